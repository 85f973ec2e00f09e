"""The skill layer's callback lists, defined once: a handle's subscribers, a runner's listeners
and watchers, the router's.

Adding a callback gives back the function that removes it (:func:`remover`); calling them
(:func:`call_each`) logs what one raises and goes on with the others, so a caller's bug stays
with that caller.

Example:
    >>> import threading
    >>> seen, fns, lock = [], [], threading.Lock()
    >>> fns.append(seen.append)
    >>> remove = remover(lock, fns, seen.append)
    >>> call_each(fns, 1, "example callback")
    >>> remove()
    >>> call_each(fns, 2, "example callback")
    >>> seen
    [1]
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager
from typing import Any, TypeVar

__all__ = ["call_each", "remover"]

log = logging.getLogger("openral.skills")

_T = TypeVar("_T")


def call_each(fns: Iterable[Callable[[_T], object]], arg: _T, what: str) -> None:
    """Calls each of ``fns`` with ``arg``, in order; what one raises is logged as ``what``'s.

    It calls a copy of ``fns``: a callback may remove itself.
    """
    for fn in list(fns):
        try:
            fn(arg)
        except Exception as e:  # a callback's bug stays with the callback
            log.warning("%s %r raised: %r", what, fn, e)


def remover(lock: AbstractContextManager[Any], fns: list[_T], fn: _T) -> Callable[[], None]:
    """The function that takes ``fn`` out of ``fns`` under ``lock`` (a no-op once it is out)."""

    def remove() -> None:
        with lock:
            if fn in fns:
                fns.remove(fn)

    return remove

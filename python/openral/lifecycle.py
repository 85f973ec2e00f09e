"""``with`` for openral's objects, defined once: what entering does and what leaving undoes.

- :class:`Started`: ``with x:`` calls ``x.start()`` (and gives what it returns), then
  ``x.stop()`` — a bus, a bridge, a detector runner, the dashboard.
- :class:`Stops`: ``with x:`` gives ``x`` (already running), then ``x.stop()`` — a consumer.
- :class:`Closes`: ``with x:`` gives ``x``, then ``x.close()`` — a skill runner, a recorder, a
  sink.

Leaving always runs, whatever ended the block; exceptions are not swallowed.

Stopping waits for a thread a bounded time (:func:`join_thread`); one that outlives it is logged
and remembered (:func:`lingering_threads`), and the object that owned it counts it in its stats.
Delayed work (a deadline, an idle release) runs on one :class:`Scheduler` thread per owner, not a
``threading.Timer`` thread each time.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Self

__all__ = [
    "Closes",
    "Scheduled",
    "Scheduler",
    "Started",
    "Stops",
    "join_thread",
    "lingering_threads",
]

log = logging.getLogger("openral")

_lingering_lock = threading.Lock()
_lingering: list[threading.Thread] = []


def join_thread(thread: threading.Thread, timeout: float, owner: str) -> bool:
    """Waits up to ``timeout`` s for ``thread`` to end; whether it did.

    A thread still running then is logged (a warning naming ``owner``, what it was doing) and
    kept in :func:`lingering_threads` until it ends: never silently forgotten.

    Example:
        >>> t = threading.Thread(target=lambda: None)
        >>> t.start()
        >>> join_thread(t, 1.0, "an example")
        True
    """
    thread.join(timeout)
    if not thread.is_alive():
        return True
    log.warning(
        "%s: thread %s did not end within %.1f s; it is left running", owner, thread.name, timeout
    )
    with _lingering_lock:
        _lingering.append(thread)
    return False


def lingering_threads() -> list[str]:
    """The names of the threads that outlived their join (:func:`join_thread`) and still run."""
    with _lingering_lock:
        _lingering[:] = [t for t in _lingering if t.is_alive()]
        return [t.name for t in _lingering]


@dataclass(eq=False)
class Scheduled:
    """One call a :class:`Scheduler` makes at ``at`` (``time.monotonic()``) unless cancelled."""

    at: float
    fn: Callable[..., object]
    args: tuple[Any, ...] = ()
    cancelled: bool = field(default=False)

    def cancel(self) -> None:
        """It will not run (a call already running or about to run is not stopped)."""
        self.cancelled = True


class Scheduler:
    """Runs calls after a delay, one at a time, on one thread of its own.

    For owners that would otherwise start a ``threading.Timer`` for each delay: starting a
    thread waits until the new thread runs, up to milliseconds on a loaded two-core computer, and
    a skill's stop (which schedules its detector's idle release) is on a planner's cancel path.
    A call's exception is logged and the thread goes on.

    Example:
        >>> s = Scheduler("an example")
        >>> done = threading.Event()
        >>> _ = s.schedule(0.01, done.set)
        >>> done.wait(1.0)
        True
        >>> s.close()
    """

    def __init__(self, name: str):
        self.name = name
        self._cond = threading.Condition()
        self._heap: list[tuple[float, int, Scheduled]] = []
        self._order = itertools.count()
        self._closed = False
        self._running: Scheduled | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def running(self) -> Scheduled | None:
        """The call being made now (read on the scheduler's thread: which call this is)."""
        return self._running

    def schedule(self, delay_s: float, fn: Callable[..., object], *args: Any) -> Scheduled:
        """``fn(*args)`` in ``delay_s`` seconds; after :meth:`close`, never."""
        call = Scheduled(time.monotonic() + max(0.0, delay_s), fn, args)
        with self._cond:
            if self._closed:
                call.cancel()
                return call
            heapq.heappush(self._heap, (call.at, next(self._order), call))
            self._cond.notify()
        return call

    def close(self, timeout: float = 2.0) -> None:
        """Drops every call not yet made and ends the thread (waits up to ``timeout`` s for a
        call in progress). Idempotent."""
        with self._cond:
            self._closed = True
            self._heap.clear()
            self._cond.notify()
        if self._thread is not threading.current_thread():
            join_thread(self._thread, timeout, self.name)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closed:
                    if self._heap and self._heap[0][2].cancelled:
                        heapq.heappop(self._heap)
                        continue
                    wait = self._heap[0][0] - time.monotonic() if self._heap else None
                    if wait is not None and wait <= 0:
                        break
                    self._cond.wait(wait)
                if self._closed:
                    return
                call = heapq.heappop(self._heap)[2]
                self._running = call
            try:
                call.fn(*call.args)
            except Exception as e:  # one call's failure must not end the others
                log.warning("%s: scheduled %r raised: %r", self.name, call.fn, e)
            finally:
                self._running = None


class Stops:
    """``with x:`` gives ``x`` and stops it at the end."""

    def stop(self) -> None:  # pragma: no cover
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


class Started(Stops):
    """``with x:`` starts ``x`` and stops it at the end (:class:`Stops` that also starts)."""

    def start(self) -> Self:  # pragma: no cover - every user defines it
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self.start()


class Closes:
    """``with x:`` gives ``x`` and closes it at the end."""

    def close(self) -> None:  # pragma: no cover
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

"""``with`` for openral's objects, defined once: what entering does and what leaving undoes.

- :class:`Started`: ``with x:`` calls ``x.start()`` (and gives what it returns), then
  ``x.stop()`` — a bus, a bridge, a detector runner, the dashboard.
- :class:`Stops`: ``with x:`` gives ``x`` (already running), then ``x.stop()`` — a consumer.
- :class:`Closes`: ``with x:`` gives ``x``, then ``x.close()`` — a skill runner, a recorder, a
  sink.

Leaving always runs, whatever ended the block; exceptions are not swallowed.
"""

from __future__ import annotations

from typing import Any, Self

__all__ = ["Closes", "Started", "Stops"]


class Started:
    """``with x:`` starts ``x`` and stops it at the end."""

    def start(self) -> Self:  # pragma: no cover - every user defines it
        raise NotImplementedError

    def stop(self) -> None:  # pragma: no cover
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


class Stops:
    """``with x:`` gives ``x`` and stops it at the end."""

    def stop(self) -> None:  # pragma: no cover
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


class Closes:
    """``with x:`` gives ``x`` and closes it at the end."""

    def close(self) -> None:  # pragma: no cover
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

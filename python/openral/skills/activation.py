"""An activation as an event stream: what :meth:`SkillRunner.activate` returns.

::

    SkillRunner.activate ──► ActivationHandle ──► started ─► progress … ─► ended(reason, code)
                                 │                   (detector's results, at most 5 Hz)
                                 ├─ events()      iterate, in order, until ended
                                 ├─ next_event()  the event after a cursor, with a timeout
                                 ├─ wait()        the ended event, with a timeout
                                 └─ subscribe()   a callback per event (replay first)

Every door consumes the handle instead of asking the runner's status over and over: the ROS 2
action's feedback and result, MCP's and the dashboard's answers, the CLI's report of a skill
that stopped. An activation that is superseded ends with reason ``switch``, a cancelled one with
the cancel's reason, one whose camera went away as ``failed`` with code ``camera_lost``.

Memory is bounded: a handle keeps its ``started`` event, its newest ``progress`` event and its
``ended`` event, each numbered (:attr:`ActivationEvent.seq`). A subscriber that comes late, or
reads slower than results arrive, gets the current state (started, the newest progress) and then
the rest; it may skip progress events, never ``started`` or ``ended``, and never sees them out
of order.

Lock order: the runner's ``_lock`` before a handle's ``_cond``; callbacks run with ``_cond``
held (in order), so they must return quickly and must not call the runner's verbs.

Example:
    >>> h = ActivationHandle(1, "nanodet-coco")
    >>> _ = h._emit(EventKind.STARTED, SkillState.RUNNING)
    >>> _ = h._emit(EventKind.ENDED, SkillState.STOPPED, reason="cancelled")
    >>> [(e.kind.value, e.reason) for e in h.events()]
    [('started', None), ('ended', 'cancelled')]
"""

from __future__ import annotations

import dataclasses
import enum
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from openral.schemas import ObjectsMetadata
from openral.skills.callbacks import call_each, remover

__all__ = ["PROGRESS_PERIOD_S", "ActivationEvent", "ActivationHandle", "EventKind", "SkillState"]

PROGRESS_PERIOD_S = 0.2
"""The shortest time between two ``progress`` events of one activation (the first result is
announced at once)."""


class SkillState(enum.StrEnum):
    """Where the runner's skill is."""

    IDLE = "idle"
    RUNNING = "running"
    STOPPED = "stopped"
    FAILED = "failed"


class EventKind(enum.StrEnum):
    """What happened to an activation."""

    STARTED = "started"
    PROGRESS = "progress"
    ENDED = "ended"


@dataclass(frozen=True)
class ActivationEvent:
    """One event of an activation.

    Attributes:
        kind: ``started``, ``progress`` or ``ended``.
        activation: The activation's number (:attr:`ActivationHandle.id`).
        skill: Its skill.
        seq: Its place in the activation's stream (1 for the first).
        at_ns: When it happened (Unix ns).
        state: The activation's state after it: ``running`` once started, ``stopped`` or
            ``failed`` once ended.
        frames: Frames its detector had processed.
        detections: The newest result's detection count (``progress``).
        fps: Results per second over the last few (``progress``).
        result: The newest result (``progress``).
        reason: Why it ended (``ended``): ``switch``, ``deadline``, ``cancelled`` (or the
            reason a cancel gave), ``detector failed``, ``camera lost``, ``runner ended``,
            ``activation failed``, ``closed``.
        error: The error that ended it, if it failed.
        error_code: That error's code (:data:`openral.errors.CODES`), if it failed.
        camera: The camera (sensor id) the activation runs on, where known.
    """

    kind: EventKind
    activation: int
    skill: str
    seq: int
    at_ns: int
    state: SkillState
    frames: int = 0
    detections: int | None = None
    fps: float | None = None
    result: ObjectsMetadata | None = None
    reason: str | None = None
    error: str | None = None
    error_code: str | None = None
    camera: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (the result left out: it is the detections doors already serve)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "result"}
        d["kind"], d["state"] = self.kind.value, self.state.value
        return d


Callback = Callable[[ActivationEvent], object]
_SUBSCRIBER = "activation subscriber"  # how a failing callback is named in the log


class ActivationHandle:
    """One activation of a skill, from request to end, as a stream of events.

    Made by the runner (:meth:`SkillRunner.activate`); thread-safe.

    Args:
        activation: Its number.
        skill: Its skill.
        cancel: Stops this activation (if it is still the active one) with a reason.
        camera: The camera (sensor id) it runs on, where known.
    """

    def __init__(
        self,
        activation: int,
        skill: str,
        cancel: Callable[[int, str], object] | None = None,
        *,
        camera: str | None = None,
    ):
        self.id = activation
        self.skill = skill
        self.camera = camera
        self._cancel = cancel
        self._cond = threading.Condition(threading.RLock())
        self._seq = 0
        self._started: ActivationEvent | None = None
        self._progress: ActivationEvent | None = None
        self._pending: dict[str, Any] | None = None  # progress that came before started
        self._ended: ActivationEvent | None = None
        self._callbacks: list[Callback] = []

    def __repr__(self) -> str:
        where = f", camera={self.camera!r}" if self.camera is not None else ""
        return f"ActivationHandle({self.id}, {self.skill!r}{where}, {self.state.value})"

    # -- reading ----------------------------------------------------------------------------

    @property
    def activation(self) -> int:
        """Its number (the same as :attr:`id`, the name :class:`SkillStatus` uses)."""
        return self.id

    @property
    def state(self) -> SkillState:
        """``idle`` until started, ``running``, then ``stopped`` or ``failed``."""
        with self._cond:
            last = self._ended or self._started
            return last.state if last is not None else SkillState.IDLE

    @property
    def ended(self) -> ActivationEvent | None:
        """The ``ended`` event, once it happened."""
        with self._cond:
            return self._ended

    @property
    def stop_reason(self) -> str | None:
        """Why it ended (``None`` while it runs)."""
        e = self.ended
        return e.reason if e is not None else None

    @property
    def error_code(self) -> str | None:
        """The code of the error that ended it, if one did."""
        e = self.ended
        return e.error_code if e is not None else None

    @property
    def last(self) -> ActivationEvent | None:
        """The newest event."""
        with self._cond:
            return self._ended or self._progress or self._started

    def _after(self, seq: int) -> ActivationEvent | None:
        for e in (self._started, self._progress, self._ended):
            if e is not None and e.seq > seq:
                return e
        return None

    def next_event(self, after: int = 0, timeout: float | None = None) -> ActivationEvent | None:
        """The first event kept whose :attr:`~ActivationEvent.seq` is above ``after``, waiting
        up to ``timeout`` s for one (``None``: as long as it takes); ``None`` on timeout, or when
        the activation has ended and ``after`` is its last event."""
        with self._cond:
            got = self._cond.wait_for(
                lambda: (
                    self._after(after) is not None
                    or (self._ended is not None and self._ended.seq <= after)
                ),
                timeout,
            )
            return self._after(after) if got else None

    def events(self) -> Iterator[ActivationEvent]:
        """Every event kept, in order, then each new one as it happens, until ``ended``."""
        seq = 0
        while (e := self.next_event(seq)) is not None:
            seq = e.seq
            yield e
            if e.kind is EventKind.ENDED:
                return

    def wait(self, timeout: float | None = None) -> ActivationEvent | None:
        """The ``ended`` event, waiting up to ``timeout`` s for it; ``None`` on timeout."""
        with self._cond:
            self._cond.wait_for(lambda: self._ended is not None, timeout)
            return self._ended

    def subscribe(self, fn: Callback) -> Callable[[], None]:
        """Calls ``fn`` with every event kept so far, then with each new one, in order, on the
        thread that made it, with the handle's lock held: ``fn`` must return quickly (set an
        event, put on a queue) and must not call the runner. What it raises is logged.

        Returns:
            A function that removes the callback.
        """
        with self._cond:
            for e in (self._started, self._progress, self._ended):
                if e is not None:
                    call_each((fn,), e, _SUBSCRIBER)
            self._callbacks.append(fn)
        return remover(self._cond, self._callbacks, fn)

    def cancel(self, reason: str = "cancelled") -> ActivationEvent | None:
        """Stops this activation if it is still the active one (its branch is detached when
        this returns); a no-op once it has ended.

        Returns:
            The ``ended`` event (``None`` if another thread is still ending it).
        """
        if self.ended is None and self._cancel is not None:
            self._cancel(self.id, reason)
        return self.ended

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: id, skill, state and the newest event."""
        last = self.last
        return {
            "id": self.id,
            "skill": self.skill,
            "camera": self.camera,
            "state": self.state.value,
            "last_event": last.to_dict() if last is not None else None,
        }

    # -- the runner's side ------------------------------------------------------------------

    def _emit(self, kind: EventKind, state: SkillState, **fields: Any) -> ActivationEvent | None:
        """Records and announces one event; ``None`` when it is dropped (anything after
        ``ended``, a second ``started``). A progress event before ``started`` waits for it."""
        with self._cond:
            if self._ended is not None or (kind is EventKind.STARTED and self._started):
                return None
            if kind is EventKind.PROGRESS and self._started is None:
                self._pending = fields
                return None
            event = self._record(kind, state, fields)
            if kind is EventKind.STARTED and self._pending is not None:
                pending, self._pending = self._pending, None
                self._record(EventKind.PROGRESS, state, pending)
            return event

    def _record(
        self, kind: EventKind, state: SkillState, fields: dict[str, Any]
    ) -> ActivationEvent:
        self._seq += 1
        event = ActivationEvent(
            kind,
            self.id,
            self.skill,
            self._seq,
            time.time_ns(),
            state,
            **fields,
            camera=self.camera,
        )
        if kind is EventKind.STARTED:
            self._started = event
        elif kind is EventKind.PROGRESS:
            self._progress = event
        else:
            self._ended = event
        self._cond.notify_all()
        call_each(self._callbacks, event, _SUBSCRIBER)
        return event

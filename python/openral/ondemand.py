"""A tee branch that exists only while someone wants what it delivers.

The ROS image topics (a branch while the topic has subscribers) and the dashboard's live video (a
JPEG branch while a browser watches) are the same thing: one thread polls ``wanted()``, attaches
the branch (built by ``spec()``, rate-limited and sized in the bus) when it turns true, hands
every frame to ``deliver`` through the bus's one consumer loop (:class:`openral.bus.Consumer`,
run on this thread) and detaches when it turns false. Nobody watching: no branch, no
conversion, no copy. A spec that changes while attached (a new rate or quality) replaces the
branch. A ``wanted()`` or ``spec()`` that raises is a fault, not an answer: it is counted in
:attr:`OnDemandBranch.errors`, kept in :attr:`OnDemandBranch.last_error` and logged (the branch
is detached meanwhile and asked again after :data:`RETRY_S`).

A camera the robot restarts gets a fresh bus: given a function that returns the camera's bus
now instead of a bus (``lambda: robot.bus("wrist")``), the branch follows it. The old bus's
branch ends with its camera; after :data:`RETRY_S` the function is asked again and the branch
is attached to whatever bus it returns (while it raises, the camera has none: a fault, retried).

Example:
    >>> from openral.bus import BranchSpec, CameraBus, Source
    >>> got = []
    >>> viewers = [1]
    >>> with CameraBus(Source.test_pattern(width=64, height=48, fps=30)) as bus:
    ...     tap = OnDemandBranch(bus, lambda: BranchSpec(name="view", format="JPEG"),
    ...                          wanted=lambda: bool(viewers), deliver=got.append).start()
    ...     _ = tap.wait_attached(True, timeout=5)
    ...     viewers.clear()
    ...     detached = tap.wait_attached(False, timeout=5)
    ...     tap.stop()
    >>> detached, [b.name for b in bus.branches()]
    (True, [])
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import TypeAlias

from openral.bus import Branch, BranchSpec, CameraBus, Consumer, CudaFrame, Frame
from openral.errors import OpenralError
from openral.lifecycle import join_thread

__all__ = ["BusSource", "OnDemandBranch"]

#: A bus, or a function returning a camera's bus now (its current one after a restart; raising
#: :class:`~openral.errors.OpenralError` while it has none).
BusSource: TypeAlias = CameraBus | Callable[[], CameraBus]

log = logging.getLogger("openral.ondemand")

#: How often ``wanted()`` is asked while nothing is attached (while a branch is, it is asked
#: before every pull of the consumer loop).
POLL_S = 0.1
#: How long after a refused attach (or a ``wanted()`` that raised) before trying again.
RETRY_S = 1.0


class OnDemandBranch:
    """Keeps one branch attached exactly while ``wanted()`` is true, on its own thread.

    Args:
        bus: The camera bus, or a function returning it now (:data:`BusSource`: asked before
            every attach, so the branch follows a camera the robot restarted).
        spec: The branch wanted now (asked on every poll; a different answer replaces the
            attached branch).
        wanted: Whether anyone wants the frames now (matched subscribers, connected viewers).
        deliver: Called with each frame on the branch's thread; what it raises is counted in
            :attr:`errors` and logged, never fatal.
        on_detach: Called with each branch after it was detached (its final stats); what it
            raises is counted in :attr:`errors` and logged.
        poll_s: How often ``wanted()`` is asked.
    """

    def __init__(
        self,
        bus: BusSource,
        spec: Callable[[], BranchSpec],
        *,
        wanted: Callable[[], bool],
        deliver: Callable[[Frame], object],
        on_detach: Callable[[Branch], object] | None = None,
        poll_s: float = POLL_S,
    ):
        self._bus_source = bus
        self._bus = bus if isinstance(bus, CameraBus) else None  # the bus of the last attach
        self._spec, self._wanted, self._deliver = spec, wanted, deliver
        self._on_detach = on_detach
        self._poll_s = poll_s
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._changed = threading.Condition()
        self._branch: Branch | None = None
        self._thread: threading.Thread | None = None
        #: Frames ``deliver`` raised on, attaches or pulls the bus refused, and the times
        #: ``wanted()``, ``spec()`` or ``on_detach`` raised.
        self.errors = 0
        #: The last of those errors, in words.
        self.last_error: str | None = None
        #: Threads that did not end within :meth:`stop`'s timeout (logged; still running).
        self.lingering = 0
        #: Frames delivered.
        self.delivered = 0
        #: Times a branch was attached.
        self.attaches = 0

    @property
    def bus(self) -> CameraBus | None:
        """The bus it attached to last (the bus given, before any attach)."""
        return self._bus

    def _current_bus(self) -> CameraBus:
        source = self._bus_source
        self._bus = bus = source if isinstance(source, CameraBus) else source()
        return bus

    @property
    def branch(self) -> Branch | None:
        """The branch attached now, if any."""
        return self._branch

    def start(self) -> OnDemandBranch:
        """Starts the thread (idempotent)."""
        if self._thread is None:
            # A fresh event per thread: a thread that outlived an earlier stop() stays stopped.
            self._stop = stop = threading.Event()
            self._thread = threading.Thread(
                target=self._loop,
                args=(stop,),
                name=f"openral-ondemand-{self._spec().name}",
                daemon=True,
            )
            self._thread.start()
        return self

    def wake(self) -> None:
        """Asks ``wanted()`` now instead of at the next poll (a viewer just connected)."""
        self._wake.set()

    def stop(self, timeout: float = 5.0) -> None:
        """Stops the thread and detaches the branch. Idempotent.

        A thread still running after ``timeout`` s (a ``deliver`` that blocks) is logged and
        counted in :attr:`lingering`; it detaches its branch when it ends."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            if not join_thread(self._thread, timeout, "on-demand branch"):
                self.lingering += 1
            self._thread = None

    def wait_attached(self, attached: bool, timeout: float) -> bool:
        """Waits until a branch is (``True``) or is not (``False``) attached; whether it came."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while (self._branch is not None) != attached:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
        return True

    def _set(self, branch: Branch | None) -> None:
        with self._changed:
            self._branch = branch
            self._changed.notify_all()

    def _fault(self, what: str, e: BaseException | str) -> None:
        """Counts an error; logs it unless it repeats the last one (a poll that fails every
        time costs one log line, not ten a second)."""
        self.errors += 1
        text = f"{what}: {e if isinstance(e, str) else f'{type(e).__name__}: {e}'}"
        if text != self.last_error:
            log.warning("%s", text)
        self.last_error = text

    def _detach(self, bus: CameraBus, branch: Branch) -> None:
        if branch.attached:
            with contextlib.suppress(OpenralError):
                bus.detach(branch)
        self._set(None)
        if self._on_detach is not None:
            try:
                self._on_detach(branch)
            except Exception as e:
                self._fault(f"{branch.name}: on_detach", e)
        log.info("%s: nobody wants it; detached", branch.name)

    def _idle(self, seconds: float) -> None:
        self._wake.wait(seconds)
        self._wake.clear()

    def _deliver_one(self, frame: Frame | CudaFrame) -> None:
        self._deliver(frame)  # type: ignore[arg-type]  # the branch's spec says which
        self.delivered += 1

    def _loop(self, stop: threading.Event) -> None:
        spec = self._spec()
        while not stop.is_set():
            try:
                wanted = self._wanted()
                spec = self._spec()
            except Exception as e:  # a fault of its owner (a ROS context gone under us...)
                self._fault(f"{spec.name}: asking whether it is wanted", e)
                self._idle(RETRY_S)
                continue
            if not wanted:
                self._idle(self._poll_s)
                continue
            try:
                bus = self._current_bus()
                branch = bus.attach(spec)
            except OpenralError as e:
                self._fault(f"cannot attach {spec.name}", e)
                self._idle(RETRY_S)
                continue
            if not self._serve(stop, bus, branch, spec):
                self._idle(RETRY_S)

    def _serve(
        self, stop: threading.Event, bus: CameraBus, branch: Branch, spec: BranchSpec
    ) -> bool:
        """Runs the one consumer loop on ``branch`` (on this thread) while it is wanted as it
        is, then detaches it; whether it ended without a fault."""
        self.attaches += 1
        self._set(branch)
        log.info("%s: wanted; attached", spec.name)
        consumer = Consumer(
            branch, self._deliver_one, bus=bus, name=f"ondemand-{spec.name}", start=False
        )
        counted, faulted = 0, False

        def keep() -> bool:
            nonlocal counted, faulted
            counted = self._count_delivery_errors(consumer, counted, spec)
            if stop.is_set():
                return False
            try:
                return self._wanted() and self._spec() == spec  # a new spec: a new branch
            except Exception as e:
                self._fault(f"{spec.name}: asking whether it is wanted", e)
                faulted = True
                return False

        try:
            end = consumer.run(keep=keep)
        finally:
            self._count_delivery_errors(consumer, counted, spec)
            self._detach(bus, branch)
        if end.reason != "stopped":  # detached under us, the camera lost, the branch failed
            self._fault(spec.name, end.error or f"the branch was {end.reason}")
            return end.reason == "detached"
        return not faulted

    def _count_delivery_errors(self, consumer: Consumer, counted: int, spec: BranchSpec) -> int:
        """Adds the frames ``deliver`` raised on since ``counted`` to :attr:`errors` (the loop
        logged the first); returns the new count."""
        now = consumer.error_count
        if now > counted:
            self.errors += now - counted
            if consumer.errors:
                e = consumer.errors[-1]
                self.last_error = f"{spec.name}: delivering a frame: {type(e).__name__}: {e}"
        return now

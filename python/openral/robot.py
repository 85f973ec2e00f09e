"""A robot at run time: one camera bus per camera of its robot file, kept running.

:class:`Robot` owns a :class:`~openral.bus.CameraBus` per camera and an
:class:`~openral.observe.Observer` over their observation branches. Each bus supervises its own
source (``teebus``: a live camera that drops is rebuilt in place, with backoff, the bus and its
branches untouched); on top of that the robot watches each bus from one thread of its own: a
camera whose bus failed, ended or never started is reported (:meth:`Robot.events`,
:meth:`Robot.status`) and started again with backoff, a fresh bus in its place, while the other
cameras run on, never waiting for it.

Example:
    >>> from openral.schemas.robot import RobotConfig
    >>> cfg = RobotConfig.from_options(["a=test:64x48@30", "b=test:64x48@30"])
    >>> with Robot(cfg) as robot:
    ...     o = robot.observe(max_skew_ms=40, max_age_ms=500, timeout=2.0, on_missing="wait")
    ...     st = robot.status()
    >>> sorted(o.frames), st["a"].state, robot.default
    (['a', 'b'], 'playing', 'a')
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Self

from openral import _native
from openral.bus import BusEvent, CameraBus
from openral.errors import OpenralError
from openral.lifecycle import Started, join_thread
from openral.observe import DEFAULT_RING_DEPTH, Observation, Observer, OnMissing, observation_spec
from openral.schemas.robot import CameraConfig, RobotConfig

__all__ = ["CameraStatus", "Robot", "RobotEvent"]

log = logging.getLogger("openral.robot")

_BUS = _native.BusOptions()
#: How often the robot's thread looks at its cameras, s.
WATCH_INTERVAL_S = 0.05
#: First and longest wait before a failed camera is started again, s.
RESTART_BACKOFF_S = (0.25, 8.0)
#: Events the robot keeps for :meth:`Robot.events` (the oldest go first).
KEEP_EVENTS = 1024


@dataclass(frozen=True)
class RobotEvent:
    """Something that happened to one camera.

    Attributes:
        camera: The camera's sensor id.
        kind: A bus event's kind (``error``, ``eos``, ``source_lost``, ``reconnecting``,
            ``reconnected``, ...) or the robot's own: ``camera_failed`` (its bus is lost or did
            not start), ``camera_restarted`` (a fresh bus delivers frames again).
        message: In words.
        at_ns: When, ns since the Unix epoch.
        bus_event: The bus's own event, for one the bus reported.
    """

    camera: str
    kind: str
    message: str
    at_ns: int
    bus_event: BusEvent | None = None


@dataclass(frozen=True)
class CameraStatus:
    """One camera now.

    Attributes:
        camera: Its sensor id.
        state: Its bus's state (``playing``, ``error``, ...), or ``failed`` while it has no
            running bus.
        restarts: How often the robot started it again.
        last_error: Why it last failed, if it did.
        source: Its source, in words.
    """

    camera: str
    state: str
    restarts: int
    last_error: str | None
    source: str


class _Camera:
    """A camera's bus and restart bookkeeping (the robot's lock guards it)."""

    def __init__(self, config: CameraConfig):
        self.config = config
        self.bus: CameraBus | None = None
        self.restarts = 0
        self.failures = 0
        self.last_error: str | None = None
        self.retry_at = 0.0
        self.reported = False


class Robot(Started):
    """The robot's cameras at run time (see the module's docstring).

    Args:
        config: The robot file.
        start_timeout: Seconds a camera's start waits for its first frame.
        hold_replay: A recording camera waits before its first frame for
            :meth:`CameraBus.resume_replay`.
        ring_depth: Frames each camera's observation ring keeps.
    """

    def __init__(
        self,
        config: RobotConfig,
        *,
        start_timeout: float = _BUS.start_timeout,
        hold_replay: bool = False,
        ring_depth: int = DEFAULT_RING_DEPTH,
    ):
        self.config = config
        self.start_timeout = start_timeout
        self.hold_replay = hold_replay
        self._cams = {c.sensor_id: _Camera(c) for c in config.cameras}
        self._observer = Observer(list(self._cams), ring_depth)
        self._lock = threading.Lock()
        self._events: deque[RobotEvent] = deque(maxlen=KEEP_EVENTS)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def cameras(self) -> list[str]:
        """The cameras' sensor ids, in the robot file's order."""
        return list(self._cams)

    @property
    def default(self) -> str:
        """The default camera's sensor id."""
        return self.config.default

    def bus(self, camera: str | None = None) -> CameraBus:
        """The running bus of ``camera`` (default: the default camera).

        Raises:
            BusError: The camera has no running bus now (it failed; the robot restarts it).
            KeyError: No such camera.
        """
        cam = self._cams[camera or self.default]
        bus = cam.bus
        if bus is None:
            from openral.errors import BusError

            raise BusError(f"camera {cam.config.sensor_id} is not running: {cam.last_error}")
        return bus

    def start(self) -> Self:
        """Starts every camera (each waits for its first frame) and the robot's thread.

        A camera other than the default that does not start is reported and retried; the
        default camera's failure raises (stopping the others).

        Raises:
            SourceError, BusError, GpuError: The default camera did not start.
        """
        for name, cam in self._cams.items():
            try:
                self._start_camera(cam)
            except OpenralError as e:
                if name == self.default:
                    self.stop()
                    raise
                self._failed(cam, str(e))
        self._stop.clear()
        self._thread = threading.Thread(target=self._watch, name="openral-robot", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stops the robot's thread and every camera. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            join_thread(self._thread, self.start_timeout + 2.0, "the robot's camera watch")
            self._thread = None
        for name, cam in self._cams.items():
            self._observer.untap(name)
            with self._lock:
                bus, cam.bus = cam.bus, None
            if bus is not None:
                bus.stop()

    def observe(
        self,
        cameras: Sequence[str] | None = None,
        *,
        max_skew_ms: float,
        max_age_ms: float,
        timeout: float = 0.0,
        on_missing: OnMissing = "omit",
    ) -> Observation:
        """One frame per camera, matched by capture time (:meth:`Observer.observe`)."""
        return self._observer.observe(
            cameras,
            max_skew_ms=max_skew_ms,
            max_age_ms=max_age_ms,
            timeout=timeout,
            on_missing=on_missing,
        )

    def status(self) -> dict[str, CameraStatus]:
        """Every camera now."""
        out = {}
        with self._lock:
            for name, cam in self._cams.items():
                bus = cam.bus
                out[name] = CameraStatus(
                    camera=name,
                    state="failed" if bus is None else bus.state,
                    restarts=cam.restarts,
                    last_error=cam.last_error,
                    source=cam.config.source if bus is None else bus.source_description,
                )
        return out

    def events(self) -> list[RobotEvent]:
        """Every event since the last call: each camera's bus events and the robot's own."""
        out = []
        while self._events:
            try:
                out.append(self._events.popleft())
            except IndexError:
                break
        return out

    # -- the watch ---------------------------------------------------------------------------

    def _start_camera(self, cam: _Camera) -> None:
        c = cam.config
        src = c.source_spec()
        if self.hold_replay and src.kind == "mcap":
            src = src.with_start_paused(True)
        bus = CameraBus(
            src,
            sensor_id=c.sensor_id,
            memory=c.memory,
            policy_format=c.policy_format,
            policy_memory=c.policy_memory,
            start_timeout=self.start_timeout,
        )
        bus.start()
        try:
            branch = bus.attach(observation_spec(bus, c.width, c.height, c.fps))
        except OpenralError:
            bus.stop()
            raise
        self._observer.tap(c.sensor_id, branch)
        with self._lock:
            cam.bus = bus

    def _event(
        self, camera: str, kind: str, message: str, bus_event: BusEvent | None = None
    ) -> None:
        at = time.time_ns() if bus_event is None else bus_event.at_ns
        self._events.append(RobotEvent(camera, kind, message, at, bus_event))

    def _failed(self, cam: _Camera, why: str) -> None:
        name = cam.config.sensor_id
        cam.last_error = why
        cam.failures += 1
        lo, hi = RESTART_BACKOFF_S
        cam.retry_at = time.monotonic() + min(hi, lo * 2 ** min(cam.failures - 1, 16))
        if not cam.reported:
            cam.reported = True
            log.warning("camera %s failed: %s (restarting it)", name, why)
            self._event(name, "camera_failed", why)

    def _watch(self) -> None:
        while not self._stop.wait(WATCH_INTERVAL_S):
            for cam in self._cams.values():
                if self._stop.is_set():
                    return
                try:
                    self._look_at(cam)
                except Exception as e:  # one camera's trouble never ends the watch
                    log.exception("camera %s: %r", cam.config.sensor_id, e)

    def _look_at(self, cam: _Camera) -> None:
        name = cam.config.sensor_id
        bus = cam.bus
        if bus is not None:
            for ev in bus.events():
                self._event(name, ev.kind, ev.message, ev)
            lost = bus.lost
            if lost is None:
                return
            self._observer.untap(name)
            with self._lock:
                cam.bus = None
            bus.stop()
            self._failed(cam, lost)
            return
        if time.monotonic() < cam.retry_at:
            return
        try:
            self._start_camera(cam)
        except OpenralError as e:
            self._failed(cam, str(e))
            return
        cam.restarts += 1
        cam.reported = False
        self._event(name, "camera_restarted", f"started again (restart {cam.restarts})")

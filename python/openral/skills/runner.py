"""``SkillRunner``: what the reasoner's tool calls do. Activate = attach, cancel = detach.

``ExecuteSkill`` on a detector skill builds its detector (on the tier the capability probe picks),
attaches its tee branch and starts it; ``CancelSkill``, the call's deadline or :meth:`deactivate`
detaches it. One skill is active at a time on the runner's camera (activating another first
stops the current one with stop reason ``switch``; the bus's TeeManager already holds many
branches); a robot's cameras have a runner each behind :class:`~openral.skills.SkillRouter`.
Every door calls the same runners: in-process :meth:`SkillRunner.handle`, the ROS 2 action
(:mod:`openral.ros`) and the MCP server (:mod:`openral.mcp`).

- Goal parameters (``max_fps``, ``score_threshold``, ``classes``, ``query``) are checked against
  the skill (:mod:`openral.skills.goal`) and applied to that activation only.
- A detector that fails, or an activation that fails for any reason, leaves the state ``failed``
  with the error; the bus is never touched. The detector's own thread reports its failure: the
  state changes, the activation ends (:meth:`history`), listeners hear it and the idle release
  starts at once, whether or not anyone asks for the status (:meth:`status` only reads).
- :meth:`activate` (and :meth:`start`, for a call the palette already checked,
  :meth:`ToolPalette.check_call`) returns the activation as an event stream
  (:class:`~openral.skills.activation.ActivationHandle`): ``started``, ``progress`` (the
  detector's results, at most 5 Hz), ``ended`` with its reason and error code. Every door
  consumes it; :meth:`watch` hears every activation's events.
- Listeners (:meth:`add_listener`) get the status after every change of state, from whichever
  thread made it: a tool call, a deadline, a failed detector.
- Sinks belong to whoever made them: the same sinks receive every activation's results and the
  runner never closes them.
- Idle cost is zero: a detector no skill uses is released (model, GPU memory, sidecar process)
  ``idle_release_s`` after it stopped (0: at once); activating it again rebuilds it.
  :attr:`SkillStatus.loaded` shows what is held and until when.

Lock order: ``_lock`` (an RLock), then an activation handle's lock; idle-release timers and the
report of a detector that ended by itself take ``_lock`` on their own threads (never the
detector's thread: stopping a detector waits for that thread while holding ``_lock``; the
detector's thread takes only its handle's lock, for ``progress``). Listeners run with ``_lock``
held, watchers with the handle's.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from openral.bus import CameraBus, Wait
from openral.detectors import (
    Detector,
    DetectorRunner,
    RunnerStats,
    build_manifest_detector,
)
from openral.detectors.runner import FrameSink, Sink
from openral.errors import OpenralError, SkillError, error_code
from openral.lifecycle import Closes, Scheduled, Scheduler
from openral.schemas import AnyManifest, DetectorManifest, ObjectsMetadata
from openral.skills.activation import (
    PROGRESS_PERIOD_S,
    ActivationEvent,
    ActivationHandle,
    EventKind,
    SkillState,
)
from openral.skills.callbacks import call_each, remover
from openral.skills.goal import ActivationRequest, SkillGoal, check_deadline, parse_goal
from openral.skills.palette import (
    AnyToolCall,
    CancelSkill,
    ExecuteSkill,
    SetDetectorQuery,
    ToolPalette,
    build_tool_palette,
    exclusion,
)
from openral.skills.registry import SkillRegistry
from openral.skills.status import (
    DEFAULT_IDLE_RELEASE_S,
    HISTORY,
    Activation,
    LoadedDetector,
    SkillStatus,
)

__all__ = [
    "DEFAULT_IDLE_RELEASE_S",
    "Activation",
    "ActivationEvent",
    "ActivationHandle",
    "ActivationRequest",
    "LoadedDetector",
    "SkillRunner",
    "SkillState",
    "SkillStatus",
]

log = logging.getLogger("openral.skills")


@dataclass
class _Idle:
    release_at_ns: int
    timer: Scheduled


class SkillRunner(Closes):
    """Runs the skills the reasoner activates, on one camera bus.

    Args:
        bus: A started camera bus.
        registry: Where skills are looked up by name.
        sinks: Receive every ``ObjectsMetadata`` of the active detector (never closed here).
        frame_sinks: Receive ``(meta, frame)`` (annotated previews).
        allow_noncommercial: Permit skills whose weights forbid commercial use.
        detector_factory: Builds a detector from a manifest (the tier-picking default).
        max_fps: Override of the detector's engine-aware rate (a goal's ``max_fps`` wins).
        idle_release_s: Seconds a stopped skill's detector is kept before it is released
            (0: at once).
        wait: How its detectors wait for frames (:class:`~openral.detectors.DetectorRunner`;
            a robot file's camera ``wait``; ``None``: each detector's tier decides).
    """

    def __init__(
        self,
        bus: CameraBus,
        registry: SkillRegistry,
        sinks: Iterable[Sink] = (),
        *,
        frame_sinks: Iterable[FrameSink] = (),
        allow_noncommercial: bool = False,
        detector_factory: Callable[[AnyManifest], Detector] = build_manifest_detector,
        max_fps: float | None = None,
        idle_release_s: float = DEFAULT_IDLE_RELEASE_S,
        wait: Wait | None = None,
    ):
        if not idle_release_s >= 0:  # also refuses NaN
            raise SkillError(f"idle_release_s {idle_release_s} must be >= 0", code="bad_argument")
        self.bus = bus
        self.registry = registry
        self.sinks = list(sinks)
        self.frame_sinks = list(frame_sinks)
        self.allow_noncommercial = allow_noncommercial
        self.max_fps = max_fps
        self.idle_release_s = float(idle_release_s)
        self.wait: Wait | None = wait
        self._factory = detector_factory
        self._detectors: dict[str, Detector] = {}
        self._idle: dict[str, _Idle] = {}
        self._lock = threading.RLock()
        # Held (taken without waiting) while an activation builds its detector, which may take
        # long (a large model loading): a second one meanwhile is refused as busy instead of
        # holding its door until the first is done. Taken before _lock, never the other way.
        self._starting = threading.Lock()
        self._starting_skill: str | None = None
        self._runner: DetectorRunner | None = None
        self._skill: str | None = None
        self._state = SkillState.IDLE
        self._started_ns: int | None = None
        self._deadline_ns: int | None = None
        self._stop_reason: str | None = None
        self._error: str | None = None
        self._error_code: str | None = None
        self._goal = SkillGoal()
        self._timer: Scheduled | None = None
        # Deadlines and idle releases: one thread for the runner's life, none started per stop.
        self._scheduler = Scheduler("openral-skill-timers")
        self._activation = 0
        self._last_stats: RunnerStats | None = None
        self._history: deque[Activation] = deque(maxlen=HISTORY)
        self._listeners: list[Callable[[SkillStatus], object]] = []
        self._watchers: list[Callable[[ActivationEvent], object]] = []
        self._current: ActivationHandle | None = None
        # Detector runners whose thread outlived stop(): counted while they still run.
        self._lingering: list[DetectorRunner] = []

    @property
    def palette(self) -> ToolPalette:
        """The tools this runner offers a reasoner (the registry as it is now, same licence
        guard)."""
        return build_tool_palette(self.registry, self.allow_noncommercial)

    @property
    def camera(self) -> str:
        """The camera (sensor id) this runner's skills run on: its bus's."""
        return self.bus.sensor_id

    def rebind(self, bus: CameraBus) -> None:
        """Runs the next activations on ``bus``: the camera's bus was replaced (the robot
        restarted it). A skill still running on the old bus ends ``failed`` with code
        ``camera_lost`` (its frames are gone); the next activation uses ``bus``."""
        with self._lock:
            if bus is self.bus:
                return
            old, self.bus = self.bus, bus
            if self._runner is not None:
                self._state, self._stop_reason = SkillState.FAILED, "camera lost"
                self._error = f"camera {old.sensor_id}: its bus was replaced after a failure"
                self._error_code = "camera_lost"
                self._stop_locked("camera lost", keep_state=True)
                self._notify_locked()

    # -- the reasoner's verbs ---------------------------------------------------------------

    def handle(self, call: AnyToolCall | ActivationRequest) -> SkillStatus:
        """Carries out one parsed tool call (see :meth:`ToolPalette.parse_call`, or an
        :class:`ActivationRequest` from :meth:`ToolPalette.check_call`); the status after it
        (:meth:`activate` and :meth:`start` return the activation itself)."""
        if isinstance(call, ActivationRequest):
            self.start(call)
            return self.status()
        if isinstance(call, ExecuteSkill):
            self.activate(call.skill, deadline_s=call.deadline_s, goal=call.goal_params)
            return self.status()
        if isinstance(call, CancelSkill):
            with self._lock:
                if call.skill is not None and call.skill != self._skill:
                    active = self._skill or "none"
                    raise SkillError(
                        f"cannot cancel '{call.skill}': the active skill is {active}",
                        code="not_active",
                    )
            return self.deactivate(call.reason or "cancelled")
        if isinstance(call, SetDetectorQuery):
            return self.set_query(call.query)
        raise SkillError(f"unknown tool call {call!r}", code="unknown_tool")

    def activate(
        self, name: str, *, deadline_s: float | None = None, goal: dict[str, Any] | None = None
    ) -> ActivationHandle:
        """Activates a skill: its branch appears on the bus and results flow to the sinks.

        Returns:
            The activation (:class:`ActivationHandle`): its events, started, progress, ended.

        Raises:
            SkillNotFound: No such skill (code ``unknown_skill``).
            ToolCallError: A goal parameter (``invalid_goal``) or the deadline
                (``invalid_arguments``) does not fit the skill.
            SkillError: The skill is not offered (``skill_not_offered``, ``licence_refused``),
                the camera delivers no frames (``camera_lost``), another activation is still
                starting its detector (``busy``: nothing changed), or activation failed (the code
                of its cause, e.g. ``weights_missing``; the status is then ``failed`` with the
                error; the previous skill, if any, stopped).
        """
        manifest = self.registry.get(name)
        out = exclusion(manifest, self.allow_noncommercial)
        if out is not None or not isinstance(manifest, DetectorManifest):
            why = out.reason if out is not None else "not a detector"
            raise SkillError(
                f"skill '{name}' cannot be activated: {why}",
                code=out.code if out is not None else "skill_not_offered",
            )
        request = ActivationRequest(
            manifest, parse_goal(manifest, goal), check_deadline(deadline_s)
        )
        return self.start(request)

    def start(self, request: ActivationRequest) -> ActivationHandle:
        """Activates an already checked request (from this runner's :attr:`palette`,
        :meth:`ToolPalette.check_call`): nothing is parsed or looked up again.

        Raises:
            SkillError: As :meth:`activate` (``camera_lost``, ``busy``, activation failed).
        """
        name = request.skill
        if request.camera is not None and request.camera != self.camera:
            raise SkillError(
                f"cannot activate '{name}' on camera {request.camera!r}: this runner's camera "
                f"is {self.camera!r}",
                code="unknown_camera",
            )
        if (lost := self.bus.lost) is not None:
            raise SkillError(
                f"cannot activate '{name}': the camera delivers no frames ({lost})",
                code="camera_lost",
            )
        if not self._starting.acquire(blocking=False):
            raise SkillError(
                f"cannot activate '{name}': '{self._starting_skill}' is still starting; retry "
                "once it runs or has failed (GetSkillStatus)",
                code="busy",
            )
        try:
            self._starting_skill = name
            return self._activate(request)
        finally:
            self._starting_skill = None
            self._starting.release()

    def _activate(self, request: ActivationRequest) -> ActivationHandle:
        name, parsed, deadline = request.skill, request.goal, request.deadline_s
        requested = time.time_ns()
        with self._lock:
            if self._runner is not None:
                self._stop_locked("switch")
            self._activation += 1
            self._skill, self._goal = name, parsed
            record = Activation(self._activation, name, requested, camera=self.camera)
            self._history.append(record)
            handle = ActivationHandle(self._activation, name, _cancel_of(self), camera=self.camera)
            handle.subscribe(self._forward)
            self._current = handle
            try:
                detector = self._detector(request.manifest)
                if parsed.query is not None:
                    self._set_query(detector, parsed.query)
                progress = _Progress(handle)
                runner = DetectorRunner(
                    self.bus,
                    detector,
                    [*self.sinks, progress],
                    frame_sinks=self.frame_sinks,
                    max_fps=parsed.max_fps or self.max_fps,
                    score_threshold=(
                        parsed.score_threshold
                        if parsed.score_threshold is not None
                        else detector.default_score_threshold
                    ),
                    classes=parsed.classes,
                    on_exit=_report_exit(self, self._activation),
                    wait=self.wait,
                )
                progress.runner = runner
                runner.start()
            except Exception as e:  # any tier's error: GpuError, BusError, SidecarError, ...
                self._state, self._error = SkillState.FAILED, f"{type(e).__name__}: {e}"
                # A foreign exception from a tier is that tier failing, not (yet) our bug.
                code = error_code(e) if isinstance(e, OpenralError) else "activation_failed"
                self._error_code = code
                self._stop_reason, self._started_ns, self._deadline_ns = (
                    "activation failed",
                    None,
                    None,
                )
                self._retire_locked(name)
                record.stop_reason, record.error = self._stop_reason, self._error
                record.error_code = code
                record.stopped_ns = time.time_ns()
                log.warning("cannot activate %s: %s", name, self._error)
                self._end_locked(record)
                self._notify_locked()
                raise SkillError(f"cannot activate '{name}': {e}", code=code) from e
            self._runner, self._state = runner, SkillState.RUNNING
            self._started_ns, self._error, self._stop_reason = time.time_ns(), None, None
            self._error_code = None
            record.started_ns = self._started_ns
            self._deadline_ns = None
            if deadline is not None:
                self._deadline_ns = self._started_ns + int(deadline * 1e9)
                self._timer = self._scheduler.schedule(deadline, self._expire, self._activation)
            log.info("activated %s (goal %s)", name, parsed.to_dict())
            handle._emit(EventKind.STARTED, SkillState.RUNNING)
            self._notify_locked()
            return handle

    def deactivate(self, reason: str = "deactivated") -> SkillStatus:
        """Stops the active skill and detaches its branch (no-op when idle)."""
        with self._lock:
            if self._runner is not None:
                self._stop_locked(reason)
                return self._notify_locked()
            return self.status()

    def set_query(self, query: str) -> SkillStatus:
        """Retargets the active open-vocabulary detector."""
        with self._lock:
            det = self._runner.detector if self._runner is not None else None
            self._set_query(det, query)
            return self.status()

    def _set_query(self, det: Detector | None, query: str) -> None:
        setter = getattr(det, "set_query", None)
        if det is None or not callable(setter):
            raise SkillError(
                f"SetDetectorQuery needs an active open-vocabulary (vlm_sidecar) skill; "
                f"active: {self._skill if self._runner is not None else 'none'}",
                code="query_unsupported",
            )
        setter(query)

    # -- state ------------------------------------------------------------------------------

    def status(self) -> SkillStatus:
        """What is running, since when, how it is doing, and which detectors are held (it only
        reads: a detector that ended by itself has already been reported)."""
        with self._lock:
            r = self._runner
            loaded = tuple(
                LoadedDetector(
                    skill=n,
                    tier=d.tier.value,
                    active=r is not None and n == self._skill,
                    release_at_ns=self._idle[n].release_at_ns if n in self._idle else None,
                    cameras=d.users,
                )
                for n, d in sorted(self._detectors.items())
            )
            return SkillStatus(
                skill=self._skill,
                state=self._state,
                branch=r.branch_name if r is not None else None,
                started_ns=self._started_ns,
                deadline_ns=self._deadline_ns,
                stop_reason=self._stop_reason,
                last_error=self._error,
                error_code=self._error_code,
                runner=self._last_stats if r is None else r.stats(),
                activation=self._activation,
                goal=self._goal,
                loaded=loaded,
                idle_release_s=self.idle_release_s,
                lingering_threads=sum(1 for x in self._lingering if x.lingering),
                camera=self.camera,
            )

    def add_listener(self, fn: Callable[[SkillStatus], object]) -> Callable[[], None]:
        """Calls ``fn`` with the status after every change of state (activated, stopped,
        failed), on the thread that made the change, with the runner's lock held: ``fn`` must
        return quickly (set an event, put on a queue). What it raises is logged.

        Returns:
            A function that removes the listener.
        """
        with self._lock:
            self._listeners.append(fn)
        return remover(self._lock, self._listeners, fn)

    @property
    def current(self) -> ActivationHandle | None:
        """The newest activation (running or ended), ``None`` before the first."""
        with self._lock:
            return self._current

    def watch(self, fn: Callable[[ActivationEvent], object]) -> Callable[[], None]:
        """Calls ``fn`` with every event of every activation from now on (started, progress,
        ended), in each activation's order, on the thread that made it, with that handle's lock
        held (see :meth:`ActivationHandle.subscribe`): ``fn`` must return quickly.

        Returns:
            A function that removes it.
        """
        with self._lock:
            self._watchers.append(fn)
        return remover(self._lock, self._watchers, fn)

    def _forward(self, event: ActivationEvent) -> None:
        call_each(self._watchers, event, "activation watcher")

    def _notify_locked(self) -> SkillStatus:
        st = self.status()
        call_each(self._listeners, st, "skill listener")
        return st

    def latest(self) -> tuple[ObjectsMetadata, int] | None:
        """The active skill's newest result and when it arrived (``time.monotonic_ns()``);
        ``None`` when no skill runs or it has produced nothing yet."""
        with self._lock:
            r = self._runner
        return r.latest() if r is not None else None

    def history(self) -> list[Activation]:
        """The last :data:`HISTORY` activations, oldest first (copies)."""
        with self._lock:
            out = [dataclasses.replace(a) for a in self._history]
            r = self._runner
        if out and r is not None and out[-1].first_result_ns is None:
            out[-1].first_result_ns = r.first_result_ns
        return out

    def sidecar_status(self) -> dict[str, Any] | None:
        """The active VLM sidecar skill's client status (pid, running, requests, timeouts,
        restarts, ...), or ``None`` when the active skill has no sidecar."""
        with self._lock:
            det = self._runner.detector if self._runner is not None else None
        status = getattr(det, "status", None)
        if det is None or not det.manifest.engine_spec.sidecar or not callable(status):
            return None
        got = status()
        if not dataclasses.is_dataclass(got) or isinstance(got, type):
            return None
        return dataclasses.asdict(got)

    @property
    def last_error(self) -> str | None:
        """The error that stopped the last skill, if any."""
        return self.status().last_error

    # -- detectors: built on activation, released when idle ----------------------------------

    def _detector(self, manifest: DetectorManifest) -> Detector:
        idle = self._idle.pop(manifest.name, None)
        if idle is not None:
            idle.timer.cancel()
        det = self._detectors.get(manifest.name)
        if det is not None and det.manifest != manifest:
            # The registry was refreshed and the skill changed: the old one goes first.
            log.info("%s changed on disk: releasing its old detector", manifest.name)
            del self._detectors[manifest.name]
            det.close()
            det = None
        if det is None:
            det = self._factory(manifest)
            self._detectors[manifest.name] = det
        return det

    def _retire_locked(self, name: str) -> None:
        """``name``'s detector is no longer used: release it now or after the idle time."""
        if name not in self._detectors or name in self._idle:
            return
        if self.idle_release_s <= 0:
            self._release_locked(name)
            return
        timer = self._scheduler.schedule(self.idle_release_s, self._release_idle, name)
        self._idle[name] = _Idle(time.time_ns() + int(self.idle_release_s * 1e9), timer)

    def _release_idle(self, name: str) -> None:
        with self._lock:
            idle = self._idle.get(name)
            # A re-activation cancelled this timer (it may already have fired and be waiting).
            if idle is None or idle.timer is not self._scheduler.running:
                return
            self._release_locked(name)

    def _release_locked(self, name: str) -> None:
        idle = self._idle.pop(name, None)
        if idle is not None:
            idle.timer.cancel()
        det = self._detectors.pop(name, None)
        if det is not None:
            try:
                det.close()
            except Exception as e:  # releasing must not take the runner down
                log.warning("closing %s's detector: %s: %s", name, type(e).__name__, e)
            log.info("released %s's detector (idle)", name)

    def _stop_locked(self, reason: str, keep_state: bool = False) -> None:
        began = time.time_ns()
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        runner, self._runner = self._runner, None
        if runner is not None:
            runner.stop()
            self._last_stats = runner.stats()
            self._lingering = [x for x in self._lingering if x.lingering]
            if runner.lingering:
                self._lingering.append(runner)
        if not keep_state:
            self._state, self._stop_reason = SkillState.STOPPED, reason
        if self._history and self._history[-1].activation == self._activation:
            record = self._history[-1]
            record.first_result_ns = runner.first_result_ns if runner is not None else None
            record.stop_requested_ns, record.stopped_ns = began, time.time_ns()
            record.stop_reason, record.error = reason, self._error
            record.error_code = self._error_code
            if runner is not None and self._last_stats is not None:
                record.frames = self._last_stats.frames_processed
            self._end_locked(record)
        if self._skill is not None:
            self._retire_locked(self._skill)
        log.info("stopped %s: %s", self._skill, reason)

    def _end_locked(self, record: Activation) -> None:
        """The activation of ``record`` ended: its handle says so (reason, error, code)."""
        h = self._current
        if h is not None and h.id == record.activation:
            h._emit(
                EventKind.ENDED,
                self._state,
                frames=record.frames,
                reason=record.stop_reason,
                error=record.error,
                error_code=record.error_code,
            )

    def _cancel_activation(self, activation: int, reason: str) -> None:
        """:meth:`ActivationHandle.cancel`: stops ``activation`` if it is still the active one."""
        with self._lock:
            if activation == self._activation and self._runner is not None:
                self._stop_locked(reason)
                self._notify_locked()

    def _expire(self, activation: int) -> None:
        with self._lock:
            if activation == self._activation and self._runner is not None:
                self._stop_locked("deadline")
                self._notify_locked()

    def _detector_ended(self, activation: int, runner: DetectorRunner) -> None:
        """A detector's thread ended by itself (reported by it, handled on a thread of its own):
        the activation ends with the detector's error, its detector goes to the idle release."""
        with self._lock:
            if activation != self._activation or self._runner is not runner:
                return  # stopped or switched meanwhile: that stop reported it
            error, code = runner.last_error, runner.last_error_code
            if code == "camera_lost":
                self._stop_reason = "camera lost"
            else:
                self._stop_reason = "detector failed" if error else "runner ended"
            self._state = SkillState.FAILED if error else SkillState.STOPPED
            self._error, self._error_code = error, code
            log.warning("%s: %s%s", self._skill, self._stop_reason, f": {error}" if error else "")
            self._stop_locked(self._stop_reason, keep_state=True)
            self._notify_locked()

    def close(self) -> None:
        """Deactivates and releases every detector built."""
        with self._lock:
            self.deactivate("closed")
            for name in list(self._detectors):
                self._release_locked(name)
        self._scheduler.close()  # outside the lock: a call in progress may be waiting for it


class _Progress:
    """The last sink of an activation's detector: its ``progress`` events, the first result at
    once, then at most one each :data:`PROGRESS_PERIOD_S` (on the detector's thread)."""

    def __init__(self, handle: ActivationHandle):
        self.handle = handle
        self.runner: DetectorRunner | None = None
        self._next = 0.0

    def __call__(self, meta: ObjectsMetadata) -> None:
        now = time.monotonic()
        if now < self._next or self.runner is None:
            return
        self._next = now + PROGRESS_PERIOD_S
        st = self.runner.stats()
        self.handle._emit(
            EventKind.PROGRESS,
            SkillState.RUNNING,
            frames=st.frames_processed,
            detections=len(meta.detections),
            fps=st.fps,
            result=meta,
        )


def _cancel_of(owner: SkillRunner) -> Callable[[int, str], None]:
    """A handle's way back to its runner, held weakly."""
    ref = weakref.ref(owner)

    def cancel(activation: int, reason: str) -> None:
        if (me := ref()) is not None:
            me._cancel_activation(activation, reason)

    return cancel


def _report_exit(owner: SkillRunner, activation: int) -> Callable[[DetectorRunner], None]:
    """A detector runner's ``on_exit``: hands the news to a thread of its own, which takes the
    skill runner's lock (the detector's thread must not: a stop holding that lock waits for it).
    Holds the skill runner weakly."""
    ref = weakref.ref(owner)

    def on_exit(runner: DetectorRunner) -> None:
        def report() -> None:
            if (me := ref()) is not None:
                me._detector_ended(activation, runner)

        threading.Thread(target=report, name="openral-skill-ended", daemon=True).start()

    return on_exit

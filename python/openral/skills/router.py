"""``SkillRouter``: one :class:`~openral.skills.SkillRunner` per camera, behind one object.

::

    doors (PlannerTools: in-process, MCP, dashboard; ROS per camera)
        │ ExecuteSkill{skill, camera?}  CancelSkill{camera?}  GetDetections{camera?}
        ▼
    SkillRouter ── camera ──► SkillRunner(head bus)    one active skill per camera
                          ├─► SkillRunner(wrist bus)   (whichever door activates last on
                          └─► SkillRunner(...)          that camera wins)

A call that names no camera goes to the default camera; one that names a camera the robot does
not have is refused with code ``unknown_camera``; ``CancelSkill`` without a camera cancels on
every camera, ``SetDetectorQuery`` without one retargets every camera running an
open-vocabulary skill. Each camera's runner is the single-camera runner unchanged, so the
one-active-skill rule, the events, the idle release and the history hold per camera, and what
one camera's skill does (fails, is switched, loses its camera) never touches another's.

Cameras come from a :class:`~openral.robot.Robot` (which restarts a failed camera with a fresh
bus) or from a mapping of sensor id to bus. Before every call on a camera the router looks up its
bus: when the robot has replaced it, the camera's runner is rebound (:meth:`SkillRunner.rebind`):
a skill still running on the old bus ends ``failed`` with code ``camera_lost`` (its frames are
gone; its activation's ``ended`` event says so, and the planner decides whether to activate it
again), and the next activation on that camera runs on the new bus. A camera with no running bus
refuses activations with ``camera_lost`` while the others go on.

Lock order: ``_lock`` (the router's tables) is never held while calling a runner.

Example:
    >>> from openral.robot import Robot
    >>> from openral.schemas.robot import RobotConfig
    >>> from openral.skills import SkillRegistry
    >>> cfg = RobotConfig.from_options(["head=test:320x240@10", "wrist=test:320x240@10"])
    >>> with Robot(cfg) as robot, SkillRouter(robot, SkillRegistry.default()) as router:
    ...     act = router.activate("nanodet-coco", camera="wrist")
    ...     states = {c: s.state.value for c, s in router.statuses().items()}
    >>> act.camera, states
    ('wrist', {'head': 'idle', 'wrist': 'running'})
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING, Any, TypeVar

from openral.bus import CameraBus, Wait
from openral.detectors import Detector, EngineShare, build_manifest_detector
from openral.detectors.runner import FrameSink, Sink
from openral.errors import OpenralError, SkillError
from openral.lifecycle import Closes
from openral.schemas import AnyManifest, ObjectsMetadata
from openral.skills.activation import ActivationEvent, ActivationHandle, SkillState
from openral.skills.callbacks import remover
from openral.skills.goal import ActivationRequest
from openral.skills.palette import (
    AnyToolCall,
    CancelSkill,
    ExecuteSkill,
    SetDetectorQuery,
    ToolPalette,
    build_tool_palette,
)
from openral.skills.registry import SkillRegistry
from openral.skills.runner import SkillRunner
from openral.skills.status import DEFAULT_IDLE_RELEASE_S, Activation, SkillStatus

if TYPE_CHECKING:
    from openral.robot import Robot

__all__ = ["SkillRouter"]

_F = TypeVar("_F", bound=Callable[..., object])


class SkillRouter(Closes):
    """Routes the reasoner's calls to one skill runner per camera (see the module's docstring).

    Args:
        cameras: A started :class:`~openral.robot.Robot`, or sensor id → started bus (the
            first is the default unless ``default`` names another).
        registry: Where skills are looked up by name.
        sinks: Receive every camera's results (each ``ObjectsMetadata`` names its sensor).
        frame_sinks: Receive ``(meta, frame)`` of every camera.
        default: The default camera (a mapping's; a robot's is its robot file's).
        share_engines: Cameras running the same skill share one engine
            (:class:`~openral.detectors.EngineShare`: one loaded model; on the GPU tier their
            frames batched into one inference, up to one frame of each camera). ``False``: each
            camera's skill builds its own detector.
        **runner_options: The runners' other options (``allow_noncommercial``,
            ``detector_factory``, ``max_fps``, ``idle_release_s``), the same for every camera.
    """

    def __init__(
        self,
        cameras: Robot | Mapping[str, CameraBus],
        registry: SkillRegistry,
        sinks: Iterable[Sink] = (),
        *,
        frame_sinks: Iterable[FrameSink] = (),
        default: str | None = None,
        allow_noncommercial: bool = False,
        detector_factory: Callable[[AnyManifest], Detector] = build_manifest_detector,
        max_fps: float | None = None,
        idle_release_s: float = DEFAULT_IDLE_RELEASE_S,
        share_engines: bool = True,
    ):
        self.registry = registry
        self.allow_noncommercial = allow_noncommercial
        self._source = cameras
        if isinstance(cameras, Mapping):
            self._cameras = list(cameras)
            self.default = default or self._cameras[0]
        else:
            self._cameras = cameras.cameras
            self.default = default or cameras.default
        if self.default not in self._cameras:
            raise SkillError(
                f"default camera {self.default!r} is not a camera here", code="bad_argument"
            )
        #: The engines the cameras' skills share (``None``: one camera, or not shared).
        self.share: EngineShare | None = None
        if share_engines and len(self._cameras) > 1:
            self.share = EngineShare(
                None if detector_factory is build_manifest_detector else detector_factory,
                max_batch=len(self._cameras),
            )
        self._options: dict[str, Any] = {
            "allow_noncommercial": allow_noncommercial,
            "detector_factory": self.share if self.share is not None else detector_factory,
            "max_fps": max_fps,
            "idle_release_s": idle_release_s,
        }
        self._sinks: list[Sink] = list(sinks)
        self._frame_sinks: list[FrameSink] = list(frame_sinks)
        self._camera_sinks: dict[str, list[Sink]] = {}
        self._watchers: list[Callable[[ActivationEvent], object]] = []
        self._listeners: list[Callable[[SkillStatus], object]] = []
        self._lock = threading.Lock()
        self._runners: dict[str, SkillRunner] = {}
        self._owned = True
        #: Whether the palette's ``camera`` arguments enumerate the cameras (a router made by
        #: :meth:`of` offers the single runner's palette, unchanged).
        self.lists_cameras = True
        for cam in self._cameras:
            with contextlib.suppress(SkillError):  # not running now: made when it is back
                self._runner_for(cam)

    @classmethod
    def of(cls, runner: SkillRunner) -> SkillRouter:
        """A router of one camera over an existing runner (which it does not close)."""
        router = cls({runner.camera: runner.bus}, runner.registry)
        router.allow_noncommercial = runner.allow_noncommercial
        router._runners = {runner.camera: runner}
        router._owned = False
        router.lists_cameras = False
        return router

    # -- cameras ----------------------------------------------------------------------------

    @property
    def cameras(self) -> list[str]:
        """The cameras' sensor ids (the default first only if it is first in the robot)."""
        return list(self._cameras)

    def camera(self, camera: str | None) -> str:
        """``camera``, or the default for ``None``.

        Raises:
            SkillError: No such camera (code ``unknown_camera``).
        """
        if camera is None:
            return self.default
        if camera not in self._cameras:
            raise SkillError(
                f"no camera {camera!r}; cameras: {', '.join(self._cameras)}", code="unknown_camera"
            )
        return camera

    def frame_id(self, camera: str | None = None) -> str | None:
        """The robot file's ``frame_id`` of ``camera``, if it names one."""
        cam = self.camera(camera)
        if isinstance(self._source, Mapping):
            return None
        return self._source.config.camera(cam).frame_id

    def bus(self, camera: str | None = None) -> CameraBus:
        """The running bus of ``camera`` (default: the default camera).

        Raises:
            SkillError: No such camera (``unknown_camera``), or it has no running bus now
                (``camera_lost``: the robot is restarting it).
        """
        cam = self.camera(camera)
        if isinstance(self._source, Mapping):
            return self._source[cam]
        try:
            return self._source.bus(cam)
        except OpenralError as e:
            raise SkillError(f"camera {cam} is not running: {e}", code="camera_lost") from None

    def runner(self, camera: str | None = None) -> SkillRunner:
        """The runner of ``camera`` (default: the default camera), on its current bus.

        Raises:
            SkillError: ``unknown_camera``, or ``camera_lost`` for a camera that has not run
                since the router was made.
        """
        return self._runner_for(self.camera(camera))

    def _runner_for(self, cam: str) -> SkillRunner:
        with self._lock:
            runner = self._runners.get(cam)
        try:
            bus = self.bus(cam)
        except SkillError:
            if runner is None:
                raise
            return runner  # its skill (if any) ends by itself: its bus is lost
        if runner is not None:
            runner.rebind(bus)  # a no-op unless the robot replaced the camera's bus
            return runner
        made = SkillRunner(
            bus,
            self.registry,
            [*self._sinks, *self._camera_sinks.get(cam, [])],
            frame_sinks=self._frame_sinks,
            wait=self._wait(cam),
            **self._options,
        )
        with self._lock:
            runner = self._runners.setdefault(cam, made)
            watchers, listeners = list(self._watchers), list(self._listeners)
        if runner is made:
            for fn in watchers:
                made.watch(fn)
            for listener in listeners:
                made.add_listener(listener)
        return runner

    def _wait(self, cam: str) -> Wait | None:
        """How the robot file has ``cam``'s detectors wait for frames (``None``, and for a bus
        mapping: as each detector's tier decides)."""
        if isinstance(self._source, Mapping):
            return None
        return self._source.config.camera(cam).wait

    def _made(self) -> list[SkillRunner]:
        with self._lock:
            return list(self._runners.values())

    # -- the reasoner's verbs ---------------------------------------------------------------

    @property
    def palette(self) -> ToolPalette:
        """The tools offered: the registry's skills, ``camera`` an enum of the cameras."""
        if not self.lists_cameras:
            return self.runner().palette
        return build_tool_palette(
            self.registry,
            self.allow_noncommercial,
            cameras=self._cameras,
            default_camera=self.default,
        )

    def start(self, request: ActivationRequest) -> ActivationHandle:
        """Activates a checked request (:meth:`ToolPalette.check_call`) on its camera.

        Raises:
            SkillError: ``unknown_camera``, ``camera_lost``, or as :meth:`SkillRunner.start`.
        """
        runner = self.runner(request.camera)
        return runner.start(request)

    def activate(
        self,
        name: str,
        *,
        camera: str | None = None,
        deadline_s: float | None = None,
        goal: dict[str, Any] | None = None,
    ) -> ActivationHandle:
        """:meth:`SkillRunner.activate` on ``camera`` (default: the default camera)."""
        return self.runner(camera).activate(name, deadline_s=deadline_s, goal=goal)

    def cancel(
        self, camera: str | None = None, *, skill: str | None = None, reason: str = "cancelled"
    ) -> list[ActivationEvent]:
        """Stops the skill on ``camera``, or on every camera (``None``); with ``skill``, only
        where that skill is the active one.

        Returns:
            The ``ended`` events of the activations it ended.

        Raises:
            SkillError: ``unknown_camera``; ``not_active`` when ``skill`` runs on none of them.
        """
        cams = [self.camera(camera)] if camera is not None else self._cameras
        targets = []
        for cam in cams:
            with self._lock:
                runner = self._runners.get(cam)
            act = runner.current if runner is not None else None
            if act is None or act.ended is not None or (skill is not None and act.skill != skill):
                continue
            targets.append(act)
        if skill is not None and not targets:
            where = f"camera {camera}" if camera is not None else "any camera"
            raise SkillError(
                f"cannot cancel '{skill}': it is not active on {where}", code="not_active"
            )
        return [e for act in targets if (e := act.cancel(reason)) is not None]

    def set_query(self, query: str, camera: str | None = None) -> list[str]:
        """Retargets the open-vocabulary skill on ``camera``, or on every camera running one
        (``None``).

        Returns:
            The cameras retargeted.

        Raises:
            SkillError: No such camera, or no camera runs a retargetable skill
                (``query_unsupported``).
        """
        if camera is not None or len(self._cameras) == 1:
            self.runner(camera).set_query(query)
            return [self.camera(camera)]
        done = []
        for cam, runner in zip(self._cameras, self._all(), strict=True):
            if runner is None or runner.status().state is not SkillState.RUNNING:
                continue
            try:
                runner.set_query(query)
            except SkillError as e:
                if e.code != "query_unsupported":
                    raise
                continue
            done.append(cam)
        if not done:
            raise SkillError(
                "SetDetectorQuery needs an active open-vocabulary (vlm_sidecar) skill on some "
                "camera; none runs one",
                code="query_unsupported",
            )
        return done

    def handle(self, call: AnyToolCall | ActivationRequest) -> dict[str, SkillStatus]:
        """Carries out one parsed tool call; every camera's status after it."""
        if isinstance(call, ActivationRequest):
            self.start(call)
        elif isinstance(call, ExecuteSkill):
            self.activate(
                call.skill, camera=call.camera, deadline_s=call.deadline_s, goal=call.goal_params
            )
        elif isinstance(call, CancelSkill):
            self.cancel(call.camera, skill=call.skill, reason=call.reason or "cancelled")
        elif isinstance(call, SetDetectorQuery):
            self.set_query(call.query, call.camera)
        else:
            raise SkillError(f"unknown tool call {call!r}", code="unknown_tool")
        return self.statuses()

    # -- state ------------------------------------------------------------------------------

    def _all(self) -> list[SkillRunner | None]:
        """Each camera's runner (rebound to its current bus), ``None`` where none was made."""
        out: list[SkillRunner | None] = []
        for cam in self._cameras:
            try:
                out.append(self._runner_for(cam))
            except SkillError:
                out.append(None)
        return out

    def status(self, camera: str | None = None) -> SkillStatus:
        """The status of ``camera``'s runner (default: the default camera)."""
        cam = self.camera(camera)
        try:
            return self._runner_for(cam).status()
        except SkillError:
            return SkillStatus(skill=None, state=SkillState.IDLE, camera=cam)

    def statuses(self) -> dict[str, SkillStatus]:
        """Every camera's status, in the robot's order."""
        return {cam: self.status(cam) for cam in self._cameras}

    def current(self, camera: str | None = None) -> ActivationHandle | None:
        """The newest activation on ``camera`` (default: the default camera)."""
        cam = self.camera(camera)
        with self._lock:
            runner = self._runners.get(cam)
        return runner.current if runner is not None else None

    def latest(self, camera: str | None = None) -> tuple[ObjectsMetadata, int] | None:
        """The newest result of ``camera``'s active skill (see :meth:`SkillRunner.latest`)."""
        cam = self.camera(camera)
        with self._lock:
            runner = self._runners.get(cam)
        return runner.latest() if runner is not None else None

    def history(self, camera: str | None = None) -> list[Activation]:
        """``camera``'s last activations, oldest first; every camera's (by request time) for
        ``None``."""
        with self._lock:
            runners = dict(self._runners)
        if camera is not None:
            runner = runners.get(self.camera(camera))
            return runner.history() if runner is not None else []
        out = [a for r in runners.values() for a in r.history()]
        return sorted(out, key=lambda a: a.requested_ns)

    def watch(self, fn: Callable[[ActivationEvent], object]) -> Callable[[], None]:
        """:meth:`SkillRunner.watch` on every camera's runner (also one made later); each event
        names its camera.

        Returns:
            A function that removes it.
        """
        return self._on_every_runner(self._watchers, fn, lambda r: r.watch(fn))

    def add_listener(self, fn: Callable[[SkillStatus], object]) -> Callable[[], None]:
        """:meth:`SkillRunner.add_listener` on every camera's runner (also one made later)."""
        return self._on_every_runner(self._listeners, fn, lambda r: r.add_listener(fn))

    def _on_every_runner(
        self, fns: list[_F], fn: _F, add: Callable[[SkillRunner], Callable[[], None]]
    ) -> Callable[[], None]:
        """Adds ``fn`` to every runner now (``add``) and to ``fns``, which runners made later
        get; returns what removes it from all of them."""
        with self._lock:
            fns.append(fn)
            runners = list(self._runners.values())
        removers = [remover(self._lock, fns, fn), *(add(r) for r in runners)]

        def remove() -> None:
            for r in removers:
                r()

        return remove

    def add_sink(self, sink: Sink, camera: str | None = None) -> None:
        """Adds a sink for ``camera``'s results, or every camera's (``None``); a skill already
        running keeps the sinks it started with."""
        with self._lock:
            if camera is None:
                self._sinks.append(sink)
                runners = list(self._runners.values())
            else:
                self._camera_sinks.setdefault(self.camera(camera), []).append(sink)
                runners = [r for c, r in self._runners.items() if c == camera]
        for r in runners:
            r.sinks.append(sink)

    def close(self) -> None:
        """Deactivates every camera's skill and releases the detectors (a router made by
        :meth:`of` leaves its runner to its owner)."""
        if self._owned:
            for r in self._made():
                r.close()

"""``openral run``: the main job.

With no arguments: a camera bus on the embedded default (bundled public-domain/CC0 photos played
as a live camera), the default detector activated through the skill runner (the same path the
reasoner's ``ExecuteSkill`` takes), a live console table of what it sees, an annotated preview
(a PNG per photo and an MP4) and ``detections.jsonl`` under ``runs/<timestamp>/``.
"""

from __future__ import annotations

import functools
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, cast

import typer
from rich.console import Console, Group
from rich.live import Live
from rich.markup import escape
from rich.table import Table

from openral.bus import CameraBus
from openral.calibration import load_calibration
from openral.cli.common import (
    DEFAULT_IDLE_RELEASE_S,
    AllowNoncommercialOpt,
    CliError,
    ConfigOpt,
    ConfOpt,
    IdleReleaseOpt,
    MaxFpsOpt,
    MemoryOpt,
    QueryOpt,
    SensorIdOpt,
    SkillOpt,
    TokenOpt,
    ToolBurstOpt,
    ToolRateOpt,
    cli_goal,
    door_options,
    explain,
    resolve_skill,
    robot_from_options,
)
from openral.detectors import JsonlSink, Sink
from openral.detectors.omdet import omdet_available
from openral.errors import OpenralError, SkillNotFound
from openral.preview import PreviewWriter
from openral.robot import Robot
from openral.schemas import DetectorManifest, ObjectsMetadata
from openral.schemas.robot import RobotConfig
from openral.skills import (
    ActivationEvent,
    EventKind,
    SkillRegistry,
    SkillRouter,
    SkillRunner,
    SkillStatus,
)

__all__ = ["choose_default_detector", "robot_from_options", "run"]

DEFAULT_DETECTOR = "nanodet-coco"
OPEN_VOCAB_DEFAULT = "omdet-turbo-indoor"


def choose_default_detector(registry: SkillRegistry) -> tuple[str, str]:
    """The default detector skill and why it was chosen.

    OmDet-Turbo over the indoor vocabulary when the ``hf`` extra is importable and its weights are
    present; otherwise the bundled NanoDet (seed amendment of 2026-06-15).
    """
    nanodet = "the bundled NanoDet COCO detector (CPU, ONNX Runtime)"
    try:
        m = registry.get(OPEN_VOCAB_DEFAULT)
    except SkillNotFound:
        return DEFAULT_DETECTOR, nanodet
    if not isinstance(m, DetectorManifest):
        return DEFAULT_DETECTOR, nanodet
    ok, why = omdet_available(m)
    if ok:
        n = len(m.detector.resolved_labels)
        return OPEN_VOCAB_DEFAULT, f"OmDet-Turbo over {n} indoor classes ({why})"
    return DEFAULT_DETECTOR, f"{nanodet}; OmDet-Turbo not used: {why}"


class _Recent:
    """The last results, for the console table (a sink)."""

    def __init__(self) -> None:
        self.last: ObjectsMetadata | None = None
        self.times: deque[float] = deque(maxlen=50)
        self.count = 0
        self.labels: dict[str, int] = {}

    def __call__(self, meta: ObjectsMetadata) -> None:
        self.last = meta
        self.count += 1
        self.times.append(time.monotonic())
        for d in meta.detections:
            self.labels[d.label] = self.labels.get(d.label, 0) + 1

    def rate(self) -> float:
        if len(self.times) < 2:
            return 0.0
        return (len(self.times) - 1) / (self.times[-1] - self.times[0])


def _view(bus: CameraBus, st: SkillStatus | None, recent: _Recent, elapsed: float) -> Group:
    legs = Table(
        title=f"{bus.source_description} · {elapsed:5.1f} s · bus {bus.state}", expand=False
    )
    for col in ("leg", "received", "gaps", "fps", "p99 inter-arrival ms"):
        legs.add_column(col, justify="left" if col == "leg" else "right")
    for leg in (bus.policy, bus.observability):
        s = leg.stats()
        legs.add_row(
            leg.name, str(s.received), str(s.gaps), f"{s.fps:.1f}", f"{s.p99_interarrival_ms:.2f}"
        )
    parts: list[Table] = [legs]
    if st is not None and st.skill:
        r = st.runner
        title = f"{st.skill} · {st.state.value} · {recent.rate():.1f} Hz"
        if r is not None:
            title += (
                f" · infer p50 {r.inference_ms_p50:.1f} / p99 {r.inference_ms_p99:.1f} ms"
                f" · {r.frames_processed} frames, {r.dropped_frames} dropped"
            )
        dets = Table("label", "confidence", "box (x, y, w, h)", title=title)
        if recent.last is not None:
            for d in recent.last.detections:
                b = d.bbox
                dets.add_row(
                    d.label,
                    f"{d.confidence:.2f}",
                    f"{b.x:.0f}, {b.y:.0f}, {b.width:.0f}, {b.height:.0f}",
                )
        parts.append(dets)
    return Group(*parts)


SourcesOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--source",
        help="A camera: default, test[:WxH@FPS], v4l2:DEV, images:DIR[@FPS], a URI or a file; "
        "repeat as NAME=SOURCE for several cameras (the first is the default)",
    ),
]


def run(
    ctx: typer.Context,
    source: SourcesOpt = None,
    config: ConfigOpt = None,
    detector: SkillOpt = None,
    no_detector: Annotated[
        bool,
        typer.Option(
            "--no-detector", help="Start with no skill active (with --ros, a planner picks)"
        ),
    ] = False,
    query: QueryOpt = None,
    conf: ConfOpt = None,
    max_fps: MaxFpsOpt = None,
    allow_noncommercial: AllowNoncommercialOpt = False,
    idle_release_s: IdleReleaseOpt = DEFAULT_IDLE_RELEASE_S,
    duration: Annotated[float, typer.Option(help="Seconds to run (0: until Ctrl-C)")] = 0.0,
    out: Annotated[
        Path | None, typer.Option(help="Output folder (default runs/<timestamp>)")
    ] = None,
    no_preview: Annotated[bool, typer.Option("--no-preview", help="No PNG/MP4 preview")] = False,
    sensor_id: SensorIdOpt = "cam0",
    ros: Annotated[
        bool, typer.Option("--ros", help="Publish on ROS 2 (needs openral[ros])")
    ] = False,
    ros_image_fps: Annotated[
        float, typer.Option(help="With --ros: camera images per second on ROS (0: none)")
    ] = 10.0,
    camera_info: Annotated[
        Path | None,
        typer.Option(
            help="With --ros or --record: a camera_calibration YAML for CameraInfo (default: "
            "uncalibrated)"
        ),
    ] = None,
    memory: MemoryOpt = "system",
    record: Annotated[
        Path | None,
        typer.Option(
            help="Record images, CameraInfo, detections and bus events to this MCAP file "
            "(needs openral[record])"
        ),
    ] = None,
    record_images: Annotated[
        str, typer.Option(help="With --record: jpeg, raw (exact pixels, large) or none")
    ] = "jpeg",
    record_fps: Annotated[
        float, typer.Option(help="With --record: images per second at most (0: every frame)")
    ] = 10.0,
    serve: Annotated[
        str | None,
        typer.Option(
            metavar="[HOST:]PORT",
            help="Serve the live dashboard (video, boxes, legs, Execute/Cancel, /metrics) on "
            "this address; HOST defaults to 127.0.0.1 (needs openral[serve]); any other address "
            "needs a token",
        ),
    ] = None,
    token: TokenOpt = None,
    tool_rate: ToolRateOpt = None,
    tool_burst: ToolBurstOpt = None,
) -> None:
    """Run the perception bus: the robot's cameras, the default detector, live results.

    One camera (the default, --source), several (--source NAME=SOURCE...) or --config FILE.

    With --ros, arguments after --ros-args go to the ROS node (remapping, -p, --params-file).
    """
    given = locals()
    o = _Options(**{k: v for k, v in given.items() if k in _Options.__dataclass_fields__})
    o.ros_args = _ros_args(ctx, ros)
    s = _set_up(o)
    try:
        _loop(s, o)
    except KeyboardInterrupt:
        pass
    finally:
        _tear_down(s)
    _summary(s)


@dataclass
class _Options:
    """What ``openral run`` was asked for."""

    source: list[str] | None
    config: Path | None
    detector: str | None
    no_detector: bool
    query: str | None
    conf: float | None
    max_fps: float | None
    allow_noncommercial: bool
    idle_release_s: float
    duration: float
    out: Path | None
    no_preview: bool
    sensor_id: str
    ros: bool
    ros_image_fps: float
    camera_info: Path | None
    memory: str
    record: Path | None
    record_images: str
    record_fps: float
    serve: str | None
    token: str | None
    tool_rate: float | None
    tool_burst: int | None
    ros_args: tuple[str, ...] = ()


@dataclass
class _Session:
    """What ``openral run`` set up, for its loop and its teardown."""

    console: Console
    robot: Robot
    bus: CameraBus
    out_dir: Path
    recent: _Recent
    jsonl: JsonlSink
    skill: str | None = None
    preview: PreviewWriter | None = None
    recorder: Any = None
    dashboard: Any = None
    door: Any = None
    runner: SkillRunner | None = None
    router: SkillRouter | None = None
    bridge: Any = None
    bridges: dict[str, Any] = field(default_factory=dict)
    #: Starts the ROS bridge of a camera that was not running at start (with --ros).
    start_bridge: Callable[[str], Any] | None = None
    #: Camera → when its late recording / bridge may be tried again (monotonic s).
    late_retry: dict[str, float] = field(default_factory=dict)
    closers: list[Callable[[], object]] = field(default_factory=list)
    #: Activations that ended with an error, oldest first (the skill runner's events).
    failed: deque[ActivationEvent] = field(default_factory=lambda: deque(maxlen=16))


def _ros_args(ctx: typer.Context, ros: bool) -> tuple[str, ...]:
    if not ctx.args:
        return ()
    if ctx.args[0] != "--ros-args" or not ros:
        raise CliError(
            f"unexpected arguments {' '.join(ctx.args)} (ROS arguments come after --ros and "
            "--ros-args)"
        )
    return tuple(ctx.args[1:])


def _start_robot(cfg: RobotConfig) -> tuple[Robot, CameraBus]:
    robot = Robot(cfg, hold_replay=True)
    try:
        robot.start()
    except OpenralError as e:
        raise CliError(f"cannot start the camera: {e}", code=e.code) from None
    return robot, robot.bus()


def _set_up(o: _Options) -> _Session:
    """Checks the options, starts the robot and everything around the default camera's skill
    runner; on a failure, stops what it started."""
    console = Console()
    if o.ros:
        # Before any camera or detector starts: fail fast when ROS 2 or openral_msgs is missing.
        try:
            import openral.ros
        except OpenralError as e:  # RosUnavailable; its message names the fix
            raise CliError(f"--ros: {e}", code=e.code) from None
    door = None
    if o.serve is not None:
        try:
            import openral.dashboard  # noqa: F401
        except ImportError as e:
            raise CliError(
                f"--serve: the dashboard needs the serve extra ({e.name} is missing): "
                "pip install 'openral[serve]'",
                code="extra_missing",
            ) from None
        door = door_options(o.serve, "--serve", o.token, o.tool_rate, o.tool_burst)
    registry, skill = _choose_skill(o, console)
    cfg = robot_from_options(o.config, o.source or [], o.sensor_id, o.memory)
    out_dir = o.out or Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"--out {out_dir}: {e}", code="cannot_write") from None
    jsonl = JsonlSink(out_dir / "detections.jsonl")
    try:
        robot, bus = _start_robot(cfg)
    except CliError:
        jsonl.close()
        raise
    s = _Session(console, robot, bus, out_dir, _Recent(), jsonl, skill=skill, door=door)
    s.closers = [jsonl.close, robot.stop]
    try:
        _set_up_sinks(s, o, registry)
    except BaseException:
        _tear_down(s)
        raise
    return s


def _choose_skill(o: _Options, console: Console) -> tuple[SkillRegistry, str | None]:
    registry = SkillRegistry.default()
    if o.no_detector:
        return registry, None
    if o.detector is None:
        skill, why = choose_default_detector(registry)
        console.print(f"detector: [bold]{skill}[/bold] — {escape(why)}")
        return registry, skill
    return resolve_skill(registry, o.detector)


def _calibration_file(s: _Session, o: _Options, camera: str) -> Path | None:
    """A camera's calibration: the robot file's, else ``--camera-info`` for the default one."""
    c = s.robot.config.camera(camera)
    if c.calibration is not None:
        return c.calibration
    return o.camera_info if camera == s.robot.default else None


def _calibration(s: _Session, o: _Options, camera: str) -> Any:
    path = _calibration_file(s, o, camera)
    return load_calibration(path) if path is not None else None


def _record_camera(s: _Session, o: _Options, camera: str) -> None:
    """Adds a running camera other than the default to the recording (its bus followed)."""
    assert s.recorder is not None
    s.recorder.add_camera(
        s.robot.bus(camera),
        calibration=_calibration(s, o, camera),
        frame_id=s.robot.config.camera(camera).frame,
        follow=functools.partial(s.robot.bus, camera),
    )


def _set_up_recorder(s: _Session, o: _Options) -> None:
    """One MCAP file for every running camera (each camera's images on its own topics)."""
    from openral.record import McapRecorder

    assert o.record is not None

    try:
        s.recorder = McapRecorder(
            s.bus,
            o.record,
            images=cast(Literal["jpeg", "raw", "none"], o.record_images),  # checked there
            image_fps=o.record_fps or None,
            calibration=_calibration(s, o, s.robot.default),
            frame_id=s.robot.config.camera(s.robot.default).frame,
            follow=functools.partial(s.robot.bus, s.robot.default),  # a restart: its new bus
        )
        for cam in s.robot.cameras:
            if cam != s.robot.default and s.robot.status()[cam].state != "failed":
                _record_camera(s, o, cam)
    except OpenralError as e:
        if s.recorder is not None:
            s.recorder.close()
        raise CliError(f"--record: {e}", code=e.code) from None
    s.closers.insert(0, s.recorder.close)


def _set_up_sinks(s: _Session, o: _Options, registry: SkillRegistry) -> None:
    """The recorder, the dashboard and a skill runner per camera (the CLI's skill, preview and
    console table on the default camera; the dashboard shows every camera)."""
    bus = s.bus
    s.preview = None if o.no_preview or s.skill is None else PreviewWriter(s.out_dir)
    if s.preview is not None:
        s.closers.insert(0, s.preview.close)
    if o.record is not None:
        _set_up_recorder(s, o)
    sinks: list[Sink] = [s.jsonl]
    if s.recorder is not None:
        sinks.append(s.recorder)
    if o.serve is not None:
        from openral.dashboard import Dashboard

        d = s.door
        s.dashboard = Dashboard(
            bus,
            host=d.host,
            port=d.port,
            token=d.token,
            tool_rate=d.tool_rate,
            tool_burst=d.tool_burst,
        )
    s.router = SkillRouter(
        s.robot,
        registry,
        sinks,
        allow_noncommercial=o.allow_noncommercial,
        idle_release_s=o.idle_release_s,
    )
    s.runner = s.router.runner()
    s.router.add_sink(s.recent, s.robot.default)
    if s.dashboard is not None:
        s.router.add_sink(s.dashboard)  # every camera's boxes, each drawn on its own video
    if s.preview is not None:
        s.runner.frame_sinks.append(s.preview)


def _start_doors(s: _Session, o: _Options) -> None:
    """The dashboard and the ROS bridge, then the first skill."""
    assert s.runner is not None and s.router is not None
    if s.dashboard is not None:
        try:
            s.dashboard.start(s.router)
        except OpenralError as e:
            raise CliError(f"--serve: {e}", code=e.code) from None
        s.console.print(f"dashboard: {s.dashboard.page_url}", soft_wrap=True)
        if s.door.token_line() is not None:
            s.console.print(s.door.token_line(), soft_wrap=True, highlight=False)
    if o.ros:
        _start_ros(s, o)
    # Activations that end with an error (this one, or one a planner started), as they end.
    s.router.watch(lambda e: s.failed.append(e) if e.kind is EventKind.ENDED and e.error else None)
    if s.skill is not None:
        try:
            s.runner.activate(s.skill, goal=cli_goal(o.query, o.conf, o.max_fps))
        except OpenralError as e:
            raise CliError(f"cannot activate {s.skill}: {explain(e)}", code=e.code) from None
    elif o.query is not None or o.conf is not None or o.max_fps is not None:
        s.console.print("[yellow]--query/--conf/--max-fps apply to a skill; none is active[/]")
    for cam in s.robot.cameras:
        if s.robot.status()[cam].state == "failed":
            continue
        bus = s.robot.bus(cam)
        if bus.replay_paused:
            bus.resume_replay()  # a recording plays once its detector is attached: every frame


def _start_ros(s: _Session, o: _Options) -> None:
    """A ROS bridge per camera (before activating: a running skill keeps its sinks)."""
    from openral.ros import RosBridgeConfig
    from openral.ros.cameras import start_ros_camera, start_ros_cameras

    assert s.router is not None
    cfg = s.robot.config
    frame_ids = {c.sensor_id: c.frame for c in cfg.cameras if c.frame_id is not None}
    kwargs: dict[str, Any] = {
        "image_fps": o.ros_image_fps or None,
        "config": RosBridgeConfig(ros_args=o.ros_args),
    }
    # The per-camera arguments, once: for the bridges started now and for a late camera's.
    calibrations = {c: _calibration_file(s, o, c) for c in s.robot.cameras}
    try:
        s.bridges = start_ros_cameras(
            s.router, frame_ids=frame_ids, calibrations=calibrations, **kwargs
        )
    except OpenralError as e:  # a bad --camera-info file, ...
        raise CliError(f"--ros: {e}", code=e.code) from None
    s.bridge = s.bridges.get(s.robot.default)
    router = s.router

    def late_bridge(cam: str) -> Any:
        return start_ros_camera(
            router,
            cam,
            frame_id=frame_ids.get(cam),
            calibration=calibrations.get(cam),
            **kwargs,
        )

    s.start_bridge = late_bridge
    for cam, bridge in s.bridges.items():
        _print_bridge(s, cam, bridge)


#: How long a camera that came up late waits before its recording or bridge is tried again, s.
LATE_RETRY_S = 5.0


def _print_bridge(s: _Session, cam: str, bridge: Any) -> None:
    who = f" ({cam})" if len(s.robot.cameras) > 1 else ""
    s.console.print(f"ROS 2{who}: " + ", ".join(f"{k} {v}" for k, v in bridge.topics.items()))


def _attach_late_cameras(s: _Session, o: _Options) -> None:
    """A camera that was not running when the recording and the ROS bridges started, and runs
    now, gets its recording and its bridge (each camera's are kept across its restarts)."""
    now = time.monotonic()
    for cam in s.robot.cameras:
        recorded = s.recorder is None or cam in s.recorder.cameras
        bridged = s.start_bridge is None or cam in s.bridges
        if (recorded and bridged) or s.late_retry.get(cam, 0.0) > now:
            continue
        if s.robot.status()[cam].state == "failed":
            continue
        s.late_retry[cam] = now + LATE_RETRY_S
        try:
            if not recorded:
                _record_camera(s, o, cam)
                s.console.print(f"recording camera {cam} too (it runs now)")
            if not bridged and s.start_bridge is not None:
                s.bridges[cam] = bridge = s.start_bridge(cam)
                _print_bridge(s, cam, bridge)
        except OpenralError as e:  # down again, or its bridge failed: tried again later
            s.console.print(f"[yellow]camera {cam}[/yellow]: {escape(str(e))}")


def _print_events(s: _Session) -> None:
    several = len(s.robot.cameras) > 1
    for ev in s.robot.events():
        who = f"{ev.camera}: " if several else ""
        s.console.print(f"[yellow]{ev.kind}[/yellow] {who}{ev.message}")
        if s.recorder is not None and ev.bus_event is not None:
            s.recorder.event(ev.bus_event)


def _loop(s: _Session, o: _Options) -> None:
    """Shows the cameras and the skill until the duration is over, Ctrl-C, or the skill stops
    with nobody else to start another."""
    assert s.runner is not None
    _start_doors(s, o)
    t0 = time.monotonic()
    with Live(console=s.console, refresh_per_second=4, transient=False) as live:
        while o.duration <= 0 or time.monotonic() - t0 < o.duration:
            _print_events(s)
            _attach_late_cameras(s, o)
            view = _view(s.bus, s.runner.status(), s.recent, time.monotonic() - t0)
            if len(s.robot.cameras) > 1:
                view = Group(_cameras_view(s.robot), view)
            live.update(view)
            if s.failed:
                ended = s.failed.popleft()
                where = f" on {ended.camera}" if len(s.robot.cameras) > 1 else ""
                s.console.print(f"[red]{ended.skill}{where} stopped:[/red] {ended.error}")
                if s.bridge is None:
                    break  # nobody else can start another skill
            time.sleep(0.25)


def _cameras_view(robot: Robot) -> Table:
    t = Table(title=f"robot · default camera {robot.default}", expand=False)
    for col in ("camera", "state", "source", "policy frames", "gaps", "fps", "restarts"):
        t.add_column(col, justify="left" if col in ("camera", "state", "source") else "right")
    for name, st in robot.status().items():
        try:
            p = robot.bus(name).policy.stats()
            legs = (str(p.received), str(p.gaps), f"{p.fps:.1f}")
        except OpenralError:
            legs = ("-", "-", "-")
        t.add_row(name, st.state, escape(st.source), *legs, str(st.restarts))
    return t


def _tear_down(s: _Session) -> None:
    """Stops everything in order: the detector's last results reach the sinks, ROS
    subscribers acknowledge them, the recording gets them, then the cameras stop."""
    if s.router is not None:
        s.router.close()
    if s.dashboard is not None:
        s.dashboard.stop()
    for bridge in s.bridges.values():
        bridge.stop()
    if s.recorder is not None:
        _print_events(s)
    for close in s.closers:
        close()


def _summary(s: _Session) -> None:
    console, recent = s.console, s.recent
    seen = ", ".join(f"{k} x{v}" for k, v in sorted(recent.labels.items(), key=lambda kv: -kv[1]))
    console.print(f"policy leg: {s.bus.policy.stats()}")
    if recent.count or s.skill is not None:
        console.print(f"{recent.count} results; seen: {seen or 'nothing'}")
        console.print(f"detections: {s.out_dir / 'detections.jsonl'}")
    if s.recorder is not None:
        rs = s.recorder.stats()
        n = sum(rs.messages.values())
        lost = sum(rs.dropped.values())
        console.print(
            f"recording: {rs.path} ({n} messages, {rs.bytes_written / 1e6:.1f} MB"
            + (f", {lost} dropped" if lost else "")
            + (f"; {rs.last_error}" if rs.last_error else "")
            + ")"
        )
    preview = s.preview
    if preview is not None:
        console.print(
            f"preview: {len(preview.pngs)} PNG in {preview.dir}"
            + (
                f", MP4 {preview.mp4} ({preview.frames_written} frames"
                + (f", {preview.frames_dropped} dropped" if preview.frames_dropped else "")
                + ")"
                if preview.mp4_error is None and preview.frames_written
                else f" (no MP4: {preview.mp4_error})"
            )
        )

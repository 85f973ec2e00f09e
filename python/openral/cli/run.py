"""``openral run``: the main job.

With no arguments: a camera bus on the embedded default (bundled public-domain/CC0 photos played
as a live camera), the default detector activated through the skill runner (the same path the
reasoner's ``ExecuteSkill`` takes), a live console table of what it sees, an annotated preview
(a PNG per photo and an MP4) and ``detections.jsonl`` under ``runs/<timestamp>/``.
"""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path
from typing import Annotated, Literal, cast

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
    ConfOpt,
    IdleReleaseOpt,
    MaxFpsOpt,
    MemoryOpt,
    QueryOpt,
    SensorIdOpt,
    SkillOpt,
    SourceOpt,
    TokenOpt,
    ToolBurstOpt,
    ToolRateOpt,
    cli_goal,
    door_options,
    explain,
    open_bus,
    resolve_skill,
)
from openral.detectors import JsonlSink, Sink
from openral.detectors.omdet import omdet_available
from openral.errors import OpenralError, SkillNotFound
from openral.preview import PreviewWriter
from openral.schemas import DetectorManifest, ObjectsMetadata
from openral.skills import (
    ActivationEvent,
    EventKind,
    SkillRegistry,
    SkillRunner,
    SkillStatus,
)

__all__ = ["choose_default_detector", "run"]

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


def run(
    ctx: typer.Context,
    source: SourceOpt = "default",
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
    """Run the perception bus: a camera, the default detector, live results.

    With --ros, arguments after --ros-args go to the ROS node (remapping, -p, --params-file).
    """
    console = Console()
    ros_args: tuple[str, ...] = ()
    if ctx.args:
        if ctx.args[0] != "--ros-args" or not ros:
            raise CliError(
                f"unexpected arguments {' '.join(ctx.args)} (ROS arguments come after --ros and "
                "--ros-args)"
            )
        ros_args = tuple(ctx.args[1:])
    if ros:
        # Before any camera or detector starts: fail fast when ROS 2 or openral_msgs is missing.
        try:
            from openral.ros import start_ros
        except OpenralError as e:  # RosUnavailable; its message names the fix
            raise CliError(f"--ros: {e}", code=e.code) from None
    dashboard = None
    if serve is not None:
        try:
            from openral.dashboard import Dashboard
        except ImportError as e:
            raise CliError(
                f"--serve: the dashboard needs the serve extra ({e.name} is missing): "
                "pip install 'openral[serve]'",
                code="extra_missing",
            ) from None
        door = door_options(serve, "--serve", token, tool_rate, tool_burst)
    registry = SkillRegistry.default()
    skill: str | None = None
    if not no_detector:
        if detector is None:
            skill, why = choose_default_detector(registry)
            console.print(f"detector: [bold]{skill}[/bold] — {escape(why)}")
        else:
            registry, skill = resolve_skill(registry, detector)
    out_dir = out or Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"--out {out_dir}: {e}", code="cannot_write") from None
    recent = _Recent()
    jsonl = JsonlSink(out_dir / "detections.jsonl")
    preview = None if no_preview or skill is None else PreviewWriter(out_dir)
    try:
        bus = open_bus(source, sensor_id, memory, hold_replay=True)
    except CliError:
        jsonl.close()
        raise
    recorder = None
    if record is not None:
        from openral.record import McapRecorder

        try:
            recorder = McapRecorder(
                bus,
                record,
                images=cast(Literal["jpeg", "raw", "none"], record_images),  # checked there
                image_fps=record_fps or None,
                calibration=load_calibration(camera_info) if camera_info else None,
            )
        except OpenralError as e:
            bus.stop()
            jsonl.close()
            raise CliError(f"--record: {e}", code=e.code) from None
    sinks: list[Sink] = [jsonl, recent]
    if recorder is not None:
        sinks.append(recorder)
    if serve is not None:
        dashboard = Dashboard(
            bus,
            host=door.host,
            port=door.port,
            token=door.token,
            tool_rate=door.tool_rate,
            tool_burst=door.tool_burst,
        )
        sinks.append(dashboard)
    try:
        runner = SkillRunner(
            bus,
            registry,
            sinks,
            frame_sinks=[preview] if preview else [],
            allow_noncommercial=allow_noncommercial,
            idle_release_s=idle_release_s,
        )
    except OpenralError:
        if recorder is not None:
            recorder.close()
        bus.stop()
        jsonl.close()
        raise
    bridge = None
    t0 = time.monotonic()
    try:
        if dashboard is not None:
            try:
                dashboard.start(runner)
            except OpenralError as e:
                raise CliError(f"--serve: {e}", code=e.code) from None
            console.print(f"dashboard: {dashboard.page_url}", soft_wrap=True)
            if door.token_line() is not None:
                console.print(door.token_line(), soft_wrap=True, highlight=False)
        if ros:
            # Before activating: a running skill keeps the sinks it started with.
            from openral.ros import RosBridgeConfig

            try:
                bridge = start_ros(
                    bus,
                    runner,
                    sensor_id=sensor_id,
                    image_fps=ros_image_fps or None,
                    config=RosBridgeConfig(calibration=camera_info, ros_args=ros_args),
                )
            except OpenralError as e:  # a bad --camera-info file, ...
                raise CliError(f"--ros: {e}", code=e.code) from None
            console.print("ROS 2: " + ", ".join(f"{k} {v}" for k, v in bridge.topics.items()))
        # Activations that end with an error (this one, or one a planner started), as they end.
        failed: deque[ActivationEvent] = deque(maxlen=16)
        runner.watch(lambda e: failed.append(e) if e.kind is EventKind.ENDED and e.error else None)
        if skill is not None:
            try:
                runner.activate(skill, goal=cli_goal(query, conf, max_fps))
            except OpenralError as e:
                raise CliError(f"cannot activate {skill}: {explain(e)}", code=e.code) from None
        elif query is not None or conf is not None or max_fps is not None:
            console.print("[yellow]--query/--conf/--max-fps apply to a skill; none is active[/]")
        if bus.replay_paused:
            bus.resume_replay()  # a recording plays once its detector is attached: every frame
        with Live(console=console, refresh_per_second=4, transient=False) as live:
            while duration <= 0 or time.monotonic() - t0 < duration:
                for ev in bus.events():
                    console.print(f"[yellow]{ev.kind}[/yellow] {ev.message}")
                    if recorder is not None:
                        recorder.event(ev)
                live.update(_view(bus, runner.status(), recent, time.monotonic() - t0))
                if failed:
                    ended = failed.popleft()
                    console.print(f"[red]{ended.skill} stopped:[/red] {ended.error}")
                    if bridge is None:
                        break  # nobody else can start another skill
                time.sleep(0.25)
    except KeyboardInterrupt:
        pass
    finally:
        runner.close()  # the detector's last results reach the sinks...
        if dashboard is not None:
            dashboard.stop()
        if bridge is not None:
            bridge.stop()  # ...and ROS subscribers acknowledge them before the node goes
        if recorder is not None:
            for ev in bus.events():
                recorder.event(ev)
            recorder.close()  # ...and the recording gets them, then its index
        bus.stop()
        jsonl.close()
        if preview is not None:
            preview.close()
    seen = ", ".join(f"{k} x{v}" for k, v in sorted(recent.labels.items(), key=lambda kv: -kv[1]))
    console.print(f"policy leg: {bus.policy.stats()}")
    if recent.count or skill is not None:
        console.print(f"{recent.count} results; seen: {seen or 'nothing'}")
        console.print(f"detections: {out_dir / 'detections.jsonl'}")
    if recorder is not None:
        rs = recorder.stats()
        n = sum(rs.messages.values())
        lost = sum(rs.dropped.values())
        console.print(
            f"recording: {rs.path} ({n} messages, {rs.bytes_written / 1e6:.1f} MB"
            + (f", {lost} dropped" if lost else "")
            + (f"; {rs.last_error}" if rs.last_error else "")
            + ")"
        )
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

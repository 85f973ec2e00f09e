"""The skill runner: ExecuteSkill attaches a detector branch; Cancel and deadlines detach it."""

from __future__ import annotations

import gc
import json
import logging
import shutil
import threading
import time
import weakref
from pathlib import Path

import pytest

import openral
import openral.detectors.runner
from helpers import REPO, wait_for
from openral.bus import BranchSpec, CameraBus, Source, default_photos_dir
from openral.detectors import CallbackSink, JsonlSink, OnnxCpuDetector, build_manifest_detector
from openral.lifecycle import lingering_threads
from openral.schemas import AnyManifest, DetectorManifest, ObjectsMetadata
from openral.skills import (
    ActivationEvent,
    CancelSkill,
    EventKind,
    SkillRegistry,
    SkillRunner,
    SkillState,
    SkillStatus,
    build_tool_palette,
)


@pytest.fixture(scope="module")
def registry(tmp_path_factory: pytest.TempPathFactory) -> SkillRegistry:
    """The bundled skills plus a second copy of NanoDet (to switch between two skills)."""
    root = tmp_path_factory.mktemp("skills")
    for name in ("nanodet-coco", "locateanything-3b-nf4", "omdet-turbo-indoor"):
        shutil.copytree(REPO / "rskills" / name, root / name)
    twin = root / "nanodet-twin"
    shutil.copytree(REPO / "rskills" / "nanodet-coco", twin)
    y = (twin / "rskill.yaml").read_text().replace("name: nanodet-coco", "name: nanodet-twin")
    (twin / "rskill.yaml").write_text(y)
    return SkillRegistry.from_dirs([root])


@pytest.fixture
def bus():
    with CameraBus(Source.images(default_photos_dir(), fps=10), sensor_id="cam0") as b:
        b.policy.reset_stats()
        yield b


def test_execute_then_cancel_through_the_palette(bus: CameraBus, registry: SkillRegistry):
    palette = build_tool_palette(registry)
    got: list[ObjectsMetadata] = []
    with SkillRunner(bus, registry, [CallbackSink(got.append)]) as runner:
        call = palette.parse_call("ExecuteSkill", json.dumps({"skill": "nanodet-coco"}))
        st = runner.handle(call)
        assert st.state is SkillState.RUNNING and st.skill == "nanodet-coco"
        assert [b.name for b in bus.branches()] == ["det-nanodet-coco"]
        wait_for(lambda: any(m.detections for m in got), timeout=20, what="detections")
        assert {d.label for m in got for d in m.detections} & {"person", "cup", "cat"}
        st = runner.handle(palette.parse_call("CancelSkill", {"reason": "done looking"}))
        assert st.state is SkillState.STOPPED and st.stop_reason == "done looking"
        assert bus.branches() == []
        assert st.runner is not None and st.runner.frames_processed >= 1
    assert bus.policy.stats().gaps == 0


def test_deadline_detaches(bus: CameraBus, registry: SkillRegistry):
    palette = build_tool_palette(registry)
    with SkillRunner(bus, registry) as runner:
        runner.handle(
            palette.parse_call("ExecuteSkill", {"skill": "nanodet-coco", "deadline_s": 0.5})
        )
        assert bus.branches()
        wait_for(lambda: not bus.branches(), timeout=5, what="the deadline")
        st = runner.status()
        assert st.state is SkillState.STOPPED and st.stop_reason == "deadline"
    assert bus.policy.stats().gaps == 0


def test_activating_while_active_switches_cleanly(bus: CameraBus, registry: SkillRegistry):
    with SkillRunner(bus, registry) as runner:
        runner.activate("nanodet-coco")
        time.sleep(0.3)
        st = runner.activate("nanodet-twin")
        assert st.skill == "nanodet-twin" and st.state is SkillState.RUNNING
        assert [b.name for b in bus.branches()] == ["det-nanodet-twin"]
        runner.deactivate()
        assert bus.branches() == []
    assert bus.policy.stats().gaps == 0


def test_guards_and_errors(bus: CameraBus, registry: SkillRegistry):
    """Each refusal carries the code a planner branches on (docs/errors.md)."""
    from openral.skills import CancelSkill

    with SkillRunner(bus, registry) as runner:
        with pytest.raises(openral.SkillNotFound, match="no-such-skill") as info:
            runner.activate("no-such-skill")
        assert info.value.code == "unknown_skill"
        with pytest.raises(openral.SkillError, match="commercial") as info:
            runner.activate("locateanything-3b-nf4")
        assert info.value.code == "licence_refused"
        with pytest.raises(openral.SkillError, match="open-vocabulary") as info:
            runner.set_query("red mug")
        assert info.value.code == "query_unsupported"
        with pytest.raises(openral.ToolCallError, match="fps") as info:
            runner.activate("nanodet-coco", goal={"fps": 3})
        assert info.value.code == "invalid_goal"
        runner.activate("nanodet-coco")
        with pytest.raises(openral.SkillError, match="fixed|open-vocabulary") as info:
            runner.set_query("red mug")
        assert info.value.code == "query_unsupported"
        with pytest.raises(openral.SkillError, match="nanodet-twin") as info:
            runner.handle(CancelSkill(skill="nanodet-twin"))
        assert info.value.code == "not_active"
        assert runner.status().state is SkillState.RUNNING
        assert runner.status().error_code is None
    assert bus.branches() == []


def test_an_activation_while_another_starts_is_busy(bus: CameraBus, registry: SkillRegistry):
    """A detector that takes long to build (a large model loading): a second activation
    meanwhile is refused at once with ``busy`` instead of waiting, and changes nothing."""
    import threading

    entered, release = threading.Event(), threading.Event()

    def slow(m: AnyManifest) -> OnnxCpuDetector:
        entered.set()
        assert release.wait(60), "never released"
        d = build_manifest_detector(m)
        assert isinstance(d, OnnxCpuDetector)
        return d

    with SkillRunner(bus, registry, detector_factory=slow) as runner:
        first: list[object] = []
        t = threading.Thread(target=lambda: first.append(runner.activate("nanodet-coco")))
        t.start()
        assert entered.wait(60)
        with pytest.raises(openral.SkillError, match="'nanodet-coco' is still starting") as info:
            runner.activate("nanodet-twin")
        assert info.value.code == "busy"
        release.set()
        t.join(60)
        st = runner.status()
        assert first and st.state is SkillState.RUNNING and st.skill == "nanodet-coco"
        assert runner.activate("nanodet-twin").skill == "nanodet-twin"  # free again


def test_a_stopped_camera_refuses_activation_as_camera_lost(registry: SkillRegistry):
    stopped = CameraBus(Source.test_pattern(160, 120, 30))
    stopped.start()
    with SkillRunner(stopped, registry) as runner:
        stopped.stop()
        with pytest.raises(openral.SkillError, match="no frames") as info:
            runner.activate("nanodet-coco")
        assert info.value.code == "camera_lost"
        assert runner.status().state is SkillState.IDLE


class _Breaks(OnnxCpuDetector):
    """The real NanoDet with a consumer bug on its second frame; ``closed`` is set when it is
    released."""

    n = 0

    def __init__(self, manifest: DetectorManifest):
        super().__init__(manifest)
        self.closed = threading.Event()

    def detect(self, frame):  # type: ignore[no-untyped-def]
        self.n += 1
        if self.n == 2:
            raise ValueError("bad tensor")
        return super().detect(frame)

    def close(self) -> None:
        self.closed.set()
        super().close()


def _breaks_factory(built: list[_Breaks]):  # type: ignore[no-untyped-def]
    def factory(m: AnyManifest) -> _Breaks:
        assert isinstance(m, DetectorManifest)
        built.append(_Breaks(m))
        return built[-1]

    return factory


class _Heard:
    """A listener: every status the runner announced, and an event per state reached."""

    def __init__(self) -> None:
        self.statuses: list[SkillStatus] = []
        self.reached = {s: threading.Event() for s in SkillState}

    def __call__(self, st: SkillStatus) -> None:
        self.statuses.append(st)
        self.reached[st.state].set()


@pytest.mark.parametrize("idle_release_s", [0.0, 60.0])
def test_a_failed_detector_reports_itself_without_anyone_asking(
    bus: CameraBus, registry: SkillRegistry, idle_release_s: float
):
    """The detector's own thread reports the failure: the state, the listeners, the activation's
    end and the idle release all happen with nobody calling status(); status() only reads."""
    built: list[_Breaks] = []
    heard = _Heard()
    with SkillRunner(
        bus,
        registry,
        detector_factory=_breaks_factory(built),
        max_fps=10,
        idle_release_s=idle_release_s,
    ) as runner:
        runner.add_listener(heard)
        act = runner.activate("nanodet-coco")
        assert heard.reached[SkillState.FAILED].wait(20), heard.statuses
        assert [s.state for s in heard.statuses] == [SkillState.RUNNING, SkillState.FAILED]
        ended = act.wait(20)
        assert ended is not None and ended.kind is EventKind.ENDED, ended
        assert (ended.state, ended.reason, ended.error_code) == (
            SkillState.FAILED,
            "detector failed",
            "detector_error",
        )
        assert "bad tensor" in (ended.error or "") and act.state is SkillState.FAILED
        assert next(e.kind for e in act.events()) is EventKind.STARTED
        st = heard.statuses[-1]
        assert "bad tensor" in (st.last_error or "") and st.stop_reason == "detector failed"
        assert st.error_code == "detector_error"  # a foreign exception in a detector: its failure
        assert st.branch is None and bus.branches() == [] and bus.state == "playing"
        (record,) = runner.history()
        assert record.stop_reason == "detector failed" and "bad tensor" in (record.error or "")
        assert record.stopped_ns is not None and record.frames >= 1
        if idle_release_s == 0:
            assert built[0].closed.wait(20) and st.loaded == ()  # released at once
        else:
            (held,) = st.loaded
            assert not held.active and held.release_at_ns is not None
            assert not built[0].closed.is_set()
        assert runner.status() == runner.status() == st  # reading changes nothing
    wait_for(lambda: bus.policy.stats().received > 3, what="policy frames")
    assert bus.policy.stats().gaps == 0


@pytest.mark.parametrize("end", ["end_of_stream", "stop"])
def test_a_running_skill_whose_camera_ends_fails_with_camera_lost(
    registry: SkillRegistry, end: str
):
    """The camera's stream ends (or the bus stops) under a running skill: its detector's thread
    (the one consumer loop) notices, and the activation fails with code
    camera_lost, reported to the listeners without anyone asking, instead of running on with no
    frames."""
    import numpy as np

    frame = np.full((240, 320, 3), 128, np.uint8)
    heard = _Heard()
    with CameraBus(Source.appsrc(320, 240, 30), sensor_id="cam0") as bus:
        stop = threading.Event()

        def feed() -> None:
            while not stop.is_set():
                bus.push(frame)
                time.sleep(1 / 30)

        pusher = threading.Thread(target=feed, daemon=True)
        pusher.start()
        with SkillRunner(bus, registry, max_fps=10, idle_release_s=0) as runner:
            runner.add_listener(heard)
            act = runner.activate("nanodet-coco")
            wait_for(lambda: runner.status().runner.frames_processed >= 1, what="a result")
            stop.set()
            pusher.join(5)
            bus.end_of_stream() if end == "end_of_stream" else bus.stop()
            assert heard.reached[SkillState.FAILED].wait(30), heard.statuses
            st = heard.statuses[-1]
            assert (st.error_code, st.stop_reason) == ("camera_lost", "camera lost"), st
            assert "camera lost" in (st.last_error or "")
            (record,) = runner.history()
            assert record.error_code == "camera_lost" and record.frames >= 1
            ended = act.wait(30)  # the same end, as the activation's last event
            assert ended is not None and ended.kind is EventKind.ENDED
            assert (ended.state, ended.reason, ended.error_code) == (
                SkillState.FAILED,
                "camera lost",
                "camera_lost",
            )
            assert ended.frames == record.frames


class _Stuck(OnnxCpuDetector):
    """The real NanoDet, stuck in its second frame until ``release`` is set."""

    n = 0

    def __init__(self, manifest: DetectorManifest):
        super().__init__(manifest)
        self.entered, self.release = threading.Event(), threading.Event()

    def detect(self, frame):  # type: ignore[no-untyped-def]
        self.n += 1
        if self.n == 2:
            self.entered.set()
            self.release.wait(60)
        return super().detect(frame)


def test_a_detector_thread_that_outlives_stop_is_logged_counted_and_silenced(
    bus: CameraBus,
    registry: SkillRegistry,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
):
    """Stopping gives up on a thread stuck in the detector after its bounded wait: the branch is
    detached under it, the thread is logged and counted in the status while it runs, and the
    result it computes once unstuck reaches no sink."""
    monkeypatch.setattr(openral.detectors.runner, "STOP_TIMEOUT_S", 0.2)
    built: list[_Stuck] = []

    def factory(m: AnyManifest) -> _Stuck:
        assert isinstance(m, DetectorManifest)
        built.append(_Stuck(m))
        return built[-1]

    got: list[ObjectsMetadata] = []
    with SkillRunner(
        bus, registry, [CallbackSink(got.append)], detector_factory=factory, max_fps=10
    ) as runner:
        runner.activate("nanodet-coco")
        assert built[0].entered.wait(20)
        with caplog.at_level(logging.WARNING, logger="openral"):
            st = runner.deactivate()
        assert st.state is SkillState.STOPPED and st.lingering_threads == 1
        assert st.runner is not None and st.runner.lingering
        assert bus.branches() == []
        (line,) = [r.getMessage() for r in caplog.records if "did not end" in r.getMessage()]
        assert "openral-det-nanodet-coco" in line and "within 0.2 s" in line
        assert "openral-det-nanodet-coco" in lingering_threads()
        delivered = len(got)
        built[0].release.set()
        wait_for(lambda: runner.status().lingering_threads == 0, 20, "the stuck thread to end")
        assert len(got) == delivered
        assert "openral-det-nanodet-coco" not in lingering_threads()
        # The runner goes on: the same skill activates again.
        assert runner.activate("nanodet-coco").state is SkillState.RUNNING


def test_missing_weights_fail_activation_with_the_reason(bus: CameraBus, tmp_path: Path):
    shutil.copytree(REPO / "rskills" / "rtdetr-coco-r18", tmp_path / "rtdetr-coco-r18")
    reg = SkillRegistry.from_dirs([tmp_path])
    with SkillRunner(bus, reg) as runner:
        with pytest.raises(openral.SkillError, match="rtdetr_r18vd_coco.onnx") as info:
            runner.activate("rtdetr-coco-r18")
        assert info.value.code == "weights_missing"
        st = runner.status()
        assert st.state is SkillState.FAILED and st.error_code == "weights_missing"
    assert bus.branches() == []


# --------------------------------------------------------------------------------------------
# What a planner switching skills relies on
# --------------------------------------------------------------------------------------------


def _lines(path: Path) -> list[ObjectsMetadata]:
    return [ObjectsMetadata.model_validate_json(x) for x in path.read_text().splitlines()]


def test_results_keep_flowing_across_cancel_and_switch(
    bus: CameraBus, registry: SkillRegistry, tmp_path: Path
):
    """The same JsonlSink serves activate → cancel → activate → switch; it is never closed by the
    runner and no sink error is counted."""
    out = tmp_path / "detections.jsonl"
    with JsonlSink(out) as jsonl, SkillRunner(bus, registry, [jsonl], max_fps=10) as runner:
        counts = []
        for step in ("nanodet-coco", "cancel", "nanodet-coco", "nanodet-twin"):
            if step == "cancel":
                runner.deactivate("cancelled")
                assert not jsonl.closed
                continue
            before = len(out.read_text().splitlines()) if out.exists() else 0
            runner.activate(step)
            wait_for(
                lambda b=before: len(out.read_text().splitlines()) >= b + 3,
                timeout=20,
                what=f"{step} to append results",
            )
            counts.append(len(out.read_text().splitlines()))
        st = runner.deactivate()
        assert st.runner is not None and st.runner.sink_errors == 0
    assert counts == sorted(counts) and counts[0] >= 3
    models = [m.model_id.split("@")[0] for m in _lines(out)]
    assert models[0] == "nanodet-coco" and models[-1] == "nanodet-twin"
    assert jsonl.closed  # by its owner, the with block


def test_a_switch_reports_switch_and_the_new_activation(bus: CameraBus, registry: SkillRegistry):
    with SkillRunner(bus, registry) as runner:
        first = runner.activate("nanodet-coco")
        second = runner.activate("nanodet-twin")
        assert second.activation == first.activation + 1
        assert second.state is SkillState.RUNNING and second.stop_reason is None
        runner.activate("nanodet-coco")
        # The twin's detector stays loaded (idle) for a quick return; nanodet-coco's is active.
        loaded = {d.skill: d for d in runner.status().loaded}
        assert loaded["nanodet-coco"].active and loaded["nanodet-coco"].release_at_ns is None
        assert not loaded["nanodet-twin"].active
        assert loaded["nanodet-twin"].release_at_ns is not None


def test_goal_params_are_honoured(bus: CameraBus, registry: SkillRegistry):
    got: list[ObjectsMetadata] = []
    palette = build_tool_palette(registry)
    with SkillRunner(bus, registry, [CallbackSink(got.append)]) as runner:
        # Defaults first: the manifest's threshold, every label.
        runner.activate("nanodet-coco", goal={"max_fps": 10})
        wait_for(lambda: len(got) >= 8, timeout=20, what="default results")
        runner.deactivate()
        default = list(got)
        default_labels = {d.label for m in default for d in m.detections}
        assert len(default_labels) >= 2, default_labels
        default_n = sum(len(m.detections) for m in default) / len(default)

        # A lower threshold than the manifest's: more detections per frame, down to it.
        got.clear()
        runner.handle(
            palette.parse_call(
                "ExecuteSkill",
                {
                    "skill": "nanodet-coco",
                    "goal_params_json": json.dumps({"max_fps": 10, "score_threshold": 0.1}),
                },
            )
        )
        assert runner.status().goal.score_threshold == 0.1
        wait_for(lambda: len(got) >= 8, timeout=20, what="low-threshold results")
        runner.deactivate()
        low = list(got)
        assert sum(len(m.detections) for m in low) / len(low) > default_n
        assert min(d.confidence for m in low for d in m.detections) < 0.3
        assert all(d.confidence >= 0.1 for m in low for d in m.detections)

        # classes: only those labels are reported; the next activation is back to defaults.
        keep = sorted(default_labels)[0]
        got.clear()
        runner.activate("nanodet-coco", goal={"max_fps": 10, "classes": [keep]})
        wait_for(lambda: len(got) >= 8, timeout=20, what="filtered results")
        runner.deactivate()
        assert {d.label for m in got for d in m.detections} == {keep}
        assert all(d.confidence >= 0.35 for m in got for d in m.detections)  # manifest's again

        # max_fps: the branch is rate-limited in the bus, measured by the results' stamps.
        got.clear()
        runner.activate("nanodet-coco", goal={"max_fps": 2})
        wait_for(lambda: len(got) >= 4, timeout=20, what="2 Hz results")
        st = runner.deactivate()
        stamps = [m.stamp_ns for m in got]
        period = (stamps[-1] - stamps[0]) / (len(stamps) - 1) / 1e9
        assert 0.4 < period < 0.7, period
        assert st.runner is not None and st.runner.rate_limited > 0
    assert bus.policy.stats().gaps == 0


@pytest.mark.parametrize(
    ("goal", "names"),
    [
        ({"fps": 2}, ["goal_params_json.fps", "unknown key", "max_fps"]),
        ({"max_fps": "fast"}, ["goal_params_json.max_fps", "number", "str"]),
        ({"max_fps": True}, ["goal_params_json.max_fps", "bool"]),
        ({"max_fps": 0}, ["goal_params_json.max_fps", "outside"]),
        ({"max_fps": 1e9}, ["goal_params_json.max_fps", "outside"]),
        ({"score_threshold": 1.5}, ["goal_params_json.score_threshold", "0..1"]),
        ({"classes": "person"}, ["goal_params_json.classes", "list"]),
        ({"classes": []}, ["goal_params_json.classes", "non-empty"]),
        ({"classes": ["person", "unicorn"]}, ["goal_params_json.classes", "'unicorn'"]),
        ({"query": "red mug"}, ["goal_params_json.query", "fixed", "classes"]),
    ],
)
def test_bad_goal_params_name_the_key(
    bus: CameraBus, registry: SkillRegistry, goal: dict[str, object], names: list[str]
):
    palette = build_tool_palette(registry)
    args = {"skill": "nanodet-coco", "goal_params_json": json.dumps(goal)}
    with pytest.raises(openral.ToolCallError) as info:
        palette.parse_call("ExecuteSkill", args)
    for n in names:
        assert n in str(info.value)
    with SkillRunner(bus, registry) as runner:
        with pytest.raises(openral.ToolCallError) as info2:
            runner.activate("nanodet-coco", goal=goal)
        assert str(info2.value) == str(info.value)
        assert runner.status().state is SkillState.IDLE and bus.branches() == []


@pytest.mark.parametrize("deadline", [-1.0, 0.0, float("nan"), float("inf"), 1e12])
def test_bad_deadlines_are_refused(bus: CameraBus, registry: SkillRegistry, deadline: float):
    palette = build_tool_palette(registry)
    with pytest.raises(openral.ToolCallError, match="deadline_s"):
        palette.parse_call("ExecuteSkill", {"skill": "nanodet-coco", "deadline_s": deadline})
    with SkillRunner(bus, registry) as runner:
        with pytest.raises(openral.ToolCallError, match="deadline_s"):
            runner.activate("nanodet-coco", deadline_s=deadline)
        assert bus.branches() == []


def test_any_activation_failure_leaves_failed(bus: CameraBus, registry: SkillRegistry):
    """A BusError (the branch name is taken) fails the activation like a DetectorError would:
    state failed with the error, the previous skill stopped, nothing attached by the runner."""
    with SkillRunner(bus, registry) as runner:
        runner.activate("nanodet-twin")
        squatter = bus.attach(BranchSpec(name="det-nanodet-coco", format="RGB"))
        with pytest.raises(openral.SkillError, match="det-nanodet-coco") as info:
            runner.activate("nanodet-coco")
        assert isinstance(info.value.__cause__, openral.BranchExists)
        assert info.value.code == "branch_exists"  # the cause's code
        st = runner.status()
        assert st.state is SkillState.FAILED and st.skill == "nanodet-coco"
        assert st.stop_reason == "activation failed"
        assert "BranchExists" in (st.last_error or "")
        assert [b.name for b in bus.branches()] == ["det-nanodet-coco"]
        bus.detach(squatter)
        assert runner.activate("nanodet-coco").state is SkillState.RUNNING


class _Tracked(OnnxCpuDetector):
    """The real NanoDet, remembering whether it was closed."""

    closed = False

    def close(self) -> None:
        self.closed = True
        super().close()


def _tracked_factory(built: list[_Tracked]):  # type: ignore[no-untyped-def]
    def factory(m: AnyManifest) -> _Tracked:
        assert isinstance(m, DetectorManifest)
        d = _Tracked(m)
        built.append(d)
        return d

    return factory


def test_a_changed_manifest_rebuilds_and_closes_the_old_detector(bus: CameraBus, tmp_path: Path):
    shutil.copytree(REPO / "rskills" / "nanodet-coco", tmp_path / "nanodet-coco")
    reg = SkillRegistry.from_dirs([tmp_path])
    built: list[_Tracked] = []
    with SkillRunner(bus, reg, detector_factory=_tracked_factory(built)) as runner:
        runner.activate("nanodet-coco")
        runner.deactivate()
        runner.activate("nanodet-coco")  # unchanged: the same detector
        assert len(built) == 1
        runner.deactivate()
        y = tmp_path / "nanodet-coco" / "rskill.yaml"
        y.write_text(y.read_text().replace("score_threshold: 0.35", "score_threshold: 0.4"))
        assert reg.refresh().changed == ("nanodet-coco",)
        runner.activate("nanodet-coco")
        assert len(built) == 2 and built[0].closed and not built[1].closed
        assert built[1].native.score_threshold == pytest.approx(0.4)
    assert built[1].closed


def _processed(runner: SkillRunner) -> int:
    r = runner.status().runner
    return r.frames_processed if r is not None else 0


def test_idle_detectors_are_released_and_rebuilt(bus: CameraBus, registry: SkillRegistry):
    built: list[_Tracked] = []
    with SkillRunner(
        bus, registry, detector_factory=_tracked_factory(built), idle_release_s=0.5
    ) as runner:
        runner.activate("nanodet-coco")
        ref = weakref.ref(built[0])
        st = runner.deactivate()
        (held,) = st.loaded
        assert held.skill == "nanodet-coco" and not held.active and held.release_at_ns
        wait_for(lambda: not runner.status().loaded, timeout=5, what="the idle release")
        assert built[0].closed
        built.clear()
        gc.collect()
        assert ref() is None, "the released detector is still referenced"
        # Activating again rebuilds it and works.
        assert runner.activate("nanodet-coco").state is SkillState.RUNNING
        assert len(built) == 1
        wait_for(lambda: _processed(runner) > 0, what="frames")
        # Re-activating within the idle time keeps the same detector.
        runner.deactivate()
        runner.activate("nanodet-coco")
        assert len(built) == 1 and not built[0].closed
    with SkillRunner(
        bus, registry, detector_factory=_tracked_factory(built), idle_release_s=0
    ) as runner:
        runner.activate("nanodet-coco")
        assert not built[-1].closed
        assert runner.deactivate().loaded == ()
        assert built[-1].closed


def test_idle_release_time_is_checked(bus: CameraBus, registry: SkillRegistry):
    for bad in (-1.0, float("nan")):
        with pytest.raises(openral.SkillError, match="idle_release_s"):
            SkillRunner(bus, registry, idle_release_s=bad)


def test_status_is_json_ready(bus: CameraBus, registry: SkillRegistry):
    with SkillRunner(bus, registry) as runner:
        runner.activate("nanodet-coco", goal={"classes": ["person"]}, deadline_s=30)
        d = runner.status().to_dict()
        back = json.loads(json.dumps(d))
        assert back["state"] == "running" and back["goal"] == {"classes": ["person"]}
        assert back["loaded"][0]["skill"] == "nanodet-coco" and back["deadline_ns"] > 0


# --------------------------------------------------------------------------------------------
# openral run's skill options
# --------------------------------------------------------------------------------------------


def _cli(*args: str):  # type: ignore[no-untyped-def]
    from typer.testing import CliRunner

    from openral.cli import app

    return CliRunner().invoke(app, list(args), terminal_width=200)


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["--skill", "locateanything-3b-nf4"], "--allow-noncommercial"),
        (["--skill", "nanodet-coco", "--conf", "2"], "--conf: 2 is outside 0..1"),
        (["--skill", "nanodet-coco", "--max-fps", "0"], "--max-fps: 0 is outside"),
        (["--skill", "nanodet-coco", "--query", "red mug"], "--query: unknown key"),
        (["--skill", "no-such-skill"], "no-such-skill"),
        (["--idle-release-s", "-1"], "idle_release_s"),
    ],
)
def test_run_refuses_bad_skill_options_with_the_flag(
    tmp_path: Path, args: list[str], expect: str
) -> None:
    r = _cli("run", "--source", "test:320x240@10", "--no-preview", "--out", str(tmp_path), *args)
    assert r.exit_code != 0, r.output
    assert expect in " ".join(r.output.split()), r.output


def test_run_with_skill_options(tmp_path: Path) -> None:
    r = _cli(
        "run",
        "--skill",
        "nanodet-coco",
        "--conf",
        "0.6",
        "--max-fps",
        "2",
        "--duration",
        "4",
        "--no-preview",
        "--out",
        str(tmp_path),
    )
    assert r.exit_code == 0, r.output
    lines = _lines(tmp_path / "detections.jsonl")
    assert 3 <= len(lines) <= 10, len(lines)  # 2 Hz over ~4 s
    confidences = [d.confidence for m in lines for d in m.detections]
    assert confidences and min(confidences) >= 0.6


# -- activations as event streams ---------------------------------------------------------------


def test_an_activation_streams_started_progress_then_ended(bus: CameraBus, registry: SkillRegistry):
    """activate → started, progress (results, at most 5 Hz), ended(deadline): in order, to an
    iterator, a callback and a late subscriber alike."""
    with SkillRunner(bus, registry) as runner:
        heard: list[ActivationEvent] = []
        watched: list[ActivationEvent] = []
        runner.watch(watched.append)
        act = runner.activate("nanodet-coco", deadline_s=2.0)
        assert act.state is SkillState.RUNNING and act.skill == "nanodet-coco"
        assert runner.current is act and act.id == runner.status().activation
        act.subscribe(heard.append)
        iterated = list(act.events())  # blocks until ended
        ended = act.wait(0)
        assert ended is not None and ended is iterated[-1] and ended is heard[-1]
        assert (ended.kind, ended.state, ended.reason) == (
            EventKind.ENDED,
            SkillState.STOPPED,
            "deadline",
        )
        assert ended.error is None and ended.error_code is None and ended.frames >= 1
        for events in (iterated, heard):
            kinds = [e.kind for e in events]
            assert kinds[0] is EventKind.STARTED and kinds[-1] is EventKind.ENDED
            assert EventKind.PROGRESS in kinds and kinds.count(EventKind.STARTED) == 1
            seqs = [e.seq for e in events]
            assert seqs == sorted(set(seqs))
        assert [e.seq for e in heard] == [e.seq for e in watched]  # the runner's watch: the same
        progress = [e for e in heard if e.kind is EventKind.PROGRESS]
        assert all(
            p.result is not None and p.detections == len(p.result.detections) for p in progress
        )
        assert [p.frames for p in progress] == sorted(p.frames for p in progress)
        late: list[ActivationEvent] = []
        act.subscribe(late.append)  # after the end: what is kept, in order
        assert [e.kind for e in late] == [EventKind.STARTED, EventKind.PROGRESS, EventKind.ENDED]
        assert late[1] is progress[-1] and late[2] is ended
        assert act.next_event(ended.seq, timeout=0.01) is None
        assert act.to_dict()["last_event"]["reason"] == "deadline"


def test_cancel_ends_the_activation_with_its_reason(bus: CameraBus, registry: SkillRegistry):
    with SkillRunner(bus, registry) as runner:
        act = runner.activate("nanodet-coco")
        ended = act.cancel("done looking")
        assert bus.branches() == []  # detached when cancel returns
        assert ended is not None and (ended.state, ended.reason) == (
            SkillState.STOPPED,
            "done looking",
        )
        assert act.cancel() is ended  # a second cancel changes nothing
        again = runner.activate("nanodet-coco")
        runner.handle(CancelSkill())
        e = again.wait(0)
        assert (
            e is not None
            and e.reason == "cancelled"
            and runner.status().state is SkillState.STOPPED
        )


def test_a_superseded_activation_ends_with_switch(bus: CameraBus, registry: SkillRegistry):
    """One active skill: activating another ends the first (reason switch) before the second
    starts; cancelling the first afterwards leaves the second running."""
    with SkillRunner(bus, registry) as runner:
        order: list[tuple[int, EventKind]] = []
        runner.watch(lambda e: order.append((e.activation, e.kind)))
        first = runner.activate("nanodet-coco")
        second = runner.activate("nanodet-twin")
        ended = first.wait(0)
        assert ended is not None and (ended.state, ended.reason) == (SkillState.STOPPED, "switch")
        assert second.state is SkillState.RUNNING and second.id == first.id + 1
        first.cancel()
        assert second.state is SkillState.RUNNING and runner.status().skill == "nanodet-twin"
        assert [x for x in order if x[1] is not EventKind.PROGRESS] == [
            (first.id, EventKind.STARTED),
            (first.id, EventKind.ENDED),
            (second.id, EventKind.STARTED),
        ]


def test_an_activation_that_fails_to_start_ends_without_starting(bus: CameraBus, tmp_path: Path):
    """Its weights are missing: activate raises, and the watchers hear one ended event, failed
    with the cause's code."""
    shutil.copytree(REPO / "rskills" / "rtdetr-coco-r18", tmp_path / "rtdetr-coco-r18")
    with SkillRunner(bus, SkillRegistry.from_dirs([tmp_path])) as runner:
        heard: list[ActivationEvent] = []
        runner.watch(heard.append)
        with pytest.raises(openral.SkillError) as info:
            runner.activate("rtdetr-coco-r18")
        (ended,) = heard
        assert (ended.kind, ended.state, ended.reason) == (
            EventKind.ENDED,
            SkillState.FAILED,
            "activation failed",
        )
        assert ended.error_code == info.value.code
        assert runner.current is not None and runner.current.ended is ended

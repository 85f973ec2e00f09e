"""The skill runner: ExecuteSkill attaches a detector branch; Cancel and deadlines detach it."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest

import openral
from helpers import REPO, wait_for
from openral.bus import CameraBus, Source, default_photos_dir
from openral.detectors import CallbackSink, OnnxCpuDetector, build_manifest_detector
from openral.schemas import AnyManifest, ObjectsMetadata
from openral.skills import (
    SkillRegistry,
    SkillRunner,
    SkillState,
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
    with SkillRunner(bus, registry) as runner:
        with pytest.raises(openral.SkillNotFound, match="no-such-skill"):
            runner.activate("no-such-skill")
        with pytest.raises(openral.SkillError, match="commercial"):
            runner.activate("locateanything-3b-nf4")
        with pytest.raises(openral.SkillError, match="open-vocabulary"):
            runner.set_query("red mug")
        runner.activate("nanodet-coco")
        with pytest.raises(openral.SkillError, match="fixed|open-vocabulary"):
            runner.set_query("red mug")
        with pytest.raises(openral.SkillError, match="nanodet-twin"):
            from openral.skills import CancelSkill

            runner.handle(CancelSkill(skill="nanodet-twin"))
        assert runner.status().state is SkillState.RUNNING
    assert bus.branches() == []


class _Breaks(OnnxCpuDetector):
    """The real NanoDet with a consumer bug on its second frame."""

    n = 0

    def detect(self, frame_rgb, sensor_id="cam0"):  # type: ignore[no-untyped-def]
        self.n += 1
        if self.n == 2:
            raise ValueError("bad tensor")
        return super().detect(frame_rgb, sensor_id)


def test_a_detector_that_raises_is_stopped_and_reported(bus: CameraBus, registry: SkillRegistry):
    def factory(m: AnyManifest) -> OnnxCpuDetector:
        base = build_manifest_detector(m)
        assert isinstance(base, OnnxCpuDetector)
        return _Breaks(base.manifest)

    with SkillRunner(bus, registry, detector_factory=factory, max_fps=10) as runner:
        runner.activate("nanodet-coco")
        wait_for(
            lambda: runner.status().state is SkillState.FAILED,
            timeout=20,
            what="the failure to be reported",
        )
        st = runner.status()
        assert "bad tensor" in (st.last_error or "") and st.stop_reason == "detector failed"
        assert bus.branches() == [] and bus.state == "playing"
    wait_for(lambda: bus.policy.stats().received > 3, what="policy frames")
    assert bus.policy.stats().gaps == 0


def test_missing_weights_fail_activation_with_the_reason(bus: CameraBus, tmp_path: Path):
    shutil.copytree(REPO / "rskills" / "rtdetr-coco-r18", tmp_path / "rtdetr-coco-r18")
    reg = SkillRegistry.from_dirs([tmp_path])
    with SkillRunner(bus, reg) as runner:
        with pytest.raises(openral.SkillError, match="rtdetr_r18vd_coco.onnx"):
            runner.activate("rtdetr-coco-r18")
        assert runner.status().state is SkillState.FAILED
    assert bus.branches() == []

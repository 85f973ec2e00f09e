"""One engine for several cameras (openral.detectors.shared): real pipelines, the real ONNX
Runtime detector shared by cameras' skills, real photos from several threads at once.

``Recorded`` below is the real CPU detector (ONNX Runtime, batches in one call) that also
notes the batches it was given and whether it was closed, so the batching of several cameras'
frames is observed without a GPU (the GPU tier's batches are tested on the GPU machine,
tests/test_gpu_live.py)."""

from __future__ import annotations

import threading
from collections.abc import Iterator, Sequence

import numpy as np
import pytest

from helpers import wait_for
from openral.bus import CudaFrame, Frame
from openral.detectors import (
    CallbackSink,
    Detector,
    EngineShare,
    OnnxCpuDetector,
    SharedDetector,
    SharedEngine,
)
from openral.errors import DetectorError
from openral.robot import Robot
from openral.schemas import AnyManifest, ObjectsMetadata
from openral.schemas.robot import RobotConfig
from openral.skills import SkillRegistry, SkillRouter
from photos import photo as load_photo

SKILL = "nanodet-coco"


class Recorded(OnnxCpuDetector):
    """The real CPU detector with ``max_batch``, noting each batch's size and its release."""

    def __init__(self, manifest: AnyManifest, max_batch: int = 4):
        super().__init__(manifest, intra_threads=1, max_batch=max_batch)
        self.batches: list[int] = []
        self.closed = False

    def detect_batch(self, frames: Sequence[Frame | CudaFrame]) -> list[ObjectsMetadata]:
        assert len(frames) <= self.max_batch
        self.batches.append(len(frames))
        return super().detect_batch(frames)

    def close(self) -> None:
        self.closed = True
        super().close()


def _same(a: ObjectsMetadata, b: ObjectsMetadata) -> bool:
    """The same detections to within a batched inference's float noise."""
    return len(a.detections) == len(b.detections) and all(
        x.label == y.label
        and abs(x.confidence - y.confidence) <= 1e-4
        and max(abs(p - q) for p, q in zip(x.bbox.xyxy, y.bbox.xyxy, strict=True)) <= 0.05
        for x, y in zip(a.detections, b.detections, strict=True)
    )


@pytest.fixture(scope="module")
def manifest() -> AnyManifest:
    return SkillRegistry.default().get(SKILL)


@pytest.fixture(scope="module")
def photos() -> list[np.ndarray]:
    return [load_photo(n) for n in ("astronaut", "coffee", "grace_hopper")]


def _frame(pixels: np.ndarray, sensor: str, stamp: int = 0) -> Frame:
    return Frame(pixels, sensor_id=sensor, capture_ns=stamp)


def test_cameras_threads_at_once_each_get_their_own_frames_result(manifest, photos):
    alone = OnnxCpuDetector(manifest, intra_threads=1)
    expected = [alone.detect(_frame(p, "x")) for p in photos]
    assert all(m.detections for m in expected), "the photos have detections"
    share = EngineShare(factory=lambda m: Recorded(m, max_batch=4), max_batch=4)
    handles = [share(manifest) for _ in range(4)]
    engine = share.engines[SKILL]
    assert all(isinstance(h, SharedDetector) for h in handles) and engine.users == 4
    assert {id(h.engine_detector) for h in handles} == {id(engine.detector)}
    got: dict[int, list[tuple[int, ObjectsMetadata]]] = {i: [] for i in range(4)}
    errors: list[BaseException] = []
    start = threading.Barrier(4)

    def camera(i: int) -> None:
        try:
            for round_ in range(12):
                start.wait(10)  # every camera's frame arrives at once: batches form
                k = (i + round_) % len(photos)
                got[i].append((k, handles[i].detect(_frame(photos[k], f"cam{i}", round_ + 1))))
        except BaseException as e:  # reported by the test's thread
            errors.append(e)
            start.abort()

    threads = [threading.Thread(target=camera, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    for i, results in got.items():
        assert len(results) == 12
        for round_, (k, meta) in enumerate(results):
            assert meta.sensor_id == f"cam{i}" and meta.stamp_ns == round_ + 1
            assert _same(meta, expected[k]), (meta, expected[k])
    det = engine.detector
    assert isinstance(det, Recorded)
    assert max(det.batches) >= 2, f"frames of several cameras ran in one batch: {det.batches}"
    stats = engine.stats()
    assert stats["frames"] == 48 and stats["largest_batch"] == max(det.batches) <= 4
    assert stats["inferences"] == len(det.batches) < 48
    for h in handles:
        h.close()
    assert det.closed and engine.closed and share.engines == {}


def test_each_handle_keeps_its_own_threshold_and_classes(manifest, photos):
    share = EngineShare(factory=lambda m: Recorded(m, max_batch=2), max_batch=2)
    strict, ties = share(manifest), share(manifest)
    strict.set_score_threshold(0.6)
    ties.set_classes(["tie"])
    alone = OnnxCpuDetector(manifest, intra_threads=1)
    every = alone.detect(_frame(photos[2], "x"))
    assert {d.label for d in every.detections} - {"tie"}, "the photo has more than ties"
    out: dict[str, ObjectsMetadata] = {}
    go = threading.Barrier(2)

    def run(name: str, h: Detector) -> None:
        go.wait(10)
        out[name] = h.detect(_frame(photos[2], name))

    ts = [threading.Thread(target=run, args=a) for a in (("strict", strict), ("ties", ties))]
    for t in ts:
        t.start()
    for t in ts:
        t.join(60)
    assert out["strict"].detections and all(d.confidence >= 0.6 for d in out["strict"].detections)
    assert [d for d in every.detections if d.confidence >= 0.6] == out["strict"].detections
    assert out["ties"].detections
    assert out["ties"].detections == [d for d in every.detections if d.label == "tie"]
    det = share.engines[SKILL].detector
    assert isinstance(det, Recorded) and max(det.batches) == 1, "unlike settings: not one batch"
    with pytest.raises(DetectorError) as e:
        strict.set_score_threshold(1.5)
    assert e.value.code == "bad_argument" and strict.score_threshold == 0.6
    strict.close()
    strict.close()  # twice is once
    with pytest.raises(DetectorError) as closed:
        strict.detect(_frame(photos[2], "strict"))
    assert closed.value.code == "closed"
    assert share.engines[SKILL].users == 1 and not det.closed
    ties.close()
    assert det.closed


def test_a_bad_frame_fails_its_own_camera_only(manifest, photos):
    engine = SharedEngine(Recorded(manifest, max_batch=4))
    good, bad = engine.handle(), engine.handle()
    # A scaled frame, and this detector takes source-size frames only: refused.
    scaled = Frame(np.zeros((120, 160, 3), np.uint8), sensor_id="bad", source_size=(1280, 720))
    outs = engine.detect([_frame(photos[1], "good"), scaled, _frame(photos[2], "good")],
                         (good.score_threshold, None))  # fmt: skip
    assert isinstance(outs[1], DetectorError) and outs[1].code == "bad_argument"
    assert [type(o) for o in (outs[0], outs[2])] == [ObjectsMetadata, ObjectsMetadata]
    assert outs[0].sensor_id == "good" and outs[0].detections
    assert engine.stats()["retried"] == 1
    with pytest.raises(DetectorError) as e:
        bad.detect(scaled)
    assert e.value.code == "bad_argument"
    assert good.detect(_frame(photos[1], "good")).detections == outs[0].detections
    good.close()
    bad.close()
    with pytest.raises(RuntimeError, match="released"):
        engine.handle()


@pytest.fixture
def three() -> Iterator[Robot]:
    cfg = RobotConfig.from_options(
        ["head=test:320x240@15", "left=test:320x240@15", "right=test:320x240@15"]
    )
    with Robot(cfg) as robot:
        yield robot


def test_a_robots_cameras_running_one_skill_share_one_engine(three):
    built: list[Detector] = []

    def factory(m: AnyManifest) -> Detector:
        built.append(OnnxCpuDetector(m, intra_threads=1))
        return built[-1]

    seen: list[ObjectsMetadata] = []
    router = SkillRouter(three, SkillRegistry.default(), [CallbackSink(seen.append)],
                         detector_factory=factory, idle_release_s=0)  # fmt: skip
    with router:
        assert router.share is not None and router.share.max_batch == 3
        for cam in three.cameras:
            router.activate(SKILL, camera=cam, goal={"max_fps": 5})
        wait_for(lambda: {m.sensor_id for m in seen} == set(three.cameras), 30, "all cameras")
        assert len(built) == 1, "one engine for the three cameras"
        engine = router.share.engines[SKILL]
        assert engine.users == 3
        assert {(s.loaded[0].tier, s.loaded[0].cameras) for s in router.statuses().values()} == {
            ("CPU_ONNX", 3)
        }
        router.cancel(camera="left")
        assert engine.users == 2  # released at once (idle_release_s=0); the others run on
        n = len(seen)
        wait_for(lambda: {m.sensor_id for m in seen[n:]} == {"head", "right"}, 30, "the others")
        router.cancel()
        assert router.share.engines == {} and engine.closed
        router.activate(SKILL, camera="right", goal={"max_fps": 5})
        assert len(built) == 2, "activated again after its release: built again"
    assert router.share.engines == {}


def test_not_shared_when_asked_or_with_one_camera(three):
    built: list[str] = []

    def factory(m: AnyManifest) -> Detector:
        built.append(m.name)
        return OnnxCpuDetector(m, intra_threads=1)

    with SkillRouter(three, SkillRegistry.default(), detector_factory=factory,
                     share_engines=False) as router:  # fmt: skip
        assert router.share is None
        for cam in ("head", "left"):
            router.activate(SKILL, camera=cam, goal={"max_fps": 5})
        assert built == [SKILL, SKILL]
    one = RobotConfig.from_options(["head=test:160x120@15"])
    with Robot(one) as robot, SkillRouter(robot, SkillRegistry.default()) as router:
        assert router.share is None

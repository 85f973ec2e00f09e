"""The CPU detector tier: the bundled NanoDet on real photos, RT-DETR decoding end to end on a
tiny RT-DETR the project built itself, Rust against independent numpy references, bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import openral
import reference_decoders as ref
from helpers import REPO, load_npz, wait_for
from openral import _native
from openral.bus import CameraBus, Frame, Source
from openral.detectors import (
    CallbackSink,
    DetectorRunner,
    DetectorTier,
    JsonlSink,
    OnnxCpuDetector,
    build_manifest_detector,
    detect_platform,
    metadata_from_boxes,
)
from openral.schemas import ObjectsMetadata, load_manifest
from openral.skills import SkillRegistry
from photos import LABELLED, PHOTO_FILES, iou, photo

FIXTURES = REPO / "tests" / "fixtures" / "detect"


@pytest.fixture(scope="module")
def nanodet() -> OnnxCpuDetector:
    det = build_manifest_detector(SkillRegistry.default().get("nanodet-coco"))
    assert isinstance(det, OnnxCpuDetector)
    return det


def best(meta: ObjectsMetadata, label: str) -> tuple[float, float, float, float] | None:
    hits = [d for d in meta.detections if d.label == label]
    return max(hits, key=lambda d: d.confidence).bbox.xyxy if hits else None


@pytest.mark.parametrize("name", sorted(LABELLED))
def test_nanodet_finds_the_labelled_object(nanodet: OnnxCpuDetector, name: str):
    label, box = LABELLED[name]
    meta = nanodet.detect(Frame(photo(name), sensor_id="cam7"))
    assert meta.sensor_id == "cam7" and meta.model_id == "nanodet-coco@1.0.0"
    found = best(meta, label)
    assert found is not None, f"no {label} in {name}: {meta.detections}"
    assert iou(found, box) >= 0.5, (found, box)
    assert all(
        d.bbox.x >= 0 and d.bbox.x + d.bbox.width <= photo(name).shape[1] + 1e-3
        for d in meta.detections
    )


def test_nothing_above_threshold_on_rocket(nanodet: OnnxCpuDetector):
    assert nanodet.detect(Frame(photo("rocket"))).detections == []


def test_tier_and_probe(nanodet: OnnxCpuDetector):
    assert nanodet.tier is DetectorTier.CPU_ONNX
    p = detect_platform()
    assert p.onnxruntime and "CPUExecutionProvider" in p.ort_providers
    assert p.elements["tee"] and p.gstreamer.startswith("GStreamer 1.")


@pytest.mark.parametrize("name", sorted(LABELLED))
def test_live_bus_and_runner_give_the_same_results_as_detect(nanodet: OnnxCpuDetector, name: str):
    direct = nanodet.detect(Frame(photo(name)))
    got: list[ObjectsMetadata] = []
    with CameraBus(Source.images([PHOTO_FILES[name]], fps=10), sensor_id="cam1") as bus:
        runner = DetectorRunner(bus, nanodet, [CallbackSink(got.append)], max_fps=10)
        with runner:
            wait_for(lambda: len(got) >= 2, timeout=20, what="runner results")
            s = runner.stats()
        assert bus.policy.stats().gaps == 0
    assert s.frames_processed >= 2 and s.inference_ms_p50 > 0 and s.last_error is None
    live = got[-1]
    assert live.sensor_id == "cam1" and live.stamp_ns > 1.6e18
    assert [d.label for d in live.detections] == [d.label for d in direct.detections]
    for a, b in zip(live.detections, direct.detections, strict=True):
        assert iou(a.bbox.xyxy, b.bbox.xyxy) >= 0.9
        assert abs(a.confidence - b.confidence) < 0.05


def test_runner_jsonl_sink_and_branch_lifecycle(nanodet: OnnxCpuDetector, tmp_path: Path):
    out = tmp_path / "det.jsonl"
    with (
        CameraBus(Source.images([PHOTO_FILES["astronaut"]], fps=30)) as bus,
        JsonlSink(out) as sink,
    ):
        runner = DetectorRunner(bus, nanodet, [sink]).start()
        assert [b.name for b in bus.branches()] == ["det-nanodet-coco"]
        wait_for(
            lambda: out.exists() and len(out.read_text().splitlines()) >= 3,
            timeout=20,
            what="three JSON lines",
        )
        runner.stop()
        assert bus.branches() == []
        s = runner.stats()
        assert s.rate_limited > 0  # 30 fps source, 5 Hz ONNX default
    lines = [ObjectsMetadata.model_validate_json(x) for x in out.read_text().splitlines()]
    assert all(m.detections and m.detections[0].label == "person" for m in lines)


def test_rust_preprocessing_matches_numpy_reference():
    rgb = photo("coffee")
    for resize, order, fmt in [
        ("stretch", "BGR", "RGB"),
        ("letterbox", "RGB", "RGB"),
        ("stretch", "RGB", "BGR"),
    ]:
        frame = rgb if fmt == "RGB" else np.ascontiguousarray(rgb[:, :, ::-1])
        args: dict[str, Any] = dict(
            width=416,
            height=320,
            color_order=order,
            scale=1 / 255,
            mean=(0.485, 0.456, 0.406),
            std=(0.229, 0.224, 0.225),
            resize=resize,
            pad_value=114,
        )
        ours = _native.preprocess(frame, _native.Preprocess(**args), fmt)
        want, _ = ref.preprocess(frame, **args, input_format=fmt)
        assert ours.shape == want.shape == (1, 3, 320, 416)
        assert np.max(np.abs(ours - want)) <= 1e-5, (resize, order, fmt)


def test_a_manifests_preprocessing_becomes_one_checked_native_value(nanodet: OnnxCpuDetector):
    """``Preprocessing.native`` is the block as the Rust core holds it: read back field by field,
    equal to itself made again, mapping frames like the reference, and refused when invalid,
    naming the field."""
    pre = nanodet.manifest.preprocessing
    assert pre is not None
    config = pre.native((416, 320))
    assert (config.width, config.height, config.color_order, config.resize) == (
        416,
        320,
        str(pre.color_order).upper(),
        str(pre.resize),
    )
    assert config.mean == pytest.approx(list(pre.mean)) and config.pad_value == pre.pad_value
    assert config == pre.native((416, 320)) and config != pre.native((320, 320))
    assert "width=416" in repr(config) and "resize=" in repr(config)
    want = ref.preprocess(
        photo("coffee"),
        width=416,
        height=320,
        color_order=config.color_order,
        scale=config.scale,
        mean=config.mean,
        std=config.std,
        resize=config.resize,
        pad_value=config.pad_value,
        input_format="RGB",
    )[1]
    t = config.transform_for(*photo("coffee").shape[1::-1])
    assert t == pytest.approx((want.scale_x, want.scale_y, want.pad_x, want.pad_y))
    fields = dict(
        width=64, height=64, color_order="RGB", scale=1.0, mean=[0.0] * 3, std=[1.0] * 3,
        resize="stretch", pad_value=0,
    )  # fmt: skip
    for bad, match in [
        (dict(color_order="YUV"), 'color_order "YUV".*RGB or BGR'),
        (dict(resize="crop"), 'resize "crop".*stretch or letterbox'),
        (dict(std=[1.0, 0.0, 1.0]), "std .* non-zero"),
        (dict(width=0), "empty"),
        (dict(scale=float("nan")), "scale"),
    ]:
        with pytest.raises(openral.DetectorError, match=match):
            _native.Preprocess(**{**fields, **bad})
    for fmt in ("NV12", "GRAY8", "YUY2"):
        with pytest.raises(openral.DetectorError, match=f'input_format "{fmt}".*RGB, BGR, .*BGRx'):
            _native.preprocess(photo("coffee"), _native.Preprocess(**fields), fmt)
    with pytest.raises(TypeError):
        _native.Preprocess(64, 64, "RGB", 1.0, [0.0] * 3, [1.0] * 3, "stretch", 0)  # type: ignore[misc]


def test_nanodet_decoder_matches_numpy_on_recorded_outputs():
    z = load_npz(FIXTURES / "nanodet_grace_hopper_outputs.npz")
    outs = [
        z[k]
        for k in (
            "Identity:0",
            "Identity_1:0",
            "Identity_2:0",
            "Identity_3:0",
            "Identity_4:0",
            "Identity_5:0",
        )
    ]
    fw, fh = (int(v) for v in z["frame_size"])
    t = tuple(float(v) for v in z["transform"])
    ours = _native.decode_nanodet(outs, 416, 416, fw, fh, t)
    want = ref.decode_nanodet(outs, (416, 416), ref.Transform(*t), (fw, fh))
    assert len(ours) == len(want) >= 2
    for a, b in zip(ours, want, strict=True):
        assert a[0] == b[0] and abs(a[1] - b[1]) < 1e-5
        assert np.allclose(a[2:], b[2:], atol=1e-3)


def test_rtdetr_decoder_matches_numpy_on_recorded_outputs():
    z = load_npz(FIXTURES / "rtdetr_tiny_outputs.npz")
    exp = json.loads((FIXTURES / "rtdetr_tiny_expected.json").read_text())
    thr = exp["score_threshold"]
    w, h = exp["orig_target_sizes"]
    ours = _native.decode_rtdetr(z["labels"], z["boxes"], z["scores"], thr, w, h)
    want = ref.decode_rtdetr(z["labels"], z["boxes"], z["scores"], thr, (w, h))
    assert len(ours) == len(want) == len(exp["detections"])
    for a, b in zip(ours, want, strict=True):
        assert a[0] == b[0] and np.allclose(a[1:], b[1:], atol=1e-3)


def _rtdetr_tiny_skill(tmp_path: Path) -> Path:
    """The rtdetr-coco-r18 skill with its weights pointed at the project's tiny RT-DETR."""
    skill = tmp_path / "rtdetr-tiny"
    shutil.copytree(REPO / "rskills" / "rtdetr-coco-r18", skill)
    shutil.copy(FIXTURES / "rtdetr_tiny.onnx", skill / "rtdetr_r18vd_coco.onnx")
    text = (skill / "rskill.yaml").read_text()
    exp = json.loads((FIXTURES / "rtdetr_tiny_expected.json").read_text())
    text = text.replace("score_threshold: 0.5", f"score_threshold: {exp['score_threshold']}")
    (skill / "rskill.yaml").write_text(text)
    return skill


def test_rtdetr_end_to_end_on_the_tiny_model(tmp_path: Path):
    m = load_manifest(_rtdetr_tiny_skill(tmp_path))
    exp = json.loads((FIXTURES / "rtdetr_tiny_expected.json").read_text())
    assert m.detector.score_threshold == pytest.approx(exp["score_threshold"])
    det = build_manifest_detector(m)
    meta = det.detect(Frame(photo("astronaut")))
    got = [(d.class_id, d.confidence, *d.bbox.xyxy) for d in meta.detections]
    assert len(got) == len(exp["detections"])
    for a, b in zip(got, exp["detections"], strict=True):
        assert a[0] == b[0] and abs(a[1] - b[1]) < 1e-3
        assert np.allclose(a[2:], b[2:], atol=0.5), (a, b)


def test_missing_rtdetr_weights_say_where_and_how():
    m = SkillRegistry.default().get("rtdetr-coco-r18")
    with pytest.raises(openral.DetectorError, match="rtdetr_r18vd_coco.onnx") as e:
        build_manifest_detector(m)
    assert e.value.code == "weights_missing" and "README" in str(e.value)


def test_corrupt_onnx_is_a_detector_error(tmp_path: Path, nanodet: OnnxCpuDetector):
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"\x08\x07garbage, not a protobuf" * 10)
    with pytest.raises(openral.DetectorError, match="corrupt.onnx") as e:
        OnnxCpuDetector(nanodet.manifest, weights=bad)
    assert e.value.code == "model_load"


def test_model_not_matching_its_declared_format(nanodet: OnnxCpuDetector):
    with pytest.raises(openral.DetectorError) as e:
        OnnxCpuDetector(nanodet.manifest, weights=FIXTURES / "rtdetr_tiny.onnx")
    assert e.value.code == "model_mismatch"


@pytest.mark.parametrize(
    "frame",
    [
        np.zeros((64, 64, 3), np.float32),
        np.zeros((64, 64), np.uint8),
        np.zeros((64, 64, 4), np.uint8),
        np.zeros((0, 64, 3), np.uint8),
        np.zeros((64, 128, 3), np.uint8)[:, ::2],
    ],
)
def test_bad_frames_are_typed_errors(nanodet: OnnxCpuDetector, frame: np.ndarray):
    with pytest.raises(openral.OpenralError) as e:
        nanodet.detect(Frame(frame))  # the frame refuses it: a bad_frame FrameError
    assert e.value.code == "bad_frame"
    assert nanodet.detect(Frame(photo("coffee"))).detections  # still usable


def test_row_padded_frames_detect_like_packed_ones(nanodet: OnnxCpuDetector):
    """The bus's frames of odd widths have padded rows (a strided view, not C-contiguous):
    detecting on such a view gives what the packed copy gives."""
    rgb = photo("coffee")
    h, w, _ = rgb.shape
    padded = np.zeros((h, w + 3, 3), np.uint8)
    padded[:, :w] = rgb
    view = padded[:, :w]
    assert not view.flags.c_contiguous
    want = nanodet.detect(Frame(rgb)).detections
    got = nanodet.detect(Frame(view)).detections
    assert want and [d.model_dump() for d in got] == [d.model_dump() for d in want]
    one_row = rgb[:1]
    assert nanodet.detect(Frame(one_row)).detections is not None
    with pytest.raises(openral.OpenralError, match="strides") as e:
        Frame(rgb[::-1])  # negative row stride
    assert e.value.code == "bad_frame"


def test_missing_onnxruntime_library_is_reported():
    code = (
        "import openral\n"
        "from openral.detectors import build_manifest_detector\n"
        "from openral.skills import SkillRegistry\n"
        "try:\n"
        "    build_manifest_detector(SkillRegistry.default().get('nanodet-coco'))\n"
        "except openral.DetectorError as e:\n"
        "    print('CODE', e.code); print('MSG', e)\n"
    )
    env = {"ORT_DYLIB_PATH": "/nonexistent/libonnxruntime.so", "PATH": "/usr/bin:/bin"}
    r = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert "CODE runtime_missing" in r.stdout, r.stdout + r.stderr
    assert "/nonexistent/libonnxruntime.so" in r.stdout and "pip install onnxruntime" in r.stdout


class _FailsOnThirdFrame(OnnxCpuDetector):
    """The real NanoDet, with a consumer bug that strikes on its third frame."""

    calls = 0

    def detect(self, frame):  # type: ignore[no-untyped-def]
        self.calls += 1
        if self.calls == 3:
            raise RuntimeError("consumer bug on frame 3")
        return super().detect(frame)


def test_a_failing_detector_stops_alone_and_the_bus_keeps_running(nanodet: OnnxCpuDetector):
    det = _FailsOnThirdFrame(nanodet.manifest)
    with CameraBus(Source.test_pattern(320, 240, 30)) as bus:
        bus.policy.reset_stats()
        runner = DetectorRunner(bus, det, max_fps=20).start()
        wait_for(lambda: not runner.running, timeout=20, what="the runner to stop")
        assert "consumer bug" in (runner.last_error or "")
        assert bus.branches() == []
        time.sleep(0.3)
        s = bus.policy.stats()
        assert s.gaps == 0 and s.received > 5 and bus.state == "playing"


# ----------------------------------------------------------------------------------------------
# The detector contract: the frame's identity goes in, the result is stamped with it
# ----------------------------------------------------------------------------------------------


def test_detect_stamps_the_result_with_the_frame_it_was_given(nanodet: OnnxCpuDetector):
    img = photo("astronaut")
    meta = nanodet.detect(Frame(img, sensor_id="cam3", capture_ns=42))
    assert (meta.stamp_ns, meta.sensor_id, meta.frame_id) == (42, "cam3", "cam3")
    assert meta.detections == nanodet.detect(Frame(img)).detections
    before = time.time_ns()
    unstamped = nanodet.detect(Frame(img))  # a frame of unknown time: stamped when it is made
    assert before <= unstamped.stamp_ns <= time.time_ns()
    with pytest.raises(openral.OpenralError) as e:
        Frame(img, capture_ns=-1)
    assert e.value.code == "bad_frame"
    with pytest.raises(openral.DetectorError, match="source-size frames") as e:
        nanodet.detect(Frame(img, source_size=(img.shape[1] * 2, img.shape[0] * 2)))
    assert e.value.code == "bad_argument"
    assert nanodet.detect(Frame(img, source_size=(img.shape[1], img.shape[0]))).detections


# Capture times a second apart (the branch's rate limit sees them), far from the clock's.
STEP = 1_000_000_007
PUSHES = 300


def _push_until(bus: CameraBus, img: np.ndarray, done: Callable[[], bool], what: str) -> None:
    """Pushes ``img`` with capture times i * STEP until ``done()`` (at most PUSHES frames)."""
    for i in range(1, PUSHES + 1):
        bus.push(img, capture_ns=i * STEP)
        time.sleep(0.02)
        if done():
            return
    wait_for(done, timeout=5, what=what)


def test_runner_results_carry_each_frames_capture_time(nanodet: OnnxCpuDetector):
    """Frames pushed with capture times far from the clock: every result carries its own
    frame's time and sensor."""
    det = nanodet
    img = photo("astronaut")
    h, w = img.shape[:2]
    pairs: list[tuple[ObjectsMetadata, int, str]] = []
    with (
        CameraBus(Source.appsrc(w, h, fps=30), sensor_id="wrist") as bus,
        DetectorRunner(
            bus, det, frame_sinks=[lambda m, f: pairs.append((m, f.capture_ns, f.sensor_id))]
        ) as runner,
    ):
        assert runner.running
        _push_until(bus, img, lambda: len(pairs) >= 3, "three results")
    stamps = [m.stamp_ns for m, _, _ in pairs]
    assert stamps == [cap for _, cap, _ in pairs]
    assert all(0 < t <= PUSHES * STEP and t % STEP == 0 for t in stamps)
    assert {(m.sensor_id, sid) for m, _, sid in pairs} == {("wrist", "wrist")}
    assert all(m.detections and m.detections[0].label == "person" for m, _, _ in pairs)


def test_one_builder_takes_class_ids_and_labels():
    labels = ["cup", "drawer handle"]
    rows = [
        (np.int64(1), np.float32(0.5), 1.0, 2.0, 3.0, 4.0),  # native ints and floats
        ("the drawer handles", 1.0, 0.0, 0.0, 5.0, 5.0),  # an open-vocabulary label
        (0, 1.5, 9.0, 9.0, 1.0, 1.0),  # inverted corners; score above 1 clamped
        (2, 0.8, 0.0, 0.0, 1.0, 1.0),  # a class id the labels don't name: class_2
        ("cat", 0.9, 0.0, 0.0, 1.0, 1.0),  # a label the query doesn't name: dropped
        (0, 0.7, 0.0, 0.0, 0.0, 1.0),  # no area: dropped
    ]
    meta = metadata_from_boxes(rows, labels, stamp_ns=3, sensor_id="cam0", model_id="m@1")
    got = [(d.label, d.class_id, d.confidence, d.bbox.xyxy) for d in meta.detections]
    assert got == [
        ("cup", 0, 1.0, (1.0, 1.0, 9.0, 9.0)),
        ("drawer handle", 1, 1.0, (0.0, 0.0, 5.0, 5.0)),
        ("class_2", 2, 0.8, (0.0, 0.0, 1.0, 1.0)),
        ("drawer handle", 1, 0.5, (1.0, 2.0, 3.0, 4.0)),
    ]
    assert meta.stamp_ns == 3 and meta.frame_id == "cam0"
    # An open-vocabulary model's index beyond its queries names nothing.
    dropped = metadata_from_boxes(
        rows, labels, stamp_ns=3, sensor_id="cam0", model_id="m@1", drop_unknown=True
    )
    assert "class_2" not in [d.label for d in dropped.detections]

"""Frames of several cameras in one inference: the models take a batch, and the GPU tier's
batched decoding equals its one-image decoding.

* the bundled NanoDet-g (re-exported with a dynamic batch by ``tools/models/dynamic_batch.py``)
  run by ONNX Runtime on three photos at once equals the three run one by one;
* the torch engine (on the CPU here; the GPU machine runs the same code on CUDA frames in
  ``test_gpu_live.py``) on a batch equals its one-image runs, and the batched decoders turn a
  batch into the same detections as the one-image decoders — each image with its own frame size;
* the re-export tool refuses what it cannot rewrite safely.

The torch cases need torch and onnx (``make test-hf``) and skip with the reason without them.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import REPO, onnx_model
from openral.errors import DetectorError
from openral.schemas import ObjectsMetadata
from openral.skills import SkillRegistry
from photos import PHOTO_FILES, photo

NANODET = REPO / "python" / "openral" / "rskills" / "nanodet-coco" / "nanodet-g-416-coco.onnx"
RTDETR = REPO / "tests" / "fixtures" / "detect" / "rtdetr_tiny.onnx"
NAMES = list(PHOTO_FILES)[:3]


def _nanodet_inputs() -> tuple[np.ndarray, list[tuple[int, int]]]:
    """The three photos as NanoDet's BGR mean/std input, stretched to 416x416 (numpy), and
    their sizes."""
    from PIL import Image

    mean = np.array([103.53, 116.28, 123.675], np.float32)
    std = np.array([57.375, 57.12, 58.395], np.float32)
    xs, sizes = [], []
    for name in NAMES:
        img = photo(name)
        sizes.append((img.shape[1], img.shape[0]))
        rgb = np.asarray(Image.fromarray(img).resize((416, 416), Image.BILINEAR), np.float32)
        xs.append(((rgb[..., ::-1] - mean) / std).transpose(2, 0, 1))
    return np.stack(xs).astype(np.float32), sizes


def test_the_bundled_nanodet_takes_a_batch_in_onnxruntime() -> None:
    ort = pytest.importorskip("onnxruntime", reason="ONNX Runtime runs the model")
    sess = ort.InferenceSession(str(NANODET), providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    assert inp.shape[0] == "N" and inp.shape[1:] == [3, 416, 416]
    x, _ = _nanodet_inputs()
    batch = sess.run(None, {inp.name: x})
    for k in range(len(x)):
        one = sess.run(None, {inp.name: x[k : k + 1]})
        for a, b in zip(batch, one, strict=True):
            assert a.shape[0] == len(x)
            np.testing.assert_allclose(a[k : k + 1], b, atol=1e-5)


def _torch() -> tuple[object, object]:
    torch = pytest.importorskip("torch", reason="the torch engine needs torch (the hf extra)")
    pytest.importorskip("onnx", reason="the torch engine needs onnx (the hf extra)")
    from openral.detectors import torch_onnx

    return torch, torch_onnx


def test_the_torch_engine_and_the_batched_nanodet_decoder_equal_their_one_image_runs() -> None:
    torch, T = _torch()
    from openral.detectors.gpu_decode import decode_nanodet_torch, decode_nanodet_torch_batch

    man = SkillRegistry.default().get("nanodet-coco")
    pre = man.preprocessing.native(tuple(man.detector.input_size))
    x, sizes = _nanodet_inputs()
    weights: dict[str, object] = {}
    one = T.TorchOnnxGraph(NANODET, "cpu", weights=weights)
    # A batch of 4 slots holding 3 images: the last slot is padding, as the GPU tier pads.
    four = T.TorchOnnxGraph(
        NANODET, "cpu", input_shapes={one.input_names[0]: (4, 3, 416, 416)}, weights=weights
    )
    # One copy of each weight for both sizes: the second graph reads the first's tensors.
    import onnx

    inits = {i.name for i in onnx.load(str(NANODET)).graph.initializer}
    shared = [k for k, v in four._consts.items() if weights.get(k) is v]
    assert set(shared) == {k for k in four._consts if k in inits} and len(shared) >= 30
    assert all(one._consts[k] is four._consts[k] for k in shared)
    alone = T.TorchOnnxGraph(NANODET, "cpu")
    assert not any(alone._consts[k] is one._consts[k] for k in shared)
    padded = torch.from_numpy(np.concatenate([x, x[:1]]))
    outs = list(four(padded))
    transforms = [pre.transform_for(w, h) for w, h in sizes]
    common = {
        "input_size": (416, 416),
        "num_classes": len(man.detector.resolved_labels),
        "nms_iou": man.detector.nms_iou,
    }
    batched = decode_nanodet_torch_batch(
        outs, count=3, transforms=transforms, frame_sizes=sizes, **common
    )
    total = 0
    for k in range(3):
        single = list(one(torch.from_numpy(x[k : k + 1])))
        for a, b in zip(outs, single, strict=True):
            np.testing.assert_allclose(a[k : k + 1].numpy(), b.numpy(), atol=1e-4)
        want = decode_nanodet_torch(single, transform=transforms[k], frame_size=sizes[k], **common)
        assert len(batched[k]) == len(want), NAMES[k]
        for got, exp in zip(batched[k], want, strict=True):
            assert got[0] == exp[0]
            np.testing.assert_allclose(got[1:], exp[1:], atol=1e-3)
        total += len(want)
    print(f"3 photos, {total} detections, batch of 4 (one padded) equal to one by one")
    assert total > 0


def test_the_batched_rtdetr_decoder_equals_its_one_image_runs() -> None:
    torch, T = _torch()
    from PIL import Image

    from openral.detectors.gpu_decode import decode_rtdetr_torch, decode_rtdetr_torch_batch

    xs, sizes = [], []
    for name in NAMES[:2]:
        img = photo(name)
        rgb = np.asarray(Image.fromarray(img).resize((640, 640), Image.BILINEAR))
        xs.append((rgb.astype(np.float32) / 255).transpose(2, 0, 1))
        sizes.append((img.shape[1], img.shape[0]))
    g = T.TorchOnnxGraph(
        RTDETR, "cpu", input_shapes={"images": (2, 3, 640, 640), "orig_target_sizes": (2, 2)}
    )
    out = dict(
        zip(
            g.output_names,
            g(torch.from_numpy(np.stack(xs)), torch.tensor(sizes, dtype=torch.int64)),
            strict=True,
        )
    )
    batched = decode_rtdetr_torch_batch(
        out["labels"], out["boxes"], out["scores"], count=2, score_threshold=0.0,
        frame_sizes=sizes, transforms=[None, None],
    )  # fmt: skip
    for k in range(2):
        want = decode_rtdetr_torch(
            out["labels"][k], out["boxes"][k], out["scores"][k], score_threshold=0.0,
            frame_size=sizes[k],
        )  # fmt: skip
        assert batched[k] == want and want


def _tool():
    path = REPO / "tools" / "models" / "dynamic_batch.py"
    spec = importlib.util.spec_from_file_location("dynamic_batch", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["dynamic_batch"] = mod
    spec.loader.exec_module(mod)
    return mod


def _reshape_model(batch: int, *, allowzero: int = 0):
    from onnx import TensorProto, helper, numpy_helper

    shape = numpy_helper.from_array(np.array([1, -1], np.int64), "shape")
    node = helper.make_node("Reshape", ["x", "shape"], ["y"], name="r", allowzero=allowzero)
    g = helper.make_graph(
        [node],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [batch, 2, 3])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [batch, 6])],
        [shape],
    )
    return onnx_model(g, 17)


def test_the_re_export_tool_makes_batch_one_reshapes_batch_free_and_refuses_the_unsafe() -> None:
    pytest.importorskip("onnx", reason="the re-export tool needs onnx (the hf extra)")
    ort = pytest.importorskip("onnxruntime", reason="ONNX Runtime runs the model")
    tool = _tool()
    model, patched = tool.make_dynamic(_reshape_model(1))
    assert patched == ["shape"]
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    x = np.arange(30, dtype=np.float32).reshape(5, 2, 3)
    (y,) = sess.run(None, {"x": x})
    assert y.shape == (5, 6) and np.array_equal(y, x.reshape(5, 6))
    with pytest.raises(ValueError, match="first dimension 2"):
        tool.make_dynamic(_reshape_model(2))
    with pytest.raises(ValueError, match="allowzero"):
        tool.make_dynamic(_reshape_model(1, allowzero=1))


def test_the_shipped_nanodet_is_what_the_tool_makes() -> None:
    """The committed model is the tool's output on itself (a second run changes nothing)."""
    pytest.importorskip("onnx", reason="the re-export tool needs onnx (the hf extra)")
    import onnx

    model = onnx.load(str(NANODET))
    before = model.SerializeToString()
    again, patched = _tool().make_dynamic(model)
    assert patched == [] and again.SerializeToString() == before
    assert Path(NANODET).stat().st_size > 7_000_000


def _same(a: ObjectsMetadata, b: ObjectsMetadata) -> None:
    """The same detections to within a batched inference's float noise."""
    assert [d.label for d in a.detections] == [d.label for d in b.detections]
    for x, y in zip(a.detections, b.detections, strict=True):
        assert abs(x.confidence - y.confidence) <= 1e-4
        np.testing.assert_allclose(x.bbox.xyxy, y.bbox.xyxy, atol=0.05)


@pytest.mark.parametrize("max_batch", [1, 2, 4])
def test_the_cpu_tier_detects_a_batch_of_cameras_frames_in_order(max_batch: int) -> None:
    """The CPU tier takes the same call: ``detect_batch`` on frames of three cameras (two
    sizes) gives each the detections ``detect`` gives it, stamped with its own camera and
    capture time; with ``max_batch`` above 1 up to that many run in one ONNX Runtime call."""
    from openral.bus import Frame
    from openral.detectors import OnnxCpuDetector

    det = OnnxCpuDetector(SkillRegistry.default().get("nanodet-coco"), max_batch=max_batch)
    assert det.max_batch == max_batch and det.native.takes_batch
    frames = [
        Frame(photo(n), sensor_id=f"cam{i}", capture_ns=1000 + i) for i, n in enumerate(NAMES)
    ]
    batch = det.detect_batch(frames)
    assert [m.sensor_id for m in batch] == ["cam0", "cam1", "cam2"]
    assert [m.stamp_ns for m in batch] == [1000, 1001, 1002]
    for f, m in zip(frames, batch, strict=True):
        _same(m, det.detect(f))
    assert any(m.detections for m in batch)
    with pytest.raises(DetectorError) as e:  # one frame it cannot use: said for the batch
        det.detect_batch([frames[0], Frame(photo(NAMES[0]), source_size=(1280, 720))])
    assert e.value.code == "bad_argument"


def test_a_cpu_batch_is_refused_out_of_range_or_for_a_fixed_batch_model(tmp_path: Path) -> None:
    from openral.detectors import OnnxCpuDetector

    manifest = SkillRegistry.default().get("nanodet-coco")
    for n in (0, 65):
        with pytest.raises(DetectorError, match="not within 1..64") as e:
            OnnxCpuDetector(manifest, max_batch=n)
        assert e.value.code == "bad_argument"
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(NANODET))
    for v in [*model.graph.input, *model.graph.output]:
        v.type.tensor_type.shape.dim[0].dim_value = 1  # one fixed batch, as first exported
    fixed = tmp_path / "fixed.onnx"
    onnx.save(model, str(fixed))
    assert not OnnxCpuDetector(manifest, fixed).native.takes_batch
    with pytest.raises(DetectorError, match="fixed batch") as e:
        OnnxCpuDetector(manifest, fixed, max_batch=2)
    assert e.value.code == "model_mismatch"


@pytest.mark.parametrize(
    ("kwargs", "code", "words"),
    [
        ({"max_batch": 0}, "bad_argument", "not within 1..64"),
        ({"max_batch": 65}, "bad_argument", "not within 1..64"),
        ({"max_batch": 4, "engine": "onnxruntime"}, "engine_unavailable", "a batch runs on"),
    ],
)
def test_a_batch_the_gpu_tier_cannot_run_is_refused_before_any_gpu_work(
    kwargs: dict[str, object], code: str, words: str
) -> None:
    """Refused with its code on any host (these run before the device is touched)."""
    from openral.detectors.gpu import GpuZeroCopyDetector
    from openral.errors import DetectorError

    with pytest.raises(DetectorError, match=words) as e:
        GpuZeroCopyDetector(SkillRegistry.default().get("nanodet-coco"), **kwargs)  # type: ignore[arg-type]
    assert e.value.code == code

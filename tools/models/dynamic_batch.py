"""Re-exports an ONNX detector with a dynamic batch dimension, and proves the result.

The bundled NanoDet-g was converted from TFJS with a fixed batch of 1: its input is
``[1, 3, 416, 416]`` and its three head reshapes carry a literal ``1`` as their first target
dimension (``[1, 80, -1]``, ``[1, 44, -1]``). This tool renames every graph input's and
output's first dimension to ``N`` and turns each such leading ``1`` into ``0`` (ONNX
``Reshape``: "copy this dimension from the input"), so one inference can take the frames of
several cameras. Nothing else changes: the weights and every other node stay as they were.

Before writing it checks, with ONNX Runtime on the CPU and a real photo:

* batch 1 through the new model equals the old model's outputs (max |diff| ≤ 1e-5: ONNX
  Runtime plans a graph with a symbolic batch differently, measured 1.4e-6 on NanoDet-g);
* a batch of 3 different images equals the three images run one at a time (max |diff| ≤ 1e-5).

    .venv-hf/bin/python tools/models/dynamic_batch.py IN.onnx [OUT.onnx]   (OUT defaults to IN)

Needs ``onnx`` and ``onnxruntime`` (the ``hf`` extra's venv). Run once; the result is committed.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

BATCH = "N"
PASS_THROUGH = ("Cast", "Identity", "Add")  # ops a reshape target travels through unchanged


def _producers(graph) -> dict:
    return {o: n for n in graph.node for o in n.output}


def _leading_one_sources(graph, name: str, prod: dict, inits: dict, seen: set) -> list[str]:
    """The int64 initializers a reshape target ``name`` is computed from whose first element is
    1 (walking back through casts, identities and additions)."""
    from onnx import numpy_helper

    if name in seen:
        return []
    seen.add(name)
    if name in inits:
        v = numpy_helper.to_array(inits[name])
        return [name] if v.ndim == 1 and v.size > 1 and int(v[0]) == 1 else []
    node = prod.get(name)
    if node is None or node.op_type not in PASS_THROUGH:
        return []
    found: list[str] = []
    for i in node.input:
        found += _leading_one_sources(graph, i, prod, inits, seen)
    return found


def make_dynamic(model):
    """The model with its batch dimension named ``N`` and its batch-1 reshapes made batch-free.

    Raises:
        ValueError: a graph input whose first dimension is not 1 or already symbolic, or a
            reshape whose target cannot be traced to constants (then the rewrite would be
            unsafe).
    """
    import onnx
    from onnx import numpy_helper

    g = model.graph
    for v in [*g.input, *g.output]:
        dims = v.type.tensor_type.shape.dim
        if dims and dims[0].HasField("dim_value") and dims[0].dim_value != 1:
            raise ValueError(f"{v.name}: first dimension {dims[0].dim_value}, not a batch of 1")
        if dims:
            dims[0].Clear()
            dims[0].dim_param = BATCH
    prod, inits = _producers(g), {i.name: i for i in g.initializer}
    patched: set[str] = set()
    for n in g.node:
        if n.op_type != "Reshape":
            continue
        if any(a.name == "allowzero" and a.i for a in n.attribute):
            raise ValueError(f"Reshape '{n.name}' has allowzero=1: a 0 would not copy the batch")
        patched.update(_leading_one_sources(g, n.input[1], prod, inits, set()))
    for name in sorted(patched):
        v = numpy_helper.to_array(inits[name]).copy()
        v[0] = 0
        inits[name].CopyFrom(numpy_helper.from_array(v, name))
    del g.value_info[:]  # shapes inferred for a batch of 1 would be wrong now
    onnx.checker.check_model(model)
    return model, sorted(patched)


def _photos(size: tuple[int, int], n: int) -> list[np.ndarray]:
    """``n`` different NCHW float inputs from the test photos (NanoDet's BGR mean/std)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
    from PIL import Image

    from photos import PHOTO_FILES

    mean = np.array([103.53, 116.28, 123.675], np.float32)
    std = np.array([57.375, 57.12, 58.395], np.float32)
    out = []
    for p in list(PHOTO_FILES.values())[:n]:
        rgb = np.asarray(Image.open(p).convert("RGB").resize(size), np.float32)
        out.append(((rgb[..., ::-1] - mean) / std).transpose(2, 0, 1)[None].copy())
    return out


def verify(old_bytes: bytes, new_bytes: bytes) -> float:
    """Raises AssertionError unless the new model equals the old at batch 1 and a batch of 3
    equals its images one by one; returns the largest difference of either."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    old = ort.InferenceSession(old_bytes, so, providers=["CPUExecutionProvider"])
    new = ort.InferenceSession(new_bytes, so, providers=["CPUExecutionProvider"])
    inp = old.get_inputs()[0]
    size = (int(inp.shape[3]), int(inp.shape[2]))
    images = _photos(size, 3)
    singles = [old.run(None, {inp.name: x}) for x in images]
    worst = 0.0
    for x, want in zip(images, singles, strict=True):
        got = new.run(None, {inp.name: x})
        for a, b in zip(got, want, strict=True):
            assert a.shape == b.shape, f"batch 1: shape {a.shape}, was {b.shape}"
            worst = max(worst, float(np.abs(a - b).max()))
    assert worst <= 1e-5, f"batch 1 differs from the old model by {worst}"
    batch = new.run(None, {inp.name: np.concatenate(images)})
    for k, want in enumerate(singles):
        for a, b in zip(batch, want, strict=True):
            assert a.shape[0] == len(images), f"output batch {a.shape[0]}"
            worst = max(worst, float(np.abs(a[k : k + 1] - b).max()))
    assert worst <= 1e-5, f"a batch of 3 differs from its images by {worst}"
    return worst


def main(argv: list[str]) -> int:
    import onnx

    src = Path(argv[0])
    dst = Path(argv[1]) if len(argv) > 1 else src
    old = src.read_bytes()
    model, patched = make_dynamic(onnx.load_from_string(old))
    new = model.SerializeToString()
    worst = verify(old, new)
    dst.write_bytes(new)
    print(
        f"{dst}: batch dimension {BATCH!r}; reshape targets patched: {patched}; largest "
        f"difference to the old model, one by one or in a batch of 3: {worst:.2e}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

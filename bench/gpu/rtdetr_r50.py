"""An RT-DETR of R50 size with seeded random weights, in the deploy format, for the streams
benchmark (``bench.gpu.streams --model rtdetr-r50``).

No registry these machines reach ships RT-DETR weights, and the benchmark measures compute, not
accuracy: ``transformers``' ``RTDetrForObjectDetection`` with its default configuration (the
R50-vd backbone, bottleneck blocks of depths 3-4-6-3, a 256-wide hybrid encoder, 6 decoder
layers, 300 queries, 80 classes — RT-DETR-R50's shape and compute) and seeded random weights,
wrapped in RT-DETR's deploy postprocessor (the one the project's test fixture uses,
``tests/fixtures/make_rtdetr_fixture.py``) and exported with a dynamic batch:

    images [N, 3, 640, 640] float32, orig_target_sizes [N, 2] int64
      -> labels [N, 300] int64, boxes [N, 300, 4] float32, scores [N, 300] float32

    python -m bench.gpu.rtdetr_r50 OUT.onnx

Needs torch, transformers and onnx (the GPU machine has them; here the hf venv).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

SEED = 20261224


def build(out: Path) -> Path:
    """Writes the model to ``out`` (once: an existing file is kept) and returns it."""
    if out.exists():
        return out
    import torch
    from transformers import RTDetrConfig, RTDetrForObjectDetection

    root = Path(__file__).resolve().parents[2]
    sys.path.insert(0, str(root / "tests"))
    sys.path.insert(0, str(root / "tests" / "fixtures"))
    from make_rtdetr_fixture import deploy_wrapper  # type: ignore[import-not-found]

    torch.manual_seed(SEED)
    config = RTDetrConfig(num_labels=80, num_queries=300, num_denoising=0)
    model = deploy_wrapper(RTDetrForObjectDetection(config).eval())
    images = torch.rand(1, 3, 640, 640)
    sizes = torch.tensor([[1920, 1080]], dtype=torch.int64)
    t0 = time.monotonic()
    tmp = out.with_suffix(".part")
    with torch.no_grad():
        torch.onnx.export(
            model,
            (images, sizes),
            str(tmp),
            input_names=["images", "orig_target_sizes"],
            output_names=["labels", "boxes", "scores"],
            dynamic_axes={n: {0: "N"} for n in ("images", "orig_target_sizes", "labels",
                                                 "boxes", "scores")},
            opset_version=17,
            dynamo=False,
        )  # fmt: skip
    tmp.rename(out)
    params = sum(p.numel() for p in model.parameters()) / 1e6
    print(f"{out}: RT-DETR R50-vd, {params:.1f} M parameters, exported in "
          f"{time.monotonic() - t0:.0f} s")  # fmt: skip
    return out


if __name__ == "__main__":
    build(Path(sys.argv[1]))

"""Where RT-DETR-R50's device time goes on the torch engine (the streams benchmark's model:
``bench.gpu.rtdetr_r50``, seeded random weights), on a GPU machine:

    python tools/gpu/rtdetr_profile.py [BATCH]

Prints the time of a batch (fp16, the CUDA graph's replay) with channels-last and NCHW
convolutions, then the kernels of one eager run under torch's profiler, most device time
first. Leaves with ``os._exit`` once printed (torch 2.11's profiler can abort at interpreter
exit: pytorch/pytorch#195207)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from bench.gpu.rtdetr_r50 import build
from openral.detectors.torch_onnx import TorchOnnxGraph


def main() -> None:
    b = int(sys.argv[1]) if len(sys.argv) > 1 else 32
    path = build(Path(os.environ.get("OPENRAL_RTDETR_R50", "/tmp/rtdetr_r50.onnx")))
    shapes = {"images": (b, 3, 640, 640), "orig_target_sizes": (b, 2)}
    x = torch.rand(b, 3, 640, 640, device="cuda")
    sizes = torch.tensor([[1920, 1080]] * b, device="cuda")
    for cl in (True, False):
        g = TorchOnnxGraph(path, "cuda:0", input_shapes=shapes, fp16=True, channels_last=cl)
        for _ in range(3):
            g(x, sizes)
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        for _ in range(10):
            g(x, sizes)
        end.record()
        torch.cuda.synchronize()
        ms = start.elapsed_time(end) / 10
        print(f"batch {b}, channels_last={cl}, {g.capture}: {ms:.2f} ms = {b * 1e3 / ms:.0f} img/s")
        del g
        torch.cuda.empty_cache()
    g = TorchOnnxGraph(path, "cuda:0", input_shapes=shapes, fp16=True, channels_last=True,
                       capture="none")  # fmt: skip
    print(f"{len(g._plan)} steps a run")
    for _ in range(2):
        g(x, sizes)
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as p:
        g(x, sizes)
        torch.cuda.synchronize()
    table = p.key_averages().table(sort_by="self_cuda_time_total", row_limit=24)
    print(table, flush=True)
    os._exit(0)


if __name__ == "__main__":
    main()

"""Baseline for the GPU preprocessing kernel: torch eager doing the same job.

1920x1080 RGBA uint8 frame in device memory → 640x640 NCHW fp32, bilinear stretch (half-pixel
centres, as ``F.interpolate(align_corners=False)``), channel order RGB, scale 1/255, ImageNet
mean/std. Timed with CUDA events over many iterations; prints one JSON line.

Run on the GPU machine: ``python3 bench/gpu/torch_eager.py [--iters N]``.
"""

from __future__ import annotations

import argparse
import json

import torch
import torch.nn.functional as F


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--iters", type=int, default=1000)
    args = ap.parse_args()
    dev = torch.device("cuda")
    g = torch.Generator(device=dev).manual_seed(0)
    frame = torch.randint(0, 256, (1080, 1920, 4), dtype=torch.uint8, device=dev, generator=g)
    mean = torch.tensor([0.485, 0.456, 0.406], device=dev).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225], device=dev).view(1, 3, 1, 1)

    def step() -> torch.Tensor:
        x = frame[..., :3].permute(2, 0, 1).unsqueeze(0).float()
        x = F.interpolate(x, size=(640, 640), mode="bilinear", align_corners=False)
        return (x * (1 / 255) - mean) / std

    for _ in range(20):
        step()
    torch.cuda.synchronize()
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    for _ in range(args.iters):
        step()
    end.record()
    torch.cuda.synchronize()
    us = start.elapsed_time(end) * 1000 / args.iters
    print(
        json.dumps(
            {
                "torch_eager_us_per_frame": us,
                "iters": args.iters,
                "torch": torch.__version__,
                "device": torch.cuda.get_device_name(),
            }
        )
    )


if __name__ == "__main__":
    main()

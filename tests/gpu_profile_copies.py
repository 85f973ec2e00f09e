"""Profiles the GPU tier on a live 1080p CUDA bus with torch.profiler (CUPTI) and prints one
JSON line: the preprocessing kernels seen and every copy between host and device on the
detector's streams, for the default detector (the manifest's fp16) or, with ``--fp32``, fp32.

Run by tests/test_gpu.py in a second process: torch 2.11's profiler frees CUPTI activity
buffers CUPTI may still write (fixed upstream in pytorch/pytorch#195207 and #195471), which
aborted a whole GPU suite at interpreter exit (`double free or corruption`, the stack in
libcupti under `cuDevicePrimaryCtxRelease`, H100, 2026-12-25). Nothing else in the GPU tier
loads CUPTI. This process therefore leaves with ``os._exit`` once its line is printed, past
torch's CUPTI teardown.

    python tests/gpu_profile_copies.py --frames 30 [--fp32]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path


def profile_copies(frames: int, fp16: bool | None) -> dict[str, object]:
    import torch
    from torch.profiler import ProfilerActivity, profile

    from openral.bus import BranchSpec, CameraBus, Source
    from openral.detectors import GpuZeroCopyDetector
    from openral.skills import SkillRegistry

    det = GpuZeroCopyDetector(SkillRegistry.default().get("nanodet-coco"), fp16=fp16)
    with CameraBus(
        Source.test_pattern(width=1920, height=1080, fps=60),
        memory="cuda",
        observability_fps=None,
    ) as bus:
        branch = bus.attach(
            BranchSpec(name="gpu", format=bus.device_format, memory="cuda", queue_depth=2)
        )
        for _ in range(5):  # warm up (kernel load, cudnn autotune)
            f = branch.pull_cuda(timeout=5)
            assert f is not None
            det.detect(f)
        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            for _ in range(frames):
                f = branch.pull_cuda(timeout=5)
                assert f is not None
                det.detect(f)
            torch.cuda.synchronize()
        bus.detach(branch)
    with tempfile.TemporaryDirectory() as tmp:
        trace = Path(tmp) / "trace.json"
        prof.export_chrome_trace(str(trace))
        events = json.loads(trace.read_text())
    det.close()
    events = events["traceEvents"] if isinstance(events, dict) else events
    kernels = [e for e in events if e.get("cat") == "kernel"]
    # the detector's streams: where its kernels ran (ours and torch's); GStreamer's own upload
    # and download copies run on its streams
    streams = {(e.get("args") or {}).get("stream") for e in kernels}
    copies = [
        {
            "name": e.get("name", ""),
            "bytes": int((e.get("args") or {}).get("bytes", 0)),
            "stream": (e.get("args") or {}).get("stream"),
        }
        for e in events
        if e.get("cat") == "gpu_memcpy"
    ]
    return {
        "engine": det.engine_name,
        "frames": frames,
        "ours": sum("openral_preprocess" in e["name"] for e in kernels),
        "kernel_names": sorted({e.get("name", "") for e in kernels})[:20],
        "streams": sorted(map(str, streams)),
        "copies": [c for c in copies if c["stream"] in streams],
        "all_copies": len(copies),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--fp32", action="store_true", help="the detector in fp32 (default: fp16)")
    args = ap.parse_args()
    fp16 = False if args.fp32 else None
    print(json.dumps(profile_copies(args.frames, fp16)), flush=True)
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    main()

"""Benchmark: the zero-copy GPU tier end to end, against the copy path, in the same run.

A 1920x1080 60 fps CUDA bus (``videotestsrc`` → ``cudaupload`` before the tee). Each path
detects with the bundled NanoDet on the same engine (torch on the GPU, the ONNX graph as torch
operators) and the same device-side decoding; only how the frame reaches the model differs:

* **zero-copy**: a ``memory="cuda"`` branch shares the bus's device frame; the NVRTC kernel
  reads it in place and writes the model tensor (DLPack to torch);
* **copy path**: a system-memory branch (``cudadownload`` in the branch) → the CPU tier's Rust
  preprocessing → ``torch.from_numpy(...).cuda()`` upload.

Per frame: capture (the bus's stamp on the source buffer) → ``ObjectsMetadata`` latency, p50 /
p99, and the policy leg's gaps over the run. Prints a table and writes
``bench/out/gpu_end_to_end.json`` (``OPENRAL_BENCH_OUT`` to move it).

Run on the GPU machine: ``python3 -m bench.gpu.end_to_end [--frames N] [--copy-frames N]``.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from bench.common import summary, table, write_json
from openral import _native
from openral.bus import BranchSpec, CameraBus, Source
from openral.detectors import GpuZeroCopyDetector
from openral.detectors.base import metadata_from_boxes
from openral.skills import SkillRegistry


def _run(bus: CameraBus, det: GpuZeroCopyDetector, frames: int, zero_copy: bool) -> dict[str, Any]:
    import torch

    block = det.manifest.preprocessing
    assert block is not None
    pre = block.native(det.input_size)  # made once, as the CPU tier does
    spec = (
        BranchSpec(name="zc", format="RGBA", memory="cuda", queue_depth=1)
        if zero_copy
        else BranchSpec(name="copy", format="RGB", queue_depth=1)
    )
    branch = bus.attach(spec)
    lat_ms: list[float] = []
    work_ms: list[float] = []
    bus.policy.reset_stats()
    seqs: list[int] = []
    n_dets = 0
    try:
        warm = 30
        while len(lat_ms) < frames:
            t0 = time.perf_counter()
            if zero_copy:
                f = branch.pull_cuda(timeout=5)
                if f is None:
                    raise RuntimeError("zero-copy branch delivered nothing for 5 s")
                t0 = time.perf_counter()
                meta = det.detect_cuda(f)
                cap, seq = f.capture_ns, f.seq
                del f
            else:
                hf = branch.pull(timeout=5)
                if hf is None:
                    raise RuntimeError("copy branch delivered nothing for 5 s")
                t0 = time.perf_counter()
                x = _native.preprocess(hf.array, pre, "RGB")
                xt = torch.from_numpy(x).to(f"cuda:{det.device}", non_blocking=False)
                outs = det._graph(xt)
                boxes = det._decode(outs, hf.width, hf.height)
                meta = metadata_from_boxes(
                    boxes,
                    det.labels,
                    stamp_ns=hf.capture_ns,
                    sensor_id=hf.sensor_id,
                    model_id=det.model_id,
                )
                cap, seq = hf.capture_ns, hf.seq
                del hf
            done = time.time_ns()
            if warm > 0:
                warm -= 1
                continue
            n_dets += len(meta.detections)
            lat_ms.append((done - cap) / 1e6)
            work_ms.append((time.perf_counter() - t0) * 1e3)
            seqs.append(seq)
    finally:
        bus.detach(branch)
    pol = bus.policy.stats()
    skipped = int(np.sum(np.diff(seqs) - 1)) if len(seqs) > 1 else 0
    return {
        "latency_ms": summary(lat_ms),
        "work_ms": summary(work_ms),
        "frames": len(lat_ms),
        "source_frames_skipped_by_detector": skipped,
        "detections_per_frame": n_dets / max(1, len(lat_ms)),
        "policy": {"received": pol.received, "gaps": pol.gaps},
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--copy-frames", type=int, default=1200)
    args = ap.parse_args()
    import torch

    det = GpuZeroCopyDetector(SkillRegistry.default().get("nanodet-coco"))
    with CameraBus(
        Source.test_pattern(width=1920, height=1080, fps=60, pattern="ball"),
        memory="cuda",
        observability_fps=None,
    ) as bus:
        zc = _run(bus, det, args.frames, zero_copy=True)
        cp = _run(bus, det, args.copy_frames, zero_copy=False)
    rows = [
        [
            name,
            r["frames"],
            r["latency_ms"]["p50"],
            r["latency_ms"]["p99"],
            r["work_ms"]["p50"],
            r["policy"]["gaps"],
        ]
        for name, r in (("zero-copy (CUDA branch)", zc), ("copy path (download+CPU+upload)", cp))
    ]
    ratio = cp["latency_ms"]["p50"] / zc["latency_ms"]["p50"]
    table(
        f"GPU tier end to end, 1080p60 CUDA bus, NanoDet 416 on torch "
        f"({torch.cuda.get_device_name()})",
        ["path", "frames", "capture→meta p50 ms", "p99 ms", "detect p50 ms", "policy gaps"],
        rows,
    )
    print(f"copy path / zero-copy (p50 latency): {ratio:.2f}x")
    path = write_json(
        "gpu_end_to_end",
        {
            "device": torch.cuda.get_device_name(),
            "engine": det.engine_name,
            "kernel": det.pre.build,
            "zero_copy": zc,
            "copy_path": cp,
            "copy_over_zero_copy_p50": ratio,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()

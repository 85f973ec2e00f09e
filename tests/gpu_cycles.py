"""Builds, runs and releases the GPU tier again and again in one process, as a robot does when its
planner activates and cancels a skill all day; prints one JSON line per cycle.

Run by tests/test_gpu_live.py in a second process, so that an abort in a native library (the
way ONNX Runtime's CUDA provider used to end a release) fails the test instead of killing pytest.

    python tests/gpu_cycles.py detector --engine torch --cycles 20 --frames 1000
    python tests/gpu_cycles.py skills --cycles 50 --results 5

``detector``: each cycle builds ``GpuZeroCopyDetector`` on a running 1920x1080 CUDA bus (a photo
played as a live camera), detects
``--frames`` frames of a CUDA branch, closes the detector and reports device memory in use
(``cudaMemGetInfo``, after torch's cache is emptied) and the process's resident memory.
``skills``: each cycle activates the bundled NanoDet through a ``SkillRunner`` with
``idle_release_s=0`` (so every cancel releases the detector), waits for ``--results``
detections and cancels.
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import threading
import time
from typing import Any


def rss_mib() -> float:
    """The process's resident memory, MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def _used_mib() -> float:
    import torch

    gc.collect()
    torch.cuda.synchronize()
    torch.cuda.empty_cache()
    free, total = torch.cuda.mem_get_info()
    return (total - free) / 2**20


def _emit(**row: Any) -> None:
    print(json.dumps(row), flush=True)


def default_photo() -> Any:
    """A bundled photo with people in it (the embedded default source's)."""
    from openral.bus import default_photos_dir

    return sorted(default_photos_dir().iterdir())[0]


def detector_cycles(engine: str, cycles: int, frames: int, fps: int) -> None:
    from openral.bus import BranchSpec, CameraBus, Source
    from openral.detectors.gpu import GpuZeroCopyDetector
    from openral.skills import SkillRegistry

    manifest = SkillRegistry.default().get("nanodet-coco")
    # A real photo scaled to 1080p once and played as a live camera: per frame only the
    # conversion and the upload (GStreamer's test pattern paints each 1080p frame, slower).
    source = Source.images([default_photo()], fps=fps, width=1920, height=1080)
    with CameraBus(source, memory="cuda", observability_fps=None) as bus:
        _emit(cycle=-1, used_mib=_used_mib(), rss_mib=rss_mib())
        for c in range(cycles):
            t0 = time.monotonic()
            det = GpuZeroCopyDetector(manifest, engine=engine)  # type: ignore[arg-type]
            branch = bus.attach(
                BranchSpec(name="gpu", format=bus.device_format, memory="cuda", queue_depth=1)
            )
            n = boxes = 0
            while n < frames:
                f = branch.pull_cuda(timeout=5)
                if f is None:
                    raise RuntimeError(f"cycle {c}: no CUDA frame for 5 s after {n} frames")
                boxes += len(det.detect(f).detections)
                del f
                n += 1
            bus.detach(branch)
            in_use = _used_mib()
            det.close()
            del det
            _emit(
                cycle=c,
                frames=n,
                boxes=boxes,
                engine=engine,
                used_running_mib=in_use,
                used_mib=_used_mib(),
                rss_mib=rss_mib(),
                gaps=bus.policy.stats().gaps,
                seconds=round(time.monotonic() - t0, 2),
            )


def skill_cycles(cycles: int, results: int) -> None:
    from openral.bus import CameraBus, Source
    from openral.detectors import CallbackSink
    from openral.skills import SkillRegistry, SkillRunner

    got: list[Any] = []
    more = threading.Event()

    def sink(meta: Any) -> None:
        got.append(meta)
        if len(got) >= results:
            more.set()

    source = Source.test_pattern(width=1920, height=1080, fps=60, pattern="ball")
    with (
        CameraBus(source, memory="cuda", observability_fps=None) as bus,
        SkillRunner(bus, SkillRegistry.default(), [CallbackSink(sink)], idle_release_s=0) as runner,
    ):
        _emit(cycle=-1, used_mib=_used_mib(), rss_mib=rss_mib())
        for c in range(cycles):
            got.clear()
            more.clear()
            runner.activate("nanodet-coco", goal={"max_fps": 30})
            if not more.wait(30):
                raise RuntimeError(f"cycle {c}: {len(got)} results in 30 s: {runner.status()}")
            running = runner.status()
            stopped = runner.deactivate("cancelled")
            _emit(
                cycle=c,
                results=len(got),
                state=str(running.state),
                tier=running.loaded[0].tier if running.loaded else None,
                loaded_while_running=len(running.loaded),
                loaded_after_cancel=len(stopped.loaded),
                used_mib=_used_mib(),
                rss_mib=rss_mib(),
                gaps=bus.policy.stats().gaps,
            )


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="what", required=True)
    d = sub.add_parser("detector")
    d.add_argument("--engine", default="torch")
    d.add_argument("--cycles", type=int, default=20)
    d.add_argument("--frames", type=int, default=1000)
    d.add_argument("--fps", type=int, default=240)
    s = sub.add_parser("skills")
    s.add_argument("--cycles", type=int, default=50)
    s.add_argument("--results", type=int, default=5)
    args = ap.parse_args()
    import torch  # before onnxruntime: its CUDA provider finds cuDNN and cuBLAS through it

    torch.cuda.init()
    if args.what == "detector":
        detector_cycles(args.engine, args.cycles, args.frames, args.fps)
    else:
        skill_cycles(args.cycles, args.results)
    print("done", flush=True)
    sys.stdout.flush()


if __name__ == "__main__":
    main()

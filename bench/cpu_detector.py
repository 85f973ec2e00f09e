"""Benchmark: the CPU detector tier, frame → ObjectsMetadata.

Same model (the bundled NanoDet-g 416), same frames (real photos at 1280x720), same machine, one
run: ours (Rust preprocessing + ONNX Runtime through ``ort`` + Rust decoding, called from Python)
against the way most projects do it (onnxruntime's Python API + OpenCV/numpy preprocessing +
numpy decoding). Also: our overhead beyond the bare ``session.run``, and what the detector branch
costs the policy leg of a live bus (gaps, inter-arrival p99 with ÷ without the detector).

Targets (issue 4): our overhead beyond ``session.run`` ≤ 10 %, throughput ≥ 1.3x the Python
baseline (p50), policy inter-arrival p99 with ÷ without the detector ≤ 1.05. The baseline needs
opencv-python-headless (``make bench`` installs it); without it the tables say so and the exit
status is non-zero (``--no-baseline`` accepts it).

Run: ``make bench`` (or ``python -m bench.cpu_detector [--frames N] [--no-baseline]``).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from bench.common import Report, arg_parser, cpu_nanodet, ratio, shown, summary
from openral.bus import CameraBus, Frame, Source
from openral.detectors import DetectorRunner, OnnxCpuDetector

try:
    import cv2
except ImportError:  # pragma: no cover - bench extra
    cv2 = None

MEAN = np.array([103.53, 116.28, 123.675], np.float32)
STD = np.array([57.375, 57.12, 58.395], np.float32)


def frames_720p() -> list[np.ndarray]:
    """Real photos resized to 1280x720 RGB (the benchmark's camera frames)."""
    from PIL import Image

    from openral.bus import default_photos_dir

    out = []
    for p in sorted(default_photos_dir().glob("*.jpg")):
        im = Image.open(p).convert("RGB").resize((1280, 720), Image.Resampling.BILINEAR)
        out.append(np.asarray(im))
    return out


class PythonBaseline:
    """NanoDet the usual way: cv2.resize, numpy normalise, session.run, numpy decode + NMS."""

    def __init__(self, model: str, threshold: float = 0.35, nms_iou: float = 0.5):
        import onnxruntime as ort

        self.sess = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
        self.inp = self.sess.get_inputs()[0].name
        self.thr, self.iou = threshold, nms_iou
        self.strides = (8, 16, 32)
        self.centers = {}
        for s in self.strides:
            n = 416 // s
            ys, xs = np.mgrid[0:n, 0:n]
            self.centers[s] = np.stack([(xs.ravel() + 0.5) * s, (ys.ravel() + 0.5) * s], 1)

    def preprocess(self, rgb: np.ndarray) -> np.ndarray:
        assert cv2 is not None
        bgr = cv2.cvtColor(
            cv2.resize(rgb, (416, 416), interpolation=cv2.INTER_LINEAR), cv2.COLOR_RGB2BGR
        )
        x = (bgr.astype(np.float32) - MEAN) / STD
        return np.ascontiguousarray(x.transpose(2, 0, 1)[None])

    def run(self, x: np.ndarray) -> list[np.ndarray]:
        return self.sess.run(None, {self.inp: x})

    def decode(self, outs: list[np.ndarray], w: int, h: int) -> list[tuple[Any, ...]]:
        by_n = {o.shape[1]: [] for o in outs}
        for o in outs:
            by_n[o.shape[1]].append(o[0])
        boxes, scores, classes = [], [], []
        for s in self.strides:
            n = (416 // s) ** 2
            a, b = by_n[n]
            sc, reg = (a, b) if a.shape[1] == 80 else (b, a)
            cls = sc.argmax(1)
            best = sc[np.arange(n), cls]
            keep = best > self.thr
            if not keep.any():
                continue
            r = reg[keep].reshape(-1, 4, 11)
            e = np.exp(r - r.max(2, keepdims=True))
            d = (e / e.sum(2, keepdims=True) * np.arange(11)).sum(2) * s
            c = self.centers[s][keep]
            xyxy = np.stack(
                [c[:, 0] - d[:, 0], c[:, 1] - d[:, 1], c[:, 0] + d[:, 2], c[:, 1] + d[:, 3]], 1
            ) * np.array([w / 416, h / 416] * 2)
            boxes.append(xyxy)
            scores.append(best[keep])
            classes.append(cls[keep])
        if not boxes:
            return []
        bx, sc, cl = np.concatenate(boxes), np.concatenate(scores), np.concatenate(classes)
        idx = cv2.dnn.NMSBoxesBatched(
            [[x1, y1, x2 - x1, y2 - y1] for x1, y1, x2, y2 in bx.tolist()],
            sc.tolist(),
            cl.tolist(),
            self.thr,
            self.iou,
        )
        return [(int(cl[i]), float(sc[i]), *bx[i].tolist()) for i in np.array(idx).ravel()]

    def detect(self, rgb: np.ndarray) -> list[tuple[Any, ...]]:
        return self.decode(self.run(self.preprocess(rgb)), rgb.shape[1], rgb.shape[0])


def time_it(fn: Any, frames: list[np.ndarray], n: int) -> list[float]:
    out = []
    for i in range(n):
        f = frames[i % len(frames)]
        t0 = time.perf_counter()
        fn(f)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def policy_cost(det: OnnxCpuDetector, seconds: float) -> dict[str, Any]:
    """Policy-leg inter-arrival p99 on a live 1280x720@30 bus with the detector ÷ without."""
    with CameraBus(Source.test_pattern(1280, 720, 30, pattern="ball")) as bus:
        time.sleep(1.0)
        bus.policy.reset_stats()
        time.sleep(seconds)
        quiet = bus.policy.stats()
        with DetectorRunner(bus, det) as runner:
            time.sleep(0.5)
            bus.policy.reset_stats()
            time.sleep(seconds)
            busy = bus.policy.stats()
            rs = runner.stats()
    return {
        "quiet_p99_ms": quiet.p99_interarrival_ms,
        "with_detector_p99_ms": busy.p99_interarrival_ms,
        "ratio": ratio(busy.p99_interarrival_ms, quiet.p99_interarrival_ms),
        "gaps": busy.gaps,
        "runner_frames": rs.frames_processed,
        "runner_infer_ms_p50": rs.inference_ms_p50,
    }


def main() -> int:
    ap = arg_parser(__doc__)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--window", type=float, default=5.0)
    args = ap.parse_args()
    rep = Report.of("cpu_detector", args)
    det = cpu_nanodet()
    frames = frames_720p()
    res: dict[str, Any] = {
        "model": "nanodet-g-416-coco.onnx",
        "frames": args.frames,
        "frame_size": "1280x720 RGB",
    }
    # Warm up both.
    time_it(lambda f: det.native.detect(f, "RGB"), frames, 10)
    walls: list[float] = []
    overheads: list[float] = []
    infer: list[float] = []

    def ours(f: np.ndarray) -> None:
        det.detect(Frame(f))

    def ours_native(f: np.ndarray) -> None:
        t0 = time.perf_counter()
        _, t = det.native.detect(f, "RGB")
        wall = (time.perf_counter() - t0) * 1e3
        walls.append(wall)
        infer.append(t["infer_us"] / 1e3)
        overheads.append(wall - t["infer_us"] / 1e3)

    res["ours_ms"] = summary(time_it(ours, frames, args.frames))
    time_it(ours_native, frames, args.frames)
    res["ours_native_ms"] = summary(walls)
    res["ours_infer_ms"] = summary(infer)
    res["ours_overhead_ms"] = summary(overheads)
    # Everything around session.run in the same calls: preprocess, decode, binding.
    res["overhead_vs_bare_run_pct"] = (
        res["ours_overhead_ms"]["p50"] / res["ours_infer_ms"]["p50"] * 100
    )
    cv2_missing = None if cv2 else "opencv-python-headless not installed (make bench installs it)"
    if rep.baseline("onnxruntime Python API + OpenCV + numpy", cv2_missing):
        base = PythonBaseline(str(det.weights))
        time_it(base.detect, frames, 10)
        res["baseline_ms"] = summary(time_it(base.detect, frames, args.frames))
        xs = [base.preprocess(f) for f in frames]
        res["bare_run_ms"] = summary(time_it(lambda x: base.run(x), xs, args.frames))  # type: ignore[arg-type]
        res["throughput_ratio"] = ratio(res["baseline_ms"]["p50"], res["ours_ms"]["p50"])
    res["policy_leg"] = policy_cost(det, args.window)
    # The same with ONNX Runtime on cores - 1 threads: one core left to the camera bus.
    threads = max(1, (os.cpu_count() or 2) - 1)
    spare = OnnxCpuDetector(det.manifest, intra_threads=threads)
    res["policy_leg_spare_core"] = {"intra_threads": threads, **policy_cost(spare, args.window)}
    rows = [
        [
            "ours frame → ObjectsMetadata p50/p99 ms",
            f"{res['ours_ms']['p50']:.2f} / {res['ours_ms']['p99']:.2f}",
        ],
        ["ours session.run inside p50 ms", f"{res['ours_infer_ms']['p50']:.2f}"],
        ["ours overhead beyond session.run (p50)", f"{res['overhead_vs_bare_run_pct']:.1f} %"],
    ]
    if "baseline_ms" in res:
        rows += [
            [
                "Python baseline p50/p99 ms",
                f"{res['baseline_ms']['p50']:.2f} / {res['baseline_ms']['p99']:.2f}",
            ],
            ["bare session.run (Python API) p50 ms", f"{res['bare_run_ms']['p50']:.2f}"],
            ["throughput ours ÷ baseline (p50)", f"{shown(res['throughput_ratio'], '.2f')}x"],
        ]
    pl, ps = res["policy_leg"], res["policy_leg_spare_core"]
    rows += [
        ["policy leg gaps with detector", pl["gaps"]],
        [
            "policy inter-arrival p99 with ÷ without",
            f"{shown(pl['ratio'])} "
            f"({pl['with_detector_p99_ms']:.2f} / {pl['quiet_p99_ms']:.2f} ms)",
        ],
        [
            f"… with the detector on {ps['intra_threads']} thread(s) (gaps {ps['gaps']})",
            f"{shown(ps['ratio'])} ({ps['runner_infer_ms_p50']:.1f} ms per inference)",
        ],
    ]
    rep.table("CPU detector — NanoDet-g 416 on 1280x720 photos", ["metric", "value"], rows)
    rep.target(
        "our overhead beyond session.run (p50)", res["overhead_vs_bare_run_pct"], 10, "<=", " %"
    )
    rep.target("throughput ours ÷ baseline (p50)", res.get("throughput_ratio"), 1.3, ">=", "x")
    rep.target("policy inter-arrival p99 with ÷ without the detector", pl["ratio"], 1.05, "<=")
    return rep.finish(res)


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: the detector's one consumer loop against a Rust runner that never takes the GIL.

Same model (the bundled NanoDet-g 416), same live bus (a 1280x720@30 test pattern), same machine,
one run, the two alternating: the one loop (``DetectorRunner``: ``openral.bus.Consumer`` pulls the
branch and calls ``detector.detect(frame)``, the model running in Rust with the GIL released)
against the Rust runner it replaced (``_native.NativeRunner``: pull, preprocess, model and decode
on a Rust thread; Python only turns its boxes into ``ObjectsMetadata``). Measured per mode: frame
capture → ``ObjectsMetadata`` in a sink (p50/p99), results per second, and the policy leg's
inter-arrival p99 and gaps with the detector running (÷ the same bus without it).

The Rust runner exists only in extensions built before issue 24; with a newer one the tables say
so (the decision's numbers are in bench/RESULTS.md, "Issue 24").

Target: the one loop's frame → ObjectsMetadata p50 within 5 % of the Rust runner's, and its
policy inter-arrival p99 no worse than 1.05x the Rust runner's.

Run: ``python -m bench.detector_loop [--window S] [--rounds N] [--fps F]``.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from bench.common import Report, arg_parser, cpu_nanodet, ratio, shown, summary
from openral import _native
from openral.bus import BranchSpec, CameraBus, Source
from openral.detectors import DetectorRunner, OnnxCpuDetector
from openral.detectors.base import metadata_from_boxes
from openral.schemas import ObjectsMetadata


class _Latency:
    """A sink: capture → ObjectsMetadata handed over, ms."""

    def __init__(self) -> None:
        self.ms: list[float] = []

    def __call__(self, meta: ObjectsMetadata) -> None:
        self.ms.append((time.time_ns() - meta.stamp_ns) / 1e6)


def _native_runner(bus: CameraBus, det: OnnxCpuDetector, fps: float, sink: _Latency) -> Any:
    """The Rust runner as DetectorRunner drove it before issue 24; returns a stop function."""
    branch = bus.attach(BranchSpec(name="det-native", format="RGB", max_fps=fps, queue_depth=1))
    runner = _native.NativeRunner(branch._native, det.native, False)  # type: ignore[attr-defined]
    stop = threading.Event()

    def dispatch() -> None:
        while not stop.is_set():
            r = runner.next(0.2)
            if r is None:
                continue
            sink(
                metadata_from_boxes(
                    r.detections,
                    det.labels,
                    stamp_ns=r.capture_ns,
                    sensor_id=r.sensor_id,
                    model_id=det.model_id,
                )
            )

    t = threading.Thread(target=dispatch, daemon=True)
    t.start()

    def end() -> None:
        stop.set()
        runner.stop()
        t.join()
        bus.detach(branch)

    return end


def _one_loop(bus: CameraBus, det: OnnxCpuDetector, fps: float, sink: _Latency) -> Any:
    return DetectorRunner(bus, det, [sink], max_fps=fps).start().stop


def measure(mode: str, det: OnnxCpuDetector, fps: float, window: float) -> dict[str, Any]:
    """One mode on a fresh live bus: quiet policy window, then the detector's window."""
    with CameraBus(Source.test_pattern(1280, 720, 30, pattern="ball")) as bus:
        time.sleep(1.0)
        bus.policy.reset_stats()
        time.sleep(window)
        quiet = bus.policy.stats()
        sink = _Latency()
        stop = (_native_runner if mode == "native" else _one_loop)(bus, det, fps, sink)
        time.sleep(0.5)
        sink.ms.clear()
        bus.policy.reset_stats()
        time.sleep(window)
        busy = bus.policy.stats()
        n = len(sink.ms)
        stop()
    return {
        "latency_ms": summary(sink.ms),
        "results_per_s": n / window,
        "policy_quiet_p99_ms": quiet.p99_interarrival_ms,
        "policy_p99_ms": busy.p99_interarrival_ms,
        "policy_ratio": ratio(busy.p99_interarrival_ms, quiet.p99_interarrival_ms),
        "policy_gaps": busy.gaps,
    }


def main() -> int:
    ap = arg_parser(__doc__)
    ap.add_argument("--window", type=float, default=6.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--fps", type=float, default=30.0)
    args = ap.parse_args()
    rep = Report.of("detector_loop", args)
    det = cpu_nanodet()
    missing = None
    if not hasattr(_native, "NativeRunner"):
        missing = "this extension has no Rust runner (removed in issue 24)"
    have_native = rep.baseline("the Rust runner (_native.NativeRunner)", missing)
    modes = ["native", "loop"] if have_native else ["loop"]
    res: dict[str, Any] = {"fps": args.fps, "window_s": args.window, "rounds": []}
    for _ in range(args.rounds):
        res["rounds"].append({m: measure(m, det, args.fps, args.window) for m in modes})
    rows = []
    for i, r in enumerate(res["rounds"], 1):
        for m in modes:
            x = r[m]
            rows.append(
                [
                    f"r{i} {'Rust runner' if m == 'native' else 'one loop'}",
                    f"{x['latency_ms']['p50']:.2f} / {x['latency_ms']['p99']:.2f}",
                    f"{x['results_per_s']:.1f}",
                    f"{x['policy_p99_ms']:.2f} ({shown(x['policy_ratio'])}x quiet)",
                    x["policy_gaps"],
                ]
            )
    rep.table(
        f"Detector loop — NanoDet-g 416, live 1280x720@30, branch at {args.fps:g} fps",
        ["mode", "capture → ObjectsMetadata p50/p99 ms", "results/s", "policy p99 ms", "gaps"],
        rows,
    )
    if have_native:

        def mean(m: str, f: Any) -> float:
            return sum(f(r[m]) for r in res["rounds"]) / len(res["rounds"])

        lat = ratio(
            mean("loop", lambda x: x["latency_ms"]["p50"]),
            mean("native", lambda x: x["latency_ms"]["p50"]),
        )
        pol = ratio(
            mean("loop", lambda x: x["policy_p99_ms"]), mean("native", lambda x: x["policy_p99_ms"])
        )
        res["latency_ratio"], res["policy_ratio"] = lat, pol
        rep.target("frame → ObjectsMetadata p50, one loop ÷ Rust runner", lat, 1.05, "<=")
        rep.target("policy inter-arrival p99, one loop ÷ Rust runner", pol, 1.05, "<=")
    return rep.finish(res)


if __name__ == "__main__":
    raise SystemExit(main())

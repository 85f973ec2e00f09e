"""Benchmark: many cameras on one small computer (issue 25, item 5, the CPU part).

N live 1280x720@30 test-pattern cameras, each on its own bus (one :class:`~openral.robot.Robot`),
with the bundled NanoDet skill activated on every camera through the skill router at its
manifest rate (the engine's 5 Hz). In the same run, on the same buses:

- baseline: the same cameras without detectors;
- detectors with the background threads at normal priority (``background_nice(0)``: branch,
  ONNX Runtime and consumer threads compete evenly with the source, tee and policy threads);
- detectors with openral's default priorities (branch threads, found through GStreamer's
  stream-status messages, ONNX Runtime's intra-op threads and the consumer threads run at a
  higher niceness than the camera's own threads), the cameras sharing one engine (the
  router's default: one ONNX Runtime session and its one thread pool for every camera);
- the same with ``background_idle(True)``: the native background work (branch workers, ONNX
  Runtime's pool, the CPU tier's inference) on Linux's ``SCHED_IDLE`` (off by default);
- the same with one engine per camera (``share_engines=False``: a session and a thread pool
  each), from two cameras on.

Every activation builds its engines (the routers' ``idle_release_s=0``), so their threads take
the priorities of the phase they serve.

The phases run ``--rounds`` times on the same buses (a shared machine's load drifts):
each round's ratios are against its own baseline; the verdict takes the median round.

Per stream: policy-leg inter-arrival p50/p99, sequence gaps, results (``ObjectsMetadata``) per
second, detections per second (the SMPTE test pattern holds no COCO object, so 0 is expected:
the detector's cost is the point, not its findings), capture → ``ObjectsMetadata`` p99. Targets
per N: every stream 0 policy gaps in every round, and the worst stream's policy inter-arrival
p99 with detectors ÷ without ≤ 1.1 (median round).

Run: ``make bench`` (or ``python -m bench.many_cameras [--cameras 1,2,4] [--seconds S]
[--rounds R]``).
"""

from __future__ import annotations

import statistics
import threading
import time
from collections import defaultdict
from typing import Any

from bench.common import Report, arg_parser, ratio, shown, summary
from openral import _native
from openral.robot import Robot
from openral.schemas import ObjectsMetadata
from openral.schemas.robot import RobotConfig
from openral.skills import SkillRegistry, SkillRouter

SKILL = "nanodet-coco"
SOURCE = "test:1280x720@30"
TARGET_RATIO = 1.1


class Results:
    """Every camera's results: count, detections, and capture → result latency."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        with self._lock:
            self.metas: dict[str, int] = defaultdict(int)
            self.dets: dict[str, int] = defaultdict(int)
            self.latency_ms: dict[str, list[float]] = defaultdict(list)

    def __call__(self, meta: ObjectsMetadata) -> None:
        now = time.time_ns()
        with self._lock:
            self.metas[meta.sensor_id] += 1
            self.dets[meta.sensor_id] += len(meta.detections)
            self.latency_ms[meta.sensor_id].append((now - meta.stamp_ns) / 1e6)


def _window(robot: Robot, seconds: float) -> dict[str, dict[str, Any]]:
    for cam in robot.cameras:
        robot.bus(cam).policy.reset_stats()
    time.sleep(seconds)
    out = {}
    for cam in robot.cameras:
        s = robot.bus(cam).policy.stats()
        out[cam] = {"p50_ms": s.p50_interarrival_ms, "p99_ms": s.p99_interarrival_ms,
                    "gaps": s.gaps, "fps": s.fps}  # fmt: skip
    return out


def _with_detectors(
    robot: Robot, router: SkillRouter, results: Results, seconds: float
) -> dict[str, dict[str, Any]]:
    """Activates the skill on every camera, measures one window, cancels it."""
    for cam in robot.cameras:
        router.activate(SKILL, camera=cam)
    time.sleep(2.0)  # the sessions load and the first results come
    results.reset()
    t0 = time.monotonic()
    legs = _window(robot, seconds)
    took = time.monotonic() - t0
    with results._lock:
        metas, dets = dict(results.metas), dict(results.dets)
        lat = {c: list(v) for c, v in results.latency_ms.items()}
    router.cancel()
    for cam, leg in legs.items():
        leg["results_per_s"] = metas.get(cam, 0) / took
        leg["detections_per_s"] = dets.get(cam, 0) / took
        leg["capture_to_result_ms"] = summary(lat.get(cam, []))
    time.sleep(1.0)  # the branches go
    return legs


#: The phases with detectors: key → label.
PHASES = {
    "detectors_even": "detectors, even priority",
    "detectors": "detectors, openral priorities",
    "detectors_idle": "detectors, openral priorities with SCHED_IDLE",
    "detectors_own": "detectors, an engine per camera",
}


def _phases(
    robot: Robot, routers: dict[str, SkillRouter], results: Results, seconds: float
) -> dict[str, Any]:
    """One round: baseline, detectors at even priority, detectors at openral's priorities
    (sharing one engine), and, given an ``own`` router, with an engine per camera."""
    default_nice, default_idle = _native.background_nice(), _native.background_idle()
    router = routers["shared"]
    out: dict[str, Any] = {"without": _window(robot, seconds)}
    try:
        _native.background_nice(0)
        out["detectors_even"] = _with_detectors(robot, router, results, seconds)
    finally:
        _native.background_nice(default_nice)
    try:
        _native.background_idle(False)
        out["detectors"] = _with_detectors(robot, router, results, seconds)
        _native.background_idle(True)
        out["detectors_idle"] = _with_detectors(robot, router, results, seconds)
    finally:
        _native.background_idle(default_idle)
    if "own" in routers:
        out["detectors_own"] = _with_detectors(robot, routers["own"], results, seconds)
    base = out["without"]
    for key in (k for k in PHASES if k in out):
        legs = out[key]
        # The worst stream's own ratio (each stream against itself without detectors).
        ratios = [ratio(s["p99_ms"], base[cam]["p99_ms"]) for cam, s in legs.items()]
        out[f"{key}_ratio"] = None if None in ratios else max(r for r in ratios if r)
        out[f"{key}_sustained"] = sum(1 for s in legs.values() if s["gaps"] == 0)
    return out


def run_n(n: int, seconds: float, rounds: int, registry: SkillRegistry) -> dict[str, Any]:
    """``rounds`` rounds of :func:`_phases` on N cameras (a shared machine's load drifts: each
    round's ratios are against its own baseline, and the median round is the verdict's)."""
    cfg = RobotConfig.from_options([f"cam{i}={SOURCE}" for i in range(n)])
    results = Results()
    with (
        Robot(cfg) as robot,
        # Every activation builds its engines (idle_release_s=0): their threads then take the
        # priorities of the phase they serve, not those of the phase that built them.
        SkillRouter(robot, registry, [results], idle_release_s=0) as shared,
        SkillRouter(robot, registry, [results], share_engines=False, idle_release_s=0) as own,
    ):
        time.sleep(1.5)
        routers = {"shared": shared, "own": own} if n > 1 else {"shared": shared}
        got = [_phases(robot, routers, results, seconds) for _ in range(rounds)]
    out: dict[str, Any] = {"cameras": n, "background_nice": _native.background_nice()}
    for key in (k for k in PHASES if k in got[0]):
        ratios = [r[f"{key}_ratio"] for r in got]
        out[f"{key}_ratios"] = ratios
        out[f"{key}_ratio"] = None if None in ratios else statistics.median(ratios)
        out[f"{key}_sustained"] = min(r[f"{key}_sustained"] for r in got)
    out["rounds"] = got
    return out


def _rows(res: dict[str, Any]) -> list[list[Any]]:
    rows = []
    labels = {"without": "no detectors", **PHASES}
    for i, rnd in enumerate(res["rounds"]):
        for key, label in ((k, v) for k, v in labels.items() if k in rnd):
            for cam, s in rnd[key].items():
                lat = s.get("capture_to_result_ms", {})
                rows.append(
                    [
                        f"round {i + 1} · {label} · {cam}",
                        s["p50_ms"],
                        s["p99_ms"],
                        s["gaps"],
                        s.get("results_per_s"),
                        s.get("detections_per_s"),
                        lat.get("p99"),
                    ]
                )
    return rows


def main() -> int:
    ap = arg_parser(__doc__)
    ap.add_argument("--cameras", default="1,2,4", help="comma-separated camera counts")
    ap.add_argument("--seconds", type=float, default=8.0, help="seconds per measured window")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of the phases per N")
    args = ap.parse_args()
    rep = Report.of("many_cameras", args)
    rep.baseline("the same cameras without detectors")
    registry = SkillRegistry.default()
    data: dict[str, Any] = {"source": SOURCE, "skill": SKILL, "runs": []}
    for n in (int(x) for x in args.cameras.split(",")):
        res = run_n(n, args.seconds, args.rounds, registry)
        data["runs"].append(res)
        rep.table(
            f"{n} camera(s) at 1280x720@30, {SKILL} on each at its manifest rate",
            ["stream", "policy p50 ms", "policy p99 ms", "gaps", "results/s", "detections/s",
             "capture→result p99 ms"],
            _rows(res),
        )  # fmt: skip
    summary_rows = []
    for res in data["runs"]:
        n = res["cameras"]
        for key, label in PHASES.items():
            if f"{key}_ratios" not in res:
                continue
            each = ", ".join(shown(r, ".3f") for r in res[f"{key}_ratios"])
            summary_rows.append(
                [
                    f"{n} cams · {label}",
                    f"{res[f'{key}_sustained']}/{n}",
                    res[f"{key}_ratio"],
                    each,
                ]
            )
        rep.target(f"{n} cams: streams with 0 policy gaps", res["detectors_sustained"], n, ">=")
        rep.target(
            f"{n} cams: worst stream policy p99 with ÷ without detectors (median round)",
            res["detectors_ratio"],
            TARGET_RATIO,
            "<=",
        )
    rep.table(
        "streams sustained (0 policy gaps), the worst stream's policy p99 with ÷ without detectors",
        ["run", "sustained (every round)", "p99 ratio (median round)", "each round"],
        summary_rows,
    )
    return rep.finish(data)


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: observations across three 30 fps cameras (issue 25, item 4).

Three live 640x480 test-pattern cameras, started one after another (free-running, out of phase
like real unsynchronised cameras), each on its own bus. A policy reads one set of frames at a
time, at 30 Hz (the capture rate) and at 10 Hz (below it):

- ours: ``Robot.observe`` (matched by capture time from each camera's ring of recent frames,
  ``on_missing="wait"``);
- baseline, in the same run on the same buses: what a policy does without it, the newest frame
  of each camera's policy leg read in turn (``latest()``).

Measured per set: skew (newest minus oldest capture time of its frames), the age of its oldest
frame when the policy has the set (latency), and the time ``observe`` itself takes.

Targets: skew p99 ≤ max_skew (40 ms) at both rates; ours' skew p50 no worse than the
baseline's (ratio ≤ 1); observe's own p99 (``omit``, the answer at once) < 1 ms; the oldest
frame's age p50 < two frame periods (66.7 ms).

Run: ``make bench`` (or ``python -m bench.observe [--seconds S]``).
"""

from __future__ import annotations

import time
from typing import Any

from bench.common import Report, arg_parser, ratio, summary
from openral.robot import Robot
from openral.schemas.robot import RobotConfig

CAMERAS = ("head", "left", "right")
FPS = 30.0
MAX_SKEW_MS = 40.0
MAX_AGE_MS = 200.0


def _ours(robot: Robot, rate: float, seconds: float) -> dict[str, Any]:
    skews, ages, missing = [], [], 0
    period = 1.0 / rate
    end = time.monotonic() + seconds
    nxt = time.monotonic()
    while time.monotonic() < end:
        o = robot.observe(
            max_skew_ms=MAX_SKEW_MS, max_age_ms=MAX_AGE_MS, timeout=0.5, on_missing="wait"
        )
        if o.complete:
            skews.append(o.skew_ms)
            ages.append(max(o.ages_ms.values()))
        else:
            missing += 1
        nxt += period
        time.sleep(max(0.0, nxt - time.monotonic()))
    return {"skew_ms": summary(skews), "oldest_age_ms": summary(ages), "incomplete": missing}


def _baseline(robot: Robot, rate: float, seconds: float) -> dict[str, Any]:
    skews, ages = [], []
    legs = [robot.bus(c).policy for c in CAMERAS]
    held: list[Any] = [None] * len(legs)
    period = 1.0 / rate
    end = time.monotonic() + seconds
    nxt = time.monotonic()
    while time.monotonic() < end:
        for i, leg in enumerate(legs):
            f = leg.latest(timeout=0.0)  # the newest frame not yet read, else the last one
            held[i] = f if f is not None else held[i]
        if all(f is not None for f in held):
            stamps = [f.capture_ns for f in held]
            now = time.time_ns()
            skews.append((max(stamps) - min(stamps)) / 1e6)
            ages.append((now - min(stamps)) / 1e6)
        nxt += period
        time.sleep(max(0.0, nxt - time.monotonic()))
    return {"skew_ms": summary(skews), "oldest_age_ms": summary(ages)}


def _call_cost(robot: Robot, n: int) -> dict[str, float]:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        robot.observe(max_skew_ms=MAX_SKEW_MS, max_age_ms=MAX_AGE_MS, on_missing="omit")
        times.append((time.perf_counter() - t0) * 1e6)
        time.sleep(0.002)
    return summary(times)


def main() -> int:
    ap = arg_parser(__doc__)
    ap.add_argument("--seconds", type=float, default=8.0, help="seconds per rate and reader")
    args = ap.parse_args()
    rep = Report.of("observe", args)
    rep.baseline("policy legs read in turn")
    cfg = RobotConfig.from_options([f"{c}=test:640x480@{FPS:g}" for c in CAMERAS])
    data: dict[str, Any] = {"cameras": list(CAMERAS), "fps": FPS, "max_skew_ms": MAX_SKEW_MS}
    with Robot(cfg) as robot:
        time.sleep(1.0)
        for rate in (30.0, 10.0):
            data[f"ours_{rate:g}hz"] = _ours(robot, rate, args.seconds)
            data[f"baseline_{rate:g}hz"] = _baseline(robot, rate, args.seconds)
        data["observe_call_us"] = _call_cost(robot, 500)
        data["policy_gaps"] = {c: robot.bus(c).policy.stats().gaps for c in CAMERAS}
    rows = []
    for rate in (30.0, 10.0):
        for who in ("ours", "baseline"):
            d = data[f"{who}_{rate:g}hz"]
            rows.append(
                [
                    f"{who} @ {rate:g} Hz",
                    d["skew_ms"]["p50"],
                    d["skew_ms"]["p99"],
                    d["oldest_age_ms"]["p50"],
                    d["oldest_age_ms"]["p99"],
                    d.get("incomplete", "-"),
                ]
            )
    rep.table(
        f"observations of three {FPS:g} fps cameras (640x480, system memory)",
        ["reader", "skew p50 ms", "skew p99 ms", "oldest age p50 ms", "oldest age p99 ms",
         "incomplete sets"],
        rows,
    )  # fmt: skip
    c = data["observe_call_us"]
    rep.table("observe() itself (on_missing=omit)", ["p50 µs", "p99 µs"], [[c["p50"], c["p99"]]])
    for rate in (30.0, 10.0):
        ours, base = data[f"ours_{rate:g}hz"], data[f"baseline_{rate:g}hz"]
        rep.target(f"skew p99 @ {rate:g} Hz", ours["skew_ms"]["p99"], MAX_SKEW_MS, "<=", " ms")
        rep.target(
            f"skew p50 ours ÷ baseline @ {rate:g} Hz",
            ratio(ours["skew_ms"]["p50"], base["skew_ms"]["p50"]),
            1.0,
            "<=",
        )
        rep.target(
            f"oldest frame age p50 @ {rate:g} Hz",
            ours["oldest_age_ms"]["p50"],
            2000.0 / FPS,
            "<",
            " ms",
        )
    rep.target("observe() p99", c["p99"] / 1000.0, 1.0, "<", " ms")
    return rep.finish(data)


if __name__ == "__main__":
    raise SystemExit(main())

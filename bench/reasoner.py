"""Benchmark: activating and cancelling a detector skill through each of the planner's doors.

The same skill (the bundled NanoDet, CPU tier) on a 640x480 30 fps test pattern, activated and
cancelled ``--n`` times through:

- ``in-process`` (the baseline): ``SkillRunner.handle(ExecuteSkill / CancelSkill)`` in this
  process; activation ends at the first result reaching a sink, cancel when ``handle`` returns
  (the branch is detached);
- ``ROS 2 action``: a plain rclpy planner in another process (``tests/ros_helpers/
  planner_peer.py latency``, its node on rclpy's ``SingleThreadedExecutor``) sends an
  ``ExecuteSkill`` goal to this process's bridge; activation ends at the first
  ``ObjectsMetadata`` it receives on the objects topic, cancel when ``cancel_goal_async``
  returns (the bridge detaches the branch before the cancel response leaves, so this is the
  in-process ``handle``'s return); the goal's result (asked for when the goal was accepted, as
  rclpy's action clients do) follows and is reported apart (``result after cancel``, not a
  target); and the same planner on rclpy's
  ``MultiThreadedExecutor`` (``--executor multi``), a row apart and not a target: what that
  executor alone adds on the planner's side;
- ``MCP``: the official SDK client here, ``openral mcp`` (its own bus) in another process over
  stdio; activation ends when ``GetDetections`` with ``wait_s`` returns the first result (it
  waits on the activation's events in the server, no polling), cancel when the ``CancelSkill``
  tool call returns.

Between the cycles each door's floor is measured the same way, a round trip with no openral code
in it: rclpy's (the bridge node's parameter service) and the MCP SDK's (its ``ping`` request).

Activation is dominated by the detector (the next frame, then one inference) and cancel by the
frame in progress (the runner returns once the last result is delivered), so the door's own cost
is measured per cycle against the runner's record of the same activation (``SkillRunner.
history()``; one host, one wall clock): request sent → runner called, plus runner's first result
(or stop) → client told. Target (issue 13): each door's p99 ≤ 5 ms over in-process's, for
activation and for cancel.

Run: ``make bench`` (or ``python -m bench.reasoner [--n N]``); needs the ros and mcp extras.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench.common import Report, arg_parser, summary

REPO = Path(__file__).resolve().parent.parent
PLANNER = REPO / "tests" / "ros_helpers" / "planner_peer.py"
#: The diagnostic row: the planner peer on rclpy's MultiThreadedExecutor (not a target).
ROS_MULTI = "ROS 2 action, planner on MultiThreadedExecutor"
SOURCE = "test:640x480@30"


def _overheads(cycles: list[dict[str, int]], history: list[Any]) -> dict[str, list[float]]:
    """Each cycle's client times against the runner's own record of the same activation (one
    host, one wall clock): the door's share of activation and of cancel, ms."""
    runs = [a for a in history if a.skill == "nanodet-coco"][-len(cycles) :]
    assert len(runs) == len(cycles), (len(runs), len(cycles))
    parts: dict[str, list[float]] = {
        k: [] for k in ("activate_in_ms", "activate_out_ms", "cancel_in_ms", "cancel_out_ms")
    }
    for c, a in zip(cycles, runs, strict=True):
        parts["activate_in_ms"].append((a.requested_ns - c["goal_sent_ns"]) / 1e6)
        parts["activate_out_ms"].append((c["first_object_ns"] - a.first_result_ns) / 1e6)
        parts["cancel_in_ms"].append((a.stop_requested_ns - c["cancel_sent_ns"]) / 1e6)
        parts["cancel_out_ms"].append((c["cancelled_ns"] - a.stopped_ns) / 1e6)
    return parts | {
        f"{m}_door_ms": [
            i + o for i, o in zip(parts[f"{m}_in_ms"], parts[f"{m}_out_ms"], strict=True)
        ]
        for m in ("activate", "cancel")
    }


def _in_process(n: int) -> dict[str, Any]:
    from openral.bus import CameraBus, Source
    from openral.detectors import CallbackSink
    from openral.skills import CancelSkill, ExecuteSkill, SkillRegistry, SkillRunner

    first = threading.Event()
    seen: list[int] = []

    def sink(_m: Any) -> None:
        if not first.is_set():
            seen.append(time.time_ns())
            first.set()

    with (
        CameraBus(Source.parse(SOURCE)) as bus,
        SkillRunner(bus, SkillRegistry.default(), [CallbackSink(sink)]) as r,
    ):
        cycles = []
        for _ in range(n):
            first.clear()
            c = {"goal_sent_ns": time.time_ns()}
            r.handle(ExecuteSkill(skill="nanodet-coco"))
            if not first.wait(30):
                raise TimeoutError("no result in process")
            c["first_object_ns"] = seen[-1]
            c["cancel_sent_ns"] = time.time_ns()
            r.handle(CancelSkill())
            c["cancelled_ns"] = c["result_ns"] = time.time_ns()
            cycles.append(c)
            time.sleep(0.3)
        history = r.history()
    return _times(cycles) | _overheads(cycles, history)


def _times(cycles: list[dict[str, int]]) -> dict[str, list[float]]:
    return {
        "activate_ms": [(c["first_object_ns"] - c["goal_sent_ns"]) / 1e6 for c in cycles],
        "cancel_ms": [(c["cancelled_ns"] - c["cancel_sent_ns"]) / 1e6 for c in cycles],
        # The goal's end known after the cancel returned (the ROS action's result; 0 elsewhere).
        "result_after_cancel_ms": [(c["result_ns"] - c["cancelled_ns"]) / 1e6 for c in cycles],
    }


def _ros(n: int, executor: str = "single") -> dict[str, Any]:
    from openral.bus import CameraBus, Source
    from openral.ros import start_ros
    from openral.ros.fastdds import PROFILE_VARS
    from openral.skills import SkillRegistry, SkillRunner

    os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(100, 200)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    with (
        CameraBus(Source.parse(SOURCE)) as bus,
        SkillRunner(bus, SkillRegistry.default()) as runner,
    ):
        bridge = start_ros(bus, runner, image_fps=None)
        try:
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "latency.json"
                env = {k: v for k, v in os.environ.items() if k not in PROFILE_VARS}
                subprocess.run(
                    [
                        sys.executable,
                        str(PLANNER),
                        "latency",
                        "--n",
                        str(n),
                        "--out",
                        str(out),
                        "--executor",
                        executor,
                    ],
                    check=True,
                    timeout=60 + 5 * n,
                    env=env,
                    stdout=subprocess.DEVNULL,
                )
                got = json.loads(out.read_text())
        finally:
            bridge.stop()
        history = runner.history()
    cycles = got["cycles"]
    return _times(cycles) | _overheads(cycles, history) | {"ping_ms": got["ping_ms"]}


def _mcp(n: int) -> dict[str, Any]:
    import anyio
    from mcp import ClientSession, StdioServerParameters, stdio_client

    from openral.skills.runner import Activation

    params = StdioServerParameters(
        command=sys.executable,
        args=["-m", "openral", "mcp", "--source", SOURCE],
        cwd=str(REPO),
        env=dict(os.environ),  # the SDK passes only a few variables: the same package here
    )
    cycles: list[dict[str, int]] = []
    history: list[Activation] = []
    pings: list[float] = []

    async def main() -> None:
        async with stdio_client(params) as (rd, wr), ClientSession(rd, wr) as s:
            await s.initialize()
            for _ in range(n):
                c = {"goal_sent_ns": time.time_ns()}
                r = await s.call_tool("ExecuteSkill", {"skill": "nanodet-coco"})
                assert not r.is_error, r
                while (await s.call_tool("GetDetections", {"wait_s": 30})).is_error:
                    if time.time_ns() - c["goal_sent_ns"] > 30e9:
                        raise TimeoutError("no result over MCP")
                c["first_object_ns"] = time.time_ns()
                c["cancel_sent_ns"] = time.time_ns()
                r = await s.call_tool("CancelSkill", {})
                assert not r.is_error, r
                c["cancelled_ns"] = c["result_ns"] = time.time_ns()
                cycles.append(c)
                st = await s.call_tool("GetSkillStatus", {})  # the server's record (not timed)
                assert st.structured_content is not None
                history.append(Activation(**st.structured_content["status"]["history"][-1]))
                # The SDK's own floor: a ping request and its answer (no openral code).
                t0 = time.perf_counter_ns()
                await s.send_ping()
                pings.append((time.perf_counter_ns() - t0) / 1e6)
                await anyio.sleep(0.3)

    anyio.run(main)
    return _times(cycles) | _overheads(cycles, history) | {"ping_ms": pings}


def main() -> int:
    ap = arg_parser(__doc__)
    ap.add_argument("--n", type=int, default=30, help="activate/cancel cycles per door")
    args = ap.parse_args()
    rep = Report.of("reasoner", args)
    rep.baseline("in process (SkillRunner.handle)")
    doors: dict[str, dict[str, Any]] = {}
    doors_run: tuple[tuple[str, Callable[[int], dict[str, Any]]], ...] = (
        ("in-process", _in_process),
        ("ROS 2 action", _ros),
        (ROS_MULTI, lambda n: _ros(n, "multi")),
        ("MCP (stdio)", _mcp),
    )
    failed: dict[str, str] = {}
    for name, fn in doors_run:
        try:
            data = fn(args.n)
        except Exception as e:  # the diagnostic row must not cost the doors' figures
            if name != ROS_MULTI:
                raise
            failed[name] = f"{type(e).__name__}: {e}"
            print(f"{name}: {failed[name]}", flush=True)
            continue
        doors[name] = {k: summary(v) for k, v in data.items()} | {"raw": data}
    rows = []
    for name, d in doors.items():
        act, can = d["activate_ms"], d["cancel_ms"]
        da, dc = d["activate_door_ms"], d["cancel_door_ms"]
        row: list[Any] = [name, act["p50"], act["p99"], da["p50"], da["p99"]]
        rows.append([*row, can["p50"], can["p99"], dc["p50"], dc["p99"]])
    rep.table(
        f"planner doors, ms, n={args.n} each (NanoDet CPU on {SOURCE}); 'door' = the time "
        "spent outside the runner: request → runner, runner's first result / stop → client",
        [
            "door",
            "activate p50",
            "p99",
            "of it door p50",
            "door p99",
            "cancel p50",
            "p99",
            "of it door p50",
            "door p99",
        ],
        rows,
    )
    pings = [
        [n, *(d[k][q] for k in ("ping_ms", "result_after_cancel_ms") for q in ("p50", "p99"))]
        for n, d in doors.items()
        if "ping_ms" in d
    ]
    rep.table(
        "Each door's floor between the same cycles, ms: ROS 2, a round trip to the bridge node's "
        "parameter service (GetParameters: rclpy's own executor, no openral code); MCP, the SDK's "
        "ping request (no openral code). A door is a one-way hop in and one out: about one round "
        "trip. And the goal's result after the cancel returned (the ROS action's; 0 for MCP)",
        ["door", "round trip p50", "p99", "result after cancel p50", "p99"],
        pings,
    )
    base = doors["in-process"]
    for name in ("ROS 2 action", "MCP (stdio)"):
        for m in ("activate", "cancel"):
            over = doors[name][f"{m}_door_ms"]["p99"] - base[f"{m}_door_ms"]["p99"]
            rep.target(f"{name}: {m} door p99 over in-process", over, 5.0, "<=", " ms")
    return rep.finish(
        {"source": SOURCE, "skill": "nanodet-coco", "n": args.n, "doors": doors, "failed": failed}
    )


if __name__ == "__main__":
    raise SystemExit(main())

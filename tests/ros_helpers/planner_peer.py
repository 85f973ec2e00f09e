"""A planner in its own process: plain rclpy driving openral's ExecuteSkill action, no openral.

    planner_peer.py scenario --out FILE
    planner_peer.py latency --out FILE [--n N] [--executor single|multi]
    planner_peer.py hold --out FILE

``scenario`` is what the tests check: ListSkills; a goal for nanodet-coco with feedback and
ObjectsMetadata on the objects topic, then a cancel (and whether objects still arrive after its
result); a goal preempted by a second one; an unknown skill, a licence-excluded skill, bad goal
parameters; a goal that ends at its deadline. ``latency`` repeats goal → first ObjectsMetadata
and cancel → result for the benchmark. ``hold`` sends one nanodet-coco goal, prints ``RUNNING``
once its feedback counts a processed frame, and waits for its result (a line ``cancel`` on stdin
cancels it first): one of several planners, for a test to order. Each writes JSON to FILE; the
domain comes from ``ROS_DOMAIN_ID``.

The node spins on rclpy's ``SingleThreadedExecutor`` (its callbacks never block: the main
thread waits on futures). ``--executor multi`` spins it on rclpy's ``MultiThreadedExecutor``
instead, as many planners do: on a loaded two-core host that alone delays every delivery to the
planner by up to 500 ms (measured by bench/reasoner.py), which the benchmark reports apart.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any

import rclpy
from action_msgs.msg import GoalStatus
from openral_msgs.action import ExecuteSkill
from openral_msgs.msg import ObjectsMetadata
from openral_msgs.srv import ListSkills
from rcl_interfaces.srv import GetParameters
from rclpy.action import ActionClient
from rclpy.executors import Executor, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

ACTION = "/openral/skills/execute"
SERVICE = "/openral/skills/list"
BRIDGE_PARAMS = "/openral/get_parameters"
OBJECTS = "/openral/perception/objects"
STATUS = {
    GoalStatus.STATUS_SUCCEEDED: "succeeded",
    GoalStatus.STATUS_CANCELED: "canceled",
    GoalStatus.STATUS_ABORTED: "aborted",
}


def _wait(future: Any, timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while not future.done():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: no answer within {timeout} s")
        time.sleep(0.001)
    return future.result()


class Planner:
    """An rclpy node with the action client, the service client and an objects subscription."""

    def __init__(self, executor: str = "single") -> None:
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("openral_test_planner")
        self.client = ActionClient(self.node, ExecuteSkill, ACTION)
        self.lister = self.node.create_client(ListSkills, SERVICE)
        # Every rclpy node serves its parameters: a round trip to the bridge's node through its
        # own executor with no openral code on the way (the floor the doors are measured on).
        self.params = self.node.create_client(GetParameters, BRIDGE_PARAMS)
        self.lock = threading.Lock()
        self.objects: list[tuple[int, int]] = []  # (receive time ns, detections)
        self.first_object = threading.Event()
        self.results: dict[bytes, Any] = {}  # goal id -> its result's future
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(ObjectsMetadata, OBJECTS, self._on_objects, qos)
        self.executor: Executor = (
            MultiThreadedExecutor(num_threads=2)
            if executor == "multi"
            else SingleThreadedExecutor()
        )
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _on_objects(self, m: Any) -> None:
        with self.lock:
            self.objects.append((time.monotonic_ns(), len(m.detections)))
        self.first_object.set()

    def wait_for_server(self, timeout: float = 60.0) -> None:
        if not self.client.wait_for_server(timeout_sec=timeout):
            raise TimeoutError(f"no action server on {ACTION}")
        if not self.lister.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"no service on {SERVICE}")
        if not self.params.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"no service on {BRIDGE_PARAMS}")
        # The objects subscription must be matched too, or the first messages reach nobody.
        deadline = time.monotonic() + timeout
        while self.node.count_publishers(OBJECTS) < 1:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no publisher on {OBJECTS}")
            time.sleep(0.01)

    def ping(self) -> float:
        """One round trip to the bridge node's parameter service, ms."""
        t0 = time.perf_counter_ns()
        _wait(self.params.call_async(GetParameters.Request(names=["image_fps"])), 10, "ping")
        return (time.perf_counter_ns() - t0) / 1e6

    def list_skills(self) -> dict[str, Any]:
        r = _wait(self.lister.call_async(ListSkills.Request()), 10, "ListSkills")
        return {"names": list(r.names), "tools": json.loads(r.tools_json), "active": r.active}

    def send(
        self, skill: str, params: str = "", deadline_s: float = 0.0, feedback: list | None = None
    ) -> Any:
        goal = ExecuteSkill.Goal(skill=skill, goal_params_json=params, deadline_s=deadline_s)

        def on_feedback(msg: Any) -> None:
            if feedback is not None:
                f = msg.feedback
                feedback.append(
                    {
                        "state": f.state,
                        "frames": int(f.frames),
                        "detections": int(f.detections),
                        "fps": float(f.fps),
                    }
                )

        handle = _wait(self.client.send_goal_async(goal, feedback_callback=on_feedback), 20, "goal")
        if handle.accepted:
            # Asked for at once, as rclpy's action clients do (and as the tutorials show): the
            # server answers the moment the goal ends, not a request's round trip later.
            self.results[bytes(handle.goal_id.uuid)] = handle.get_result_async()
        return handle

    def result(self, handle: Any, timeout: float = 30.0) -> dict[str, Any]:
        future = self.results.pop(bytes(handle.goal_id.uuid), None) or handle.get_result_async()
        return _result(_wait(future, timeout, "result"))

    def objects_since(self, t_ns: int) -> int:
        with self.lock:
            return sum(1 for t, _ in self.objects if t > t_ns)

    def close(self) -> None:
        # Spinning must have ended before the clients and the node go, or rclpy's C++ side may
        # abort the process at exit ("terminate called without an active exception").
        self.executor.shutdown(timeout_sec=5)
        self.thread.join(5)
        self.client.destroy()
        self.node.destroy_node()
        rclpy.shutdown()


def _result(r: Any) -> dict[str, Any]:
    """An action result (``get_result_async``'s), as JSON."""
    res = r.result
    return {
        "status": STATUS.get(r.status, str(r.status)),
        "state": res.state,
        "stop_reason": res.stop_reason,
        "last_error": res.last_error,
        "error_code": res.error_code,
        "frames": int(res.frames),
        "at_ns": time.monotonic_ns(),
    }


def scenario(p: Planner) -> dict[str, Any]:
    out: dict[str, Any] = {"skills": p.list_skills()}

    # 1. Activate, see feedback and objects, cancel; nothing arrives after the result.
    feedback: list[dict[str, Any]] = []
    t0 = time.monotonic_ns()
    h = p.send("nanodet-coco", feedback=feedback)
    out["accepted"] = bool(h.accepted)
    deadline = time.monotonic() + 30
    while (p.objects_since(t0) < 3 or len(feedback) < 2) and time.monotonic() < deadline:
        time.sleep(0.05)
    out["listed_while_running"] = p.list_skills()["active"]
    out["objects_before_cancel"] = p.objects_since(t0)
    out["feedback"] = list(feedback)
    c0 = time.monotonic_ns()
    cancel = _wait(h.cancel_goal_async(), 10, "cancel")
    out["cancel_ms"] = (time.monotonic_ns() - c0) / 1e6
    out["cancel_goals"] = len(cancel.goals_canceling)
    out["cancelled"] = p.result(h)
    time.sleep(1.5)
    out["objects_after_result"] = p.objects_since(out["cancelled"]["at_ns"] + 500_000_000)
    out["listed_after_cancel"] = p.list_skills()["active"]

    # 2. A second goal preempts the first.
    first_fb: list[dict[str, Any]] = []
    a = p.send("nanodet-coco", feedback=first_fb)
    deadline = time.monotonic() + 20
    while not first_fb and time.monotonic() < deadline:
        time.sleep(0.02)
    b = p.send("nanodet-coco", params='{"max_fps": 2}')
    out["preempted"] = p.result(a)
    time.sleep(0.5)
    _wait(b.cancel_goal_async(), 10, "cancel b")
    out["preempting"] = p.result(b)

    # 3. Goals that cannot run end at once, with the reason.
    for key, skill, params in (
        ("unknown", "yolo-world", ""),
        ("excluded", "locateanything-3b-nf4", ""),
        ("bad_params", "nanodet-coco", '{"fps": 2}'),
    ):
        out[key] = p.result(p.send(skill, params))

    # 4. A deadline ends the goal as succeeded.
    out["deadline"] = p.result(p.send("nanodet-coco", deadline_s=1.0))
    return out


def latency(p: Planner, n: int) -> dict[str, Any]:
    """Per cycle, wall-clock times (ns, this host's clock, which the server shares): goal sent,
    first ObjectsMetadata received, cancel sent, cancel answered, result received; and between
    cycles, round trips to the bridge node's parameter service."""
    cycles: list[dict[str, int]] = []
    pings: list[float] = []
    for _ in range(n):
        p.first_object.clear()
        c = {"goal_sent_ns": time.time_ns()}
        h = p.send("nanodet-coco")
        if not p.first_object.wait(30):
            raise TimeoutError("no ObjectsMetadata after the goal")
        c["first_object_ns"] = time.time_ns()
        c["cancel_sent_ns"] = time.time_ns()
        _wait(h.cancel_goal_async(), 10, "cancel")  # answered once the branch is detached
        c["cancelled_ns"] = time.time_ns()
        p.result(h)
        c["result_ns"] = time.time_ns()
        cycles.append(c)
        time.sleep(0.1)  # let messages in flight land before the next activation
        for _ in range(3):
            pings.append(p.ping())
            time.sleep(0.05)
    return {
        "cycles": cycles,
        "ping_ms": pings,
        "activate_ms": [(c["first_object_ns"] - c["goal_sent_ns"]) / 1e6 for c in cycles],
        "cancel_ms": [(c["cancelled_ns"] - c["cancel_sent_ns"]) / 1e6 for c in cycles],
    }


def hold(p: Planner, timeout: float = 120.0) -> dict[str, Any]:
    """One goal, held until it ends (another planner's goal preempts it, or a ``cancel`` line
    on stdin cancels it)."""
    feedback: list[dict[str, Any]] = []
    h = p.send("nanodet-coco", feedback=feedback)
    deadline = time.monotonic() + 30
    while not any(f["frames"] >= 1 for f in list(feedback)):
        if time.monotonic() > deadline:
            raise TimeoutError(f"no feedback with a processed frame: {feedback}")
        time.sleep(0.01)
    print("RUNNING", flush=True)
    cancel = threading.Event()

    def read_stdin() -> None:
        if sys.stdin.readline().strip() == "cancel":
            cancel.set()

    threading.Thread(target=read_stdin, daemon=True).start()
    result = p.results.pop(bytes(h.goal_id.uuid))
    cancelled = False
    deadline = time.monotonic() + timeout
    while not result.done():
        if time.monotonic() > deadline:
            raise TimeoutError(f"the goal did not end within {timeout} s")
        if cancel.is_set() and not cancelled:
            _wait(h.cancel_goal_async(), 10, "cancel")
            cancelled = True
        time.sleep(0.01)
    return {"accepted": bool(h.accepted), "cancel_sent": cancelled, **_result(result.result())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("cmd", choices=["scenario", "latency", "hold"])
    ap.add_argument("--out", required=True)
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--executor", choices=["single", "multi"], default="single")
    args = ap.parse_args()
    p = Planner(args.executor)
    try:
        p.wait_for_server()
        print("READY", flush=True)
        if args.cmd == "scenario":
            data = scenario(p)
        elif args.cmd == "hold":
            data = hold(p)
        else:
            data = latency(p, args.n)
    finally:
        p.close()
    with open(args.out, "w", encoding="utf-8") as fh:
        json.dump(data, fh)
    return 0


if __name__ == "__main__":
    sys.exit(main())

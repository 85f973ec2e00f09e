"""The ROS 2 doors of the skill runner: the ``ExecuteSkill`` action and the ``ListSkills`` service.

::

    planner node ──goal──► /openral/skills/execute (openral_msgs/action/ExecuteSkill)
                              accept → PlannerTools.activate (attach)  feedback: progress events
                              cancel → ActivationHandle.cancel (detach) → result, CANCELED
                              deadline → the runner stops it           → result, SUCCEEDED
                              a newer goal (any node, any door)        → result, ABORTED "switch"
                              detector failure                          → result, ABORTED + error
    planner node ──call──► /openral/skills/list (openral_msgs/srv/ListSkills)

The same :class:`~openral.skills.SkillRunner` serves every door (in-process tool calls, MCP), so
the one-active-skill rule holds across them: whichever activates last wins, and the goal it
preempted ends (one that comes while another is still starting its detector is refused as
``busy``). A goal that cannot run (unknown or licence-excluded skill, bad goal parameters or
deadline, the camera lost, busy) is accepted by the action server and ends at once ABORTED
with state ``failed``, stop reason ``rejected``, the reason in ``last_error`` and its code in
``error_code`` (``unknown_skill``, ``licence_refused``, ``invalid_goal``, ...) — a rejected ROS
goal could carry neither. Every result that ends in an error carries its code.

A goal is activated through :class:`~openral.skills.doors.PlannerTools` like every other door
(parsed and checked once) and follows its activation's events
(:class:`~openral.skills.activation.ActivationHandle`): ``started`` and ``progress`` become
feedback, ``ended`` (a cancel, a deadline, a failed detector, a lost camera, another door's goal)
the result, at once; nothing polls the runner. Cancelling ends the activation in the cancel
callback itself, so the branch is detached before the cancel response leaves. Callbacks run in a
reentrant group on the bridge's multi-threaded executor: a goal waiting for its skill to end
never blocks a cancel, a second goal or the service.

Lock order: ``_lock`` only (goal bookkeeping); never held while calling the runner.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from openral_msgs.action import ExecuteSkill as ExecuteSkillAction
from openral_msgs.srv import ListSkills
from rclpy.action.server import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node

from openral.errors import OpenralError, error_code
from openral.skills import SkillRunner, SkillState
from openral.skills.activation import ActivationEvent, ActivationHandle, EventKind
from openral.skills.doors import PlannerTools

__all__ = ["EXECUTE_ACTION", "LIST_SERVICE", "SkillDoors"]

log = logging.getLogger("openral.ros")

EXECUTE_ACTION = "openral/skills/execute"
"""The ``openral_msgs/action/ExecuteSkill`` action (relative: under the node's namespace)."""
LIST_SERVICE = "openral/skills/list"
"""The ``openral_msgs/srv/ListSkills`` service."""


def _nothing() -> None:
    pass


@dataclass
class _Goal:
    """One accepted goal: its activation once it runs, and the event that wakes its loop (set
    by each of the activation's events)."""

    wake: threading.Event = field(default_factory=threading.Event)
    activation: ActivationHandle | None = None
    unsubscribe: Callable[[], None] = _nothing
    cancelled: bool = False
    outcome: Any = None  # the result to end with at once (the goal could not run)


# Goal handles are rclpy's ServerGoalHandle (generic in some distributions, not in others).
def _key(handle: Any) -> bytes:
    return bytes(handle.goal_id.uuid)


class SkillDoors:
    """Serves the action and the service on ``node`` over ``runner``.

    Args:
        node: The bridge's node (its executor must be multi-threaded).
        runner: The skill runner every goal acts on.
        feedback_hz: Feedback messages per second while a goal runs.
        action_name: The action's name.
        service_name: The service's name.
    """

    def __init__(
        self,
        node: Node,
        runner: SkillRunner,
        *,
        feedback_hz: float = 5.0,
        action_name: str = EXECUTE_ACTION,
        service_name: str = LIST_SERVICE,
    ):
        if not feedback_hz > 0:
            raise OpenralError(f"feedback_hz {feedback_hz} must be > 0", code="bad_argument")
        self.runner = runner
        self.tools = PlannerTools(runner)
        self.period_s = 1.0 / feedback_hz
        self._action_name = node.resolve_service_name(action_name)
        self._lock = threading.Lock()
        self._goals: dict[bytes, _Goal] = {}
        self._closing = False
        group = ReentrantCallbackGroup()
        self.action = ActionServer(
            node,
            ExecuteSkillAction,
            action_name,
            execute_callback=self._execute,
            goal_callback=lambda _request: GoalResponse.ACCEPT,
            handle_accepted_callback=self._accepted,
            cancel_callback=self._cancel,
            callback_group=group,
        )
        self.service = node.create_service(
            ListSkills, service_name, self._list, callback_group=group
        )

    @property
    def names(self) -> dict[str, str]:
        """Fully qualified names: ``execute`` (the action) and ``list`` (the service)."""
        return {"execute": self._action_name, "list": self.service.service_name}

    def close(self, timeout: float = 2.0) -> None:
        """Ends every goal still running (ABORTED, stop reason ``ros bridge stopped``; the skill
        itself keeps running in its runner) and waits up to ``timeout`` s for their results to
        be sent. The executor must still spin."""
        with self._lock:
            self._closing = True
            goals = list(self._goals.values())
        for g in goals:
            g.wake.set()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if not self._goals:
                    return
            time.sleep(0.01)
        log.warning("ROS: %d ExecuteSkill goal(s) did not end within %.1f s", len(goals), timeout)

    def destroy(self) -> None:
        """Removes the action server and the service from the node (after :meth:`close`)."""
        self.action.destroy()
        self.service.destroy()

    # -- the service ------------------------------------------------------------------------

    def _list(self, _request: Any, response: Any) -> Any:
        palette = self.runner.palette
        st = self.runner.status()
        response.names = list(palette.skills)
        response.tools_json = json.dumps(palette.to_openai())
        response.active = st.skill if st.state is SkillState.RUNNING and st.skill else ""
        return response

    # -- the action -------------------------------------------------------------------------

    def _accepted(self, handle: Any) -> None:
        # The skill is activated here, on the goal's acceptance, not one executor hop later in
        # the execute callback, which then only reports its activation's events.
        goal = _Goal()
        with self._lock:
            self._goals[_key(handle)] = goal
        goal.outcome = self._activate(handle, goal)
        handle.execute()

    def _activate(self, handle: Any, goal: _Goal) -> Any:
        """Activates the goal's skill (through the planner's tools, parsed and checked once);
        the result to end with at once if it cannot run."""
        req = handle.request
        args: dict[str, Any] = {"skill": str(req.skill)}
        if req.goal_params_json:
            args["goal_params_json"] = str(req.goal_params_json)
        if req.deadline_s != 0.0:
            args["deadline_s"] = float(req.deadline_s)
        before = self.runner.current
        try:
            act = self.tools.activate(args)
        except OpenralError as e:  # refused, or its activation failed
            failed = self.runner.current
            ended = failed.ended if failed is not None and failed is not before else None
            if ended is None:  # refused before it started (unknown skill, camera lost, busy...)
                log.info("ExecuteSkill goal for %r rejected: %s", req.skill, e)
                return self._result(SkillState.FAILED.value, "rejected", str(e), 0, e.code)
            return self._result(ended.state.value, ended.reason, str(e), 0, error_code(e))
        goal.activation = act
        goal.unsubscribe = act.subscribe(lambda _event: goal.wake.set())
        return None

    def _cancel(self, handle: Any) -> CancelResponse:
        with self._lock:
            goal = self._goals.get(_key(handle))
        if goal is None:
            return CancelResponse.REJECT
        goal.cancelled = True
        if goal.activation is not None:
            # Detach now, before the cancel response leaves: the planner's "stop" is immediate
            # (a no-op when another goal superseded it meanwhile).
            goal.activation.cancel("cancelled")
        goal.wake.set()
        return CancelResponse.ACCEPT

    def _execute(self, handle: Any) -> Any:
        key = _key(handle)
        with self._lock:
            goal = self._goals.setdefault(key, _Goal())
        try:
            return self._run(handle, goal)
        finally:
            goal.unsubscribe()
            with self._lock:
                self._goals.pop(key, None)

    @staticmethod
    def _cancel_requested(handle: Any, timeout: float = 1.0) -> bool:
        """Whether the server has moved the goal to CANCELING: the cancel callback wakes the
        goal before it returns, so the transition may still be on its way."""
        deadline = time.monotonic() + timeout
        while not handle.is_cancel_requested:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.0005)
        return True

    def _result(
        self,
        state: str,
        stop_reason: str | None,
        error: str | None,
        frames: int,
        code: str | None = None,
    ) -> Any:
        return ExecuteSkillAction.Result(
            state=state,
            stop_reason=stop_reason or "",
            last_error=error or "",
            error_code=code or "",
            frames=frames,
        )

    def _run(self, handle: Any, goal: _Goal) -> Any:
        """Reports the goal's activation from its events: feedback for ``started`` and each
        ``progress``, the result from ``ended``."""
        act = goal.activation
        if goal.outcome is not None or act is None:
            handle.abort()
            return goal.outcome or self._result(SkillState.FAILED.value, "rejected", None, 0)
        seq, frames, last_feedback = 0, 0, -self.period_s
        while True:
            if self._closing:
                handle.abort()
                return self._result(act.state.value, "ros bridge stopped", None, frames)
            event = act.next_event(seq, timeout=0)
            if event is None:
                if goal.cancelled and handle.is_cancel_requested and act.ended is None:
                    act.cancel("cancelled")  # cancelled while it was starting
                    continue
                goal.wake.wait()  # set by the activation's next event, a cancel, close()
                goal.wake.clear()
                continue
            seq = event.seq
            if event.kind is EventKind.ENDED:
                return self._end(handle, goal, event)
            frames = event.frames
            now = time.monotonic()
            if event.kind is EventKind.STARTED or now - last_feedback >= self.period_s:
                last_feedback = now
                handle.publish_feedback(
                    ExecuteSkillAction.Feedback(
                        state=event.state.value,
                        frames=frames,
                        detections=event.detections or 0,
                        fps=float(event.fps or 0.0),
                    )
                )

    def _end(self, handle: Any, goal: _Goal, ended: ActivationEvent) -> Any:
        if ended.reason == "switch":  # a newer goal (any door) superseded it
            handle.abort()
            return self._result(SkillState.STOPPED.value, "switch", None, ended.frames)
        if goal.cancelled and self._cancel_requested(handle):
            handle.canceled()
        elif ended.reason == "deadline":
            handle.succeed()
        else:
            handle.abort()
        return self._result(
            ended.state.value, ended.reason, ended.error, ended.frames, ended.error_code
        )

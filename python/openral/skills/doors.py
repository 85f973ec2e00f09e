"""The planner's tools for a planner in another process: one JSON answer per call, never a crash.

:class:`PlannerTools` wraps one :class:`~openral.skills.SkillRunner` and is what the MCP server
(:mod:`openral.mcp`) and the ROS 2 doors (:mod:`openral.ros`) call. It offers the palette's tools
with the same JSON schemas (``ExecuteSkill``, ``CancelSkill``, ``SetDetectorQuery`` when an
open-vocabulary skill is offered) and two read-only ones:

- ``GetDetections``: the active skill's latest ``ObjectsMetadata`` as JSON, with its age in ms,
  optionally filtered by ``min_confidence`` and ``label``: "what do you see?"; with ``wait_s``,
  a skill that has produced nothing yet is waited for (its activation's first ``progress`` or
  ``ended`` event), up to that long;
- ``GetSkillStatus``: what runs, since when, how it is doing, which detectors are held.

Every call returns a :class:`ToolResult` whose ``data`` is a JSON object a model can act on:
``ok``, what happened, the runner's status, and on failure the error's ``code`` (one of
:data:`openral.errors.CODES`, to branch on), type, message, problems (one per bad argument) and
how to fix it (chosen by the code: :func:`openral.errors.fix_for`).

Example:
    >>> from openral.bus import CameraBus, Source
    >>> from openral.skills import SkillRegistry, SkillRunner
    >>> with CameraBus(Source.test_pattern(width=320, height=240, fps=10)) as bus:
    ...     with SkillRunner(bus, SkillRegistry.default()) as runner:
    ...         tools = PlannerTools(runner)
    ...         r = tools.call("ExecuteSkill", {"skill": "no-such-skill"})
    >>> r.ok, r.data["error"]["type"], r.data["error"]["code"]
    (False, 'ToolCallError', 'unknown_skill')
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from openral.errors import OpenralError, SkillError, ToolCallError, error_code, fix_for
from openral.schemas import DetectorManifest
from openral.schemas.robot import SENSOR_ID_PATTERN
from openral.skills.activation import ActivationHandle, EventKind
from openral.skills.goal import ActivationRequest, goal_keys
from openral.skills.palette import (
    CancelSkill,
    ToolSpec,
    decode_arguments,
    exclusion,
    validation_problems,
)
from openral.skills.router import SkillRouter
from openral.skills.runner import SkillRunner, SkillState, SkillStatus

__all__ = ["MAX_WAIT_S", "READ_TOOLS", "PlannerTools", "ToolResult", "error_answer"]

MAX_WAIT_S = 30.0
"""The longest ``GetDetections`` may wait for a first result."""


class _Read(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class GetDetections(_Read):
    """Arguments of ``GetDetections``."""

    min_confidence: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] | None = None
    label: Annotated[str, Field(min_length=1, max_length=200)] | None = None
    wait_s: Annotated[float, Field(ge=0.0, le=MAX_WAIT_S, allow_inf_nan=False)] | None = None
    camera: Annotated[str, Field(pattern=SENSOR_ID_PATTERN)] | None = None


class GetSkillStatus(_Read):
    """``GetSkillStatus`` takes no arguments."""


READ_TOOLS: dict[str, tuple[type[_Read], ToolSpec]] = {
    "GetDetections": (
        GetDetections,
        ToolSpec(
            name="GetDetections",
            description=(
                "What the active detector skill sees now: its latest detections (label, "
                "confidence 0..1, box x/y/width/height in camera pixels), the frame's capture "
                "time and the result's age in ms. Optional filters: min_confidence, label; "
                "wait_s: wait up to that long for a skill that has no result yet. "
                "Fails with a hint when no skill is active."
            ),
            parameters={
                "type": "object",
                "properties": {
                    "min_confidence": {
                        "type": "number",
                        "minimum": 0,
                        "maximum": 1,
                        "description": "Optional: only detections at least this confident.",
                    },
                    "label": {
                        "type": "string",
                        "minLength": 1,
                        "maxLength": 200,
                        "description": "Optional: only detections with this label.",
                    },
                    "wait_s": {
                        "type": "number",
                        "minimum": 0,
                        "maximum": MAX_WAIT_S,
                        "description": "Optional: wait up to this many seconds for the "
                        "running skill's first result.",
                    },
                    "camera": {
                        "type": "string",
                        "description": "Optional: the camera whose skill to ask; default: the "
                        "default camera.",
                    },
                },
                "required": [],
                "additionalProperties": False,
            },
        ),
    ),
    "GetSkillStatus": (
        GetSkillStatus,
        ToolSpec(
            name="GetSkillStatus",
            description=(
                "The skill runner's state: the active or last skill, running/stopped/failed, "
                "why it stopped, its last error, frames processed, results per second, the "
                "goal it runs with, which detectors are loaded, and the last activations with "
                "their timings."
            ),
            parameters={
                "type": "object",
                "properties": {},
                "required": [],
                "additionalProperties": False,
            },
        ),
    ),
}
"""The read-only tools the doors add to the palette: name → (argument model, spec)."""


@dataclass(frozen=True)
class ToolResult:
    """One tool call's answer.

    Attributes:
        ok: Whether the call did what it asked.
        data: A JSON object: ``ok``, ``tool``, what happened, ``status``; on failure ``error``
            with ``code``, ``type``, ``message``, ``problems`` and ``fix``.
    """

    ok: bool
    data: dict[str, Any]


def error_answer(e: BaseException, *, allow: str = "allow_noncommercial=True") -> dict[str, Any]:
    """The ``error`` object of a failed call: ``code``, ``type``, ``message``, ``problems`` and
    ``fix`` (chosen by the code); every door answers with it.

    Args:
        e: What was raised.
        allow: How this door lifts the licence guard, for ``licence_refused``'s fix.
    """
    code = error_code(e)
    return {
        "code": code,
        "type": type(e).__name__,
        "message": str(e),
        "problems": list(getattr(e, "problems", [])),
        "fix": fix_for(code, allow=allow),
    }


class PlannerTools:
    """The palette's tools plus ``GetDetections`` / ``GetSkillStatus`` over a robot's cameras.

    Args:
        runner: A :class:`~openral.skills.router.SkillRouter` (one runner per camera; calls
            name their ``camera``, the default camera unless they do) or one camera's
            :class:`~openral.skills.SkillRunner`.
        noncommercial_hint: How the licence guard is lifted where this door runs (e.g.
            ``"--allow-noncommercial"``), for the ``fix`` of a refused skill.
    """

    def __init__(
        self,
        runner: SkillRunner | SkillRouter,
        *,
        noncommercial_hint: str = "allow_noncommercial=True",
    ):
        self.router = runner if isinstance(runner, SkillRouter) else SkillRouter.of(runner)
        self.noncommercial_hint = noncommercial_hint

    @property
    def runner(self) -> SkillRunner:
        """The default camera's runner."""
        return self.router.runner()

    def specs(self) -> list[ToolSpec]:
        """Every tool offered: the palette's (as the registry is now), then the read tools
        (``GetDetections``'s ``camera`` an enum of the cameras)."""
        reads = [spec for _, spec in READ_TOOLS.values()]
        if self.router.lists_cameras:
            get = reads[0].to_dict()
            get["parameters"]["properties"]["camera"]["enum"] = self.router.cameras
            reads[0] = ToolSpec(**get)
        return [*self.router.palette.tools, *reads]

    def call(self, name: str, arguments: Mapping[str, Any] | str | None = None) -> ToolResult:
        """Carries out one call; bad calls and failures come back as ``ok: false``.

        The palette is built once per call and the call parsed and checked once (tool, skill,
        goal, deadline); the checked request goes to :meth:`SkillRunner.start` as it is.
        """
        try:
            if name in READ_TOOLS:
                return self._read(name, arguments)
            palette = self.router.palette
            if name not in palette.tool_names:
                offered = [*palette.tool_names, *READ_TOOLS]
                raise ToolCallError(
                    name, [f"unknown tool; offered: {', '.join(offered)}"], code="unknown_tool"
                )
            call = palette.check_call(name, arguments)
            if isinstance(call, ActivationRequest):
                activation = self.router.start(call)
                data = {
                    "did": f"activated {call.skill} on camera {activation.camera}: its "
                    "detections flow now",
                    "activation": activation.to_dict(),
                }
            elif isinstance(call, CancelSkill):
                data = self._cancel(call)
            else:
                cams = self.router.set_query(call.query, call.camera)
                data = {
                    "did": f"the detector on {', '.join(cams)} now looks for: {call.query}",
                    "cameras": cams,
                }
        except OpenralError as e:
            return self._failed(name, e)
        return ToolResult(True, {"ok": True, "tool": name, **data, "status": self.status()})

    def activate(self, arguments: Mapping[str, Any] | str | None) -> ActivationHandle:
        """``ExecuteSkill`` for a door that follows the activation itself (the ROS 2 action):
        parsed and checked once, then started.

        Raises:
            OpenralError: The call was refused (``unknown_skill``, ``invalid_goal``, ...) or
                the activation failed (see :meth:`SkillRunner.activate`).
        """
        call = self.router.palette.check_call("ExecuteSkill", arguments)
        if not isinstance(call, ActivationRequest):  # check_call("ExecuteSkill") gives one
            raise ToolCallError("ExecuteSkill", ["not an activation"], code="internal")
        return self.router.start(call)

    def _cancel(self, call: CancelSkill) -> dict[str, Any]:
        """``CancelSkill`` (on its camera, or every camera): what it did, and the ``ended``
        event of each activation it ended (``ended``: the first, as with one camera)."""
        ended = self.router.cancel(call.camera, skill=call.skill, reason=call.reason or "cancelled")
        if not ended:
            return {"did": "nothing was active"}
        stopped = ", ".join(f"{e.skill} on {e.camera}" for e in ended)
        if len(self.router.cameras) == 1:
            stopped = ended[0].skill
        return {
            "did": f"stopped {stopped}",
            "ended": ended[0].to_dict(),
            "ended_all": [e.to_dict() for e in ended],
        }

    def _read(self, name: str, arguments: Mapping[str, Any] | str | None) -> ToolResult:
        model, _ = READ_TOOLS[name]
        args = decode_arguments(name, arguments)
        try:
            parsed = model.model_validate(args)
        except ValidationError as exc:
            raise ToolCallError(name, validation_problems(exc)) from exc
        if isinstance(parsed, GetDetections):
            return self.detections(
                parsed.min_confidence, parsed.label, parsed.wait_s, camera=parsed.camera
            )
        return ToolResult(True, {"ok": True, "tool": name, "status": self.status()})

    def _failed(self, tool: str, e: OpenralError) -> ToolResult:
        error = error_answer(e, allow=self.noncommercial_hint)
        return ToolResult(
            False, {"ok": False, "tool": tool, "error": error, "status": self.status()}
        )

    def detections(
        self,
        min_confidence: float | None = None,
        label: str | None = None,
        wait_s: float | None = None,
        *,
        camera: str | None = None,
    ) -> ToolResult:
        """``GetDetections``: ``camera``'s (default: the default camera's) active skill's
        latest result, filtered (waiting up to ``wait_s`` for a running skill's first one)."""
        try:
            cam = self.router.camera(camera)
        except OpenralError as refused:
            return self._failed("GetDetections", refused)
        if wait_s:
            self._first_result(wait_s, cam)
        st = self.router.status(cam)
        latest = self.router.latest(cam) if st.state is SkillState.RUNNING else None
        if latest is None:
            running = st.state is SkillState.RUNNING
            why = (
                f"{st.skill} is running but has produced no result yet"
                if running
                else "no skill is active"
            )
            if len(self.router.cameras) > 1:
                why += f" on camera {cam}"
            e = SkillError(why, code="no_result_yet" if running else "no_active_skill")
            return self._failed("GetDetections", e)
        meta, at_ns = latest
        dets = [
            d.model_dump(mode="json")
            for d in meta.detections
            if (min_confidence is None or d.confidence >= min_confidence)
            and (label is None or d.label == label)
        ]
        return ToolResult(
            True,
            {
                "ok": True,
                "tool": "GetDetections",
                "skill": st.skill,
                "camera": cam,
                "model_id": meta.model_id,
                "sensor_id": meta.sensor_id,
                "frame_id": self.router.frame_id(cam) or meta.frame_id,
                "stamp_ns": meta.stamp_ns,
                "age_ms": round((time.monotonic_ns() - at_ns) / 1e6, 3),
                "count": len(dets),
                "detections": dets,
            },
        )

    def _first_result(self, timeout: float, camera: str) -> None:
        """Waits for ``camera``'s current activation's first result (a ``progress`` event) or
        its end."""
        act = self.router.current(camera)
        if act is None or act.ended is not None or self.router.latest(camera) is not None:
            return
        deadline = time.monotonic() + timeout
        seq = 0
        while (e := act.next_event(seq, max(0.0, deadline - time.monotonic()))) is not None:
            if e.kind is not EventKind.STARTED:
                return
            seq = e.seq

    def status(self) -> dict[str, Any]:
        """``GetSkillStatus`` / ``openral://status``: the default camera's runner and camera at
        the top (as with one camera), every camera's under ``cameras``."""
        cameras = {cam: self.camera_status(cam) for cam in self.router.cameras}
        return {
            **cameras[self.router.default],
            "default_camera": self.router.default,
            "cameras": cameras,
        }

    def camera_status(self, camera: str) -> dict[str, Any]:
        """One camera's runner status, its bus's state and its last activations."""
        try:
            bus = self.router.bus(camera)
        except OpenralError as e:  # the robot is restarting it
            state: dict[str, Any] = {"sensor_id": camera, "state": "failed", "last_error": str(e)}
        else:
            p = bus.policy.stats()
            state = {
                "source": bus.source_description,
                "sensor_id": bus.sensor_id,
                "state": bus.state,
                "policy_received": p.received,
                "policy_gaps": p.gaps,
                "policy_fps": p.fps,
                "branches": [b.name for b in bus.branches()],
            }
        return {
            **self.router.status(camera).to_dict(),
            "camera": state,
            "history": [a.to_dict() for a in self.router.history(camera)[-10:]],
        }

    def skills(self) -> dict[str, Any]:
        """``openral://skills``: every registered skill, whether it is offered, and why not."""
        from openral.detectors import select_tier

        out = []
        for m in self.router.registry.list():
            excluded = exclusion(m, self.router.allow_noncommercial)
            why = excluded.reason if excluded is not None else None
            entry: dict[str, Any] = {
                "name": m.name,
                "kind": m.kind,
                "version": m.version,
                "description": " ".join(m.description.split()),
                "offered": why is None,
                "license": m.license.model_dump(mode="json"),
            }
            if excluded is not None:
                entry["excluded_because"], entry["excluded_code"] = why, excluded.code
            if isinstance(m, DetectorManifest):
                tier, tier_why = select_tier(m)
                entry.update(
                    engine=str(m.resolved_engine),
                    tier=tier.value,
                    tier_reason=tier_why,
                    retargetable=m.is_retargetable,
                    labels=len(m.detector.resolved_labels),
                    goal_keys=list(goal_keys(m)),
                )
            out.append(entry)
        return {
            "skills": out,
            "errors": [str(e) for e in self.router.registry.errors],
            "active": _active(self.router.status()),
            "active_by_camera": {c: _active(st) for c, st in self.router.statuses().items()},
        }


def _active(st: SkillStatus) -> str | None:
    """The skill a status says runs, if one does."""
    return st.skill if st.state is SkillState.RUNNING else None

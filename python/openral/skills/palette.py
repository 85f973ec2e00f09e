"""The reasoner's tool palette: skills from the registry, offered as JSON-schema tools.

:func:`build_tool_palette` filters the registry to the skills the reasoner may run — ``role: s1``
(palette inclusion; a detector has no actuation authority) and through the licence guard
(``license.commercial_use`` true, unless ``allow_noncommercial``) — and offers three tools:

- ``ExecuteSkill``: activate a skill (for a detector: attach its tee branch and publish
  ``ObjectsMetadata``). ``skill`` is an enum of the palette's skills.
- ``CancelSkill``: deactivate the active skill (for a detector: detach its branch).
- ``SetDetectorQuery``: retarget the active open-vocabulary detector (ROS 2 peers do the same
  through the ``/openral/perception/detector_query`` topic). Offered only when a ``vlm_sidecar``
  skill is in the palette: that engine takes a free-text query at run time. ``zeroshot_hf``
  (OmDet-Turbo) is open-vocabulary too, but its vocabulary is fixed by its labels file and its text
  embeddings are computed once, so a query tool would promise something it cannot do.

The palette renders for any tool-calling API (:meth:`ToolPalette.to_openai`,
:meth:`ToolPalette.to_anthropic`, or the neutral :attr:`ToolPalette.tools`) and parses the
model's calls back with :meth:`ToolPalette.parse_call`, validated against this palette.

Example:
    >>> from openral.skills import SkillRegistry
    >>> palette = build_tool_palette(SkillRegistry.default())
    >>> [t.name for t in palette.tools]
    ['ExecuteSkill', 'CancelSkill']
    >>> palette.parse_call("ExecuteSkill", '{"skill": "nanodet-coco", "deadline_s": 30}')
    ... # doctest: +NORMALIZE_WHITESPACE
    ExecuteSkill(tool='ExecuteSkill', skill='nanodet-coco', goal_params_json=None,
                 deadline_s=30.0, camera=None)
"""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, field_validator

from openral.engines import names_where
from openral.errors import RequestRefused, ToolCallError
from openral.schemas import AnyManifest, DetectorManifest
from openral.schemas.robot import SENSOR_ID_PATTERN
from openral.skills.goal import (
    GOAL_KEYS,
    MAX_DEADLINE_S,
    MAX_QUERY_CHARS,
    ActivationRequest,
    bounded_json,
    goal_keys,
    parse_goal,
    query_problem,
)
from openral.skills.registry import SkillRegistry

__all__ = [
    "DETECTOR_QUERY_TOPIC",
    "AnyToolCall",
    "CancelSkill",
    "Exclusion",
    "ExecuteSkill",
    "ReasonerToolCall",
    "SetDetectorQuery",
    "ToolCallError",
    "ToolPalette",
    "ToolSpec",
    "build_tool_palette",
    "decode_arguments",
    "exclusion",
    "validation_problems",
]

DETECTOR_QUERY_TOPIC = "/openral/perception/detector_query"
"""The std_msgs/String topic that ``SetDetectorQuery`` publishes to."""

_SKILL_NAME = r"^[a-z0-9][a-z0-9-]*$"


class _Call(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    def arguments(self) -> dict[str, Any]:
        """The arguments as a model would send them (``tool`` and unset fields left out)."""
        return self.model_dump(exclude={"tool"}, exclude_none=True)


class ExecuteSkill(_Call):
    """Activate one skill of the palette.

    Attributes:
        skill: The skill's name.
        goal_params_json: Optional goal parameters, a JSON object in a string (a string keeps the
            tool schema closed, which strict tool-calling modes require).
        deadline_s: Optional: deactivate the skill after this many seconds.
        camera: Optional: the camera (sensor id) to run it on; default: the default camera.
    """

    tool: Literal["ExecuteSkill"] = "ExecuteSkill"
    skill: Annotated[str, Field(pattern=_SKILL_NAME)]
    goal_params_json: str | None = None
    deadline_s: Annotated[float, Field(gt=0, le=MAX_DEADLINE_S, allow_inf_nan=False)] | None = None
    camera: Annotated[str, Field(pattern=SENSOR_ID_PATTERN)] | None = None

    @field_validator("goal_params_json")
    @classmethod
    def _check_goal_params(cls, value: str | None) -> str | None:
        if value is not None:
            parsed = bounded_json(value, "goal_params_json")
            if not isinstance(parsed, dict):
                raise ValueError(
                    f"goal_params_json must be a JSON object, got {type(parsed).__name__}"
                )
        return value

    @property
    def goal_params(self) -> dict[str, Any]:
        """``goal_params_json`` decoded (empty when not given)."""
        if self.goal_params_json is None:
            return {}
        parsed: dict[str, Any] = bounded_json(self.goal_params_json, "goal_params_json")
        return parsed


class CancelSkill(_Call):
    """Deactivate the active skill.

    Attributes:
        skill: Optional: cancel only if this skill is the active one.
        reason: Optional: why, for the logs.
        camera: Optional: cancel on this camera only; ``None``: on every camera.
    """

    tool: Literal["CancelSkill"] = "CancelSkill"
    skill: Annotated[str, Field(pattern=_SKILL_NAME)] | None = None
    reason: Annotated[str, Field(max_length=500)] | None = None
    camera: Annotated[str, Field(pattern=SENSOR_ID_PATTERN)] | None = None


class SetDetectorQuery(_Call):
    """Retarget the open-vocabulary (VLM sidecar) detector.

    Attributes:
        query: What to look for, in free text (e.g. ``"red mug, bread knife"``).
        camera: Optional: retarget the skill of this camera only; ``None``: of every camera
            running an open-vocabulary skill.
    """

    tool: Literal["SetDetectorQuery"] = "SetDetectorQuery"
    query: Annotated[str, Field(min_length=1, max_length=MAX_QUERY_CHARS)]
    camera: Annotated[str, Field(pattern=SENSOR_ID_PATTERN)] | None = None

    @field_validator("query")
    @classmethod
    def _check_query(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("query must not be blank")
        if (why := query_problem(value)) is not None:
            raise ValueError(f"query: {why}")
        return value


ReasonerToolCall = Annotated[
    ExecuteSkill | CancelSkill | SetDetectorQuery, Field(discriminator="tool")
]
"""A parsed tool call; ``tool`` tells which."""

AnyToolCall = ExecuteSkill | CancelSkill | SetDetectorQuery

_CALL_ADAPTER: TypeAdapter[AnyToolCall] = TypeAdapter(ReasonerToolCall)


@dataclass(frozen=True)
class ToolSpec:
    """One tool, API-neutral.

    Attributes:
        name: The tool's name (``ExecuteSkill``, ...).
        description: What the tool does, for the model.
        parameters: JSON schema (an object schema) of the arguments.
    """

    name: str
    description: str
    parameters: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """``{"name", "description", "parameters"}`` (a deep copy)."""
        return {
            "name": self.name,
            "description": self.description,
            "parameters": copy.deepcopy(self.parameters),
        }


def _object_schema(properties: dict[str, Any], required: list[str]) -> dict[str, Any]:
    return {
        "type": "object",
        "properties": properties,
        "required": required,
        "additionalProperties": False,
    }


def _skill_line(m: AnyManifest) -> str:
    return f"- {m.name}: {' '.join(m.description.split())}"


class ToolPalette:
    """The tools offered to the reasoner, built by :func:`build_tool_palette`.

    Attributes:
        skills: Names of the skills ``ExecuteSkill`` may activate, sorted.
        query_skills: Names of the retargetable (``vlm_sidecar``) skills among them.
        excluded: Skill name → why it is not in the palette.
        allow_noncommercial: Whether the licence guard let non-commercial skills in.
        cameras: The robot's cameras (sensor ids) a call may name; empty: not known here.
        default_camera: The camera a call that names none runs on.
    """

    def __init__(
        self,
        manifests: list[AnyManifest],
        *,
        excluded: Mapping[str, Exclusion] | None = None,
        allow_noncommercial: bool = False,
        cameras: Sequence[str] = (),
        default_camera: str | None = None,
    ) -> None:
        """Offer tools for ``manifests`` (already filtered; use :func:`build_tool_palette`).

        Args:
            manifests: The skills to offer.
            excluded: Skills left out and why, as :func:`exclusion` gives it.
            allow_noncommercial: Recorded for display.
            cameras: The cameras a call may name (the ``camera`` argument's enum).
            default_camera: The camera a call that names none runs on (the first unless given).
        """
        self.cameras: tuple[str, ...] = tuple(cameras)
        self.default_camera = default_camera or (self.cameras[0] if self.cameras else None)
        self._manifests = {m.name: m for m in sorted(manifests, key=lambda m: m.name)}
        self.skills: tuple[str, ...] = tuple(self._manifests)
        self.query_skills: tuple[str, ...] = tuple(
            m.name
            for m in self._manifests.values()
            if isinstance(m, DetectorManifest) and m.is_retargetable
        )
        self._excluded: dict[str, Exclusion] = dict(excluded or {})
        self.excluded: dict[str, str] = {k: x.reason for k, x in self._excluded.items()}
        self.allow_noncommercial = allow_noncommercial
        self._tools = self._build_tools()

    @property
    def tools(self) -> list[ToolSpec]:
        """The tools, API-neutral: ExecuteSkill and CancelSkill (when any skill is offered), then
        SetDetectorQuery (when a retargetable skill is)."""
        return list(self._tools)

    @property
    def tool_names(self) -> tuple[str, ...]:
        """Names of the offered tools."""
        return tuple(t.name for t in self._tools)

    def manifest(self, skill: str) -> AnyManifest:
        """The manifest of an offered skill.

        Raises:
            ToolCallError: ``skill`` is not in the palette.
        """
        try:
            return self._manifests[skill]
        except KeyError:
            code, why = self._not_offered(skill)
            raise ToolCallError("ExecuteSkill", [why], code=code) from None

    def to_openai(self) -> list[dict[str, Any]]:
        """Tools in the OpenAI Chat Completions form: ``{"type": "function", "function": ...}``."""
        return [{"type": "function", "function": t.to_dict()} for t in self._tools]

    def to_anthropic(self) -> list[dict[str, Any]]:
        """Tools in the Anthropic Messages form: ``{"name", "description", "input_schema"}``."""
        return [
            {
                "name": t.name,
                "description": t.description,
                "input_schema": copy.deepcopy(t.parameters),
            }
            for t in self._tools
        ]

    def parse_call(
        self, name: str, arguments: Mapping[str, Any] | str | None = None
    ) -> ReasonerToolCall:
        """Parse a model's tool call and check it against this palette.

        Args:
            name: The tool name the model called.
            arguments: Its arguments: a mapping, or the JSON text most APIs deliver
                (``None`` or ``""`` mean no arguments).

        Returns:
            The call, as :class:`ExecuteSkill`, :class:`CancelSkill` or :class:`SetDetectorQuery`.

        Raises:
            ToolCallError: The tool is not offered, the arguments are not a JSON object, do not
                validate (missing, extra or mistyped fields), or name a skill not in the palette.
        """
        call = self._parse(name, arguments)
        if isinstance(call, ExecuteSkill):
            parse_goal(self._manifests[call.skill], call.goal_params, name)
        return call

    def _parse(self, name: str, arguments: Mapping[str, Any] | str | None) -> ReasonerToolCall:
        """The call validated against the palette's tools and skills (its goal not yet)."""
        if name not in self.tool_names:
            offered = ", ".join(self.tool_names) or "none"
            why = ""
            if name == "SetDetectorQuery":
                query_engines = names_where(lambda e: e.retargetable)
                why = f" (SetDetectorQuery needs a {query_engines} skill in the palette)"
            raise ToolCallError(
                name,
                [f"tool not offered{why}; this palette offers: {offered}"],
                code="unknown_tool",
            )
        args = decode_arguments(name, arguments)
        if "tool" in args:
            raise ToolCallError(name, ["tool: unknown field 'tool'"])
        try:
            call = _CALL_ADAPTER.validate_python({"tool": name, **args})
        except ValidationError as exc:
            raise ToolCallError(
                name, validation_problems(exc, skip=1), code=_validation_code(exc)
            ) from exc
        if (
            isinstance(call, ExecuteSkill | CancelSkill)
            and call.skill is not None
            and call.skill not in self._manifests
        ):
            code, why = self._not_offered(call.skill)
            raise ToolCallError(name, [f"skill: {why}"], code=code)
        camera = getattr(call, "camera", None)
        if camera is not None and self.cameras and camera not in self.cameras:
            raise ToolCallError(
                name,
                [f"camera: {camera!r} is not a camera here; cameras: {', '.join(self.cameras)}"],
                code="unknown_camera",
            )
        return call

    def check_call(
        self, name: str, arguments: Mapping[str, Any] | str | None = None
    ) -> ActivationRequest | CancelSkill | SetDetectorQuery:
        """:meth:`parse_call`, with an ``ExecuteSkill`` turned into the
        :class:`~openral.skills.goal.ActivationRequest` :meth:`SkillRunner.start` takes: parsed,
        looked up and checked here once, and not again.

        Raises:
            ToolCallError: As :meth:`parse_call`.
        """
        call = self._parse(name, arguments)
        if not isinstance(call, ExecuteSkill):
            return call
        manifest = self._manifests[call.skill]
        if not isinstance(manifest, DetectorManifest):  # exclusion() keeps these out
            raise ToolCallError(
                name, [f"skill: {call.skill} is not a detector"], code="skill_not_offered"
            )
        goal = parse_goal(manifest, call.goal_params, name)
        return ActivationRequest(manifest, goal, call.deadline_s, call.camera)

    def _not_offered(self, skill: str) -> tuple[str, str]:
        """Why ``skill`` cannot be called: its code (``unknown_skill``, or the exclusion's) and
        the problem in words."""
        code, why = self._excluded.get(skill, Exclusion(code="unknown_skill", reason=""))
        offered = ", ".join(self.skills) or "none"
        return (
            code,
            f"{skill!r} is not in the palette{f' ({why})' if why else ''}; offered: {offered}",
        )

    def _goal_keys(self) -> list[str]:
        """The goal keys any offered skill takes, in :data:`GOAL_KEYS` order."""
        keys = {k for m in self._manifests.values() for k in goal_keys(m)}
        return [k for k in GOAL_KEYS if k in keys]

    def _camera_property(self, what: str) -> dict[str, Any]:
        """The ``camera`` argument's schema: an enum of the robot's cameras where known."""
        prop: dict[str, Any] = {"type": "string"}
        if self.cameras:
            prop["enum"] = list(self.cameras)
        default = f"; default: {self.default_camera}" if self.default_camera else ""
        prop["description"] = f"Optional: {what}{default}."
        return prop

    def _build_tools(self) -> list[ToolSpec]:
        """ExecuteSkill and CancelSkill when any skill is offered, SetDetectorQuery when a
        retargetable one is."""
        if not self.skills:
            return []
        skill_enum = {"type": "string", "enum": list(self.skills)}
        tools = [self._execute_tool(skill_enum), self._cancel_tool(skill_enum)]
        if self.query_skills:
            tools.append(self._query_tool())
        return tools

    def _query_tool(self) -> ToolSpec:
        """SetDetectorQuery: retarget the active one of the retargetable skills."""
        return ToolSpec(
            name="SetDetectorQuery",
            description=(
                "Replace what the active open-vocabulary detector ("
                + ", ".join(self.query_skills)
                + ") looks for, from its next frame on. Use short noun phrases "
                "separated by commas, e.g. 'red mug, bread knife, drawer handle'. The "
                "detector must be active (ExecuteSkill first, or give the query in its "
                "goal_params_json); otherwise the call fails and nothing changes. ROS 2 "
                "nodes do the same by publishing std_msgs/String on "
                f"{DETECTOR_QUERY_TOPIC}."
            ),
            parameters=_object_schema(
                {
                    "query": {
                        "type": "string",
                        "minLength": 1,
                        "maxLength": MAX_QUERY_CHARS,
                        "description": "What to look for, in free text.",
                    },
                    "camera": self._camera_property(
                        "retarget this camera's skill only; omitted: every camera running an "
                        "open-vocabulary skill"
                    ),
                },
                ["query"],
            ),
        )

    def _execute_tool(self, skill_enum: dict[str, Any]) -> ToolSpec:
        """ExecuteSkill: the offered skills with their descriptions and the goal keys they take."""
        return ToolSpec(
            name="ExecuteSkill",
            description=(
                "Activate one rSkill. Activating a detector attaches it to the camera and "
                "starts publishing the objects it sees (ObjectsMetadata on "
                "/openral/perception/objects); detectors never move the robot. One skill is "
                "active at a time: activating another replaces it. Available skills:\n"
                + "\n".join(_skill_line(m) for m in self._manifests.values())
            ),
            parameters=_object_schema(
                {
                    "skill": {**skill_enum, "description": "Name of the skill to activate."},
                    "goal_params_json": {
                        "type": "string",
                        "description": (
                            "Optional goal parameters as a JSON object encoded in a string, "
                            'e.g. "{\\"max_fps\\": 2, \\"classes\\": [\\"cup\\"]}". Omit '
                            "for the skill's defaults. Keys: "
                            + "; ".join(f"{k}: {GOAL_KEYS[k]}" for k in self._goal_keys())
                            + ". Unknown keys are refused."
                        ),
                    },
                    "deadline_s": {
                        "type": "number",
                        "exclusiveMinimum": 0,
                        "maximum": MAX_DEADLINE_S,
                        "description": (
                            "Optional: deactivate the skill after this many seconds "
                            f"(at most {MAX_DEADLINE_S:g})."
                        ),
                    },
                    "camera": self._camera_property(
                        "the camera to run it on (one skill runs per camera: this replaces "
                        "that camera's skill only)"
                    ),
                },
                ["skill"],
            ),
        )

    def _cancel_tool(self, skill_enum: dict[str, Any]) -> ToolSpec:
        """CancelSkill: deactivate the active skill (optionally named, optionally on one
        camera)."""
        return ToolSpec(
            name="CancelSkill",
            description=(
                "Deactivate the active rSkill (a detector stops and detaches from the camera). "
                "Give skill to cancel only if that skill is the active one."
            ),
            parameters=_object_schema(
                {
                    "skill": {
                        **skill_enum,
                        "description": "Optional: the skill expected to be active.",
                    },
                    "reason": {
                        "type": "string",
                        "maxLength": 500,
                        "description": "Optional: why, for the logs.",
                    },
                    "camera": self._camera_property(
                        "cancel on this camera only; omitted: on every camera"
                    ),
                },
                [],
            ),
        )


def decode_arguments(name: str, arguments: Mapping[str, Any] | str | None) -> dict[str, Any]:
    """A tool call's arguments as a dict: a mapping, JSON text, or nothing (``None``, ``""``).

    Raises:
        ToolCallError: Not valid JSON, not an object, or names that are not strings.
    """
    if arguments is None:
        return {}
    if isinstance(arguments, str):
        if not arguments.strip():
            return {}
        try:
            decoded = bounded_json(arguments, "arguments")
        except RequestRefused as exc:
            raise ToolCallError(name, [str(exc)], code=exc.code) from None
    else:
        decoded = arguments
    if not isinstance(decoded, Mapping):
        raise ToolCallError(
            name, [f"arguments must be a JSON object, got {type(decoded).__name__}"]
        )
    if not all(isinstance(k, str) for k in decoded):
        raise ToolCallError(name, ["argument names must be strings"])
    if not isinstance(arguments, str):  # a mapping from an SDK: the same bounds as text
        try:
            text = json.dumps(decoded, default=repr)
        except (ValueError, RecursionError) as exc:  # a cycle, or nested past the stack
            raise ToolCallError(name, [f"arguments: {exc}"], code="json_too_deep") from None
        try:
            bounded_json(text, "arguments")
        except RequestRefused as exc:
            raise ToolCallError(name, [str(exc)], code=exc.code) from None
    return dict(decoded)


def _validation_code(exc: ValidationError) -> str:
    """The code of a tool call that failed validation: ``goal_params_json`` alone is the goal's
    fault (``invalid_goal``, or the JSON bound it broke: ``json_too_deep``, ``invalid_json``,
    ...), anything else the arguments' (``invalid_arguments``)."""
    # The discriminated union puts the tool's name first in every error location.
    errors = exc.errors()
    if not all(e["loc"][1:2] == ("goal_params_json",) for e in errors):
        return "invalid_arguments"
    refused = [e.get("ctx", {}).get("error") for e in errors]
    if len(refused) == 1 and isinstance(refused[0], RequestRefused):
        return refused[0].code
    return "invalid_goal"


def validation_problems(exc: ValidationError, skip: int = 0) -> list[str]:
    """One ``"<argument>: <what is wrong>"`` line per pydantic error (``skip`` leading location
    parts dropped)."""
    problems = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err["loc"][skip:]) or "arguments"
        if err["type"] == "extra_forbidden":
            message = f"unknown field {err['loc'][-1]!r}"
        elif err["type"] == "value_error" and "error" in err.get("ctx", {}):
            message = str(err["ctx"]["error"])
        else:
            message = err["msg"]
        problems.append(f"{loc}: {message}")
    return problems


class Exclusion(NamedTuple):
    """Why the palette leaves a skill out.

    Attributes:
        code: ``skill_not_offered`` (not a detector with ``role: s1``) or ``licence_refused``
            (its weights forbid commercial use and non-commercial skills are not allowed).
        reason: The same in words.
    """

    code: str
    reason: str


def exclusion(m: AnyManifest, allow_noncommercial: bool = False) -> Exclusion | None:
    """Why the palette leaves ``m`` out; ``None``: offered."""
    if not isinstance(m, DetectorManifest) or m.role != "s1":
        return Exclusion(code="skill_not_offered", reason="not role s1")
    if not m.license.commercial_use and not allow_noncommercial:
        licence = m.license.weights_license or m.license.spdx
        return Exclusion(
            code="licence_refused",
            reason=f"non-commercial licence ({licence}); offered only where non-commercial "
            "skills are allowed (allow_noncommercial=True, --allow-noncommercial on the command "
            "line)",
        )
    return None


def build_tool_palette(
    registry: SkillRegistry,
    allow_noncommercial: bool = False,
    *,
    cameras: Sequence[str] = (),
    default_camera: str | None = None,
) -> ToolPalette:
    """Build the reasoner's palette from the registry.

    A skill is offered when its manifest says ``role: s1`` (only detectors have a role today) and
    it passes the licence guard: ``license.commercial_use`` is true, or ``allow_noncommercial``.

    Args:
        registry: Where the skills come from (its current state; refresh it first if needed).
        allow_noncommercial: Offer skills whose licence forbids commercial use (research setups).
        cameras: The robot's cameras a call may name (``camera``: an enum of these).
        default_camera: The camera a call that names none runs on.

    Returns:
        The palette; :attr:`ToolPalette.excluded` says why each other skill is left out.
    """
    offered: list[AnyManifest] = []
    excluded: dict[str, Exclusion] = {}
    for m in registry.list():
        out = exclusion(m, allow_noncommercial)
        if out is None:
            offered.append(m)
        else:
            excluded[m.name] = out
    return ToolPalette(
        offered,
        excluded=excluded,
        allow_noncommercial=allow_noncommercial,
        cameras=cameras,
        default_camera=default_camera,
    )

"""A skill's goal parameters: what a planner may ask of a detector when it activates one.

``ExecuteSkill``'s ``goal_params_json`` (the same string through the in-process palette, the ROS 2
action and the MCP server) is parsed here against the skill's manifest, so every door accepts and
refuses exactly the same things:

- ``max_fps`` (number > 0, at most :data:`MAX_GOAL_FPS`): frames per second fed to the detector;
- ``score_threshold`` (number in 0..1): the confidence a detection needs (lower or higher than
  the manifest's default);
- ``classes`` (non-empty list of label names): report only these; a fixed-vocabulary detector
  names its labels, so an unknown one is refused;
- ``query`` (text): what a retargetable (``vlm_sidecar``) detector looks for, as
  ``SetDetectorQuery`` would set it.

Unknown keys and wrong types are a :class:`~openral.errors.ToolCallError` naming the key.

Example:
    >>> from openral.skills import SkillRegistry
    >>> m = SkillRegistry.default().get("nanodet-coco")
    >>> parse_goal(m, {"max_fps": 2, "classes": ["person", "cup"]})
    SkillGoal(max_fps=2.0, score_threshold=None, classes=('person', 'cup'), query=None)
    >>> parse_goal(m, {"fps": 2})
    Traceback (most recent call last):
    ...
    openral.errors.ToolCallError: ...goal_params_json.fps: unknown key; nanodet-coco takes ...
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from openral.errors import RequestRefused, ToolCallError
from openral.schemas import AnyManifest, DetectorManifest

__all__ = [
    "GOAL_KEYS",
    "MAX_DEADLINE_S",
    "MAX_GOAL_FPS",
    "MAX_JSON_CHARS",
    "MAX_JSON_DEPTH",
    "MAX_QUERY_CHARS",
    "MAX_QUERY_PHRASES",
    "ActivationRequest",
    "SkillGoal",
    "bounded_json",
    "check_deadline",
    "check_json",
    "goal_keys",
    "parse_goal",
    "query_problem",
]

MAX_DEADLINE_S = 86_400.0
"""The longest deadline a call may give (a day); beyond it, omit the deadline."""
MAX_GOAL_FPS = 240.0
"""The highest ``max_fps`` a goal may ask for."""
MAX_QUERY_CHARS = 1_000
"""The longest ``query`` a goal (or ``SetDetectorQuery``) may carry."""
MAX_QUERY_PHRASES = 32
"""The most comma-separated phrases a query may name."""
MAX_JSON_CHARS = 64 * 1024
"""The longest JSON text a tool call's arguments (or its ``goal_params_json``) may be."""
MAX_JSON_DEPTH = 16
"""The deepest nesting of arrays and objects a tool call's JSON may have."""

GOAL_KEYS: dict[str, str] = {
    "max_fps": "frames per second fed to the detector (number > 0)",
    "score_threshold": "confidence a detection needs, 0..1",
    "classes": "report only these labels (list of names)",
    "query": "what to look for, comma-separated phrases (open-vocabulary skills)",
}
"""Every goal key, with what it does (the tool description lists them)."""


@dataclass(frozen=True)
class SkillGoal:
    """A parsed goal; ``None`` keeps the skill's default.

    Attributes:
        max_fps: Frames per second fed to the detector.
        score_threshold: The confidence a detection needs.
        classes: Labels to report (others are dropped).
        query: What a retargetable detector looks for.
    """

    max_fps: float | None = None
    score_threshold: float | None = None
    classes: tuple[str, ...] | None = None
    query: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The keys that were given, JSON-ready."""
        return {
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in asdict(self).items()
            if v is not None
        }


@dataclass(frozen=True)
class ActivationRequest:
    """An ``ExecuteSkill`` call parsed and checked once (by :meth:`ToolPalette.check_call`):
    the offered skill's manifest, its goal and deadline, handed on to
    :meth:`SkillRunner.start` so nothing is parsed, looked up or checked again.

    Attributes:
        manifest: The skill's manifest (an offered detector).
        goal: Its parsed goal parameters.
        deadline_s: Seconds until it is deactivated, if given.
        camera: The camera (sensor id) it runs on; ``None``: the default camera.
    """

    manifest: DetectorManifest
    goal: SkillGoal = SkillGoal()
    deadline_s: float | None = None
    camera: str | None = None

    @property
    def skill(self) -> str:
        """The skill's name."""
        return self.manifest.name


def check_json(
    text: str,
    what: str,
    *,
    max_chars: int | None = MAX_JSON_CHARS,
    max_depth: int = MAX_JSON_DEPTH,
) -> None:
    """Refuses JSON text longer than ``max_chars`` characters (``None``: any length) or nested
    deeper than ``max_depth`` levels, in one pass and without decoding it, so a hostile text can
    neither exhaust the recursion limit nor the memory. Whether it is valid JSON is not checked.

    Raises:
        RequestRefused: Too long (code ``json_too_large``) or too deep (``json_too_deep``); the
            message names ``what``.
    """
    if max_chars is not None and len(text) > max_chars:
        raise RequestRefused(
            f"{what} is {len(text)} characters, at most {max_chars}", code="json_too_large"
        )
    depth = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > max_depth:
                raise RequestRefused(
                    f"{what} nests deeper than {max_depth} levels", code="json_too_deep"
                )
        elif ch in "]}":
            depth -= 1


def bounded_json(text: str, what: str) -> Any:
    """``json.loads(text)`` for text from a model or a peer: at most :data:`MAX_JSON_CHARS`
    characters and :data:`MAX_JSON_DEPTH` levels, checked first (:func:`check_json`).

    Raises:
        RequestRefused: Too long (code ``json_too_large``), too deep (``json_too_deep``), or not
            valid JSON (``invalid_json``); the message names ``what``. A ``ValueError`` too.
    """
    check_json(text, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise RequestRefused(f"{what} is not valid JSON: {exc}", code="invalid_json") from None


def query_problem(text: str) -> str | None:
    """What is wrong with a query's size (``None``: nothing): too long or too many phrases."""
    if len(text) > MAX_QUERY_CHARS:
        return f"{len(text)} characters, at most {MAX_QUERY_CHARS}"
    phrases = text.count(",") + 1
    if phrases > MAX_QUERY_PHRASES:
        return f"{phrases} phrases, at most {MAX_QUERY_PHRASES}"
    return None


def goal_keys(manifest: AnyManifest) -> tuple[str, ...]:
    """The goal keys ``manifest``'s skill takes."""
    if not isinstance(manifest, DetectorManifest):
        return ()
    if manifest.is_retargetable:
        return ("max_fps", "score_threshold", "query")
    return ("max_fps", "score_threshold", "classes")


def _number(key: str, value: Any, problems: list[str]) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        problems.append(f"goal_params_json.{key}: expected a number, got {type(value).__name__}")
        return None
    v = float(value)
    if not math.isfinite(v):
        problems.append(f"goal_params_json.{key}: {value} is not a finite number")
        return None
    return v


def check_deadline(deadline_s: Any, tool: str = "ExecuteSkill") -> float | None:
    """``deadline_s`` as a float, or ``None`` for none.

    Raises:
        ToolCallError: It is not a finite number in (0, :data:`MAX_DEADLINE_S`].
    """
    if deadline_s is None:
        return None
    problems: list[str] = []
    v = _number("deadline_s", deadline_s, problems)
    if v is not None and not 0.0 < v <= MAX_DEADLINE_S:
        problems.append(f"deadline_s: {v:g} is outside (0, {MAX_DEADLINE_S:g}] seconds")
    if problems:
        raise ToolCallError(tool, [p.removeprefix("goal_params_json.") for p in problems])
    return v


def parse_goal(
    manifest: AnyManifest, params: Mapping[str, Any] | None, tool: str = "ExecuteSkill"
) -> SkillGoal:
    """Checks ``params`` (``goal_params_json`` decoded) against what ``manifest``'s skill takes.

    Raises:
        ToolCallError: One problem per unknown key, wrong type or out-of-range value.
    """
    if not params:
        return SkillGoal()
    takes = goal_keys(manifest)
    problems: list[str] = []
    out: dict[str, Any] = {}
    for key, value in params.items():
        if key not in takes:
            why = ""
            if key == "query" and "classes" in takes:
                why = f" ({manifest.name}'s vocabulary is fixed: use classes to pick labels)"
            elif key == "classes" and "query" in takes:
                why = f" ({manifest.name} is open-vocabulary: use query to say what to look for)"
            problems.append(
                f"goal_params_json.{key}: unknown key{why}; {manifest.name} takes "
                + ", ".join(takes)
            )
            continue
        if key == "max_fps":
            v = _number(key, value, problems)
            if v is not None and not 0.0 < v <= MAX_GOAL_FPS:
                problems.append(f"goal_params_json.max_fps: {v:g} is outside (0, {MAX_GOAL_FPS:g}]")
            else:
                out[key] = v
        elif key == "score_threshold":
            v = _number(key, value, problems)
            if v is not None and not 0.0 <= v <= 1.0:
                problems.append(f"goal_params_json.score_threshold: {v:g} is outside 0..1")
            else:
                out[key] = v
        elif key == "classes":
            out[key] = _classes(manifest, value, problems)
        elif key == "query":
            if not isinstance(value, str) or not value.strip():
                problems.append("goal_params_json.query: expected non-blank text")
            elif (too_big := query_problem(value)) is not None:
                problems.append(f"goal_params_json.query: {too_big}")
            else:
                out[key] = value
    if problems:
        raise ToolCallError(tool, problems, code="invalid_goal")
    return SkillGoal(**{k: v for k, v in out.items() if v is not None})


def _classes(manifest: AnyManifest, value: Any, problems: list[str]) -> tuple[str, ...] | None:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        problems.append("goal_params_json.classes: expected a non-empty list of label names")
        return None
    assert isinstance(manifest, DetectorManifest)
    known = set(manifest.detector.resolved_labels)
    unknown = [v for v in value if v not in known]
    if unknown:
        sample = ", ".join(sorted(known)[:12])
        problems.append(
            f"goal_params_json.classes: {', '.join(map(repr, unknown))} not among "
            f"{manifest.name}'s {len(known)} labels (e.g. {sample})"
        )
        return None
    return tuple(dict.fromkeys(value))

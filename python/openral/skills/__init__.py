"""Skills for the reasoner: the registry of rSkill manifests and the tool palette built from it.

:class:`SkillRegistry` finds ``*/rskill.yaml`` under a list of folders (by default the bundled
``rskills/``, see :func:`default_skill_dirs`); :func:`build_tool_palette` turns the registry into
the tools a tool-calling LLM gets (``ExecuteSkill``, ``CancelSkill``, ``SetDetectorQuery``) and
parses its calls back (:meth:`ToolPalette.parse_call`).

Example:
    >>> from openral.skills import SkillRegistry, build_tool_palette
    >>> palette = build_tool_palette(SkillRegistry.default())
    >>> "nanodet-coco" in palette.skills, "locateanything-3b-nf4" in palette.skills
    (True, False)
    >>> call = palette.parse_call("ExecuteSkill", {"skill": "nanodet-coco"})
    >>> call.skill
    'nanodet-coco'
"""

from __future__ import annotations

from openral.skills.activation import ActivationEvent, ActivationHandle, EventKind
from openral.skills.goal import ActivationRequest
from openral.skills.palette import (
    DETECTOR_QUERY_TOPIC,
    AnyToolCall,
    CancelSkill,
    ExecuteSkill,
    ReasonerToolCall,
    SetDetectorQuery,
    ToolCallError,
    ToolPalette,
    ToolSpec,
    build_tool_palette,
)
from openral.skills.registry import RegistryChanges, SkillRegistry, default_skill_dirs
from openral.skills.router import SkillRouter
from openral.skills.runner import SkillRunner, SkillState, SkillStatus

__all__ = [
    "DETECTOR_QUERY_TOPIC",
    "ActivationEvent",
    "ActivationHandle",
    "ActivationRequest",
    "AnyToolCall",
    "CancelSkill",
    "EventKind",
    "ExecuteSkill",
    "ReasonerToolCall",
    "RegistryChanges",
    "SetDetectorQuery",
    "SkillRegistry",
    "SkillRouter",
    "SkillRunner",
    "SkillState",
    "SkillStatus",
    "ToolCallError",
    "ToolPalette",
    "ToolSpec",
    "build_tool_palette",
    "default_skill_dirs",
]

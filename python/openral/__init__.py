"""openral: the robot perception bus.

One GStreamer pipeline per camera owns the frames; consumers (detectors, policies) attach as tee
branches at run time and detach when done. See :mod:`openral.bus` to start.

The everyday API is here, loaded when first used (``import openral`` stays light)::

    from openral import BranchSpec, CameraBus, SkillRegistry, SkillRunner, Source
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from openral.errors import (
    BranchExists,
    BranchFailed,
    BranchNotAttached,
    BusError,
    CalibrationError,
    DetectorError,
    FrameError,
    GpuError,
    ManifestError,
    ManifestProblem,
    OpenralError,
    RecordingError,
    RosUnavailable,
    SidecarError,
    SkillError,
    SkillNotFound,
    SourceError,
    SpecError,
    ToolCallError,
)

if TYPE_CHECKING:
    from openral.bus import Branch, BranchSpec, CameraBus, Frame, Source
    from openral.detectors import CallbackSink, DetectorRunner, JsonlSink
    from openral.schemas import BBox, ObjectDetection2D, ObjectsMetadata
    from openral.skills import SkillRegistry, SkillRunner, SkillState, SkillStatus
    from openral.skills.doors import PlannerTools

__version__ = "0.1.0"

#: The everyday names and the module each comes from.
_EVERYDAY = {
    "Branch": "openral.bus",
    "BranchSpec": "openral.bus",
    "CameraBus": "openral.bus",
    "Frame": "openral.bus",
    "Source": "openral.bus",
    "CallbackSink": "openral.detectors",
    "DetectorRunner": "openral.detectors",
    "JsonlSink": "openral.detectors",
    "BBox": "openral.schemas",
    "ObjectDetection2D": "openral.schemas",
    "ObjectsMetadata": "openral.schemas",
    "SkillRegistry": "openral.skills",
    "SkillRunner": "openral.skills",
    "SkillState": "openral.skills",
    "SkillStatus": "openral.skills",
    "PlannerTools": "openral.skills.doors",
}


def __getattr__(name: str) -> Any:
    module = _EVERYDAY.get(name)
    if module is None:
        raise AttributeError(f"module 'openral' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EVERYDAY])


__all__ = [
    "BBox",
    "Branch",
    "BranchExists",
    "BranchFailed",
    "BranchNotAttached",
    "BranchSpec",
    "BusError",
    "CalibrationError",
    "CallbackSink",
    "CameraBus",
    "DetectorError",
    "DetectorRunner",
    "Frame",
    "FrameError",
    "GpuError",
    "JsonlSink",
    "ManifestError",
    "ManifestProblem",
    "ObjectDetection2D",
    "ObjectsMetadata",
    "OpenralError",
    "PlannerTools",
    "RecordingError",
    "RosUnavailable",
    "SidecarError",
    "SkillError",
    "SkillNotFound",
    "SkillRegistry",
    "SkillRunner",
    "SkillState",
    "SkillStatus",
    "Source",
    "SourceError",
    "SpecError",
    "ToolCallError",
    "__version__",
]

"""openral: the robot perception bus.

One GStreamer pipeline per camera owns the frames; consumers (detectors, policies) attach as tee
branches at run time and detach when done. See :mod:`openral.bus` to start.
"""

from __future__ import annotations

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

__version__ = "0.1.0"

__all__ = [
    "BranchExists",
    "BranchFailed",
    "BranchNotAttached",
    "BusError",
    "CalibrationError",
    "DetectorError",
    "FrameError",
    "GpuError",
    "ManifestError",
    "ManifestProblem",
    "OpenralError",
    "RecordingError",
    "RosUnavailable",
    "SidecarError",
    "SkillError",
    "SkillNotFound",
    "SourceError",
    "SpecError",
    "ToolCallError",
    "__version__",
]

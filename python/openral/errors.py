"""The openral exception hierarchy.

Every error openral raises derives from :class:`OpenralError`. The native extension maps each
variant of its core crates' error enums onto one of these classes (see
``crates/openral-py/src/errors.rs``), so Python code can catch precisely what it can handle.
"""

from __future__ import annotations

from dataclasses import dataclass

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
]


class OpenralError(Exception):
    """Root of every error raised by openral.

    Args:
        *args: The message (as for any exception).
        code: A stable, machine-readable reason (``weights_missing``, ``timeout``, ...) that
            callers and the planner's doors branch on; ``None`` when the class says it all.
            Errors from the Rust core carry theirs too.
    """

    code: str | None = None

    def __init__(self, *args: object, code: str | None = None):
        super().__init__(*args)
        if code is not None:
            self.code = code


class BusError(OpenralError):
    """A camera bus operation failed (pipeline, state change, branch plumbing)."""


class SourceError(BusError):
    """The camera source could not be opened or failed while streaming."""


class SpecError(BusError, ValueError):
    """A source or branch specification is invalid (format, size, rate, depth)."""


class FrameError(BusError, ValueError):
    """A frame pushed into the bus does not match the source's declared shape or dtype."""


class BranchNotAttached(BusError):
    """The branch is not (or no longer) attached to the bus."""


class BranchExists(BusError):
    """A branch with this name is already attached to the bus."""


class BranchFailed(BusError):
    """An element of the branch failed: the branch delivers nothing more (detach it; the bus
    and its other branches go on)."""


class CalibrationError(OpenralError, ValueError):
    """A camera calibration file is unreadable or invalid, or does not fit the images."""


class RecordingError(OpenralError):
    """An MCAP recording cannot be written or read (the ``record`` extra is missing, the file
    cannot be created, or it is not an MCAP file with images)."""


class RosUnavailable(OpenralError, ImportError):
    """ROS 2 (rclpy and its message packages) or ``openral_msgs`` cannot be imported here."""


class GpuError(OpenralError):
    """CUDA, NVRTC or a GPU surface operation failed, or no GPU is available."""


class DetectorError(OpenralError):
    """A detector could not be built or failed on a frame.

    Attributes:
        code: A stable snake_case code when the native layer raised it (``runtime_missing``,
            ``model_load``, ``model_mismatch``, ``bad_frame``, ``bad_argument``, ...).
    """

    code: str = "detector_error"


class SidecarError(DetectorError):
    """The VLM sidecar process could not be reached, timed out or answered badly."""


class SkillError(OpenralError):
    """A skill could not be activated, cancelled or parsed from a tool call."""


class ToolCallError(SkillError, ValueError):
    """A reasoner's tool call does not fit the palette (unknown tool or skill, bad arguments).

    Attributes:
        tool: The tool name the call used.
        problems: What is wrong, one entry per problem, each starting with the argument's name.
    """

    def __init__(self, tool: str, problems: list[str]) -> None:
        self.tool = tool
        self.problems = list(problems)
        super().__init__(f"bad call to tool {tool!r}: " + "; ".join(self.problems))


class SkillNotFound(SkillError, KeyError):
    """No skill of that name is in the registry."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable.
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True)
class ManifestProblem:
    """One problem found in a manifest.

    Attributes:
        loc: Dotted field path inside the manifest (``"detector.labels"``), or ``""`` for the file.
        code: A stable snake_case code (``"missing"``, ``"extra_forbidden"``, ``"bad_uri"``, ...).
        message: What is wrong, in words.
    """

    loc: str
    code: str
    message: str

    def __str__(self) -> str:
        where = self.loc or "<file>"
        return f"{where}: {self.message} [{self.code}]"


class ManifestError(OpenralError, ValueError):
    """A manifest could not be read or failed validation.

    The message names the file; :attr:`errors` lists every problem found.
    """

    def __init__(self, path: str, errors: list[ManifestProblem]) -> None:
        self.path = path
        self.errors = list(errors)
        lines = "\n".join(f"  - {e}" for e in self.errors)
        super().__init__(f"invalid manifest {path}: {len(self.errors)} problem(s)\n{lines}")

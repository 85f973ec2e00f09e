"""The openral exception hierarchy and its error codes.

Every error openral raises derives from :class:`OpenralError`. The native extension maps each
variant of its core crates' error enums onto one of these classes (see
``crates/openral-py/src/errors.rs``), so Python code can catch precisely what it can handle.

Every error also carries a stable snake_case ``.code`` (each class has a default, raise sites a
more specific one where it helps) that callers and the planner's doors branch on without parsing
English: the MCP and dashboard results, the ROS action's ``error_code`` and the command line's
last line all carry it. :data:`CODES` is the one table of them, with what each means, how to fix
it (:func:`fix_for`, the hint a planner gets) and the exit status of ``openral`` on it;
``docs/errors.md`` is generated from it (``python tools/error_codes.py``).

Example:
    >>> from openral.errors import SkillNotFound, CODES, error_code
    >>> e = SkillNotFound("no skill named 'x'")
    >>> e.code, error_code(ValueError("a bug")), int(CODES["unknown_skill"].exit)
    ('unknown_skill', 'internal', 2)
"""

from __future__ import annotations

import enum
import tomllib
from dataclasses import dataclass
from importlib import resources

__all__ = [
    "CODES",
    "BranchExists",
    "BranchFailed",
    "BranchNotAttached",
    "BusError",
    "CalibrationError",
    "DetectorError",
    "ErrorCode",
    "Exit",
    "FrameError",
    "GpuError",
    "ManifestError",
    "ManifestProblem",
    "ObservationIncomplete",
    "OpenralError",
    "RecordingError",
    "RequestRefused",
    "RobotConfigError",
    "RosUnavailable",
    "SidecarError",
    "SkillError",
    "SkillNotFound",
    "SourceError",
    "SpecError",
    "ToolCallError",
    "error_code",
    "error_code_table",
    "fix_for",
]


class OpenralError(Exception):
    """Root of every error raised by openral.

    Args:
        *args: The message (as for any exception).
        code: A stable, machine-readable reason (``weights_missing``, ``timeout``, ...) that
            callers and the planner's doors branch on, one of :data:`CODES`; the class's default
            when not given. Errors from the Rust core carry theirs too.
    """

    code: str = "error"

    def __init__(self, *args: object, code: str | None = None):
        super().__init__(*args)
        if code is not None:
            self.code = code


class BusError(OpenralError):
    """A camera bus operation failed (pipeline, state change, branch plumbing)."""

    code = "bus_error"


class SourceError(BusError):
    """The camera source could not be opened or failed while streaming."""

    code = "source_failed"


class SpecError(BusError, ValueError):
    """A source or branch specification is invalid (format, size, rate, depth)."""

    code = "invalid_spec"


class FrameError(BusError, ValueError):
    """A frame pushed into the bus does not match the source's declared shape or dtype."""

    code = "bad_frame"


class BranchNotAttached(BusError):
    """The branch is not (or no longer) attached to the bus."""

    code = "branch_not_attached"


class BranchExists(BusError):
    """A branch with this name is already attached to the bus."""

    code = "branch_exists"


class BranchFailed(BusError):
    """An element of the branch failed: the branch delivers nothing more (detach it; the bus
    and its other branches go on)."""

    code = "branch_failed"


class CalibrationError(OpenralError, ValueError):
    """A camera calibration file is unreadable or invalid, or does not fit the images."""

    code = "invalid_calibration"


class RecordingError(OpenralError):
    """An MCAP recording cannot be written or read (the ``record`` extra is missing, the file
    cannot be created, or it is not an MCAP file with images)."""

    code = "recording_error"


class RosUnavailable(OpenralError, ImportError):
    """ROS 2 (rclpy and its message packages) or ``openral_msgs`` cannot be imported here."""

    code = "ros_unavailable"


class GpuError(OpenralError):
    """CUDA, NVRTC or a GPU surface operation failed, or no GPU is available."""

    code = "gpu_error"


class DetectorError(OpenralError):
    """A detector could not be built or failed on a frame.

    Attributes:
        code: A stable snake_case code when the native layer raised it (``runtime_missing``,
            ``model_load``, ``model_mismatch``, ``bad_frame``, ``bad_argument``, ...).
    """

    code: str = "detector_error"


class SidecarError(DetectorError):
    """The VLM sidecar process could not be reached, timed out or answered badly."""

    code = "sidecar_error"


class SkillError(OpenralError):
    """A skill could not be activated, cancelled or parsed from a tool call."""

    code = "skill_error"


class ToolCallError(SkillError, ValueError):
    """A reasoner's tool call does not fit the palette (unknown tool or skill, bad arguments).

    Attributes:
        tool: The tool name the call used.
        problems: What is wrong, one entry per problem, each starting with the argument's name.
        code: ``invalid_arguments`` unless the raise site says more: ``unknown_tool``,
            ``unknown_skill``, ``licence_refused``, ``invalid_goal``, ``invalid_json``, ...
    """

    code = "invalid_arguments"

    def __init__(self, tool: str, problems: list[str], *, code: str | None = None) -> None:
        self.tool = tool
        self.problems = list(problems)
        super().__init__(f"bad call to tool {tool!r}: " + "; ".join(self.problems), code=code)


class SkillNotFound(SkillError, KeyError):
    """No skill of that name is in the registry."""

    code = "unknown_skill"

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable.
        return str(self.args[0]) if self.args else ""


class RequestRefused(OpenralError, ValueError):
    """A door refused a request before any tool ran: JSON text too large, too deep or not JSON;
    an HTTP body over its limit or not JSON; no or a wrong token; a page of another origin; too
    many calls. :attr:`code` says which (``json_too_deep``, ``body_too_large``, ...)."""

    code = "bad_request"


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
    #: The line of the file it is on (1-based), where the loader knows it.
    line: int | None = None

    def __str__(self) -> str:
        where = self.loc or "<file>"
        line = "" if self.line is None else f" (line {self.line})"
        return f"{where}: {self.message} [{self.code}]{line}"


class ObservationIncomplete(BusError):
    """An observation with ``on_missing="fail"`` lacked a camera after its timeout.

    Attributes:
        missing: Camera → why it is left out.
    """

    code = "observation_incomplete"

    def __init__(self, missing: dict[str, str]) -> None:
        self.missing = dict(missing)
        why = "; ".join(f"{k}: {v}" for k, v in self.missing.items())
        super().__init__(f"observation incomplete: {why}")


class _FileProblems(OpenralError, ValueError):
    """A YAML file of ours (a manifest, a robot file) that could not be read or failed
    validation: the message names the file, :attr:`errors` lists every problem found, each with
    its key path, its line and its own code."""

    code = "bad_request"
    #: What the file is, in the message ("manifest", "robot file").
    what = "file"
    #: The code when the only problem is that there is no file.
    missing_code = "file_not_found"

    def __init__(self, path: str, errors: list[ManifestProblem]) -> None:
        self.path = path
        self.errors = list(errors)
        lines = "\n".join(f"  - {e}" for e in self.errors)
        missing = bool(self.errors) and all(e.code == "file_not_found" for e in self.errors)
        super().__init__(
            f"invalid {self.what} {path}: {len(self.errors)} problem(s)\n{lines}",
            code=self.missing_code if missing else None,
        )


class ManifestError(_FileProblems):
    """A manifest could not be read or failed validation.

    The message names the file; :attr:`errors` lists every problem found, each with its own
    code (the manifest's fields, not the error's). :attr:`code` is ``manifest_not_found`` when
    the only problem is that there is no file, else ``invalid_manifest``.
    """

    code = "invalid_manifest"
    what = "manifest"
    missing_code = "manifest_not_found"


class RobotConfigError(_FileProblems):
    """A robot file (its cameras) could not be read or failed validation.

    The message names the file; :attr:`errors` lists every problem found, each with its key
    path, its line and its own code, as :class:`ManifestError` does for a manifest.
    """

    code = "invalid_robot_file"
    what = "robot file"


# -- the codes -------------------------------------------------------------------------------


class Exit(enum.IntEnum):
    """What ``openral`` exits with on an error, by kind (BSD ``sysexits.h`` where it has one;
    what each means: the end of ``docs/errors.md``)."""

    FAILED = 1
    USAGE = 2
    DATA = 65
    NO_INPUT = 66
    UNAVAILABLE = 69
    SOFTWARE = 70
    OS_ERROR = 71
    TEMPORARY = 75
    NO_PERMISSION = 77
    CONFIG = 78


@dataclass(frozen=True)
class ErrorCode:
    """One error code: what it means, how to fix it, what ``openral`` exits with.

    Attributes:
        code: The code (``unknown_skill``).
        area: Where it comes from (``doors``, ``skills``, ``bus``, ``detector``, ...).
        exit: The command line's exit status on it.
        meaning: What happened, in a sentence.
        fix: What to do about it (the ``fix`` a planner's door returns); ``{allow}`` stands for
            how this door lifts the licence guard.
    """

    code: str
    area: str
    exit: Exit
    meaning: str
    fix: str


def _read_codes() -> dict[str, ErrorCode]:
    """The table, from ``data/error_codes.toml`` (shipped in the package)."""
    text = resources.files("openral").joinpath("data/error_codes.toml").read_text("utf-8")
    rows = tomllib.loads(text)["code"]
    table = {
        r["code"]: ErrorCode(r["code"], r["area"], Exit[r["exit"]], r["meaning"], r["fix"])
        for r in rows
    }
    assert len(table) == len(rows), "an error code is listed twice"
    return table


CODES: dict[str, ErrorCode] = _read_codes()
"""Every error code openral raises (and its Rust core's): ``data/error_codes.toml``."""


def error_code(e: BaseException) -> str:
    """``e``'s code: an ``OpenralError``'s own (or its cause's, for a foreign error raised from
    one), else ``internal`` (an unexpected exception is a bug)."""
    for x in (e, e.__cause__):
        if isinstance(x, OpenralError):
            return x.code
    return "internal"


def fix_for(code: str, *, allow: str = "allow_noncommercial=True") -> str:
    """What to do about ``code`` (an unknown code gets ``error``'s hint).

    Args:
        code: The code.
        allow: How the door that answers lifts the licence guard (``--allow-noncommercial``).
    """
    row = CODES.get(code) or CODES["error"]
    return row.fix.replace("{allow}", allow)


def error_code_table() -> str:
    """``docs/errors.md``: every code as a Markdown table (``tools/error_codes.py`` writes it; a
    test checks the file matches)."""
    lines = [
        "# Error codes",
        "",
        "Generated from `openral.errors.CODES` by `python tools/error_codes.py`;",
        "`tests/test_errors.py` checks that it matches, that every code raised in",
        "`python/openral` or by the Rust core is here, and that every code here is raised.",
        "",
        "Every `OpenralError` carries one of these as `.code`; the MCP and dashboard results",
        "carry it as `error.code` (with `error.fix`, this table's fix), the ROS 2 action's",
        "result as `error_code`, and `openral` ends its last line with it and exits with the",
        "status below (`Exit` in `openral.errors`).",
        "",
        "| code | area | exit | meaning | fix |",
        "| --- | --- | --- | --- | --- |",
    ]
    for c in CODES.values():
        fix = c.fix.replace("{allow}", "--allow-noncommercial / allow_noncommercial=True")
        cells = (f"`{c.code}`", c.area, str(int(c.exit)), c.meaning, fix)
        lines.append("| " + " | ".join(x.replace("|", "\\|") for x in cells) + " |")
    lines += ["", "Exit statuses:", ""]
    lines += [f"- {int(x)} ({x.name.lower()}): {_EXIT_DOCS[x]}" for x in Exit]
    return "\n".join(lines) + "\n"


_EXIT_DOCS = {
    Exit.FAILED: "it started, then failed (the camera was lost, a skill or a detector failed)",
    Exit.USAGE: "a bad option, argument or name on the command line",
    Exit.DATA: "bad input data (a manifest, a calibration, a model, JSON)",
    Exit.NO_INPUT: "a file, folder or device that was named does not exist",
    Exit.UNAVAILABLE: "this host lacks something (an extra, ROS 2, a runtime, weights, a GPU)",
    Exit.SOFTWARE: "a bug in openral",
    Exit.OS_ERROR: "the system refused (an address in use or not of this host, a file)",
    Exit.TEMPORARY: "try again later (busy, rate-limited, no result yet)",
    Exit.NO_PERMISSION: "refused by policy (a non-commercial skill)",
    Exit.CONFIG: "a configuration refused (a non-loopback door without a strong token)",
}

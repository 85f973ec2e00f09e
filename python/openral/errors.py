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
from dataclasses import dataclass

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


class RobotConfigError(OpenralError, ValueError):
    """A robot file (its cameras) could not be read or failed validation.

    The message names the file; :attr:`errors` lists every problem found, each with its key
    path, its line and its own code, as :class:`ManifestError` does for a manifest.
    """

    code = "invalid_robot_file"

    def __init__(self, path: str, errors: list[ManifestProblem]) -> None:
        self.path = path
        self.errors = list(errors)
        lines = "\n".join(f"  - {e}" for e in self.errors)
        missing = bool(self.errors) and all(e.code == "file_not_found" for e in self.errors)
        super().__init__(
            f"invalid robot file {path}: {len(self.errors)} problem(s)\n{lines}",
            code="file_not_found" if missing else None,
        )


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


class ManifestError(OpenralError, ValueError):
    """A manifest could not be read or failed validation.

    The message names the file; :attr:`errors` lists every problem found, each with its own
    code (the manifest's fields, not the error's). :attr:`code` is ``manifest_not_found`` when
    the only problem is that there is no file, else ``invalid_manifest``.
    """

    code = "invalid_manifest"

    def __init__(self, path: str, errors: list[ManifestProblem]) -> None:
        self.path = path
        self.errors = list(errors)
        lines = "\n".join(f"  - {e}" for e in self.errors)
        missing = bool(self.errors) and all(e.code == "file_not_found" for e in self.errors)
        super().__init__(
            f"invalid manifest {path}: {len(self.errors)} problem(s)\n{lines}",
            code="manifest_not_found" if missing else None,
        )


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


_E = Exit
_ROWS: tuple[tuple[str, str, Exit, str, str], ...] = (
    # -- any area ---------------------------------------------------------------------------
    (
        "error",
        "any",
        _E.FAILED,
        "An error with no more specific code.",
        "read the message; a missing code is a bug worth reporting",
    ),
    (
        "internal",
        "any",
        _E.SOFTWARE,
        "A bug in openral: a panic in the Rust core or an unexpected exception.",
        "report it with the message (OPENRAL_DEBUG=1 makes the command line print the traceback)",
    ),
    (
        "bad_argument",
        "any",
        _E.USAGE,
        "A Python call's argument is out of range or of the wrong kind.",
        "correct the argument the message names",
    ),
    (
        "bad_option",
        "cli",
        _E.USAGE,
        "A command-line option's value is refused.",
        "correct the option the message names (openral COMMAND --help)",
    ),
    (
        "extra_missing",
        "any",
        _E.UNAVAILABLE,
        "An optional package (an extra of openral) is not installed.",
        "install the extra the message names, e.g. pip install 'openral[serve]'",
    ),
    (
        "closed",
        "any",
        _E.FAILED,
        "The object was closed and cannot be used again.",
        "make a new one",
    ),
    (
        "file_not_found",
        "any",
        _E.NO_INPUT,
        "A file that was named does not exist.",
        "check the path",
    ),
    (
        "cannot_write",
        "any",
        _E.OS_ERROR,
        "A file cannot be created or written.",
        "check the folder exists and is writable, and the disk has room",
    ),
    # -- the planner's doors ----------------------------------------------------------------
    (
        "unknown_tool",
        "doors",
        _E.USAGE,
        "The tool is not offered by this door.",
        "call one of the tools offered (MCP tools/list, ROS ListSkills, the palette)",
    ),
    (
        "invalid_arguments",
        "doors",
        _E.USAGE,
        "A tool call's arguments do not fit its input schema: a missing, unknown or mistyped "
        "field, a deadline out of range.",
        "correct the arguments named in problems (see the tool's input schema) and retry",
    ),
    (
        "invalid_goal",
        "doors",
        _E.USAGE,
        "goal_params_json names a key the skill does not take, or a value it refuses.",
        "correct the goal keys named in problems (ExecuteSkill's schema lists them) and retry",
    ),
    (
        "invalid_json",
        "doors",
        _E.DATA,
        "A tool call's arguments or a body are not valid JSON.",
        "send one JSON object",
    ),
    (
        "json_too_large",
        "doors",
        _E.DATA,
        "A tool call's JSON is longer than its bound (MAX_JSON_CHARS).",
        "send shorter arguments",
    ),
    (
        "json_too_deep",
        "doors",
        _E.DATA,
        "A tool call's JSON nests deeper than its bound (MAX_JSON_DEPTH).",
        "send flatter arguments",
    ),
    (
        "no_active_skill",
        "doors",
        _E.FAILED,
        "GetDetections was asked while no skill runs.",
        "call ExecuteSkill with a detector skill, then GetDetections",
    ),
    (
        "no_result_yet",
        "doors",
        _E.TEMPORARY,
        "The active skill has produced no result yet.",
        "retry in a moment",
    ),
    (
        "no_runner",
        "doors",
        _E.FAILED,
        "This door has no skill runner behind it (a dashboard started without one).",
        "start the door with a SkillRunner",
    ),
    (
        "rate_limited",
        "doors",
        _E.TEMPORARY,
        "Too many tool calls from this client in too short a time.",
        "wait the seconds the answer names (Retry-After), then retry",
    ),
    (
        "body_too_large",
        "doors",
        _E.DATA,
        "An HTTP request's body is over the door's limit (refused before it is read).",
        "send a smaller body (the answer names the limit)",
    ),
    (
        "unsupported_media_type",
        "doors",
        _E.USAGE,
        "A tool call over HTTP was not sent as application/json.",
        "send the arguments as a JSON object with Content-Type: application/json",
    ),
    (
        "unauthorized",
        "doors",
        _E.USAGE,
        "The door needs a token and the request carried none or another one.",
        "send Authorization: Bearer TOKEN (or open the page as /?token=TOKEN); the token is "
        "printed when the door starts, or was given with --token / OPENRAL_TOKEN",
    ),
    (
        "cross_origin",
        "doors",
        _E.USAGE,
        "A request that changes state came from a page of another origin.",
        "call the door from its own page, or from a program (which sends no Origin)",
    ),
    (
        "token_required",
        "doors",
        _E.CONFIG,
        "A door was asked to listen on an address other than loopback without a token.",
        "give a token (--token or OPENRAL_TOKEN; the command line makes one when none is given) "
        "or listen on 127.0.0.1",
    ),
    (
        "weak_token",
        "doors",
        _E.CONFIG,
        "The token given is too short to guess-proof the door.",
        "use a longer token (at least MIN_TOKEN_CHARS characters), or let openral make one",
    ),
    (
        "bad_address",
        "doors",
        _E.USAGE,
        "An address to listen on is not [HOST:]PORT.",
        "give PORT, HOST:PORT or [IPv6]:PORT, e.g. 8080 or 0.0.0.0:8080",
    ),
    (
        "address_in_use",
        "doors",
        _E.OS_ERROR,
        "The address to listen on is in use.",
        "stop what listens there, or pick another port (0: any free one)",
    ),
    (
        "address_unavailable",
        "doors",
        _E.OS_ERROR,
        "The address cannot be listened on: not an address of this host, or not permitted.",
        "listen on 127.0.0.1, 0.0.0.0 or an address of this host, on a port above 1023",
    ),
    # -- skills -----------------------------------------------------------------------------
    (
        "skill_error",
        "skills",
        _E.FAILED,
        "A skill operation failed (no more specific code).",
        "read the message; the previous state is kept (see the status)",
    ),
    (
        "unknown_skill",
        "skills",
        _E.USAGE,
        "No skill of that name is registered here.",
        "use a name ListSkills, ExecuteSkill's schema or `openral skills list` gives",
    ),
    (
        "skill_not_offered",
        "skills",
        _E.USAGE,
        "The skill exists but is not offered to a planner (not a detector with role s1).",
        "activate a skill of the palette",
    ),
    (
        "licence_refused",
        "skills",
        _E.NO_PERMISSION,
        "The skill's weights forbid commercial use and non-commercial skills are not allowed here.",
        "pick a skill whose licence allows commercial use, or allow non-commercial skills where "
        "this door runs ({allow})",
    ),
    (
        "not_active",
        "skills",
        _E.FAILED,
        "CancelSkill named a skill that is not the active one; nothing was cancelled.",
        "cancel without naming a skill, or name the one GetSkillStatus reports",
    ),
    (
        "query_unsupported",
        "skills",
        _E.USAGE,
        "A query needs an active open-vocabulary (vlm_sidecar) skill.",
        "activate a vlm_sidecar skill first, or give the query in its goal_params_json",
    ),
    (
        "busy",
        "skills",
        _E.TEMPORARY,
        "Another activation is still starting its detector (a model loading); nothing changed.",
        "retry once it runs or has failed (GetSkillStatus says which), or cancel it then",
    ),
    (
        "camera_lost",
        "skills",
        _E.FAILED,
        "The camera delivers no frames: its source failed or ended, or the bus was stopped.",
        "check the camera (the status's camera.state); restart with a --source that works",
    ),
    (
        "activation_failed",
        "skills",
        _E.FAILED,
        "The skill could not start here, for a reason without a more specific code.",
        "read the message; try another skill",
    ),
    (
        "invalid_manifest",
        "skills",
        _E.DATA,
        "An rSkill manifest failed to load; its errors list each problem with its field.",
        "fix the fields named (openral skills validate PATH)",
    ),
    (
        "manifest_not_found",
        "skills",
        _E.NO_INPUT,
        "There is no rskill.yaml where one was named.",
        "name a skill folder, an rskill.yaml, or a registered skill",
    ),
    # -- the camera bus (the Rust core's teebus::Error) ------------------------------------
    ("bus_error", "bus", _E.FAILED, "A camera bus operation failed.", "read the message"),
    (
        "gstreamer_init",
        "bus",
        _E.UNAVAILABLE,
        "GStreamer could not be initialised.",
        "install GStreamer (make system installs the Debian packages)",
    ),
    (
        "invalid_spec",
        "bus",
        _E.USAGE,
        "A source or branch specification is invalid (format, size, rate, depth, name).",
        "correct the value the message names",
    ),
    (
        "source_failed",
        "bus",
        _E.FAILED,
        "The camera source could not be opened, or failed while streaming.",
        "check the source (a URI that answers, a device that works, a file that decodes)",
    ),
    (
        "source_not_found",
        "bus",
        _E.NO_INPUT,
        "The source names a file, folder, device or recording that does not exist.",
        "check the path; --source takes default, test[:WxH@FPS], v4l2:DEV, images:DIR[@FPS], a "
        "URI or a file",
    ),
    (
        "bad_frame",
        "bus",
        _E.DATA,
        "A frame does not match what it must be (its source's shape, the detector's input).",
        "push frames of the declared size, format and dtype",
    ),
    (
        "branch_not_attached",
        "bus",
        _E.FAILED,
        "The branch is not (or no longer) attached.",
        "attach a new branch",
    ),
    (
        "branch_exists",
        "bus",
        _E.FAILED,
        "A branch with this name is already attached.",
        "detach it first, or name the new one differently",
    ),
    (
        "branch_failed",
        "bus",
        _E.FAILED,
        "An element of the branch failed; it delivers nothing more (the bus goes on).",
        "detach it and attach a new one",
    ),
    (
        "missing_element",
        "bus",
        _E.UNAVAILABLE,
        "A GStreamer element is not installed.",
        "install the Debian package the message names",
    ),
    (
        "bad_state",
        "bus",
        _E.FAILED,
        "The operation is not valid in the bus's current state.",
        "start the bus first, or make a new one",
    ),
    (
        "cuda_unavailable",
        "bus",
        _E.UNAVAILABLE,
        "CUDA memory was asked for and cannot be had here.",
        "use memory system, or a host with an NVIDIA driver and GStreamer's CUDA elements",
    ),
    ("gstreamer", "bus", _E.FAILED, "A GStreamer call failed.", "read the message"),
    # -- a robot's cameras (openral.robot, openral.observe) ----------------------------------
    (
        "invalid_robot_file",
        "robot",
        _E.CONFIG,
        "A robot file failed to load; its errors list each problem with its key and line.",
        "fix the keys named (openral doctor --config FILE checks the file and each camera)",
    ),
    (
        "observation_incomplete",
        "robot",
        _E.TEMPORARY,
        "An observation asked to fail when a camera is missing found one missing or stale.",
        "look at the cameras named (Robot.status()); or observe with on_missing='omit'",
    ),
    # -- GPU (nvmm::Error) ------------------------------------------------------------------
    ("gpu_error", "gpu", _E.FAILED, "A GPU operation failed.", "read the message"),
    (
        "no_driver",
        "gpu",
        _E.UNAVAILABLE,
        "No CUDA driver or device here.",
        "run on a host with an NVIDIA GPU and driver, or use the CPU tier",
    ),
    (
        "nvrtc_missing",
        "gpu",
        _E.UNAVAILABLE,
        "NVRTC (the CUDA compiler library) is not found.",
        "pip install nvidia-cuda-nvrtc, or set OPENRAL_NVRTC to libnvrtc.so.13",
    ),
    (
        "compile_failed",
        "gpu",
        _E.FAILED,
        "A kernel or a torch.compile graph did not compile.",
        "read the compiler's log in the message; use the default (uncompiled) engine",
    ),
    ("cuda", "gpu", _E.FAILED, "A CUDA call failed.", "read the message"),
    (
        "bad_surface",
        "gpu",
        _E.DATA,
        "A GPU frame's memory is not what it claims.",
        "attach a CUDA branch of a supported format",
    ),
    (
        "unsupported",
        "gpu",
        _E.UNAVAILABLE,
        "This GPU or format is not supported.",
        "use a supported format (the message lists them) or the CPU tier",
    ),
    # -- detectors (detect::Error and the Python tiers) -----------------------------------
    (
        "detector_error",
        "detector",
        _E.FAILED,
        "A detector failed (no more specific code).",
        "read the message; try another skill",
    ),
    (
        "runtime_missing",
        "detector",
        _E.UNAVAILABLE,
        "No ONNX Runtime library can be loaded.",
        "pip install 'openral[cpu]' (or [gpu]); openral doctor shows what is found",
    ),
    (
        "runtime_too_old",
        "detector",
        _E.UNAVAILABLE,
        "The ONNX Runtime found is too old.",
        "upgrade onnxruntime (the message names the minimum)",
    ),
    (
        "runtime_load",
        "detector",
        _E.UNAVAILABLE,
        "The ONNX Runtime library does not load.",
        "reinstall onnxruntime; openral doctor shows which library is tried",
    ),
    (
        "runtime_conflict",
        "detector",
        _E.UNAVAILABLE,
        "Another ONNX Runtime library is already loaded in this process.",
        "use one onnxruntime package per venv (unset ORT_DYLIB_PATH or match it)",
    ),
    (
        "model_load",
        "detector",
        _E.DATA,
        "The model file does not load.",
        "check the weights file the manifest names",
    ),
    (
        "model_mismatch",
        "detector",
        _E.DATA,
        "The model's inputs or outputs are not what the manifest says.",
        "fix the manifest's detector contract or use the matching model",
    ),
    (
        "model_invalid",
        "detector",
        _E.DATA,
        "The model graph is not a valid ONNX model.",
        "re-export the model",
    ),
    (
        "unsupported_op",
        "detector",
        _E.DATA,
        "The model uses an operator this engine lacks.",
        "use ONNX Runtime's engine for this model",
    ),
    (
        "unsupported_opset",
        "detector",
        _E.DATA,
        "The model's opset is outside what is supported.",
        "re-export the model at a supported opset",
    ),
    (
        "unsupported_attribute",
        "detector",
        _E.DATA,
        "An operator's attribute is not supported by this engine.",
        "use ONNX Runtime's engine for this model",
    ),
    (
        "unsupported_type",
        "detector",
        _E.DATA,
        "A tensor type is not supported by this engine.",
        "use ONNX Runtime's engine for this model",
    ),
    (
        "dynamic_shape",
        "detector",
        _E.DATA,
        "The model has a shape the engine needs fixed.",
        "re-export with fixed input sizes",
    ),
    (
        "bad_config",
        "detector",
        _E.DATA,
        "A detector's configuration is refused.",
        "correct the value the message names",
    ),
    (
        "bad_output",
        "detector",
        _E.FAILED,
        "The model's output cannot be decoded.",
        "check the manifest's output format for this model",
    ),
    ("inference", "detector", _E.FAILED, "Running the model failed.", "read the message"),
    (
        "weights_missing",
        "detector",
        _E.UNAVAILABLE,
        "The skill's weights are not on this host.",
        "fetch the weights the manifest names (its README says how) or pick another skill",
    ),
    (
        "engine_unavailable",
        "detector",
        _E.UNAVAILABLE,
        "No engine for this tier can run here (ONNX Runtime's GPU providers, torch).",
        "install what the message names, or use the CPU tier",
    ),
    (
        "tier_unavailable",
        "detector",
        _E.UNAVAILABLE,
        "The tier asked for cannot run here.",
        "openral doctor says which tier each skill gets and why",
    ),
    (
        "bad_query",
        "detector",
        _E.USAGE,
        "The query names nothing to look for.",
        "give short noun phrases separated by commas",
    ),
    # -- the VLM sidecar (SidecarError, and its protocol's codes) -------------------------
    (
        "sidecar_error",
        "sidecar",
        _E.FAILED,
        "The sidecar failed (no more specific code).",
        "read the message",
    ),
    (
        "sidecar_missing",
        "sidecar",
        _E.UNAVAILABLE,
        "The sidecar's venv is not provisioned.",
        "openral sidecar provision",
    ),
    (
        "lock_missing",
        "sidecar",
        _E.NO_INPUT,
        "The sidecar's lock file cannot be read.",
        "check --lock, or use the bundled lock",
    ),
    (
        "bad_lock",
        "sidecar",
        _E.DATA,
        "The lock file has an entry not pinned with hashes.",
        "pin every requirement with --hash",
    ),
    (
        "provision_failed",
        "sidecar",
        _E.FAILED,
        "Provisioning the sidecar's venv failed.",
        "read pip's output in the message and retry",
    ),
    (
        "bad_weights",
        "sidecar",
        _E.DATA,
        "The sidecar's model folder is not usable.",
        "point --model at a folder with the model's files",
    ),
    (
        "unpinned_revision",
        "sidecar",
        _E.DATA,
        "Remote code from a Hub repo without a 40-hex commit revision is refused.",
        "give --revision a commit, or --no-trust-remote-code",
    ),
    (
        "crashed",
        "sidecar",
        _E.FAILED,
        "The sidecar process died repeatedly.",
        "read its log; openral sidecar serve runs it in the foreground",
    ),
    (
        "timeout",
        "sidecar",
        _E.FAILED,
        "The sidecar did not answer in time.",
        "raise the timeout or lower the rate; a first request loads the model",
    ),
    (
        "unreachable",
        "sidecar",
        _E.FAILED,
        "No sidecar answers at the endpoint.",
        "start one (openral sidecar serve) or let the client spawn it",
    ),
    (
        "start_failed",
        "sidecar",
        _E.FAILED,
        "The sidecar process could not be started.",
        "check the sidecar's Python (openral sidecar provision)",
    ),
    (
        "malformed",
        "sidecar",
        _E.FAILED,
        "A sidecar message is not a valid frame.",
        "run matching openral versions on both sides",
    ),
    (
        "version_mismatch",
        "sidecar",
        _E.FAILED,
        "The sidecar speaks another protocol version.",
        "run matching openral versions on both sides",
    ),
    (
        "bad_request",
        "sidecar",
        _E.DATA,
        "A request is missing a field or has a wrong one.",
        "read the message",
    ),
    (
        "unknown_op",
        "sidecar",
        _E.FAILED,
        "The sidecar does not know the operation.",
        "run matching openral versions on both sides",
    ),
    (
        "message_too_large",
        "sidecar",
        _E.DATA,
        "A message is over the size bound.",
        "send smaller frames, or raise --max-message-bytes on both sides",
    ),
    (
        "response_too_large",
        "sidecar",
        _E.FAILED,
        "The sidecar's answer is over the size bound.",
        "raise --max-message-bytes on both sides",
    ),
    (
        "image_too_large",
        "sidecar",
        _E.DATA,
        "An image is larger than the bound.",
        "send smaller images",
    ),
    (
        "bad_image",
        "sidecar",
        _E.DATA,
        "An image is not what its encoding says.",
        "send JPEG or rgb8 images of the declared size",
    ),
    (
        "model_error",
        "sidecar",
        _E.FAILED,
        "The sidecar's model failed on a request.",
        "read the message",
    ),
    (
        "bad_endpoint",
        "sidecar",
        _E.USAGE,
        "The sidecar endpoint is not usable.",
        "give ipc:///absolute/path or tcp://127.0.0.1:PORT",
    ),
    (
        "not_a_socket",
        "sidecar",
        _E.FAILED,
        "The ipc path exists and is not a socket.",
        "remove it or pick another path",
    ),
    (
        "endpoint_in_use",
        "sidecar",
        _E.OS_ERROR,
        "Another sidecar listens on the endpoint.",
        "stop it, or pick another endpoint",
    ),
    # -- ROS 2, recording, calibration ----------------------------------------------------
    (
        "ros_unavailable",
        "ros",
        _E.UNAVAILABLE,
        "ROS 2 or the openral_msgs interface package cannot be imported here.",
        "pip install 'openral[ros]', then make ros",
    ),
    (
        "bad_ros_arguments",
        "ros",
        _E.USAGE,
        "rclpy refused the arguments after --ros-args.",
        "correct the ROS arguments (remappings, -p name:=value, --params-file)",
    ),
    (
        "ros_not_running",
        "ros",
        _E.FAILED,
        "The ROS bridge is not running.",
        "start it (start_ros) before publishing",
    ),
    ("recording_error", "recording", _E.FAILED, "A recording failed.", "read the message"),
    (
        "invalid_calibration",
        "calibration",
        _E.DATA,
        "A calibration file is not a valid camera_calibration YAML, or does not fit the images.",
        "give the camera_calibration YAML of this camera at this image size",
    ),
)
CODES: dict[str, ErrorCode] = {row[0]: ErrorCode(*row) for row in _ROWS}
"""Every error code openral raises (and its Rust core's), in one table."""
assert len(CODES) == len(_ROWS), "an error code is listed twice"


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

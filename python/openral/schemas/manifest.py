"""rSkill manifest models: what an ``rskill.yaml`` may say, checked by pydantic.

:data:`RSkillManifest` is a discriminated union on ``kind``:

- ``vla`` (:class:`VlaManifest`): a policy; requires ``model_family``, ``weights_uri`` and an
  :class:`ActionContract`.
- ``ros_action`` (:class:`RosActionManifest`): an action-server-shaped skill; carries no weights.
- ``detector`` (:class:`DetectorManifest`): an object detector that publishes ``ObjectsMetadata``
  and returns no action; forbids ``model_family`` and ``action``.

Every model forbids unknown fields and is strict about types (``"416"`` is not an int). Rules that
span several fields (engine versus runtime, scores versus threshold) are checked after the fields
and reported with the path of the field to fix. Problems come back as pydantic errors whose
``type`` is a stable snake_case code (``bad_uri``, ``incompatible``, ...); :mod:`.loader` turns
them into :class:`openral.ManifestError`.

Relative paths in a manifest (weights, labels file) resolve against the skill folder, which the
loader passes in the validation context (``{"skill_dir": Path}``) and which each manifest keeps
as :attr:`~_ManifestBase.skill_dir` (not a field: it is neither read from YAML nor serialised).

A skill folder may come from a third party, so the files it names are checked (see
:mod:`.files`): a labels file must be a regular file that stays inside the skill folder once
symlinks are resolved, within :data:`~.files.MAX_LABELS_FILE_BYTES`; a relative weights path
must likewise resolve inside the folder and be a regular file (or a model folder), while an
absolute weights path is the manifest's explicit choice of a place on this machine and may be
anywhere, but is still refused when it is a FIFO, a device or oversized. The ``name`` must make
a valid tee branch name (:data:`DETECTOR_BRANCH_PREFIX` + name, by ``BranchSpec``'s rule), and
``sidecar.trust_remote_code`` needs a ``weights_uri`` pinned to a commit
(``hf://org/repo@<40-hex commit>``, see :attr:`HfRef.is_pinned`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, Self, get_args
from urllib.parse import unquote

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PositiveFloat,
    PositiveInt,
    PrivateAttr,
    StringConstraints,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic.functional_validators import ModelWrapValidatorHandler
from pydantic_core import InitErrorDetails, PydanticCustomError

from openral.errors import ManifestError, ManifestProblem
from openral.schemas.files import (
    MAX_LABELS_FILE_BYTES,
    FileProblem,
    check_weights_path,
    read_regular_file,
    resolve_inside,
)

if TYPE_CHECKING:
    from openral import _native

__all__ = [
    "BRANCH_NAME_MAX",
    "DETECTOR_BRANCH_PREFIX",
    "DETECTOR_ENGINES",
    "DETECTOR_RUNTIMES",
    "MANIFEST_ADAPTER",
    "MANIFEST_KINDS",
    "OUTPUT_FORMATS",
    "SCHEMA_VERSION",
    "ActionContract",
    "AnyManifest",
    "ColorOrder",
    "DetectorContract",
    "DetectorEngine",
    "DetectorManifest",
    "DetectorRuntime",
    "HardwareHints",
    "HfRef",
    "LicenseInfo",
    "OutputFormat",
    "Preprocessing",
    "RSkillManifest",
    "ResizeMode",
    "RosActionManifest",
    "SidecarConfig",
    "VlaManifest",
    "parse_weights_uri",
    "resolve_engine",
]

SCHEMA_VERSION = "0.1"
"""The one manifest schema version this code reads (there is no migrator)."""

DetectorRuntime = Literal["onnx", "tensorrt", "pytorch"]
DetectorEngine = Literal["nanodet_onnx", "rtdetr_onnx", "zeroshot_hf", "vlm_sidecar"]
OutputFormat = Literal["nanodet_dfl", "rtdetr_deploy", "hf_zeroshot", "grounding_text"]
ColorOrder = Literal["RGB", "BGR"]
ResizeMode = Literal["stretch", "letterbox"]

DETECTOR_RUNTIMES: tuple[DetectorRuntime, ...] = get_args(DetectorRuntime)
DETECTOR_ENGINES: tuple[DetectorEngine, ...] = get_args(DetectorEngine)
OUTPUT_FORMATS: tuple[OutputFormat, ...] = get_args(OutputFormat)

# What each engine runs on and which output it decodes. The single source for resolve_engine and
# for the consistency checks on an explicit engine.
_ENGINE_RUNTIMES: dict[DetectorEngine, tuple[DetectorRuntime, ...]] = {
    "nanodet_onnx": ("onnx", "tensorrt"),
    "rtdetr_onnx": ("onnx", "tensorrt"),
    "zeroshot_hf": ("pytorch",),
    "vlm_sidecar": ("pytorch",),
}
_ENGINE_FORMAT: dict[DetectorEngine, OutputFormat] = {
    "nanodet_onnx": "nanodet_dfl",
    "rtdetr_onnx": "rtdetr_deploy",
    "zeroshot_hf": "hf_zeroshot",
    "vlm_sidecar": "grounding_text",
}
_ONNX_FORMAT_ENGINE: dict[OutputFormat, DetectorEngine] = {
    "nanodet_dfl": "nanodet_onnx",
    "rtdetr_deploy": "rtdetr_onnx",
}
_ONNX_ENGINES: frozenset[DetectorEngine] = frozenset({"nanodet_onnx", "rtdetr_onnx"})

_SLUG = re.compile(r"^[a-z0-9][a-z0-9-]*$")
# A full git commit id: the only Hub revision that cannot be re-pointed at other code. The
# sidecar server (openral.sidecar.protocol.is_commit_hash) applies the same rule on its side.
_COMMIT = re.compile(r"^[0-9a-f]{40}$")

#: A detector's tee branch is called ``det-<name>`` (``DetectorRunner``'s default).
DETECTOR_BRANCH_PREFIX = "det-"

#: The longest branch name ``BranchSpec`` accepts (``crates/teebus/src/tee.rs``,
#: ``BranchSpec::validate``: 1-64 characters of ``A-Z a-z 0-9 _ - .``).
BRANCH_NAME_MAX = 64

# BranchSpec::validate's rule, mirrored so that a skill whose branch could never attach is
# refused when its manifest loads instead of when it is activated.
_BRANCH_NAME = re.compile(rf"^[A-Za-z0-9_.-]{{1,{BRANCH_NAME_MAX}}}$")
_NAME_MAX = BRANCH_NAME_MAX - len(DETECTOR_BRANCH_PREFIX)
_SEMVER = re.compile(r"^\d+\.\d+(\.\d+)?([-+][0-9A-Za-z.+-]+)?$")
_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):")
_HF_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_HF_REVISION = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._/-]*$")

NonEmptyStr = Annotated[str, StringConstraints(min_length=1)]


def _error(code: str, message: str) -> PydanticCustomError:
    """A pydantic error whose ``type`` is our stable code (the message is taken literally)."""
    return PydanticCustomError(code, "{message}", {"message": message})


def _detail(loc: tuple[str | int, ...], code: str, message: str, value: Any) -> InitErrorDetails:
    return InitErrorDetails(type=_error(code, message), loc=loc, input=value)


def _reraise(title: str, extra: list[InitErrorDetails], exc: ValidationError) -> ValidationError:
    """Merge our own problems with the ones pydantic already found, keeping every loc."""
    merged = list(extra)
    for err in exc.errors(include_url=False):
        merged.append(_detail(tuple(err["loc"]), err["type"], err["msg"], err.get("input")))
    return ValidationError.from_exception_data(title, merged)


def _context_dir(info: ValidationInfo) -> Path | None:
    ctx = info.context
    if isinstance(ctx, Mapping):
        value = ctx.get("skill_dir")
        if value is not None:
            return Path(value)
    return None


_SPDX = re.compile(r"^[A-Za-z0-9.+:() -]{1,200}$")


def _check_spdx(value: str) -> str:
    if not _SPDX.match(value):
        raise _error(
            "bad_value",
            f"{value!r} is not an SPDX licence expression (e.g. Apache-2.0, MIT OR Apache-2.0, "
            "LicenseRef-Vendor-Terms)",
        )
    return value


SpdxExpression = Annotated[str, AfterValidator(_check_spdx)]


class _Model(BaseModel):
    """Base of every manifest part: unknown fields are errors, types are strict, values frozen."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


# --------------------------------------------------------------------------------------------
# Weights URIs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HfRef:
    """A Hugging Face Hub model repository, from ``hf://org/repo[@revision][/path/in/repo]``.

    Attributes:
        org: The owner (user or organisation).
        repo: The model repository name.
        revision: A branch, tag or commit; ``None`` means the default branch.
        filename: A file inside the repository (e.g. an ONNX file), or ``None`` for the whole
            snapshot (what ``from_pretrained`` loads).
    """

    org: str
    repo: str
    revision: str | None = None
    filename: str | None = None

    @property
    def repo_id(self) -> str:
        """``"org/repo"``, as the Hub client expects it."""
        return f"{self.org}/{self.repo}"

    @property
    def is_pinned(self) -> bool:
        """Whether the revision is a full 40-hex commit id (branches and tags can move).

        Example:
            >>> HfRef("org", "m", "c32291ca5e996f5a7a485845b4f57a233936bba0").is_pinned
            True
            >>> HfRef("org", "m", "main").is_pinned, HfRef("org", "m").is_pinned
            (False, False)
        """
        return self.revision is not None and _COMMIT.match(self.revision) is not None

    def __str__(self) -> str:
        rev = f"@{self.revision}" if self.revision else ""
        path = f"/{self.filename}" if self.filename else ""
        return f"hf://{self.repo_id}{rev}{path}"


def _parse_hf(uri: str) -> HfRef:
    rest = uri[len("hf://") :]
    parts = rest.split("/")
    if len(parts) < 2 or not parts[0] or not parts[1]:
        raise _error("bad_uri", f"{uri!r}: a Hub reference is hf://org/repo[@revision][/file]")
    org, repo_part, *path_parts = parts
    if org in {"datasets", "spaces"}:
        raise _error("bad_uri", f"{uri!r}: only model repositories are supported, not {org}")
    repo, at, revision = repo_part.partition("@")
    if not _HF_NAME.match(org) or not _HF_NAME.match(repo):
        raise _error("bad_uri", f"{uri!r}: {org}/{repo} is not a valid Hub repository id")
    rev: str | None = None
    if at:
        rev = unquote(revision)  # refs/pr/1 is written refs%2Fpr%2F1, as in HfFileSystem
        if not _HF_REVISION.match(rev):
            raise _error("bad_uri", f"{uri!r}: bad revision {revision!r}")
    filename: str | None = None
    if path_parts:
        if any(p in {"", ".", ".."} for p in path_parts):
            raise _error("bad_uri", f"{uri!r}: bad file path inside the repository")
        filename = "/".join(path_parts)
    return HfRef(org=org, repo=repo, revision=rev, filename=filename)


def parse_weights_uri(uri: str, base: Path | None = None) -> Path | HfRef:
    """Parse a ``weights_uri`` into a local path or a Hub reference.

    Accepted forms:

    - a relative path (``model.onnx``, ``weights/model.onnx``), resolved against ``base``
      (the skill folder);
    - an absolute path (``/opt/models/model.onnx``);
    - an absolute ``file:`` URI (``file:///opt/models/model.onnx``, ``file://localhost/...``;
      percent-escapes are decoded);
    - ``hf://org/repo``, optionally with ``@revision`` and a file inside the repository
      (``hf://org/repo@v1.0/model.onnx``).

    Args:
        uri: The URI as written in the manifest.
        base: The folder relative paths resolve against; ``None`` leaves them relative.

    Returns:
        A :class:`~pathlib.Path` (absolute when ``base`` is given or the URI was absolute) or an
        :class:`HfRef`. Existence is not checked: the detector reports missing weights.

    Raises:
        pydantic_core.PydanticCustomError: With type ``bad_uri`` when the form is not one of the
            above (an unknown scheme, a relative or remote ``file:`` URI, an empty string).

    Examples:
        >>> parse_weights_uri("hf://omlab/omdet-turbo-swin-tiny-hf")
        HfRef(org='omlab', repo='omdet-turbo-swin-tiny-hf', revision=None, filename=None)
        >>> parse_weights_uri("model.onnx", Path("/skills/nanodet"))
        PosixPath('/skills/nanodet/model.onnx')
    """
    if not uri or uri != uri.strip():
        raise _error("bad_uri", f"{uri!r}: weights_uri must be a non-empty path or URI")
    if uri.startswith("hf://"):
        return _parse_hf(uri)
    scheme = _SCHEME.match(uri)
    if scheme is None:
        path = Path(uri)
        if path.is_absolute() or base is None:
            return path
        return base / path
    if scheme.group(1).lower() != "file":
        raise _error(
            "bad_uri",
            f"{uri!r}: unsupported scheme {scheme.group(1)!r}; use a path, file:///abs/path "
            "or hf://org/repo",
        )
    rest = uri[len(scheme.group(0)) :]
    if rest.startswith("//"):
        host, slash, path_part = rest[2:].partition("/")
        if host not in {"", "localhost"}:
            raise _error("bad_uri", f"{uri!r}: file URIs on another host ({host}) are not local")
        rest = slash + path_part
    if not rest.startswith("/") or rest == "/":
        raise _error(
            "bad_uri",
            f"{uri!r}: a file: URI must hold an absolute path (file:///abs/path); write a "
            "relative path without the scheme",
        )
    return Path(unquote(rest))


# --------------------------------------------------------------------------------------------
# Common parts
# --------------------------------------------------------------------------------------------


class LicenseInfo(_Model):
    """Licence metadata; feeds the palette's licence guard.

    Attributes:
        spdx: SPDX expression for the skill package itself (manifest, labels, code).
        weights_license: SPDX identifier or ``LicenseRef-...`` for the model weights; required
            for kinds that carry weights.
        commercial_use: Whether the skill (weights included) may be used commercially. The
            palette hides skills with ``false`` unless explicitly allowed.
    """

    spdx: SpdxExpression
    weights_license: SpdxExpression | None = None
    commercial_use: bool


class HardwareHints(_Model):
    """What the skill needs to run well. Hints only: the capability probe decides.

    Attributes:
        min_vram_gb: GPU memory the skill needs, if it uses a GPU.
        gpu_preferred: Whether a GPU makes a real difference.
        cpu_ok: Whether the skill runs acceptably on a CPU alone.
    """

    min_vram_gb: PositiveFloat | None = None
    gpu_preferred: bool = False
    cpu_ok: bool = True


class ActionContract(_Model):
    """The action a VLA emits.

    Attributes:
        action_space: Name of the action space, e.g. ``ee_delta_6dof``.
        dims: Number of values per action.
        chunk_size: Actions per inference (action chunking); 1 for none.
        rate_hz: Rate at which actions are executed.
    """

    action_space: Annotated[str, StringConstraints(pattern=r"^[a-z0-9_]+$")]
    dims: PositiveInt
    chunk_size: PositiveInt
    rate_hz: PositiveFloat


class _ManifestBase(_Model):
    """Fields every manifest kind has, plus the kind-specific rule hooks.

    Subclasses declare ``_FORBIDDEN`` (field name → why it is not allowed for this kind; reported
    as ``forbidden_for_kind`` instead of a bare ``extra_forbidden``) and override
    :meth:`_cross_check` for rules spanning several fields.
    """

    _FORBIDDEN: ClassVar[Mapping[str, str]] = {}

    schema_version: Literal["0.1"]
    kind: str
    name: str
    version: str
    description: NonEmptyStr
    license: LicenseInfo
    hardware: HardwareHints = Field(default_factory=HardwareHints)

    _skill_dir: Path | None = PrivateAttr(default=None)

    @property
    def skill_dir(self) -> Path:
        """The folder this manifest was loaded from; relative paths resolve against it.

        A manifest validated without a ``skill_dir`` in the context uses the current directory.
        """
        return self._skill_dir if self._skill_dir is not None else Path.cwd()

    @field_validator("schema_version", mode="before")
    @classmethod
    def _check_schema_version(cls, value: Any) -> Any:
        if value == SCHEMA_VERSION and isinstance(value, str):
            return value
        if isinstance(value, float | int) and not isinstance(value, bool):
            # YAML reads an unquoted 0.1 as a float.
            raise _error(
                "wrong_type", f'schema_version must be the string "{SCHEMA_VERSION}" (quote it)'
            )
        raise _error(
            "unsupported_schema_version",
            f"schema_version {value!r} is not supported; this openral reads {SCHEMA_VERSION!r}",
        )

    @field_validator("name")
    @classmethod
    def _check_name(cls, value: str) -> str:
        if not _SLUG.match(value):
            raise _error(
                "bad_value",
                f"name {value!r} must be a slug: lowercase letters, digits and '-', starting "
                f"with a letter or digit, at most {_NAME_MAX} characters",
            )
        branch = DETECTOR_BRANCH_PREFIX + value
        if not _BRANCH_NAME.match(branch):
            raise _error(
                "bad_value",
                f"name {value[:16]!r}... is {len(value)} characters: its tee branch "
                f"{DETECTOR_BRANCH_PREFIX}<name> must be a valid branch name (1-"
                f"{BRANCH_NAME_MAX} characters of A-Z a-z 0-9 _ - .), so a name has at most "
                f"{_NAME_MAX}",
            )
        return value

    @field_validator("version")
    @classmethod
    def _check_version(cls, value: str) -> str:
        if not _SEMVER.match(value):
            raise _error("bad_value", f"version {value!r} must look like 1.2 or 1.2.3[-pre]")
        return value

    @model_validator(mode="wrap")
    @classmethod
    def _kind_rules(
        cls, data: Any, handler: ModelWrapValidatorHandler[Self], info: ValidationInfo
    ) -> Self:
        problems: list[InitErrorDetails] = []
        if isinstance(data, Mapping) and cls._FORBIDDEN:
            present = [key for key in cls._FORBIDDEN if key in data]
            if present:
                problems = [
                    _detail((key,), "forbidden_for_kind", cls._FORBIDDEN[key], data[key])
                    for key in present
                ]
                data = {k: v for k, v in data.items() if k not in cls._FORBIDDEN}
        try:
            model = handler(data)
        except ValidationError as exc:
            if not problems:
                raise
            raise _reraise(cls.__name__, problems, exc) from None
        skill_dir = _context_dir(info)
        if skill_dir is not None and not isinstance(data, _ManifestBase):
            model._skill_dir = skill_dir  # never re-home an instance someone passed in
        problems.extend(model._cross_check())
        if problems:
            raise ValidationError.from_exception_data(cls.__name__, problems)
        return model

    def _cross_check(self) -> list[InitErrorDetails]:
        """Rules spanning several fields; runs only when every field is valid on its own."""
        return []

    def _require_weights_license(self) -> list[InitErrorDetails]:
        if self.license.weights_license is None:
            return [
                _detail(
                    ("license", "weights_license"),
                    "missing",
                    f"kind {self.kind!r} carries weights: name their licence in "
                    "license.weights_license",
                    None,
                )
            ]
        return []


def _local_weights(uri: str, skill_dir: Path) -> tuple[Path, bool] | None:
    """The local path a ``weights_uri`` names and whether it was written relative, or ``None``
    for a Hub reference."""
    ref = parse_weights_uri(uri, skill_dir)
    if isinstance(ref, HfRef):
        return None
    # file: URIs are absolute by construction (parse_weights_uri refuses relative ones).
    return ref, _SCHEME.match(uri) is None and not Path(uri).is_absolute()


def _check_weights_uri(value: str, info: ValidationInfo) -> str:
    folder = _context_dir(info) or Path.cwd()
    local = _local_weights(value, folder)
    if local is not None:
        path, relative = local
        if relative and ".." in Path(value).parts:
            raise _error(
                "bad_uri",
                f"{value!r}: a relative weights path must stay inside the skill folder (no "
                "'..'); write an absolute path for weights kept elsewhere",
            )
        try:
            check_weights_path(path, folder, relative=relative)
        except FileProblem as e:
            raise _error(e.code, str(e)) from None
    return value


def _resolve_local_weights(manifest: VlaManifest | DetectorManifest) -> Path | HfRef:
    """``resolve_weights`` for both kinds: the path checked again now, when it is used.

    Raises:
        openral.ManifestError: The weights path escapes the skill folder, is a FIFO or device,
            or is over the size cap.
    """
    local = _local_weights(manifest.weights_uri, manifest.skill_dir)
    if local is None:
        return parse_weights_uri(manifest.weights_uri)
    path, relative = local
    try:
        check_weights_path(path, manifest.skill_dir, relative=relative)
    except FileProblem as e:
        raise ManifestError(
            str(manifest.skill_dir / "rskill.yaml"),
            [ManifestProblem("weights_uri", e.code, str(e))],
        ) from None
    return path


# --------------------------------------------------------------------------------------------
# kind: vla
# --------------------------------------------------------------------------------------------


class VlaManifest(_ManifestBase):
    """A vision-language-action policy.

    Attributes:
        model_family: The policy family (e.g. ``openvla``, ``pi0``); picks the loader.
        weights_uri: Where the weights are (see :func:`parse_weights_uri`).
        action: What the policy emits.
    """

    kind: Literal["vla"]
    model_family: Annotated[str, StringConstraints(pattern=r"^[a-z0-9][a-z0-9_.-]*$")]
    weights_uri: str
    action: ActionContract

    _validate_uri = field_validator("weights_uri")(_check_weights_uri)

    def resolve_weights(self) -> Path | HfRef:
        """The weights as a local path (resolved against :attr:`skill_dir`) or a Hub reference.

        Raises:
            openral.ManifestError: A local path that is unsafe now (see :mod:`.files`).
        """
        return _resolve_local_weights(self)

    def _cross_check(self) -> list[InitErrorDetails]:
        return self._require_weights_license()


# --------------------------------------------------------------------------------------------
# kind: ros_action
# --------------------------------------------------------------------------------------------


class RosActionManifest(_ManifestBase):
    """A skill that is a ROS 2 action server somewhere else; it loads no model here.

    Attributes:
        action_server: The action server's name (``/arm/pick``).
        action_type: The action interface (``my_pkg/action/Pick``).
    """

    _FORBIDDEN: ClassVar[Mapping[str, str]] = {
        "weights_uri": "a ros_action skill runs on its action server and carries no weights "
        "here; remove weights_uri (or use kind 'vla' or 'detector')",
        "model_family": "model_family belongs to kind 'vla'; a ros_action skill loads no model",
    }

    kind: Literal["ros_action"]
    action_server: Annotated[str, StringConstraints(pattern=r"^/?[A-Za-z_][A-Za-z0-9_/]*$")]
    action_type: Annotated[
        str, StringConstraints(pattern=r"^[A-Za-z][A-Za-z0-9_]*/action/[A-Z][A-Za-z0-9]*$")
    ]


# --------------------------------------------------------------------------------------------
# kind: detector
# --------------------------------------------------------------------------------------------


def _read_labels_file(path: Path, skill_dir: Path | None) -> list[str]:
    """One label per line; blank lines and lines starting with ``#`` are skipped.

    The file must be a regular file inside the skill folder (symlinks resolved) of at most
    :data:`~.files.MAX_LABELS_FILE_BYTES`.
    """
    what = "labels file"
    try:
        resolve_inside(path, skill_dir if skill_dir is not None else Path.cwd(), what)
        raw = read_regular_file(path, MAX_LABELS_FILE_BYTES, what)
    except FileProblem as e:
        code = "labels_file_missing" if e.code in {"missing", "unreadable"} else e.code
        raise _error(code, str(e)) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _error(
            "labels_file_missing", f"labels file {str(path)!r} is unreadable: {exc}"
        ) from None
    labels = [
        line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")
    ]
    if not labels:
        raise _error("labels_empty", f"labels file {str(path)!r} holds no labels")
    seen: dict[str, int] = {}
    for number, label in enumerate(labels):
        if label in seen:
            raise _error(
                "duplicate_label",
                f"labels file {str(path)!r}: label {label!r} appears twice "
                f"(entries {seen[label]} and {number})",
            )
        seen[label] = number
    return labels


def _labels_path(name: str, skill_dir: Path | None) -> Path:
    rel = PurePosixPath(name)
    if rel.is_absolute() or ".." in rel.parts or not name.strip():
        raise _error(
            "bad_value",
            f"labels file {name!r} must be a relative path inside the skill folder",
        )
    return (skill_dir if skill_dir is not None else Path.cwd()) / rel


class DetectorContract(_Model):
    """What the model takes and emits.

    Attributes:
        labels: The class names, inline (a list, class id = index) or the name of a labels file in
            the skill folder (one label per line; blank lines and ``#`` comments skipped). Required
            except for ``vlm_sidecar``, whose labels are the query.
        input_size: The model input ``[width, height]`` in pixels.
        output_format: What the model outputs, i.e. which decoder applies.
        score_threshold: Detections below this confidence are dropped. Required when the model
            emits scores; not allowed when it does not (``scores: none``).
        nms_iou: IoU for per-class non-maximum suppression; ``null`` disables NMS (RT-DETR needs
            none). Ignored when the model emits no scores.
        engine: Which engine runs the model; when absent it is derived from ``runtime`` and
            ``output_format`` (see :func:`resolve_engine`).
        scores: ``model`` when the model emits confidences; ``none`` when it does not (a grounding
            VLM): detections then carry confidence 1.0 and no threshold applies.
        default_query: For the retargetable ``vlm_sidecar`` engine only: what to look for until
            a ``SetDetectorQuery`` arrives (short noun phrases).
    """

    labels: list[str] | str | None = None
    input_size: Annotated[list[PositiveInt], Field(min_length=2, max_length=2)]
    output_format: OutputFormat
    score_threshold: Annotated[float, Field(ge=0.0, le=1.0)] | None = None
    nms_iou: Annotated[float, Field(gt=0.0, le=1.0)] | None = 0.5
    engine: DetectorEngine | None = None
    scores: Literal["model", "none"] = "model"
    default_query: Annotated[list[NonEmptyStr], Field(min_length=1)] | None = None

    _resolved_labels: list[str] = PrivateAttr(default_factory=list)
    _labels_file: Path | None = PrivateAttr(default=None)

    @field_validator("labels", mode="before")
    @classmethod
    def _check_labels_shape(cls, value: Any) -> Any:
        # One clear error instead of one per member of ``list[str] | str``.
        if value is None or isinstance(value, str):
            return value
        if isinstance(value, list) and all(isinstance(v, str) for v in value):
            if not value or not all(v.strip() for v in value):
                raise _error("bad_value", "labels must be a non-empty list of non-blank names")
            return value
        raise _error("wrong_type", "labels must be a list of strings or the name of a labels file")

    @field_validator("labels")
    @classmethod
    def _check_labels(cls, value: list[str] | str | None, info: ValidationInfo) -> Any:
        if isinstance(value, str):
            _read_labels_file(_labels_path(value, _context_dir(info)), _context_dir(info))
        elif value is not None:
            _check_unique(value, "labels")
        return value

    @field_validator("default_query")
    @classmethod
    def _check_query(cls, value: list[str] | None) -> list[str] | None:
        if value is not None:
            _check_unique(value, "default_query")
        return value

    @model_validator(mode="after")
    def _load_labels(self, info: ValidationInfo) -> Self:
        if isinstance(self.labels, str):
            path = _labels_path(self.labels, _context_dir(info))
            self._labels_file = path
            self._resolved_labels = _read_labels_file(path, _context_dir(info))
        elif self.labels is not None:
            self._resolved_labels = list(self.labels)
        elif self.default_query is not None:
            self._resolved_labels = list(self.default_query)
        return self

    @property
    def resolved_labels(self) -> list[str]:
        """The class names (class id = index), read from the labels file if one is named.

        For a ``vlm_sidecar`` model without labels this is the default query.
        """
        return list(self._resolved_labels)

    @property
    def labels_file(self) -> Path | None:
        """The labels file's path, or ``None`` when labels are inline."""
        return self._labels_file


def _check_unique(values: list[str], what: str) -> None:
    seen: set[str] = set()
    for value in values:
        if value in seen:
            raise _error("duplicate_label", f"{what}: {value!r} appears more than once")
        seen.add(value)


class Preprocessing(_Model):
    """How a frame becomes the model's input tensor (ONNX engines).

    Per channel, in ``color_order``: ``x = (pixel * scale - mean) / std``, laid out NCHW.

    Attributes:
        color_order: Channel order the model expects.
        scale: Applied to 0..255 pixel values first (``1.0``, or ``1/255``; the string form
            ``"1/255"`` is accepted and read as a fraction).
        mean: Three values subtracted after scaling, in ``color_order``.
        std: Three positive divisors, in ``color_order``.
        resize: ``stretch`` to ``input_size``, or ``letterbox`` (keep aspect, pad).
        pad_value: Pixel value (0..255, before scaling) of letterbox padding.
    """

    color_order: ColorOrder
    scale: PositiveFloat
    mean: Annotated[list[float], Field(min_length=3, max_length=3)]
    std: Annotated[list[PositiveFloat], Field(min_length=3, max_length=3)]
    resize: ResizeMode
    pad_value: Annotated[int, Field(ge=0, le=255)] = 114

    @field_validator("scale", mode="before")
    @classmethod
    def _parse_fraction(cls, value: Any) -> Any:
        if isinstance(value, str):
            try:
                return float(Fraction(value.strip()))
            except (ValueError, ZeroDivisionError):
                raise _error(
                    "bad_value", f"scale {value!r} is not a number or a fraction like 1/255"
                ) from None
        return value

    def native(self, input_size: Sequence[int]) -> _native.Preprocess:
        """The block for a model input of ``input_size`` ``(width, height)``, as every native
        preprocessor takes it (``OnnxDetector``, ``GpuPreprocessor``, ``preprocess``): a
        :class:`openral._native.Preprocess`, checked by the Rust core (``DetectorError``
        naming the field it refuses)."""
        from openral import _native

        w, h = (int(v) for v in input_size)
        return _native.Preprocess(
            width=w,
            height=h,
            color_order=str(self.color_order),
            scale=float(self.scale),
            mean=[float(v) for v in self.mean],
            std=[float(v) for v in self.std],
            resize=str(self.resize),
            pad_value=int(self.pad_value),
        )


class SidecarConfig(_Model):
    """How to reach and run a ``vlm_sidecar`` model (its own process and venv).

    Attributes:
        endpoint: ZMQ endpoint of the sidecar (``tcp://127.0.0.1:5557``); ``None`` = client default.
        quantization: Weight quantization the sidecar loads the model with.
        timeout_s: How long one request may take before the client gives up.
        trust_remote_code: Whether the sidecar runs the Python code in the model's repository
            (LocateAnything needs it). Only from a ``weights_uri`` pinned to a commit
            (``hf://org/repo@<40-hex commit>``) or a local folder: a branch or tag could be
            re-pointed at other code.
    """

    endpoint: Annotated[str, StringConstraints(pattern=r"^(tcp|ipc|inproc)://.+$")] | None = None
    quantization: Literal["nf4", "int8", "fp16", "bf16", "fp32"] | None = None
    timeout_s: PositiveFloat | None = None
    trust_remote_code: bool = False


def resolve_engine(
    runtime: DetectorRuntime, output_format: OutputFormat, engine: DetectorEngine | None = None
) -> DetectorEngine:
    """The engine a detector runs on.

    Rule: an explicit ``engine`` is used as is (it must suit ``runtime`` and ``output_format``).
    Without one, runtime ``onnx`` or ``tensorrt`` picks by output format (``nanodet_dfl`` →
    ``nanodet_onnx``, ``rtdetr_deploy`` → ``rtdetr_onnx``), and runtime ``pytorch`` means
    ``zeroshot_hf``. The ``vlm_sidecar`` engine is never implied: name it.

    Args:
        runtime: The manifest's ``runtime``.
        output_format: The contract's ``output_format``.
        engine: The contract's ``engine``, if given.

    Returns:
        The engine.

    Raises:
        ValueError: If the combination is contradictory or no engine follows from it.

    Examples:
        >>> resolve_engine("onnx", "rtdetr_deploy")
        'rtdetr_onnx'
        >>> resolve_engine("pytorch", "hf_zeroshot")
        'zeroshot_hf'
    """
    problem = _engine_problem(runtime, output_format, engine)
    if problem is not None:
        raise ValueError(problem[2])
    if engine is not None:
        return engine
    if runtime == "pytorch":
        return "zeroshot_hf"
    return _ONNX_FORMAT_ENGINE[output_format]


def _engine_problem(
    runtime: DetectorRuntime, output_format: OutputFormat, engine: DetectorEngine | None
) -> tuple[tuple[str, ...], str, str] | None:
    """``(loc, code, message)`` of what makes the combination invalid, or ``None``."""
    if engine is not None:
        if runtime not in _ENGINE_RUNTIMES[engine]:
            allowed = " or ".join(_ENGINE_RUNTIMES[engine])
            return (
                ("runtime",),
                "incompatible",
                f"engine {engine} runs on runtime {allowed}, not {runtime}",
            )
        if output_format != _ENGINE_FORMAT[engine]:
            return (
                ("detector", "output_format"),
                "incompatible",
                f"engine {engine} decodes output_format {_ENGINE_FORMAT[engine]}, "
                f"not {output_format}",
            )
        return None
    if runtime == "pytorch":
        if output_format != "hf_zeroshot":
            return (
                ("detector", "engine"),
                "incompatible",
                f"runtime pytorch implies engine zeroshot_hf (output_format hf_zeroshot), but "
                f"output_format is {output_format}; name the engine (vlm_sidecar for "
                "grounding_text)",
            )
        return None
    if output_format not in _ONNX_FORMAT_ENGINE:
        return (
            ("detector", "engine"),
            "incompatible",
            f"no {runtime} engine decodes output_format {output_format}",
        )
    return None


class DetectorManifest(_ManifestBase):
    """An object detector: its step publishes ``ObjectsMetadata`` and returns no action.

    Attributes:
        role: ``s1`` puts the skill in the reasoner's palette. A detector has no actuation
            authority either way.
        runtime: What runs the model: ``onnx`` (ONNX Runtime, CPU or CUDA), ``tensorrt``
            (ONNX Runtime's TensorRT provider) or ``pytorch`` (transformers / a sidecar venv).
        weights_uri: Where the weights are (see :func:`parse_weights_uri`). ONNX engines need a
            file: a local path or ``hf://org/repo/file.onnx``.
        detector: The model's input/output contract.
        preprocessing: Frame → tensor; required by ONNX engines, not allowed for the others
            (their processor does it).
        latency_budget_ms: Per-frame inference time the skill is expected to meet.
        max_fps: Cap on frames fed to the detector (overrides the engine default).
        sidecar: Sidecar settings; only for engine ``vlm_sidecar``.
        fp16: Whether the engine may run the model in half precision (TensorRT builds an fp16
            engine); only for ``runtime: tensorrt``.
    """

    _FORBIDDEN: ClassVar[Mapping[str, str]] = {
        "model_family": "model_family belongs to kind 'vla'; a detector names its engine in "
        "detector.engine and its runtime in runtime",
        "action": "a detector publishes ObjectsMetadata and emits no action; remove the "
        "action contract",
    }

    kind: Literal["detector"]
    role: Literal["s1"] | None = None
    runtime: DetectorRuntime
    weights_uri: str
    detector: DetectorContract
    preprocessing: Preprocessing | None = None
    latency_budget_ms: PositiveFloat
    max_fps: PositiveFloat | None = None
    sidecar: SidecarConfig | None = None
    fp16: bool = False

    _validate_uri = field_validator("weights_uri")(_check_weights_uri)

    @property
    def resolved_engine(self) -> DetectorEngine:
        """``detector.engine`` if given, else derived by :func:`resolve_engine`."""
        return resolve_engine(self.runtime, self.detector.output_format, self.detector.engine)

    @property
    def is_open_vocabulary(self) -> bool:
        """Whether the detector's vocabulary is text (``zeroshot_hf`` or ``vlm_sidecar``)."""
        return self.resolved_engine in {"zeroshot_hf", "vlm_sidecar"}

    @property
    def is_retargetable(self) -> bool:
        """Whether ``SetDetectorQuery`` can change what it looks for (``vlm_sidecar`` only)."""
        return self.resolved_engine == "vlm_sidecar"

    def resolve_weights(self) -> Path | HfRef:
        """The weights as a local path (resolved against :attr:`skill_dir`) or a Hub reference.

        A local path is checked again here, when it is about to be used (the folder may have
        changed since the manifest loaded).

        Raises:
            openral.ManifestError: A local path that is unsafe now (see :mod:`.files`).
        """
        return _resolve_local_weights(self)

    def _cross_check(self) -> list[InitErrorDetails]:
        problems = self._require_weights_license()
        contract = self.detector
        engine_problem = _engine_problem(self.runtime, contract.output_format, contract.engine)
        if engine_problem is not None:
            loc, code, message = engine_problem
            problems.append(_detail(loc, code, message, contract.engine or self.runtime))
            return problems
        engine = self.resolved_engine

        def add(loc: tuple[str, ...], code: str, message: str, value: Any = None) -> None:
            problems.append(_detail(loc, code, message, value))

        onnx = engine in _ONNX_ENGINES
        if onnx and self.preprocessing is None:
            add(("preprocessing",), "missing", f"engine {engine} needs a preprocessing block")
        if not onnx and self.preprocessing is not None:
            add(
                ("preprocessing",),
                "incompatible",
                f"engine {engine} preprocesses frames with the model's own processor; remove "
                "the preprocessing block",
            )
        if contract.labels is None and engine != "vlm_sidecar":
            add(("detector", "labels"), "missing", f"engine {engine} needs labels")
        if engine == "vlm_sidecar":
            if contract.default_query is None:
                add(
                    ("detector", "default_query"),
                    "missing",
                    "engine vlm_sidecar needs a default_query (what to look for at start)",
                )
        else:
            if contract.default_query is not None:
                add(
                    ("detector", "default_query"),
                    "incompatible",
                    f"engine {engine} has a fixed vocabulary (labels); default_query is for "
                    "vlm_sidecar",
                    contract.default_query,
                )
            if self.sidecar is not None:
                add(("sidecar",), "incompatible", "sidecar settings are for engine vlm_sidecar")
        if contract.scores == "none":
            if engine != "vlm_sidecar":
                add(
                    ("detector", "scores"),
                    "incompatible",
                    f"engine {engine} emits scores; scores: none is for vlm_sidecar",
                    "none",
                )
            if contract.score_threshold is not None:
                add(
                    ("detector", "score_threshold"),
                    "incompatible",
                    "the model emits no scores (confidence is 1.0), so no threshold applies; "
                    "remove score_threshold",
                    contract.score_threshold,
                )
        elif contract.score_threshold is None:
            add(
                ("detector", "score_threshold"),
                "missing",
                "score_threshold is required when the model emits scores",
            )
        if self.fp16 and self.runtime != "tensorrt":
            add(
                ("fp16",),
                "incompatible",
                f"fp16 selects TensorRT's half-precision engine; runtime is {self.runtime}, "
                "not tensorrt",
                True,
            )
        sidecar = self.sidecar
        if engine == "vlm_sidecar" and sidecar is not None and sidecar.trust_remote_code:
            ref = parse_weights_uri(self.weights_uri)
            if isinstance(ref, HfRef) and not ref.is_pinned:
                add(
                    ("weights_uri",),
                    "unpinned_revision",
                    f"sidecar.trust_remote_code runs the Python code of {ref.repo_id}: pin it to "
                    f"a commit, hf://{ref.repo_id}@<40-hex commit> ("
                    f"{ref.revision or 'the default branch'} can move to other code)",
                    self.weights_uri,
                )
        if onnx:
            ref = parse_weights_uri(self.weights_uri, self.skill_dir)
            if isinstance(ref, HfRef) and ref.filename is None:
                add(
                    ("weights_uri",),
                    "bad_uri",
                    f"engine {engine} loads one ONNX file: write hf://{ref.repo_id}/<file>.onnx "
                    "or a local path",
                    self.weights_uri,
                )
        return problems


RSkillManifest = Annotated[
    VlaManifest | RosActionManifest | DetectorManifest, Field(discriminator="kind")
]
"""Any rSkill manifest, discriminated on ``kind``. Validate with :data:`MANIFEST_ADAPTER`."""

AnyManifest = VlaManifest | RosActionManifest | DetectorManifest

MANIFEST_ADAPTER: TypeAdapter[AnyManifest] = TypeAdapter(RSkillManifest)
"""Validates a mapping into the manifest class its ``kind`` names."""

MANIFEST_KINDS: tuple[str, ...] = ("vla", "ros_action", "detector")

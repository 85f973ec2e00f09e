"""Field types and helpers every manifest kind shares: the strict base model, the stable error
codes, licence and hardware metadata, and weights URIs (``hf://`` references and local paths,
checked against the skill folder by :mod:`.files`).

Problems are pydantic errors whose ``type`` is a stable snake_case code (:func:`custom_error`);
:mod:`.loader` turns them into :class:`openral.ManifestError`. The skill folder travels in the
validation context as ``{"skill_dir": Path}`` (:func:`context_dir`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import unquote

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    PositiveFloat,
    StringConstraints,
    ValidationError,
    ValidationInfo,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from openral.errors import ManifestError, ManifestProblem
from openral.schemas.files import FileProblem, check_weights_path

__all__ = [
    "HardwareHints",
    "HfRef",
    "LicenseInfo",
    "NonEmptyStr",
    "SpdxExpression",
    "StrictModel",
    "check_weights_uri",
    "context_dir",
    "custom_error",
    "error_detail",
    "local_weights",
    "merge_errors",
    "parse_weights_uri",
    "resolve_local_weights",
]

# A full git commit id: the only Hub revision that cannot be re-pointed at other code. The
# sidecar server (openral.sidecar.protocol.is_commit_hash) applies the same rule on its side.
_COMMIT = re.compile(r"^[0-9a-f]{40}$")
_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):")
_HF_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_HF_REVISION = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._/-]*$")

NonEmptyStr = Annotated[str, StringConstraints(min_length=1)]


def custom_error(code: str, message: str) -> PydanticCustomError:
    """A pydantic error whose ``type`` is our stable code (the message is taken literally)."""
    return PydanticCustomError(code, "{message}", {"message": message})


def error_detail(
    loc: tuple[str | int, ...], code: str, message: str, value: Any
) -> InitErrorDetails:
    return InitErrorDetails(type=custom_error(code, message), loc=loc, input=value)


def merge_errors(
    title: str, extra: list[InitErrorDetails], exc: ValidationError
) -> ValidationError:
    """Merge our own problems with the ones pydantic already found, keeping every loc."""
    merged = list(extra)
    for err in exc.errors(include_url=False):
        merged.append(error_detail(tuple(err["loc"]), err["type"], err["msg"], err.get("input")))
    return ValidationError.from_exception_data(title, merged)


def context_dir(info: ValidationInfo) -> Path | None:
    ctx = info.context
    if isinstance(ctx, Mapping):
        value = ctx.get("skill_dir")
        if value is not None:
            return Path(value)
    return None


_SPDX = re.compile(r"^[A-Za-z0-9.+:() -]{1,200}$")


def _check_spdx(value: str) -> str:
    if not _SPDX.match(value):
        raise custom_error(
            "bad_value",
            f"{value!r} is not an SPDX licence expression (e.g. Apache-2.0, MIT OR Apache-2.0, "
            "LicenseRef-Vendor-Terms)",
        )
    return value


SpdxExpression = Annotated[str, AfterValidator(_check_spdx)]


class StrictModel(BaseModel):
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
        raise custom_error(
            "bad_uri", f"{uri!r}: a Hub reference is hf://org/repo[@revision][/file]"
        )
    org, repo_part, *path_parts = parts
    if org in {"datasets", "spaces"}:
        raise custom_error("bad_uri", f"{uri!r}: only model repositories are supported, not {org}")
    repo, at, revision = repo_part.partition("@")
    if not _HF_NAME.match(org) or not _HF_NAME.match(repo):
        raise custom_error("bad_uri", f"{uri!r}: {org}/{repo} is not a valid Hub repository id")
    rev: str | None = None
    if at:
        rev = unquote(revision)  # refs/pr/1 is written refs%2Fpr%2F1, as in HfFileSystem
        if not _HF_REVISION.match(rev):
            raise custom_error("bad_uri", f"{uri!r}: bad revision {revision!r}")
    filename: str | None = None
    if path_parts:
        if any(p in {"", ".", ".."} for p in path_parts):
            raise custom_error("bad_uri", f"{uri!r}: bad file path inside the repository")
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
        raise custom_error("bad_uri", f"{uri!r}: weights_uri must be a non-empty path or URI")
    if uri.startswith("hf://"):
        return _parse_hf(uri)
    scheme = _SCHEME.match(uri)
    if scheme is None:
        path = Path(uri)
        if path.is_absolute() or base is None:
            return path
        return base / path
    if scheme.group(1).lower() != "file":
        raise custom_error(
            "bad_uri",
            f"{uri!r}: unsupported scheme {scheme.group(1)!r}; use a path, file:///abs/path "
            "or hf://org/repo",
        )
    rest = uri[len(scheme.group(0)) :]
    if rest.startswith("//"):
        host, slash, path_part = rest[2:].partition("/")
        if host not in {"", "localhost"}:
            raise custom_error(
                "bad_uri", f"{uri!r}: file URIs on another host ({host}) are not local"
            )
        rest = slash + path_part
    if not rest.startswith("/") or rest == "/":
        raise custom_error(
            "bad_uri",
            f"{uri!r}: a file: URI must hold an absolute path (file:///abs/path); write a "
            "relative path without the scheme",
        )
    return Path(unquote(rest))


# --------------------------------------------------------------------------------------------
# Common parts
# --------------------------------------------------------------------------------------------


class LicenseInfo(StrictModel):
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


class HardwareHints(StrictModel):
    """What the skill needs to run well. Hints only: the capability probe decides.

    Attributes:
        min_vram_gb: GPU memory the skill needs, if it uses a GPU.
        gpu_preferred: Whether a GPU makes a real difference.
        cpu_ok: Whether the skill runs acceptably on a CPU alone.
    """

    min_vram_gb: PositiveFloat | None = None
    gpu_preferred: bool = False
    cpu_ok: bool = True


def local_weights(uri: str, skill_dir: Path) -> tuple[Path, bool] | None:
    """The local path a ``weights_uri`` names and whether it was written relative, or ``None``
    for a Hub reference."""
    ref = parse_weights_uri(uri, skill_dir)
    if isinstance(ref, HfRef):
        return None
    # file: URIs are absolute by construction (parse_weights_uri refuses relative ones).
    return ref, _SCHEME.match(uri) is None and not Path(uri).is_absolute()


def check_weights_uri(value: str, info: ValidationInfo) -> str:
    folder = context_dir(info) or Path.cwd()
    local = local_weights(value, folder)
    if local is not None:
        path, relative = local
        if relative and ".." in Path(value).parts:
            raise custom_error(
                "bad_uri",
                f"{value!r}: a relative weights path must stay inside the skill folder (no "
                "'..'); write an absolute path for weights kept elsewhere",
            )
        try:
            check_weights_path(path, folder, relative=relative)
        except FileProblem as e:
            raise custom_error(e.code, str(e)) from None
    return value


def resolve_local_weights(weights_uri: str, skill_dir: Path) -> Path | HfRef:
    """A manifest's ``resolve_weights`` (every kind with weights): the path checked again now,
    when it is used.

    Raises:
        openral.ManifestError: The weights path escapes the skill folder, is a FIFO or device,
            or is over the size cap.
    """
    local = local_weights(weights_uri, skill_dir)
    if local is None:
        return parse_weights_uri(weights_uri)
    path, relative = local
    try:
        check_weights_path(path, skill_dir, relative=relative)
    except FileProblem as e:
        raise ManifestError(
            str(skill_dir / "rskill.yaml"),
            [ManifestProblem("weights_uri", e.code, str(e))],
        ) from None
    return path

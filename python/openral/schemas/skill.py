"""The manifest kinds that are not detectors, and the base every kind shares.

:class:`ManifestBase` holds the fields every ``rskill.yaml`` has (schema version, kind, name,
version, description, licence, hardware) and the hooks for kind-specific rules: ``_FORBIDDEN``
fields reported as ``forbidden_for_kind``, and ``_cross_check`` for rules spanning several fields.
:class:`WeightsManifest` adds what a kind with weights has (their URI and its checks, the
licence rule). :class:`VlaManifest` is a policy with an :class:`ActionContract`;
:class:`RosActionManifest` an action server elsewhere. The detector kind is :mod:`.detector`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Self

from pydantic import (
    Field,
    PositiveFloat,
    PositiveInt,
    PrivateAttr,
    StringConstraints,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic.functional_validators import ModelWrapValidatorHandler
from pydantic_core import InitErrorDetails

from openral.schemas.fields import (
    HardwareHints,
    HfRef,
    LicenseInfo,
    NonEmptyStr,
    StrictModel,
    check_weights_uri,
    context_dir,
    custom_error,
    error_detail,
    merge_errors,
    resolve_local_weights,
)

__all__ = [
    "BRANCH_NAME_MAX",
    "DETECTOR_BRANCH_PREFIX",
    "SCHEMA_VERSION",
    "ActionContract",
    "ManifestBase",
    "RosActionManifest",
    "VlaManifest",
    "WeightsManifest",
]

SCHEMA_VERSION = "0.1"
"""The one manifest schema version this code reads (there is no migrator)."""

_SLUG = re.compile(r"^[a-z0-9][a-z0-9-]*$")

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


class ActionContract(StrictModel):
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


class ManifestBase(StrictModel):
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
            raise custom_error(
                "wrong_type", f'schema_version must be the string "{SCHEMA_VERSION}" (quote it)'
            )
        raise custom_error(
            "unsupported_schema_version",
            f"schema_version {value!r} is not supported; this openral reads {SCHEMA_VERSION!r}",
        )

    @field_validator("name")
    @classmethod
    def _check_name(cls, value: str) -> str:
        if not _SLUG.match(value):
            raise custom_error(
                "bad_value",
                f"name {value!r} must be a slug: lowercase letters, digits and '-', starting "
                f"with a letter or digit, at most {_NAME_MAX} characters",
            )
        branch = DETECTOR_BRANCH_PREFIX + value
        if not _BRANCH_NAME.match(branch):
            raise custom_error(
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
            raise custom_error("bad_value", f"version {value!r} must look like 1.2 or 1.2.3[-pre]")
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
                    error_detail((key,), "forbidden_for_kind", cls._FORBIDDEN[key], data[key])
                    for key in present
                ]
                data = {k: v for k, v in data.items() if k not in cls._FORBIDDEN}
        try:
            model = handler(data)
        except ValidationError as exc:
            if not problems:
                raise
            raise merge_errors(cls.__name__, problems, exc) from None
        skill_dir = context_dir(info)
        if skill_dir is not None and not isinstance(data, ManifestBase):
            model._skill_dir = skill_dir  # never re-home an instance someone passed in
        problems.extend(model._cross_check())
        if problems:
            raise ValidationError.from_exception_data(cls.__name__, problems)
        return model

    def _cross_check(self) -> list[InitErrorDetails]:
        """Rules spanning several fields; runs only when every field is valid on its own."""
        return []


class WeightsManifest(ManifestBase):
    """The base of every kind that carries model weights (``vla``, ``detector``): their URI,
    checked when the manifest loads and again when it is used, and their licence.

    Attributes:
        weights_uri: Where the weights are (see :func:`parse_weights_uri`).
    """

    weights_uri: str

    _validate_uri = field_validator("weights_uri")(check_weights_uri)

    def resolve_weights(self) -> Path | HfRef:
        """The weights as a local path (resolved against :attr:`skill_dir`) or a Hub reference.

        A local path is checked again here, when it is about to be used (the folder may have
        changed since the manifest loaded).

        Raises:
            openral.ManifestError: A local path that is unsafe now (see :mod:`.files`).
        """
        return resolve_local_weights(self.weights_uri, self.skill_dir)

    def _cross_check(self) -> list[InitErrorDetails]:
        """The weights need their licence named."""
        if self.license.weights_license is None:
            return [
                error_detail(
                    ("license", "weights_license"),
                    "missing",
                    f"kind {self.kind!r} carries weights: name their licence in "
                    "license.weights_license",
                    None,
                )
            ]
        return []


# --------------------------------------------------------------------------------------------
# kind: vla
# --------------------------------------------------------------------------------------------


class VlaManifest(WeightsManifest):
    """A vision-language-action policy.

    Attributes:
        model_family: The policy family (e.g. ``openvla``, ``pi0``); picks the loader.
        action: What the policy emits.
    """

    kind: Literal["vla"]
    model_family: Annotated[str, StringConstraints(pattern=r"^[a-z0-9][a-z0-9_.-]*$")]
    action: ActionContract


# --------------------------------------------------------------------------------------------
# kind: ros_action
# --------------------------------------------------------------------------------------------


class RosActionManifest(ManifestBase):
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

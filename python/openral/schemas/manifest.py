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
them into :class:`openral.ManifestError`. What each detector engine allows comes from the engine
table, :mod:`openral.engines`.

The models live in three modules, all re-exported here and from :mod:`openral.schemas`:
:mod:`.fields` (the shared field types, licence and hardware metadata, weights URIs),
:mod:`.skill` (the base of every kind, ``vla`` and ``ros_action``) and :mod:`.detector`.

Relative paths in a manifest (weights, labels file) resolve against the skill folder, which the
loader passes in the validation context (``{"skill_dir": Path}``) and which each manifest keeps
as :attr:`~.skill.ManifestBase.skill_dir` (not a field: neither read from YAML nor serialised).

A skill folder may come from a third party, so the files it names are checked (see
:mod:`.files`): a labels file must be a regular file that stays inside the skill folder once
symlinks are resolved, within :data:`~.files.MAX_LABELS_FILE_BYTES`; a relative weights path
must likewise resolve inside the folder and be a regular file (or a model folder), while an
absolute weights path is the manifest's explicit choice of a place on this machine and may be
anywhere, but is still refused when it is a FIFO, a device or oversized. The ``name`` must make
a valid tee branch name (:data:`DETECTOR_BRANCH_PREFIX` + name, by ``BranchSpec``'s rule), and
``sidecar.trust_remote_code`` needs a ``weights_uri`` pinned to a commit
(``hf://org/repo@<40-hex commit>``, see :attr:`HfRef.is_pinned`).

Example:
    >>> m = MANIFEST_ADAPTER.validate_python({
    ...     "schema_version": "0.1", "kind": "ros_action", "name": "pick", "version": "1.0",
    ...     "description": "Pick an object.", "action_server": "/arm/pick",
    ...     "action_type": "my_pkg/action/Pick",
    ...     "license": {"spdx": "Apache-2.0", "commercial_use": True}})
    >>> type(m).__name__, m.action_server
    ('RosActionManifest', '/arm/pick')
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, TypeAdapter

from openral.schemas.detector import (
    DETECTOR_ENGINES,
    DETECTOR_RUNTIMES,
    OUTPUT_FORMATS,
    ColorOrder,
    DetectorContract,
    DetectorEngine,
    DetectorManifest,
    DetectorRuntime,
    OutputFormat,
    Preprocessing,
    ResizeMode,
    SidecarConfig,
    resolve_engine,
)
from openral.schemas.fields import HardwareHints, HfRef, LicenseInfo, parse_weights_uri
from openral.schemas.skill import (
    BRANCH_NAME_MAX,
    DETECTOR_BRANCH_PREFIX,
    SCHEMA_VERSION,
    ActionContract,
    RosActionManifest,
    VlaManifest,
)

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

RSkillManifest = Annotated[
    VlaManifest | RosActionManifest | DetectorManifest, Field(discriminator="kind")
]
"""Any rSkill manifest, discriminated on ``kind``. Validate with :data:`MANIFEST_ADAPTER`."""

AnyManifest = VlaManifest | RosActionManifest | DetectorManifest

MANIFEST_ADAPTER: TypeAdapter[AnyManifest] = TypeAdapter(RSkillManifest)
"""Validates a mapping into the manifest class its ``kind`` names."""

MANIFEST_KINDS: tuple[str, ...] = ("vla", "ros_action", "detector")

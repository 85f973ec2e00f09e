"""Typed data of openral: rSkill manifests and the perception messages.

Manifests (``rskills/<name>/rskill.yaml``) are read with :func:`load_manifest`, which returns a
:class:`VlaManifest`, :class:`RosActionManifest` or :class:`DetectorManifest` (the
:data:`RSkillManifest` union, discriminated on ``kind``) or raises :class:`openral.ManifestError`
listing every problem with its field path and a stable code.

Example:
    >>> from openral.schemas import load_manifest
    >>> from openral.skills import default_skill_dirs
    >>> m = load_manifest(default_skill_dirs()[0] / "nanodet-coco")
    >>> m.detector.input_size, len(m.detector.resolved_labels)
    ([416, 416], 80)
"""

from __future__ import annotations

from openral.schemas.loader import (
    MANIFEST_FILENAME,
    load_manifest,
    manifest_file,
    manifest_json_schema,
    parse_manifest,
    problems_from_validation,
)
from openral.schemas.manifest import (
    DETECTOR_ENGINES,
    DETECTOR_RUNTIMES,
    MANIFEST_ADAPTER,
    MANIFEST_KINDS,
    OUTPUT_FORMATS,
    SCHEMA_VERSION,
    ActionContract,
    AnyManifest,
    ColorOrder,
    DetectorContract,
    DetectorEngine,
    DetectorManifest,
    DetectorRuntime,
    HardwareHints,
    HfRef,
    LicenseInfo,
    OutputFormat,
    Preprocessing,
    ResizeMode,
    RosActionManifest,
    RSkillManifest,
    SidecarConfig,
    VlaManifest,
    parse_weights_uri,
    resolve_engine,
)
from openral.schemas.messages import BBox, ObjectDetection2D, ObjectsMetadata

__all__ = [
    "DETECTOR_ENGINES",
    "DETECTOR_RUNTIMES",
    "MANIFEST_ADAPTER",
    "MANIFEST_FILENAME",
    "MANIFEST_KINDS",
    "OUTPUT_FORMATS",
    "SCHEMA_VERSION",
    "ActionContract",
    "AnyManifest",
    "BBox",
    "ColorOrder",
    "DetectorContract",
    "DetectorEngine",
    "DetectorManifest",
    "DetectorRuntime",
    "HardwareHints",
    "HfRef",
    "LicenseInfo",
    "ObjectDetection2D",
    "ObjectsMetadata",
    "OutputFormat",
    "Preprocessing",
    "RSkillManifest",
    "ResizeMode",
    "RosActionManifest",
    "SidecarConfig",
    "VlaManifest",
    "load_manifest",
    "manifest_file",
    "manifest_json_schema",
    "parse_manifest",
    "parse_weights_uri",
    "problems_from_validation",
    "resolve_engine",
]

"""Detectors in tiers, built from rSkill manifests, and the runner that attaches them to a bus.

Example:
    >>> import numpy as np
    >>> from openral.detectors import DetectorTier, build_manifest_detector
    >>> from openral.skills import SkillRegistry
    >>> det = build_manifest_detector(SkillRegistry.default().get("nanodet-coco"))
    >>> det.tier in (DetectorTier.CPU_ONNX, DetectorTier.GPU_ZERO_COPY)  # the GPU one with CUDA
    True
    >>> from openral.bus import Frame
    >>> det.detect(Frame(np.zeros((240, 320, 3), np.uint8), sensor_id="cam0")).detections
    []
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from openral.detectors.base import DEFAULT_MAX_FPS, Detector, DetectorTier, metadata_from_boxes
from openral.detectors.gpu import (
    GpuZeroCopyDetector,
    auto_engine,
    gpu_tier_unavailable,
    require_tensorrt,
)
from openral.detectors.gpu_engine_choice import precision, precision_tag
from openral.detectors.locateanything import LocateAnythingDetector, SidecarStatus
from openral.detectors.omdet import OmDetTurboDetector, boxes_from_results, omdet_available
from openral.detectors.onnx import OnnxCpuDetector, find_onnxruntime_library, load_onnxruntime
from openral.detectors.runner import CallbackSink, DetectorRunner, JsonlSink, RunnerStats, Sink
from openral.detectors.shared import SHARED_TIERS, EngineShare, SharedDetector, SharedEngine
from openral.errors import DetectorError
from openral.platform import Platform, detect_platform
from openral.schemas import AnyManifest, DetectorManifest

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_MAX_FPS",
    "CallbackSink",
    "Detector",
    "DetectorRunner",
    "DetectorTier",
    "EngineShare",
    "GpuZeroCopyDetector",
    "JsonlSink",
    "LocateAnythingDetector",
    "OmDetTurboDetector",
    "OnnxCpuDetector",
    "Platform",
    "RunnerStats",
    "SharedDetector",
    "SharedEngine",
    "SidecarStatus",
    "Sink",
    "boxes_from_results",
    "build_manifest_detector",
    "detect_platform",
    "find_onnxruntime_library",
    "gpu_tier_unavailable",
    "load_onnxruntime",
    "metadata_from_boxes",
    "omdet_available",
    "select_tier",
]


def select_tier(
    manifest: DetectorManifest, platform: Platform | None = None
) -> tuple[DetectorTier, str]:
    """The tier a manifest's detector gets on this host, and why: the first of its engine's
    tiers (the engine table, :mod:`openral.engines`) that can run here."""
    spec = manifest.engine_spec
    if DetectorTier.GPU_ZERO_COPY not in spec.tiers:
        where = ""
        if platform is not None:
            where = spec.on_cuda if platform.has_cuda else spec.on_cpu
        return DetectorTier(spec.tiers[0]), f"engine {spec.name} {spec.runs}{where}"
    why = "ONNX engine on ONNX Runtime's CPU provider"
    if platform is None or platform.has_cuda:
        why_not = gpu_tier_unavailable(spec.name)
        if why_not is None:
            if manifest.runtime == "tensorrt":
                eng, reason = "ONNX Runtime's TensorRT provider", "runtime tensorrt"
                half, cl, _ = precision(manifest, "tensorrt", None, None)
            else:
                eng, reason = auto_engine(spec.gpu_engines)
                half, cl, _ = precision(manifest, eng, None, None)
            tag = precision_tag(half, cl)
            how = f" in {tag} (the manifest's)" if tag else ""
            return (
                DetectorTier.GPU_ZERO_COPY,
                f"CUDA frames -> NVRTC preprocessing kernel -> {eng}{how} ({reason}), no host copy",
            )
        if platform is not None:
            why += f" (GPU tier unavailable: {why_not})"
    else:
        why += " (no CUDA driver on this host)"
    return DetectorTier.CPU_ONNX, why


#: The detector class of each tier.
_TIER_DETECTORS: dict[DetectorTier, Callable[..., Detector]] = {
    DetectorTier.GPU_ZERO_COPY: GpuZeroCopyDetector,
    DetectorTier.CPU_ONNX: OnnxCpuDetector,
    DetectorTier.ZEROSHOT_HF: OmDetTurboDetector,
    DetectorTier.VLM_SIDECAR: LocateAnythingDetector,
}


def build_manifest_detector(
    manifest: AnyManifest, *, weights: Path | None = None, max_batch: int = 1
) -> Detector:
    """Builds the detector a manifest describes, on the tier the capability probe picks.

    Each tier has its detector class: ``zeroshot_hf``'s tier builds an
    :class:`OmDetTurboDetector` (loads the model now; needs the ``hf`` extra), ``vlm_sidecar``'s a
    :class:`LocateAnythingDetector` (connects, or starts the sidecar, on its first frame; needs
    the ``sidecar`` extra).

    ``max_batch`` (frames of several cameras in one inference) is the GPU and the CPU tier's
    (the GPU tier's torch engine; ONNX Runtime on the CPU, for a model that takes a batch);
    where the engine cannot, the detector runs one frame at a time (logged). The other tiers
    detect one frame at a time.

    Raises:
        DetectorError: the manifest is not a detector, its weights are missing (the message says
            where it looked and how to provide them), or its engine can't run here (code
            ``extra_missing`` when an optional extra is not installed; ``engine_unavailable``
            for ``runtime: tensorrt`` where ONNX Runtime has no TensorRT provider).
    """
    if not isinstance(manifest, DetectorManifest):
        raise DetectorError(f"{manifest.name}: kind '{manifest.kind}' is not a detector")
    if manifest.runtime == "tensorrt":
        # Runs on TensorRT in the GPU tier or is refused: never silently on the CPU tier.
        require_tensorrt(gpu_tier_unavailable(manifest.resolved_engine))
    tier, why = select_tier(manifest)
    build = _TIER_DETECTORS.get(tier)
    if build is not None and tier in SHARED_TIERS and max_batch > 1:
        try:
            return build(manifest, weights=weights, max_batch=max_batch)
        except DetectorError as e:
            if e.code not in ("engine_unavailable", "extra_missing", "model_mismatch"):
                raise
            log.warning("%s: no batch of %d on tier %s (%s): one frame at a time",
                        manifest.name, max_batch, tier.value, e)  # fmt: skip
    if build is not None:
        return build(manifest, weights=weights)
    raise DetectorError(
        f"{manifest.name}: tier {tier.value} ({why}) is not available in this build",
        code="tier_unavailable",
    )

"""What every detector tier shares: the tier enum, the Detector interface, result conversion."""

from __future__ import annotations

import abc
import enum
from collections.abc import Sequence
from typing import Any

import numpy as np

from openral.errors import DetectorError
from openral.schemas import BBox, DetectorManifest, ObjectDetection2D, ObjectsMetadata

__all__ = [
    "DEFAULT_MAX_FPS",
    "Detector",
    "DetectorTier",
    "RawDetection",
    "metadata_from_boxes",
]

#: One detection as the native layer returns it: (class_id, score, x1, y1, x2, y2), frame pixels.
RawDetection = tuple[int, float, float, float, float, float]


class DetectorTier(enum.StrEnum):
    """Where a detector runs: zero-copy on the GPU (device frames into model tensors in place),
    ONNX Runtime on the CPU, an open-vocabulary model in the process (OmDet-Turbo), or a VLM
    grounding sidecar over ZMQ (:func:`openral.detectors.select_tier` picks one)."""

    GPU_ZERO_COPY = "GPU_ZERO_COPY"
    CPU_ONNX = "CPU_ONNX"
    ZEROSHOT_HF = "ZEROSHOT_HF"
    VLM_SIDECAR = "VLM_SIDECAR"


#: Engine-aware default rates for the detector's branch (and its publishing), frames per second.
DEFAULT_MAX_FPS: dict[str, float] = {
    "nanodet_onnx": 5.0,
    "rtdetr_onnx": 5.0,
    "zeroshot_hf": 2.0,
    "vlm_sidecar": 0.5,
}


def metadata_from_boxes(
    boxes: Sequence[RawDetection],
    labels: Sequence[str],
    *,
    stamp_ns: int,
    sensor_id: str,
    model_id: str,
    frame_id: str | None = None,
) -> ObjectsMetadata:
    """Turns native ``(class_id, score, x1, y1, x2, y2)`` tuples into :class:`ObjectsMetadata`."""
    dets = []
    for class_id, score, x1, y1, x2, y2 in boxes:
        cid = int(class_id)
        label = labels[cid] if 0 <= cid < len(labels) else f"class_{cid}"
        dets.append(
            ObjectDetection2D(
                label=label,
                class_id=cid,
                confidence=min(1.0, max(0.0, float(score))),
                bbox=BBox.from_xyxy(float(x1), float(y1), float(x2), float(y2)),
            )
        )
    return ObjectsMetadata(
        stamp_ns=stamp_ns,
        frame_id=frame_id or sensor_id,
        sensor_id=sensor_id,
        model_id=model_id,
        detections=dets,
    )


class Detector(abc.ABC):
    """A detector built from a manifest: ``detect(frame) -> ObjectsMetadata``.

    Attributes:
        manifest: The skill manifest it was built from.
        tier: Where it runs.
    """

    tier: DetectorTier

    def __init__(self, manifest: DetectorManifest):
        self.manifest = manifest
        self.score_threshold = self.default_score_threshold

    @property
    def default_score_threshold(self) -> float:
        """The manifest's ``score_threshold`` (0 when it has none)."""
        t = self.manifest.detector.score_threshold
        return float(t) if t is not None else 0.0

    def set_score_threshold(self, value: float) -> None:
        """The confidence a detection needs, from the next frame on.

        Raises:
            DetectorError: ``value`` is not a number in 0..1 (code ``bad_argument``).
        """
        if not 0.0 <= value <= 1.0:  # also refuses NaN
            raise DetectorError(
                f"{self.manifest.name}: score_threshold {value} is outside 0..1",
                code="bad_argument",
            )
        self.score_threshold = float(value)

    @property
    def model_id(self) -> str:
        """``<skill name>@<version>``, carried by every result."""
        return f"{self.manifest.name}@{self.manifest.version}"

    @property
    def labels(self) -> list[str]:
        """Class names, by class id."""
        return list(self.manifest.detector.resolved_labels)

    @property
    def engine(self) -> str:
        """The manifest's (resolved) engine."""
        return str(self.manifest.resolved_engine)

    @property
    def default_max_fps(self) -> float:
        """The manifest's ``max_fps`` or the engine-aware default."""
        if self.manifest.max_fps is not None:
            return float(self.manifest.max_fps)
        return DEFAULT_MAX_FPS.get(self.engine, 5.0)

    @abc.abstractmethod
    def detect(self, frame_rgb: np.ndarray[Any, Any], sensor_id: str = "cam0") -> ObjectsMetadata:
        """Detects objects in an HxWx3 uint8 RGB frame; boxes are in that frame's pixels."""

    def close(self) -> None:  # noqa: B027 (optional hook)
        """Releases what the detector holds (models, sessions, processes)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.model_id}, tier={self.tier.value})"

"""What every detector tier shares: the tier enum, the Detector interface, result conversion."""

from __future__ import annotations

import abc
import dataclasses
import enum
import inspect
import math
import time
import warnings
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from openral.errors import DetectorError
from openral.schemas import BBox, DetectorManifest, ObjectDetection2D, ObjectsMetadata
from openral.sidecar.grounding import match_label

__all__ = [
    "DEFAULT_MAX_FPS",
    "Box",
    "Detector",
    "DetectorTier",
    "FrameId",
    "RawDetection",
    "metadata_from_boxes",
]

#: One detection as the native layer returns it: (class_id, score, x1, y1, x2, y2), frame pixels.
RawDetection = tuple[int, float, float, float, float, float]

#: One box for :func:`metadata_from_boxes`: ``(class, score, x1, y1, x2, y2)`` in frame pixels,
#: ``class`` being a class id (an index into the labels) or a label (matched against them).
Box = tuple[int | str, float, float, float, float, float]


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


def _class_of(key: object, labels: Sequence[str], drop_unknown: bool) -> tuple[int, str] | None:
    """The class id and label a box's ``class`` names in ``labels``; a class id beyond them is
    ``class_<id>`` (kept: a model may know more classes than its manifest names) unless
    ``drop_unknown``; a label that matches nothing is ``None``."""
    if isinstance(key, str):
        cid = match_label(key, labels)
        return None if cid is None else (cid, labels[cid])
    cid = int(key)  # type: ignore[call-overload]  # numpy and torch integers too
    if 0 <= cid < len(labels):
        return cid, labels[cid]
    return None if drop_unknown or cid < 0 else (cid, f"class_{cid}")


def metadata_from_boxes(
    boxes: Iterable[Sequence[Any]],
    labels: Sequence[str],
    *,
    stamp_ns: int,
    sensor_id: str,
    model_id: str,
    frame_id: str | None = None,
    score_threshold: float = 0.0,
    frame_size: tuple[int, int] | None = None,
    min_size: float = 0.0,
    drop_unknown: bool = False,
) -> ObjectsMetadata:
    """Turns ``(class, score, x1, y1, x2, y2)`` boxes (:data:`Box`) into :class:`ObjectsMetadata`.

    The one conversion every tier uses (native ONNX and GPU results, OmDet-Turbo's, the
    grounding sidecar's). ``class`` is a class id into ``labels`` (a closed vocabulary), or a
    label, matched against ``labels`` as an open-vocabulary query is
    (:func:`openral.sidecar.grounding.match_label`); either way the detection carries the
    label's position and its name in ``labels``. A class id beyond ``labels`` is named
    ``class_<id>`` (a model may know more classes than its manifest lists) unless
    ``drop_unknown`` (an open-vocabulary model's index into its queries). A box is dropped when
    its label matches nothing in ``labels``, a value is not finite, or its score is below
    ``score_threshold``. Corners are reordered when inverted and, given ``frame_size`` ``(width,
    height)``, clipped to the frame; boxes with no area, or narrower or lower than ``min_size``
    pixels, are dropped. Confidence is the score clamped to 0..1; the detections are sorted by
    it, best first (stable).

    Example:
        >>> meta = metadata_from_boxes(
        ...     [(1, 0.9, -5.0, 10.0, 50.0, 40.0), ("Cups", 0.95, 0, 0, 8, 8),
        ...      (7, 0.99, 0, 0, 9, 9), ("plate", 0.99, 0, 0, 9, 9)],
        ...     ["cup", "jar"], stamp_ns=0, sensor_id="cam0", model_id="m@1", frame_size=(64, 48))
        >>> [(d.label, d.class_id, d.bbox.xyxy[2]) for d in meta.detections]
        [('class_7', 7, 9.0), ('cup', 0, 8.0), ('jar', 1, 50.0)]
    """
    kept: list[tuple[float, ObjectDetection2D]] = []
    for box in boxes:
        key, score, *corners = box
        named = _class_of(key, labels, drop_unknown)
        s = float(score)
        coords = [float(v) for v in corners]
        if named is None or len(coords) != 4 or not all(math.isfinite(v) for v in (s, *coords)):
            continue
        if s < score_threshold:
            continue
        x1, x2 = sorted((coords[0], coords[2]))
        y1, y2 = sorted((coords[1], coords[3]))
        if frame_size is not None:
            fw, fh = float(frame_size[0]), float(frame_size[1])
            x1, x2 = min(max(x1, 0.0), fw), min(max(x2, 0.0), fw)
            y1, y2 = min(max(y1, 0.0), fh), min(max(y2, 0.0), fh)
        w, h = x2 - x1, y2 - y1
        if w <= 0.0 or h <= 0.0 or w < min_size or h < min_size:
            continue
        cid, label = named
        det = ObjectDetection2D(
            label=label,
            class_id=cid,
            confidence=min(1.0, max(0.0, s)),
            bbox=BBox.from_xyxy(x1, y1, x2, y2),
        )
        kept.append((s, det))
    kept.sort(key=lambda t: -t[0])
    return ObjectsMetadata(
        stamp_ns=stamp_ns,
        frame_id=frame_id or sensor_id,
        sensor_id=sensor_id,
        model_id=model_id,
        detections=[d for _, d in kept],
    )


@dataclasses.dataclass(frozen=True)
class FrameId:
    """The identity of the frame a tier's :meth:`Detector._detect` is given; its result carries
    ``sensor_id`` and ``stamp_ns`` as they are.

    Attributes:
        sensor_id: The camera it came from (the result's ``sensor_id`` and ``frame_id``).
        stamp_ns: Its capture time, ns since the Unix epoch (the result's ``stamp_ns``).
        source_size: ``(width, height)`` of the source frame when the pixels are that frame
            letterboxed by the bus to the detector's :attr:`Detector.frame_size`; ``None``
            when they are the source frame itself.
    """

    sensor_id: str
    stamp_ns: int
    source_size: tuple[int, int] | None = None


def _restamped(meta: ObjectsMetadata, stamp_ns: int | None) -> ObjectsMetadata:
    if stamp_ns is None or meta.stamp_ns == stamp_ns:
        return meta
    return meta.model_copy(update={"stamp_ns": stamp_ns})


class Detector(abc.ABC):
    """A detector built from a manifest: ``detect(pixels, sensor_id, stamp_ns=...)`` gives
    the frame's :class:`ObjectsMetadata`.

    :meth:`detect` is the one entry point; a tier implements :meth:`_detect`, which receives the
    frame's identity (its sensor and capture time) and stamps its result with it, so no tier
    reads the clock and no caller restamps a result.

    Attributes:
        manifest: The skill manifest it was built from.
        tier: Where it runs.
    """

    tier: DetectorTier

    def __init__(self, manifest: DetectorManifest):
        self.manifest = manifest
        self.score_threshold = self.default_score_threshold

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        legacy = cls.__dict__.get("detect")
        if legacy is None or "stamp_ns" in inspect.signature(legacy).parameters:
            return
        # Deprecated: a subclass overriding detect(frame, sensor_id) from before the frame's
        # identity was passed in. It keeps working: its results are restamped with the frame's
        # capture time (one copy per frame, which overriding _detect avoids).
        warnings.warn(
            f"{cls.__qualname__} overrides detect(frame, sensor_id); override "
            "_detect(pixels, frame: FrameId) instead (detect() now takes "
            "the frame's stamp_ns)",
            DeprecationWarning,
            stacklevel=2,
        )

        def detect(
            self: Detector,
            pixels: np.ndarray[Any, Any],
            sensor_id: str = "cam0",
            *,
            stamp_ns: int | None = None,
            source_size: tuple[int, int] | None = None,
        ) -> ObjectsMetadata:
            return _restamped(legacy(self, pixels, sensor_id), stamp_ns)

        detect.__doc__ = legacy.__doc__
        cls.detect = detect  # type: ignore[method-assign]
        if getattr(getattr(cls, "_detect", None), "__isabstractmethod__", False):
            # A direct subclass whose detect() is the whole detector: it is the tier's _detect.
            def _detect(
                self: Detector, pixels: np.ndarray[Any, Any], frame: FrameId
            ) -> ObjectsMetadata:
                return _restamped(legacy(self, pixels, frame.sensor_id), frame.stamp_ns)

            cls._detect = _detect  # type: ignore[method-assign]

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

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """The ``(width, height)`` its frames should have, letterboxed by the bus (a branch of
        that size), or ``None`` for source-size frames (the default: the tier resizes itself)."""
        return None

    def detect(
        self,
        pixels: np.ndarray[Any, Any],
        sensor_id: str = "cam0",
        *,
        stamp_ns: int | None = None,
        source_size: tuple[int, int] | None = None,
    ) -> ObjectsMetadata:
        """Detects objects in an HxWx3 uint8 RGB frame; boxes are in the source frame's pixels.

        Args:
            pixels: The frame.
            sensor_id: The camera it came from (the result's ``sensor_id`` and ``frame_id``).
            stamp_ns: Its capture time (the result's ``stamp_ns``); only when none is given is
                the clock read, here, for a frame of unknown time.
            source_size: ``(width, height)`` of the source frame when ``pixels`` is that frame
                letterboxed by the bus to :attr:`frame_size`; boxes then come back in the
                source's pixels. Only a detector with a ``frame_size`` takes scaled frames.

        Raises:
            DetectorError: ``bad_argument`` for a negative ``stamp_ns``, or a ``source_size``
                given to a detector that takes source-size frames only; ``bad_frame`` (or the
                tier's own codes) for pixels it cannot use.
        """
        if stamp_ns is None:
            stamp_ns = time.time_ns()
        elif stamp_ns < 0:
            raise DetectorError(
                f"{self.model_id}: stamp_ns must be >= 0, got {stamp_ns}", code="bad_argument"
            )
        if source_size is not None and self.frame_size is None:
            shape: tuple[int, ...] = tuple(getattr(pixels, "shape", ()))
            if len(shape) < 2 or (int(shape[1]), int(shape[0])) != tuple(source_size):
                raise DetectorError(
                    f"{self.model_id}: takes source-size frames only, got {shape} pixels of a "
                    f"{source_size[0]}x{source_size[1]} source",
                    code="bad_argument",
                )
            source_size = None
        return self._detect(pixels, FrameId(sensor_id, stamp_ns, source_size))

    @abc.abstractmethod
    def _detect(self, pixels: np.ndarray[Any, Any], frame: FrameId) -> ObjectsMetadata:
        """The tier's detection: its result carries ``frame.sensor_id`` and ``frame.stamp_ns``.

        ``frame.source_size`` is ``None`` unless the detector has a :attr:`frame_size` and
        ``pixels`` is a source frame of that size letterboxed to it (see :meth:`detect`).
        """

    def close(self) -> None:  # noqa: B027 (optional hook)
        """Releases what the detector holds (models, sessions, processes)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.model_id}, tier={self.tier.value})"

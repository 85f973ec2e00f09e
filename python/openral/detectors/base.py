"""What every detector tier shares: the tier enum, the Detector interface, result conversion."""

from __future__ import annotations

import abc
import enum
import math
from collections.abc import Collection, Iterable, Sequence
from typing import Any, Literal

import numpy as np

from openral._native import CudaFrame, Frame
from openral.engines import ENGINES
from openral.errors import DetectorError
from openral.schemas import BBox, DetectorManifest, ObjectDetection2D, ObjectsMetadata
from openral.sidecar.grounding import match_label

__all__ = [
    "DEFAULT_MAX_FPS",
    "Box",
    "Detector",
    "DetectorTier",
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


#: Engine-aware default rates for the detector's branch (and its publishing), frames per second,
#: from the engine table.
DEFAULT_MAX_FPS: dict[str, float] = {e.name: e.default_max_fps for e in ENGINES}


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
    classes: Collection[str] | None = None,
) -> ObjectsMetadata:
    """Turns ``(class, score, x1, y1, x2, y2)`` boxes (:data:`Box`) into :class:`ObjectsMetadata`.

    The one conversion every tier uses (native ONNX and GPU results, OmDet-Turbo's, the grounding
    sidecar's). ``class`` is a class id into ``labels`` (a closed vocabulary), or a label, matched
    against ``labels`` as an open-vocabulary query is
    (:func:`openral.sidecar.grounding.match_label`); either way the detection carries the label's
    position and its name in ``labels``. A class id beyond ``labels`` is named ``class_<id>`` (a
    model may know more classes than its manifest lists) unless ``drop_unknown`` (an open-vocabulary
    model's index into its queries). A box is dropped when its label matches nothing in ``labels``
    (or, given ``classes``, is not one of them), a value is not finite, or its score is below
    ``score_threshold``. Corners are reordered when inverted and, given ``frame_size`` ``(width,
    height)``, clipped to the frame; boxes with no area, or narrower or lower than ``min_size``
    pixels, are dropped. Confidence is the score clamped to 0..1; the detections are sorted by it,
    best first (stable).

    Example:
        >>> meta = metadata_from_boxes(
        ...     [(1, 0.9, -5.0, 10.0, 50.0, 40.0), ("Cups", 0.95, 0, 0, 8, 8),
        ...      (7, 0.99, 0, 0, 9, 9), ("plate", 0.99, 0, 0, 9, 9)],
        ...     ["cup", "jar"], stamp_ns=0, sensor_id="cam0", model_id="m@1", frame_size=(64, 48))
        >>> [(d.label, d.class_id, d.bbox.xyxy[2]) for d in meta.detections]
        [('class_7', 7, 9.0), ('cup', 0, 8.0), ('jar', 1, 50.0)]
    """
    kept: list[tuple[float, ObjectDetection2D]] = []
    isfinite = math.isfinite
    clip = frame_size is not None
    fw, fh = (float(frame_size[0]), float(frame_size[1])) if frame_size is not None else (0, 0)
    for box in boxes:  # every frame of every tier: plain comparisons, no helper per value
        key, score, *corners = box
        if len(corners) != 4:
            continue
        named = _class_of(key, labels, drop_unknown)
        if named is None or (classes is not None and named[1] not in classes):
            continue
        s = float(score)
        a, b, c, d = float(corners[0]), float(corners[1]), float(corners[2]), float(corners[3])
        if not (isfinite(s) and isfinite(a) and isfinite(b) and isfinite(c) and isfinite(d)):
            continue
        if s < score_threshold:
            continue
        x1, x2 = (a, c) if a <= c else (c, a)
        y1, y2 = (b, d) if b <= d else (d, b)
        if clip:
            x1 = 0.0 if x1 < 0.0 else fw if x1 > fw else x1
            x2 = 0.0 if x2 < 0.0 else fw if x2 > fw else x2
            y1 = 0.0 if y1 < 0.0 else fh if y1 > fh else y1
            y2 = 0.0 if y2 < 0.0 else fh if y2 > fh else y2
        w, h = x2 - x1, y2 - y1
        if w <= 0.0 or h <= 0.0 or w < min_size or h < min_size:
            continue
        cid, label = named
        det = ObjectDetection2D(
            label=label,
            class_id=cid,
            confidence=1.0 if s > 1.0 else 0.0 if s <= 0.0 else s,
            bbox=BBox(x=x1, y=y1, width=w, height=h),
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


class Detector(abc.ABC):
    """A detector built from a manifest: ``detect(frame)`` gives the frame's
    :class:`ObjectsMetadata`.

    A frame is the bus's :class:`~openral.bus.Frame` (host pixels) or
    :class:`~openral.bus.CudaFrame` (device memory), and carries its own identity: sensor,
    sequence number, capture time, source size. Every tier implements :meth:`detect` and stamps
    its result with that identity, so no tier reads the clock and no caller restamps a result.
    A frame that did not come from a bus (a still, a test image) is made with
    ``Frame(array, sensor_id=..., capture_ns=...)``.

    Attributes:
        manifest: The skill manifest it was built from.
        tier: Where it runs.
        memory: What its branch carries: ``system`` frames, or ``cuda`` for a tier that reads
            device memory (the runner asks the bus for a CUDA branch where it has a context).
    """

    tier: DetectorTier
    memory: Literal["system", "cuda"] = "system"

    def __init__(self, manifest: DetectorManifest):
        self.manifest = manifest
        self.score_threshold = self.default_score_threshold
        #: The labels reported (``None``: all), set by :meth:`set_classes`.
        self.classes: frozenset[str] | None = None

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

    def set_classes(self, classes: Iterable[str] | None) -> None:
        """Reports only detections with these labels from the next frame on (``None``: all).

        The detector's results are filtered once, where they are made: the score where the
        scores are (the decoder, the model's post-processing), the labels in
        :meth:`metadata`; the runner filters nothing again.
        """
        self.classes = frozenset(classes) if classes is not None else None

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

    @abc.abstractmethod
    def detect(self, frame: Frame | CudaFrame) -> ObjectsMetadata:
        """Detects objects in a frame; boxes are in the source frame's pixels, the result
        carries the frame's ``sensor_id`` and ``capture_ns``.

        A frame whose size is not its source's is one the bus letterboxed to :attr:`frame_size`;
        only a detector with a ``frame_size`` takes those.

        Raises:
            DetectorError: ``bad_frame`` (or the tier's own codes) for a frame it cannot use,
                ``bad_argument`` for a scaled frame given to a detector of source-size frames.
        """

    #: The most frames :meth:`detect_batch` runs in one inference (1: one at a time).
    max_batch: int = 1

    def detect_batch(self, frames: Sequence[Frame | CudaFrame]) -> list[ObjectsMetadata]:
        """:meth:`detect` on several frames (of one camera or several), results in their
        order. A tier whose engine takes a batch runs up to :attr:`max_batch` of them in one
        inference; the others detect them one by one.

        Raises:
            DetectorError: as :meth:`detect`, for the first frame it cannot use.
        """
        return [self.detect(f) for f in frames]

    def pixels(self, frame: Frame | CudaFrame) -> np.ndarray[Any, Any]:
        """A host frame's HxWx3 RGB pixels (no copy), for the tiers that read RGB arrays.

        Raises:
            DetectorError: ``bad_frame`` for a CUDA frame or one in another pixel format.
        """
        if not isinstance(frame, Frame) or frame.format != "RGB":
            what = "a CUDA frame" if isinstance(frame, CudaFrame) else f"a {frame.format} frame"
            raise DetectorError(
                f"{self.model_id}: takes RGB host frames, got {what}", code="bad_frame"
            )
        return frame.array

    def source_size(self, frame: Frame | CudaFrame) -> tuple[int, int] | None:
        """``(width, height)`` of the source when ``frame`` is it letterboxed to
        :attr:`frame_size`, ``None`` when it is the source frame itself.

        Raises:
            DetectorError: ``bad_argument``: a scaled frame, and this detector takes source-size
                frames only.
        """
        size = (frame.width, frame.height)
        source = (frame.source_width, frame.source_height) if isinstance(frame, Frame) else size
        if source == size:
            return None
        if self.frame_size is None:
            raise DetectorError(
                f"{self.model_id}: takes source-size frames only, got {size[0]}x{size[1]} "
                f"pixels of a {source[0]}x{source[1]} source",
                code="bad_argument",
            )
        return source

    def metadata(
        self, boxes: Iterable[Sequence[Any]], frame: Frame | CudaFrame, **options: Any
    ) -> ObjectsMetadata:
        """:func:`metadata_from_boxes` for ``frame``'s boxes: stamped with its identity, named
        with this detector's labels and model id, only its :attr:`classes` kept (``options``
        are the function's others; ``labels`` among them for an open vocabulary)."""
        options.setdefault("labels", self.labels)
        return metadata_from_boxes(
            boxes,
            stamp_ns=frame.capture_ns,
            sensor_id=frame.sensor_id,
            model_id=self.model_id,
            classes=self.classes,
            **options,
        )

    @property
    def users(self) -> int:
        """How many cameras' skills use this detector's engine (1: it is its own; a
        :class:`~openral.detectors.SharedDetector` counts its engine's handles)."""
        return 1

    def close(self) -> None:  # noqa: B027 (optional hook)
        """Releases what the detector holds (models, sessions, processes)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.model_id}, tier={self.tier.value})"

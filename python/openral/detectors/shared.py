"""One engine for several cameras: the skills of a robot's cameras that run the same detector
share one loaded model, and the GPU tier runs their frames in one batch.

A :class:`SharedEngine` holds one detector (the *engine*) and hands out
:class:`SharedDetector` handles, one per camera's skill. A handle is a :class:`Detector` like
any other (the runner, the doors and the views see no difference), with its own score
threshold and classes. Its :meth:`~SharedDetector.detect` queues the frame; whichever caller
finds the engine free runs one :meth:`Detector.detect_batch` over the frames waiting with the
same settings (up to the engine's ``max_batch``) and hands every caller its own result.
Nothing waits for a batch to fill: frames that arrive while the engine runs make up the next
batch (continuous batching), so one camera alone pays no added latency and many cameras get
batches as large as the load makes them. A frame the engine cannot use fails its own caller
only: a batch that raises is run again one frame at a time.

:class:`EngineShare` is the detector factory a :class:`~openral.skills.SkillRouter` gives its
cameras' runners: the first camera that activates a skill builds its engine (the GPU tier with
``max_batch`` = the number of cameras), the others get handles to it, and the engine is
released when the last handle is. Open-vocabulary detectors (a query or a vocabulary of their
own) are not shared: each camera keeps its own.

Example:
    >>> import numpy as np
    >>> from openral.bus import Frame
    >>> from openral.skills import SkillRegistry
    >>> share = EngineShare(max_batch=2)
    >>> head = share(SkillRegistry.default().get("nanodet-coco"))
    >>> wrist = share(SkillRegistry.default().get("nanodet-coco"))
    >>> head.engine_detector is wrist.engine_detector, head.users
    (True, 2)
    >>> wrist.set_score_threshold(0.9)  # a handle's own, not the other's
    >>> frame = Frame(np.zeros((96, 128, 3), np.uint8), sensor_id="wrist")
    >>> wrist.detect(frame).sensor_id, head.score_threshold
    ('wrist', 0.35)
    >>> head.close(); wrist.close(); share.engines
    {}
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from openral._native import CudaFrame, Frame
from openral.detectors.base import Detector, DetectorTier
from openral.errors import DetectorError
from openral.schemas import AnyManifest, ObjectsMetadata

__all__ = ["EngineShare", "SharedDetector", "SharedEngine"]

log = logging.getLogger(__name__)

#: The tiers whose engine is shared between cameras and takes a batch of their frames: closed
#: vocabularies, no per-camera query.
SHARED_TIERS = frozenset({DetectorTier.GPU_ZERO_COPY, DetectorTier.CPU_ONNX})

#: A request's settings: (score threshold, classes). Frames of one batch share them.
_Settings = tuple[float, frozenset[str] | None]


@dataclass(eq=False)
class _Request:
    frame: Frame | CudaFrame
    settings: _Settings
    done: bool = False
    result: ObjectsMetadata | None = None
    error: Exception | None = None


@dataclass
class _Counters:
    inferences: int = 0
    frames: int = 0
    largest_batch: int = 0
    retried: int = 0  # batches that raised and ran again one frame at a time


class SharedEngine:
    """One detector serving several handles (see the module's docstring).

    Args:
        detector: The engine; closed when the last handle is.
        on_released: Called (with this engine) once its last handle is closed.
    """

    def __init__(
        self, detector: Detector, on_released: Callable[[SharedEngine], object] | None = None
    ):
        self.detector = detector
        self._on_released = on_released
        self._cond = threading.Condition()
        self._queue: list[_Request] = []
        self._busy = False
        self._users = 0
        self._closed = False
        self._counters = _Counters()

    @property
    def users(self) -> int:
        """The handles open now."""
        with self._cond:
            return self._users

    @property
    def closed(self) -> bool:
        """Whether its last handle was closed (and the detector with it)."""
        with self._cond:
            return self._closed

    def stats(self) -> dict[str, int]:
        """Inferences run, frames detected, the largest batch, and batches retried frame by
        frame (one of their frames failed)."""
        with self._cond:
            return dict(vars(self._counters))

    def handle(self) -> SharedDetector:
        """A new handle (a camera's skill).

        Raises:
            RuntimeError: The engine was released (its last handle closed).
        """
        with self._cond:
            if self._closed:
                raise RuntimeError(f"{self.detector.model_id}: the shared engine was released")
            self._users += 1
        return SharedDetector(self)

    def release(self) -> None:
        """One handle less; the last closes the detector."""
        with self._cond:
            self._users -= 1
            last = self._users == 0
            if last:
                self._closed = True
        if last:
            try:
                self.detector.close()
            finally:
                if self._on_released is not None:
                    self._on_released(self)

    def detect(self, frames: Sequence[Frame | CudaFrame], settings: _Settings) -> list[Any]:
        """The frames' results, in order: each an ``ObjectsMetadata`` or the exception its
        frame raised."""
        mine = [_Request(f, settings) for f in frames]
        with self._cond:
            self._queue.extend(mine)
            while not all(r.done for r in mine):
                if self._busy:
                    self._cond.wait()
                    continue
                batch = self._take()
                self._busy = True
                self._cond.release()
                try:
                    self._run(batch)
                finally:
                    for r in batch:  # interrupted (KeyboardInterrupt, ...): nobody waits on
                        if not r.done:
                            r.error = RuntimeError("the shared engine's run was interrupted")
                            r.done = True
                    self._cond.acquire()
                    self._busy = False
                    self._cond.notify_all()
        return [r.error if r.error is not None else r.result for r in mine]

    def _take(self) -> list[_Request]:
        """The oldest request and those waiting with its settings, up to ``max_batch``."""
        first = self._queue[0].settings
        batch = [r for r in self._queue if r.settings == first][: max(1, self.detector.max_batch)]
        taken = set(map(id, batch))
        self._queue = [r for r in self._queue if id(r) not in taken]
        return batch

    def _run(self, batch: list[_Request]) -> None:
        """Detects a batch (outside the lock: one runner of the engine at a time)."""
        det = self.detector
        threshold, classes = batch[0].settings
        try:
            if det.score_threshold != threshold:
                det.set_score_threshold(threshold)
            det.set_classes(classes)
            results = det.detect_batch([r.frame for r in batch])
            for r, m in zip(batch, results, strict=True):
                r.result = m
            inferences, retried = 1, 0
        except Exception as e:
            if len(batch) == 1:
                batch[0].error = e
                inferences, retried = 1, 0
            else:  # one frame's fault fails that frame only
                for r in batch:
                    try:
                        r.result = det.detect(r.frame)
                    except Exception as one:
                        r.error = one
                inferences, retried = 1 + len(batch), 1
        for r in batch:
            r.done = True
        c = self._counters
        with self._cond:
            c.inferences += inferences
            c.frames += len(batch)
            c.largest_batch = max(c.largest_batch, len(batch))
            c.retried += retried


class SharedDetector(Detector):
    """A camera's handle on a :class:`SharedEngine`: the engine's manifest, tier and frames,
    its own score threshold and classes. :meth:`close` releases the handle (the engine goes
    with the last one)."""

    def __init__(self, engine: SharedEngine):
        inner = engine.detector
        self._engine = engine
        self._closed = False
        super().__init__(inner.manifest)  # the engine's default threshold, every class
        self.tier = inner.tier
        self.memory = inner.memory
        self.max_batch = inner.max_batch

    @property
    def engine_detector(self) -> Detector:
        """The detector every handle of the engine shares."""
        return self._engine.detector

    @property
    def users(self) -> int:
        """How many handles (cameras' skills) share the engine now."""
        return self._engine.users

    @property
    def default_score_threshold(self) -> float:
        return self._engine.detector.default_score_threshold

    @property
    def frame_size(self) -> tuple[int, int] | None:
        return self._engine.detector.frame_size

    def _settings(self) -> _Settings:
        return (self.score_threshold, self.classes)

    def detect(self, frame: Frame | CudaFrame) -> ObjectsMetadata:
        return self.detect_batch([frame])[0]

    def detect_batch(self, frames: Sequence[Frame | CudaFrame]) -> list[ObjectsMetadata]:
        if self._closed:
            raise DetectorError(f"{self.model_id}: this handle was closed", code="closed")
        outs = self._engine.detect(frames, self._settings())
        for out in outs:
            if isinstance(out, Exception):
                raise out
        return outs

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._engine.release()

    def __repr__(self) -> str:
        return f"SharedDetector({self._engine.detector!r}, users={self.users})"


@dataclass
class EngineShare:
    """A detector factory whose detectors of one skill share one engine (see the module's
    docstring); the :class:`~openral.skills.SkillRouter` of several cameras uses one.

    Args:
        factory: Builds an engine from a manifest (default: the tier-picking
            :func:`~openral.detectors.build_manifest_detector`, asked for ``max_batch``).
        max_batch: The most frames one inference of a shared GPU engine takes (the number of
            cameras; the default factory's other tiers detect one frame at a time).
    """

    factory: Callable[[AnyManifest], Detector] | None = None
    max_batch: int = 1
    _engines: dict[str, SharedEngine] = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def engines(self) -> dict[str, SharedEngine]:
        """Skill name → its engine, while a handle of it is open."""
        with self._lock:
            return dict(self._engines)

    def __call__(self, manifest: AnyManifest) -> Detector:
        """A handle on ``manifest``'s engine (built now if none is open, or if the manifest
        changed since), or a detector of its own for a tier that is not shared.

        Raises:
            DetectorError: As the factory's.
        """
        with self._lock:  # one build at a time: a second camera waits for the first's engine
            engine = self._engines.get(manifest.name)
            if engine is not None and engine.detector.manifest == manifest:
                with contextlib.suppress(RuntimeError):  # its last handle went meanwhile
                    return engine.handle()
            det = self._build(manifest)
            if det.tier not in SHARED_TIERS:
                return det
            engine = SharedEngine(det, on_released=self._forget)
            self._engines[manifest.name] = engine
            return engine.handle()

    def _build(self, manifest: AnyManifest) -> Detector:
        if self.factory is not None:
            return self.factory(manifest)
        from openral.detectors import build_manifest_detector
        from openral.detectors.gpu import MAX_BATCH

        return build_manifest_detector(manifest, max_batch=min(self.max_batch, MAX_BATCH))

    def _forget(self, engine: SharedEngine) -> None:
        with self._lock:
            name = engine.detector.manifest.name
            if self._engines.get(name) is engine:
                del self._engines[name]

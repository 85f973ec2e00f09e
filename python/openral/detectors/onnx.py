"""The CPU tier: ONNX models run by ONNX Runtime from Rust (``crates/detect``).

The runtime library is the one the ``onnxruntime`` wheel installs; it is found here (an absolute
path, as ``ort``'s ``load-dynamic`` needs) and loaded once per process.
"""

from __future__ import annotations

import glob
import importlib.util
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from openral import _native
from openral._native import CudaFrame, Frame
from openral.detectors.base import Detector, DetectorTier
from openral.errors import DetectorError
from openral.schemas import DetectorManifest, HfRef, ObjectsMetadata

__all__ = ["OnnxCpuDetector", "find_onnxruntime_library", "load_onnxruntime"]


def find_onnxruntime_library() -> Path:
    """The absolute path of ``libonnxruntime.so.*`` from the installed ``onnxruntime`` wheel.

    ``$ORT_DYLIB_PATH`` wins when set. Raises DetectorError (code ``runtime_missing``) saying where
    it looked and how to provide it.
    """
    env = os.environ.get("ORT_DYLIB_PATH")
    if env:
        p = Path(env)
        if p.is_file():
            return p.resolve()
        raise _missing(f"$ORT_DYLIB_PATH={env} does not exist")
    spec = importlib.util.find_spec("onnxruntime")
    if spec is None or not spec.submodule_search_locations:
        raise _missing("the onnxruntime package is not installed")
    searched = []
    for loc in spec.submodule_search_locations:
        pattern = os.path.join(loc, "capi", "libonnxruntime.so*")
        searched.append(pattern)
        found = sorted(glob.glob(pattern), key=len)
        if found:
            return Path(found[-1]).resolve()
    raise _missing(f"no libonnxruntime.so in {', '.join(searched)}")


def _missing(why: str) -> DetectorError:
    return DetectorError(
        f"ONNX Runtime not found: {why}. Install one runtime: `pip install 'openral[cpu]'` "
        "(that is, `pip install onnxruntime`) or, on an NVIDIA GPU, `pip install 'openral[gpu]'` "
        "(onnxruntime-gpu; never both), or point $ORT_DYLIB_PATH at libonnxruntime.so.",
        code="runtime_missing",
    )


def load_onnxruntime() -> dict[str, Any]:
    """Loads ONNX Runtime into the process (once) and returns {path, version, providers}."""
    info = _native.onnxruntime_info()
    if info is not None:
        return info
    return _native.init_onnxruntime(str(find_onnxruntime_library()))


def _weights_path(manifest: DetectorManifest) -> Path:
    w = manifest.resolve_weights()
    if isinstance(w, HfRef):
        raise DetectorError(
            f"{manifest.name}: weights {manifest.weights_uri} are on the Hugging Face hub; the "
            "ONNX tier needs a local file — download it and set weights_uri to its path",
            code="weights_missing",
        )
    if not w.is_file():
        raise DetectorError(
            f"{manifest.name}: model file not found: {w} (weights_uri '{manifest.weights_uri}' in "
            f"{manifest.skill_dir / 'rskill.yaml'}). See {manifest.skill_dir / 'README.md'} for "
            "how to obtain it, then place it there or point weights_uri at it.",
            code="weights_missing",
        )
    return w


class OnnxCpuDetector(Detector):
    """A NanoDet or RT-DETR ONNX model on ONNX Runtime's CPU provider; per-frame work in Rust.

    Args:
        manifest: The skill manifest.
        weights: Override of the manifest's model file.
        intra_threads: ONNX Runtime's intra-op threads (default: its own choice, one per core).
            On a small host, ``os.cpu_count() - 1`` leaves a core to the camera bus.
        max_batch: The most frames :meth:`detect_batch` runs in one inference (frames of
            several cameras; 1..``MAX_BATCH``). Above 1 the model must take a batch (a dynamic
            first dimension: the bundled NanoDet-g and the RT-DETR deploy format do).

    Raises:
        DetectorError: ``weights_missing``, ``runtime_missing``; ``bad_argument`` for a
            ``max_batch`` out of range; ``model_mismatch`` for a batch and a model of one
            fixed batch.
    """

    tier = DetectorTier.CPU_ONNX

    def __init__(
        self,
        manifest: DetectorManifest,
        weights: Path | None = None,
        *,
        intra_threads: int | None = None,
        max_batch: int = 1,
    ):
        super().__init__(manifest)
        if not 1 <= int(max_batch) <= _native.MAX_BATCH:
            raise DetectorError(
                f"{manifest.name}: max_batch {max_batch} is not within 1..{_native.MAX_BATCH}",
                code="bad_argument",
            )
        self.max_batch = int(max_batch)
        pre = manifest.preprocessing
        if pre is None:
            raise DetectorError(f"{manifest.name}: ONNX engines need a preprocessing block")
        self.runtime = load_onnxruntime()
        self.weights = weights or _weights_path(manifest)
        c = manifest.detector
        nms = c.nms_iou if c.nms_iou is not None else 1.0
        self.native = _native.OnnxDetector(
            str(self.weights),
            self.engine,
            pre.native(c.input_size),
            len(self.labels),
            self.score_threshold,
            float(nms),
            intra_threads,
        )
        if self.max_batch > 1 and not self.native.takes_batch:
            raise DetectorError(
                f"{self.weights.name}: has one fixed batch, and max_batch is {self.max_batch}; "
                "export it with a dynamic first dimension (tools/models/dynamic_batch.py)",
                code="model_mismatch",
            )

    def set_score_threshold(self, value: float) -> None:
        """The confidence a detection needs, from the next frame on (the Rust decoder, where
        the scores are made, applies it)."""
        super().set_score_threshold(value)
        self.native.score_threshold = self.score_threshold

    def detect(self, frame: Frame | CudaFrame) -> ObjectsMetadata:
        """Runs the model on a host frame of a packed colour format (RGB, BGR, RGBA, ...;
        DetectorError ``bad_frame`` for any other); the GIL is released while it runs."""
        if not isinstance(frame, Frame):
            raise DetectorError(
                f"{self.model_id}: takes host frames, got {frame!r}", code="bad_frame"
            )
        self.source_size(frame)  # refuses a scaled frame: boxes are in the frame's pixels
        boxes, _timings = self.native.detect(frame.array, frame.format)
        return self.metadata(boxes, frame)

    def detect_batch(self, frames: Sequence[Frame | CudaFrame]) -> list[ObjectsMetadata]:
        """:meth:`detect` on several host frames, up to :attr:`max_batch` of them in one
        inference (the GIL released while it runs)."""
        host: list[Frame] = []
        for frame in frames:
            if not isinstance(frame, Frame):
                raise DetectorError(
                    f"{self.model_id}: takes host frames, got {frame!r}", code="bad_frame"
                )
            self.source_size(frame)
            host.append(frame)
        out: list[ObjectsMetadata] = []
        for i in range(0, len(host), self.max_batch):
            part = host[i : i + self.max_batch]
            runs = self.native.detect_batch([(f.array, f.format) for f in part])
            out += [self.metadata(boxes, f) for (boxes, _), f in zip(runs, part, strict=True)]
        return out

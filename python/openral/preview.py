"""Annotated previews of what a detector sees: a PNG per distinct frame and an MP4 of all of them.

Used by ``openral run`` as a frame sink of the detector runner: it gets each result together with
the very frame it was computed on (no copy until it draws). The MP4 is encoded by GStreamer in
this process (``teebus::VideoWriter``: x264, fragmented MP4 with a fragment every second), each
frame at its capture time, so it plays with the camera's real timing and a killed run leaves a
file that plays up to its last fragment.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from openral import _native
from openral.bus import Frame, letterbox_rect
from openral.errors import OpenralError
from openral.schemas import BBox, ObjectsMetadata

__all__ = ["PreviewWriter", "annotate"]

log = logging.getLogger("openral.preview")

_COLOURS = [
    (230, 25, 75),
    (60, 180, 75),
    (255, 225, 25),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
    (210, 245, 60),
    (250, 190, 212),
]


def annotate(rgb: np.ndarray, meta: ObjectsMetadata) -> Image.Image:
    """Draws the detections (box, label, confidence) on a copy of an HxWx3 RGB frame."""
    im = Image.fromarray(np.ascontiguousarray(rgb[:, :, :3]))
    d = ImageDraw.Draw(im)
    for det in meta.detections:
        c = _COLOURS[det.class_id % len(_COLOURS)]
        x1, y1, x2, y2 = det.bbox.xyxy
        d.rectangle([x1, y1, x2, y2], outline=c, width=3)
        text = f"{det.label} {det.confidence:.2f}"
        tw = d.textlength(text)
        d.rectangle([x1, max(0, y1 - 14), x1 + tw + 6, max(14, y1)], fill=c)
        d.text((x1 + 3, max(0, y1 - 13)), text, fill=(0, 0, 0))
    return im


def _into_letterbox(
    meta: ObjectsMetadata, source: tuple[int, int], size: tuple[int, int]
) -> ObjectsMetadata:
    """``meta`` with its source-pixel boxes moved into a frame letterboxed to ``size``."""
    x, y, w, h = letterbox_rect(source, size)
    sx, sy = w / source[0], h / source[1]
    dets = [
        d.model_copy(
            update={
                "bbox": BBox(
                    x=x + d.bbox.x * sx,
                    y=y + d.bbox.y * sy,
                    width=d.bbox.width * sx,
                    height=d.bbox.height * sy,
                )
            }
        )
        for d in meta.detections
    ]
    return meta.model_copy(update={"detections": dets})


class PreviewWriter:
    """Frame sink writing ``<out>/preview/NNN.png`` (one per distinct frame) and ``preview.mp4``.

    Args:
        out_dir: The run's output folder.
        max_pngs: Stop writing PNGs after this many (a live camera makes endless distinct frames).
        mp4_size: Canvas of the MP4 (frames are letterboxed into it).
        fragment_s: The MP4 gets a fragment (playable on its own) this often.
    """

    def __init__(
        self,
        out_dir: Path,
        *,
        max_pngs: int = 200,
        mp4_size: tuple[int, int] = (960, 720),
        fragment_s: float = 1.0,
    ):
        self.dir = Path(out_dir) / "preview"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.mp4 = Path(out_dir) / "preview.mp4"
        self.max_pngs = max_pngs
        self.size = mp4_size
        self.pngs: list[Path] = []
        self.frames_written = 0
        self.frames_dropped = 0
        self.mp4_error: str | None = None
        self._seen: set[bytes] = set()
        self._lock = threading.Lock()
        self._video: _native.NativeVideoWriter | None = None
        w, h = mp4_size
        try:
            self._video = _native.NativeVideoWriter(
                str(self.mp4), w, h, "RGB", round(fragment_s * 1000)
            )
        except OpenralError as e:  # no x264enc or mp4mux, an unwritable folder
            self.mp4_error = f"cannot write the MP4: {e}"

    def _canvas(self, im: Image.Image) -> np.ndarray:
        w, h = self.size
        s = min(w / im.width, h / im.height)
        rw, rh = max(1, round(im.width * s)), max(1, round(im.height * s))
        canvas = Image.new("RGB", (w, h))
        canvas.paste(im.resize((rw, rh), Image.Resampling.BILINEAR), ((w - rw) // 2, (h - rh) // 2))
        return np.asarray(canvas)

    def __call__(self, meta: ObjectsMetadata, frame: Frame) -> None:
        rgb = frame.array
        source = (frame.source_width, frame.source_height)
        if (frame.width, frame.height) != source:
            # A branch the bus letterboxed (the VLM sidecar's): boxes are in source pixels.
            meta = _into_letterbox(meta, source, (frame.width, frame.height))
        im = annotate(rgb, meta)
        key = hashlib.blake2b(
            np.ascontiguousarray(rgb[::8, ::8]).tobytes(), digest_size=16
        ).digest()
        with self._lock:
            if key not in self._seen and len(self.pngs) < self.max_pngs:
                self._seen.add(key)
                path = self.dir / f"{len(self.pngs):03d}.png"
                im.save(path)
                self.pngs.append(path)
            if self._video is not None:
                try:
                    if self._video.write(self._canvas(im), meta.stamp_ns):
                        self.frames_written += 1
                except OpenralError as e:
                    self.mp4_error = f"MP4 writing stopped: {e}"
                    log.warning("preview: %s", self.mp4_error)
                    self._video = None

    def close(self) -> None:
        """Finishes the MP4 (its last fragment and index). Idempotent."""
        with self._lock:
            video, self._video = self._video, None
        if video is not None:
            try:
                video.finish()
            except OpenralError as e:
                self.mp4_error = f"MP4 not finished: {e}"
            self.frames_dropped = video.dropped
        if video is not None and self.frames_written == 0:
            self.mp4.unlink(missing_ok=True)  # the writer's own empty file

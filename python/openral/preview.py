"""Annotated previews of what a detector sees: a PNG per distinct frame and an MP4 of all of them.

Used by ``openral run`` as a frame sink of the detector runner: it gets each result together with
the very frame it was computed on (no copy until it draws).
"""

from __future__ import annotations

import hashlib
import logging
import shutil
import subprocess
import threading
from pathlib import Path
from typing import IO

import numpy as np
from PIL import Image, ImageDraw

from openral.bus import Frame
from openral.schemas import ObjectsMetadata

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


class PreviewWriter:
    """Frame sink writing ``<out>/preview/NNN.png`` (one per distinct frame) and ``preview.mp4``.

    Args:
        out_dir: The run's output folder.
        max_pngs: Stop writing PNGs after this many (a live camera makes endless distinct frames).
        mp4_size: Canvas of the MP4 (frames are letterboxed into it).
        mp4_fps: Frame rate written into the MP4.
    """

    def __init__(
        self,
        out_dir: Path,
        *,
        max_pngs: int = 200,
        mp4_size: tuple[int, int] = (960, 720),
        mp4_fps: int = 5,
    ):
        self.dir = Path(out_dir) / "preview"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.mp4 = Path(out_dir) / "preview.mp4"
        self.max_pngs = max_pngs
        self.size = mp4_size
        self.pngs: list[Path] = []
        self.frames_written = 0
        self.mp4_error: str | None = None
        self._seen: set[bytes] = set()
        self._lock = threading.Lock()
        self._proc: subprocess.Popen[bytes] | None = None
        self._stdin: IO[bytes] | None = None
        exe = shutil.which("gst-launch-1.0")
        if exe is None:
            self.mp4_error = "gst-launch-1.0 not found (apt install gstreamer1.0-tools)"
            return
        w, h = mp4_size
        args = [
            exe,
            "-q",
            "-e",
            "fdsrc",
            "fd=0",
            "!",
            "rawvideoparse",
            f"width={w}",
            f"height={h}",
            "format=rgb",
            f"framerate={mp4_fps}/1",
            "!",
            "videoconvert",
            "!",
            "x264enc",
            "speed-preset=ultrafast",
            "tune=zerolatency",
            "!",
            "mp4mux",
            "!",
            "filesink",
            f"location={self.mp4}",
        ]
        try:
            self._log = (Path(out_dir) / "preview-encoder.log").open("wb")
            self._proc = subprocess.Popen(
                args, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self._log
            )
            self._stdin = self._proc.stdin
        except OSError as e:
            self.mp4_error = f"cannot start the MP4 encoder: {e}"

    def _canvas(self, im: Image.Image) -> bytes:
        w, h = self.size
        s = min(w / im.width, h / im.height)
        rw, rh = max(1, round(im.width * s)), max(1, round(im.height * s))
        canvas = Image.new("RGB", (w, h))
        canvas.paste(im.resize((rw, rh), Image.Resampling.BILINEAR), ((w - rw) // 2, (h - rh) // 2))
        return canvas.tobytes()

    def __call__(self, meta: ObjectsMetadata, frame: Frame) -> None:
        rgb = frame.array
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
            if self._stdin is not None:
                try:
                    self._stdin.write(self._canvas(im))
                    self.frames_written += 1
                except (BrokenPipeError, OSError) as e:
                    self.mp4_error = f"MP4 encoder stopped: {e}"
                    self._stdin = None

    def close(self) -> None:
        """Finishes the MP4 (EOS to the encoder) and waits for it."""
        with self._lock:
            stdin, self._stdin = self._stdin, None
        if stdin is not None:
            stdin.close()
        if self._proc is not None:
            try:
                self._proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._log.close()
            if self._proc.returncode != 0 and self.mp4_error is None:
                err = Path(self._log.name).read_text(errors="replace").strip()
                self.mp4_error = f"MP4 encoder failed ({self._proc.returncode}): {err}"
            if self.frames_written == 0 and self.mp4.exists():
                self.mp4.unlink()
            self._proc = None

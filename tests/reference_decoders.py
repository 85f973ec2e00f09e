"""Independent numpy references for `crates/detect`: preprocessing and detector decoders.

Written the way a numpy user would write them, separately from the Rust code, so tests can
check the Rust implementation (directly, or through `openral._native`) against them. The
rules they follow are the ones documented in `crates/detect/src/preprocess.rs` and
`crates/detect/src/decode.rs`:

* bilinear resize with half-pixel centres, ``src = (dst + 0.5) * in / out - 0.5`` clamped to
  ``[0, in - 1]``; letterbox with ``s = min(W / w, H / h)``, content size ``round(w * s)``,
  centred with integer padding, border filled with ``pad_value`` before normalisation;
* normalisation ``(v * scale - mean) / std`` per model plane;
* a candidate is kept when ``score > threshold``; boxes map to the frame with
  ``x = (x_model - pad_x) / scale_x``, are clipped to the frame and dropped when empty;
  per-class greedy NMS drops a box whose IoU with a kept box of its class is ``> nms_iou``;
  results are sorted by score, highest first (stable).

Only numpy is needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# Byte positions of R, G, B inside a pixel, per input format.
_RGB_POSITIONS = {
    "RGB": (0, 1, 2),
    "BGR": (2, 1, 0),
    "RGBA": (0, 1, 2),
    "BGRA": (2, 1, 0),
    "RGBX": (0, 1, 2),
    "BGRX": (2, 1, 0),
}


@dataclass(frozen=True)
class Transform:
    """Maps model-input coordinates to frame pixels: ``x = (x_model - pad_x) / scale_x``."""

    scale_x: float
    scale_y: float
    pad_x: float
    pad_y: float

    @staticmethod
    def identity() -> Transform:
        return Transform(1.0, 1.0, 0.0, 0.0)


def content_box(
    frame_w: int, frame_h: int, width: int, height: int, resize: str
) -> tuple[int, int, int, int]:
    """Returns ``(x, y, w, h)`` of the resized frame inside the model input."""
    if resize == "stretch":
        return 0, 0, width, height
    s = min(width / frame_w, height / frame_h)
    # floor(x + 0.5): round half away from zero, as Rust's f64::round (Python's round() is
    # half-to-even).
    cw = min(max(int(np.floor(frame_w * s + 0.5)), 1), width)
    ch = min(max(int(np.floor(frame_h * s + 0.5)), 1), height)
    return (width - cw) // 2, (height - ch) // 2, cw, ch


def _taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ratio = np.float32(n_in) / np.float32(n_out)
    src = (np.arange(n_out, dtype=np.float32) + np.float32(0.5)) * ratio - np.float32(0.5)
    src = np.clip(src, np.float32(0.0), np.float32(n_in - 1))
    i0 = np.floor(src).astype(np.int64)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, (src - i0).astype(np.float32)


def preprocess(
    frame: np.ndarray,
    width: int,
    height: int,
    color_order: str = "RGB",
    scale: float = 1.0,
    mean: Sequence[float] = (0.0, 0.0, 0.0),
    std: Sequence[float] = (1.0, 1.0, 1.0),
    resize: str = "stretch",
    pad_value: int = 0,
    input_format: str = "RGB",
) -> tuple[np.ndarray, Transform]:
    """HxWxC uint8 frame -> ([1, 3, height, width] float32, Transform)."""
    fmt = input_format.upper()
    positions = _RGB_POSITIONS[fmt]
    if color_order.upper() == "BGR":
        positions = positions[::-1]
    h, w = frame.shape[:2]
    rgb = frame[:, :, list(positions)].astype(np.float32)  # planes in the model's order

    bx, by, cw, ch = content_box(w, h, width, height, resize.lower())
    x0, x1, fx = _taps(w, cw)
    y0, y1, fy = _taps(h, ch)
    top = rgb[y0][:, x0] + (rgb[y0][:, x1] - rgb[y0][:, x0]) * fx[None, :, None]
    bot = rgb[y1][:, x0] + (rgb[y1][:, x1] - rgb[y1][:, x0]) * fx[None, :, None]
    resized = top + (bot - top) * fy[:, None, None]

    canvas = np.full((height, width, 3), np.float32(pad_value), dtype=np.float32)
    canvas[by : by + ch, bx : bx + cw] = resized
    mean32 = np.asarray(mean, dtype=np.float32)
    std32 = np.asarray(std, dtype=np.float32)
    out = (canvas * np.float32(scale) - mean32) / std32
    tensor = np.ascontiguousarray(out.transpose(2, 0, 1)[None])
    return tensor, Transform(cw / w, ch / h, float(bx), float(by))


def _to_frame(
    boxes: np.ndarray, t: Transform, frame_w: int, frame_h: int
) -> tuple[np.ndarray, np.ndarray]:
    """Maps [N, 4] model-space xyxy boxes to clipped frame boxes; returns (boxes, keep mask)."""
    out = np.empty_like(boxes, dtype=np.float32)
    out[:, 0] = np.clip((boxes[:, 0] - t.pad_x) / t.scale_x, 0, frame_w)
    out[:, 1] = np.clip((boxes[:, 1] - t.pad_y) / t.scale_y, 0, frame_h)
    out[:, 2] = np.clip((boxes[:, 2] - t.pad_x) / t.scale_x, 0, frame_w)
    out[:, 3] = np.clip((boxes[:, 3] - t.pad_y) / t.scale_y, 0, frame_h)
    keep = (out[:, 2] > out[:, 0]) & (out[:, 3] > out[:, 1])
    return out, keep


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of one box ``a`` [4] against boxes ``b`` [N, 4]."""
    iw = np.clip(np.minimum(a[2], b[:, 2]) - np.maximum(a[0], b[:, 0]), 0, None)
    ih = np.clip(np.minimum(a[3], b[:, 3]) - np.maximum(a[1], b[:, 1]), 0, None)
    inter = iw * ih
    area_a = (a[2] - a[0]) * (a[3] - a[1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0)


def nms_per_class(
    boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou_threshold: float
) -> np.ndarray:
    """Indices kept by greedy per-class NMS, ordered by score (highest first, stable)."""
    order = np.argsort(-scores, kind="stable")
    kept: list[int] = []
    for i in order:
        same = [k for k in kept if classes[k] == classes[i]]
        if same and np.any(iou(boxes[i], boxes[same]) > iou_threshold):
            continue
        kept.append(int(i))
    return np.asarray(kept, dtype=np.int64)


def _rows(
    detections_boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray
) -> list[tuple[int, float, float, float, float, float]]:
    return [
        (int(c), float(s), float(b[0]), float(b[1]), float(b[2]), float(b[3]))
        for b, s, c in zip(detections_boxes, scores, classes, strict=True)
    ]


def decode_nanodet(
    outputs: Sequence[np.ndarray],
    input_size: tuple[int, int] = (416, 416),
    transform: Transform | None = None,
    frame_size: tuple[int, int] | None = None,
    num_classes: int = 80,
    reg_max: int = 10,
    strides: Sequence[int] = (8, 16, 32),
    score_threshold: float = 0.35,
    nms_iou: float = 0.5,
) -> list[tuple[int, float, float, float, float, float]]:
    """NanoDet head -> [(class_id, score, x1, y1, x2, y2)] in frame pixels.

    ``outputs`` are the model's six outputs in any order; they are matched by shape
    (``[1, n, num_classes]`` scores, ``[1, n, 4 * (reg_max + 1)]`` boxes).
    """
    in_w, in_h = input_size
    transform = transform or Transform.identity()
    frame_w, frame_h = frame_size or input_size
    bins = reg_max + 1
    by_shape = {tuple(np.asarray(o).shape[1:]): np.asarray(o, dtype=np.float32)[0] for o in outputs}

    all_scores, all_dists, all_centres = [], [], []
    for s in strides:
        cols, rows = -(-in_w // s), -(-in_h // s)
        n = cols * rows
        cls = by_shape[(n, num_classes)]
        reg = by_shape[(n, 4 * bins)].reshape(n, 4, bins)
        ys, xs = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
        centres = np.stack([(xs.ravel() + 0.5) * s, (ys.ravel() + 0.5) * s], axis=1)
        e = np.exp(reg - reg.max(axis=2, keepdims=True))
        p = e / e.sum(axis=2, keepdims=True)
        dist = (p * np.arange(bins, dtype=np.float32)).sum(axis=2) * s
        all_scores.append(cls)
        all_dists.append(dist)
        all_centres.append(centres)
    scores = np.concatenate(all_scores)
    dists = np.concatenate(all_dists)
    centres = np.concatenate(all_centres).astype(np.float32)

    classes = scores.argmax(axis=1)
    best = scores[np.arange(len(scores)), classes]
    sel = best > score_threshold
    c, d = centres[sel], dists[sel]
    model_boxes = np.stack(
        [c[:, 0] - d[:, 0], c[:, 1] - d[:, 1], c[:, 0] + d[:, 2], c[:, 1] + d[:, 3]], axis=1
    )
    boxes, keep = _to_frame(model_boxes, transform, frame_w, frame_h)
    boxes, best, classes = boxes[keep], best[sel][keep], classes[sel][keep]
    kept = nms_per_class(boxes, best, classes, nms_iou)
    if len(kept) == 0:
        return []
    return _rows(boxes[kept], best[kept], classes[kept])


def decode_rtdetr(
    labels: np.ndarray,
    boxes: np.ndarray,
    scores: np.ndarray,
    score_threshold: float,
    frame_size: tuple[int, int],
    transform: Transform | None = None,
) -> list[tuple[int, float, float, float, float, float]]:
    """RT-DETR / D-FINE deploy outputs of one image -> [(class_id, score, x1, y1, x2, y2)].

    ``labels [Q]`` / ``boxes [Q, 4]`` (xyxy in the pixels of the ``orig_target_sizes`` fed) /
    ``scores [Q]``; a leading batch axis of 1 is accepted. No NMS.
    """
    labels = np.asarray(labels).reshape(-1)
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float32).reshape(-1)
    sel = (scores > score_threshold) & (labels >= 0)
    b, keep = _to_frame(boxes[sel], transform or Transform.identity(), *frame_size)
    s, lab = scores[sel][keep], labels[sel][keep]
    b = b[keep]
    order = np.argsort(-s, kind="stable")
    return _rows(b[order], s[order], lab[order])

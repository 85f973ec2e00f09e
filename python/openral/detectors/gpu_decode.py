"""The GPU tier's decoding: in torch only what must run on the device, the rest the CPU tier's.

The CPU tier's decoders (``crates/detect``'s ``decode``) hold the rules; the GPU tier shares
them through the binding and keeps on the device only the work over the whole model output:

* NanoDet: which output is which stride's scores and boxes, and the head's parameters and
  thresholds not given, are the CPU decoder's (``_native.nanodet_levels``: its match by shape and
  its defaults). On the device: each anchor's best class, the strict score threshold, and the
  DFL expectation of every anchor's box in model pixels (a few thousand rows of fixed shape: no
  device-to-host wait to learn how many pass). The rows are copied to the host once, into
  page-locked memory the caller keeps (``staging``), where the strict score threshold picks the
  candidates and the CPU decoder's last step (``_native.finish_candidates``) maps them to the
  frame, clips them, drops empty boxes, runs per-class NMS and sorts them.
* RT-DETR / D-FINE: the deploy outputs are already a few hundred rows; they are copied to the
  host once the same way and finished by the same step (no NMS), as the CPU decoder does.

The device part of each (:func:`nanodet_rows`, :func:`rtdetr_rows`: fixed shapes, no host wait)
is what the torch engine records into the model's CUDA graph as its epilogue, so a frame's
decoding costs no launch of its own there; :func:`finish_rows` is the host part.

One wait per frame (or batch), on the caller's stream, and no pageable copy: a pageable
device-to-host copy goes through the driver's staging buffer, which the camera buses' uploads
from system memory also use.

Both return ``(class, score, x1, y1, x2, y2)`` rows in frame pixels, highest score first, which
:meth:`~openral.detectors.base.Detector.metadata` turns into the message as for every tier.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import numpy as np

from openral import _native
from openral.detectors.base import RawDetection
from openral.errors import DetectorError

__all__ = [
    "HostStaging",
    "decode_nanodet_torch",
    "decode_nanodet_torch_batch",
    "decode_rtdetr_torch",
    "decode_rtdetr_torch_batch",
    "device_rows",
    "finish_rows",
    "nanodet_head",
    "nanodet_rows",
    "rtdetr_rows",
]


#: Page-locked host buffers, one per (shape, dtype), that a detector keeps for its copies.
HostStaging = dict[tuple[Any, ...], Any]


def _to_host(rows: Any, staging: HostStaging | None) -> np.ndarray:
    """``rows`` (a torch tensor) on the host, with one wait on the current stream: into a
    page-locked buffer of ``staging`` (made once per shape) when the tensor is on a CUDA device
    and ``staging`` is given, else a plain copy. The result is the caller's until its next call
    with the same ``staging``."""
    if rows.device.type != "cuda" or staging is None:
        return np.ascontiguousarray(rows.cpu().numpy())
    import torch

    key = (tuple(rows.shape), rows.dtype, str(rows.device))
    buf = staging.get(key)
    if buf is None:
        if len(staging) > 64:  # many batch sizes and models over time: start over
            staging.clear()
        buf = staging[key] = torch.empty(rows.shape, dtype=rows.dtype, pin_memory=True)
    buf.copy_(rows, non_blocking=True)
    torch.cuda.current_stream(rows.device).synchronize()
    return np.asarray(buf.numpy())


def decode_rtdetr_torch(
    labels: Any,
    boxes: Any,
    scores: Any,
    *,
    score_threshold: float,
    frame_size: tuple[int, int],
    transform: tuple[float, float, float, float] | None = None,
) -> list[RawDetection]:
    """RT-DETR / D-FINE deploy outputs of one image (device tensors ``labels [1, Q]``, ``boxes
    [1, Q, 4]`` xyxy in the pixels of the ``orig_target_sizes`` fed, ``scores [1, Q]``) →
    detections in frame pixels, by the CPU tier's rules (strict threshold, negative labels
    dropped, ``transform`` (scale x, scale y, pad x, pad y) to the frame when the sizes fed were
    the model input's (letterbox; ``None`` = identity), clipped, empty boxes dropped, sorted by
    score, stable). One copy of the ``Q x 6`` rows to the host.

    Raises:
        DetectorError: code ``model_mismatch`` when the three outputs disagree in length.
    """
    return decode_rtdetr_torch_batch(
        labels.reshape(1, -1),
        boxes.reshape(1, -1, 4),
        scores.reshape(1, -1),
        count=1,
        score_threshold=score_threshold,
        frame_sizes=[frame_size],
        transforms=[transform],
    )[0]


def decode_rtdetr_torch_batch(
    labels: Any,
    boxes: Any,
    scores: Any,
    *,
    count: int,
    score_threshold: float,
    frame_sizes: Sequence[tuple[int, int]],
    transforms: Sequence[tuple[float, float, float, float] | None],
    staging: HostStaging | None = None,
) -> list[list[RawDetection]]:
    """:func:`decode_rtdetr_torch` on the first ``count`` images of a batch (``labels [B, Q]``,
    ``boxes [B, Q, 4]``, ``scores [B, Q]``; each image with its frame size and transform): one
    copy of the ``count x Q x 6`` rows to the host for all of them (into ``staging``'s
    page-locked memory when given).

    Raises:
        DetectorError: code ``model_mismatch`` when the three outputs disagree in shape.
    """
    rows = rtdetr_rows(labels[:count], boxes[:count], scores[:count])
    return finish_rows(rows, count, score_threshold, frame_sizes, transforms, None, staging)


def rtdetr_rows(labels: Any, boxes: Any, scores: Any) -> Any:
    """RT-DETR's deploy outputs of every image of a batch → ``[B, Q, 6]`` rows (label, score,
    x1, y1, x2, y2) on their device: fixed shapes, no host wait, so a CUDA graph can record it
    with the model (the torch engine's epilogue).

    Raises:
        DetectorError: code ``model_mismatch`` when the three outputs disagree in shape.
    """
    import torch

    if not (labels.shape == scores.shape and tuple(boxes.shape) == (*labels.shape, 4)):
        raise DetectorError(
            f"RT-DETR outputs disagree: labels {tuple(labels.shape)}, scores "
            f"{tuple(scores.shape)}, boxes {tuple(boxes.shape)}",
            code="model_mismatch",
        )
    return torch.cat([labels[..., None].float(), scores[..., None].float(), boxes.float()], -1)


def finish_rows(
    rows: Any,
    count: int,
    score_threshold: float,
    frame_sizes: Sequence[tuple[int, int]],
    transforms: Sequence[tuple[float, float, float, float] | None],
    nms_iou: float | None,
    staging: HostStaging | None = None,
) -> list[list[RawDetection]]:
    """The device rows (``[B, n, 6]``: class, score, box in model pixels) of the first ``count``
    images → each image's detections in its frame's pixels: one copy to the host (into
    ``staging``'s page-locked memory when given) and one wait, then, image by image, the rows
    above the strict score threshold through the CPU decoder's last step
    (``_native.finish_candidates``: to the frame, clipped, empty boxes dropped, per-class NMS
    where ``nms_iou`` is given, sorted)."""
    host = _to_host(rows[:count], staging)  # the one wait, every row in the decoder's order
    # Each image's rows as they lie (a contiguous view): the threshold is the native step's
    # (strict, as the CPU decoders'), 0.2-0.3x the time of filtering them in numpy first.
    return [
        _native.finish_candidates(host[k], score_threshold, fw, fh, tr, nms_iou)
        for k, ((fw, fh), tr) in enumerate(zip(frame_sizes, transforms, strict=True))
    ]


_ANCHORS: dict[tuple[Any, ...], Any] = {}


def _nanodet_anchors(levels: Sequence[tuple[int, int, int, int, int]], device: Any) -> Any:
    """The centre (x, y) and stride of every NanoDet anchor, all levels in stride order, as one
    ``[n, 3]`` float tensor on ``device`` (made once per head and device). Point ``k`` of a
    level sits at column ``k % cols``, row ``k // cols`` (the CPU decoder's layout)."""
    import torch

    key = (tuple((s, c, r) for s, c, r, _, _ in levels), str(device))
    if key not in _ANCHORS:
        rows = []
        for stride, cols, grid_rows, _, _ in levels:
            i = torch.arange(cols * grid_rows, device=device)
            cx = ((i % cols).float() + 0.5) * stride
            cy = (torch.div(i, cols, rounding_mode="floor").float() + 0.5) * stride
            rows.append(torch.stack([cx, cy, torch.full_like(cx, float(stride))], 1))
        # setdefault: a CUDA graph records the first tensor stored, which must stay the one
        # kept here (never replaced or dropped) while any graph replays it.
        return _ANCHORS.setdefault(key, torch.cat(rows))
    return _ANCHORS[key]


def decode_nanodet_torch(
    outputs: list[Any],
    *,
    input_size: tuple[int, int],
    num_classes: int,
    transform: tuple[float, float, float, float],
    frame_size: tuple[int, int],
    strides: Sequence[int] | None = None,
    reg_max: int | None = None,
    score_threshold: float | None = None,
    nms_iou: float | None = None,
) -> list[RawDetection]:
    """NanoDet's outputs (device tensors ``[1, n, C]`` scores and ``[1, n, 4*(reg_max+1)]``
    boxes per stride, any order) → detections in frame pixels, by the CPU tier's decoder:
    its match of outputs to strides, its defaults for what is not given (strides, ``reg_max``,
    thresholds: ``NanoDetParams::coco_416``), its last step on the candidates.

    One pass over every level's anchors at once on the device: the candidates above the
    threshold are found with one device-to-host wait, their boxes decoded together, and only
    their rows are copied to the host.

    Raises:
        DetectorError: code ``model_mismatch`` when the outputs do not fit the head.
    """
    return decode_nanodet_torch_batch(
        outputs,
        count=1,
        input_size=input_size,
        num_classes=num_classes,
        transforms=[transform],
        frame_sizes=[frame_size],
        strides=strides,
        reg_max=reg_max,
        score_threshold=score_threshold,
        nms_iou=nms_iou,
    )[0]


def decode_nanodet_torch_batch(
    outputs: list[Any],
    *,
    count: int,
    input_size: tuple[int, int],
    num_classes: int,
    transforms: Sequence[tuple[float, float, float, float]],
    frame_sizes: Sequence[tuple[int, int]],
    strides: Sequence[int] | None = None,
    reg_max: int | None = None,
    score_threshold: float | None = None,
    nms_iou: float | None = None,
    staging: HostStaging | None = None,
) -> list[list[RawDetection]]:
    """:func:`decode_nanodet_torch` on the first ``count`` images of a batch (outputs ``[B, n,
    C]``; each image with its frame size and transform): every anchor's best class, score and
    box of every image copied to the host together with one wait (into ``staging``'s
    page-locked memory when given), then thresholded and finished image by image.

    Raises:
        DetectorError: code ``model_mismatch`` when the outputs do not fit the head.
    """
    levels, reg_max, thr, iou = nanodet_head(
        outputs, input_size, num_classes, strides, reg_max, score_threshold, nms_iou
    )
    rows = nanodet_rows([t[:count] for t in outputs], levels, reg_max)
    return finish_rows(rows, count, thr, frame_sizes, transforms, iou, staging)


def device_rows(rtdetr: bool, input_size: tuple[int, int], num_classes: int) -> Any:
    """The device half of a detector's decoder as one function of ``{output name: tensor}``
    (every image of the batch): :func:`rtdetr_rows` by output name, or :func:`nanodet_rows`
    with the head its outputs' shapes give. What the torch engine records as its epilogue; it
    holds no reference to the detector."""

    def rows(outputs: dict[str, Any]) -> Any:
        if rtdetr:
            return rtdetr_rows(outputs["labels"], outputs["boxes"], outputs["scores"])
        out = list(outputs.values())
        levels, reg_max, _, _ = nanodet_head(out, input_size, num_classes)
        return nanodet_rows(out, levels, reg_max)

    return rows


def nanodet_head(
    outputs: Sequence[Any],
    input_size: tuple[int, int],
    num_classes: int,
    strides: Sequence[int] | None = None,
    reg_max: int | None = None,
    score_threshold: float | None = None,
    nms_iou: float | None = None,
) -> tuple[list[tuple[int, int, int, int, int]], int, float, float]:
    """The CPU decoder's reading of a NanoDet head from its outputs' shapes (any batch): the
    levels (stride, columns, rows, scores output, boxes output, in stride order), ``reg_max``,
    the score threshold and the NMS IoU, each the given one or the CPU decoder's default
    (``NanoDetParams::coco_416``).

    Raises:
        DetectorError: code ``model_mismatch`` when the outputs do not fit the head.
    """
    return _nanodet_head(
        tuple(tuple(int(d) for d in t.shape[1:]) for t in outputs),  # matched per image
        (int(input_size[0]), int(input_size[1])),
        num_classes,
        reg_max,
        None if strides is None else tuple(int(s) for s in strides),
        score_threshold,
        nms_iou,
    )


@functools.lru_cache(maxsize=64)
def _nanodet_head(
    shapes: tuple[tuple[int, ...], ...],
    input_size: tuple[int, int],
    num_classes: int,
    reg_max: int | None,
    strides: tuple[int, ...] | None,
    score_threshold: float | None,
    nms_iou: float | None,
) -> tuple[list[tuple[int, int, int, int, int]], int, float, float]:
    """:func:`nanodet_head` on hashable arguments, read once per head and thresholds: every
    frame of a detector asks it again with the same ones."""
    levels, reg_max, thr, iou = _native.nanodet_levels(
        [[1, *s] for s in shapes],
        input_size[0],
        input_size[1],
        num_classes,
        reg_max,
        None if strides is None else list(strides),
        score_threshold,
        nms_iou,
    )
    return levels, reg_max, thr, iou


def nanodet_rows(
    outputs: Sequence[Any], levels: Sequence[tuple[int, int, int, int, int]], reg_max: int
) -> Any:
    """NanoDet's outputs of every image of a batch (``[B, n, C]`` per level, read by
    :func:`nanodet_head`) → ``[B, n, 6]`` rows on their device, every anchor in the CPU
    decoder's order: best class, its score, and the DFL expectation of the box in model pixels.
    Fixed shapes, no host wait: a CUDA graph can record it with the model (the torch engine's
    epilogue)."""
    import torch

    bins = reg_max + 1
    sc = torch.cat([outputs[s] for _, _, _, s, _ in levels], 1).float()
    bx = torch.cat([outputs[b] for _, _, _, _, b in levels], 1)
    best, cls = sc.max(dim=2)  # [B, n]
    a = _nanodet_anchors(levels, bx.device)
    prob = torch.softmax(bx.float().reshape(bx.shape[0], -1, 4, bins), dim=-1)
    dist = (prob * torch.arange(bins, device=bx.device, dtype=prob.dtype)).sum(-1) * a[:, 2:3]
    ax, ay = a[:, 0], a[:, 1]
    boxes = torch.stack(
        [ax - dist[..., 0], ay - dist[..., 1], ax + dist[..., 2], ay + dist[..., 3]], -1
    )
    return torch.cat([cls[..., None].float(), best[..., None], boxes], -1)

"""The torch engine's neural-network layer operators (ONNX default domain), each
following the ONNX specification of the opset the model imports. Imported only where torch is
(see ``graph._ops``)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

from openral.detectors.torch_onnx.spec import (
    _auto_pads,
    _axis,
    _Ctx,
    _Op,
    _pad_pairs,
    _unsupported_attr,
    fl,
)
from openral.errors import DetectorError


def conv(
    c: _Ctx,
    x: Any,
    w: Any,
    b: Any = None,
    auto_pad: str = "NOTSET",
    dilations: Any = None,
    group: int = 1,
    kernel_shape: Any = None,
    pads: Any = None,
    strides: Any = None,
) -> Any:
    n = w.dim() - 2
    if n not in (1, 2, 3):
        raise _unsupported_attr("Conv", "kernel rank", n)
    k = list(kernel_shape or w.shape[2:])
    s = list(strides or [1] * n)
    d = list(dilations or [1] * n)
    if auto_pad != "NOTSET":
        pads = _auto_pads(auto_pad, x.shape[2:], k, s, d)
    pads = list(pads or [0] * (2 * n))
    if pads[:n] == pads[n:]:
        padding = pads[:n]
    else:
        x = F.pad(x, _pad_pairs([0, 0, *pads[:n], 0, 0, *pads[n:]], x.dim()))
        padding = [0] * n
    fn = (F.conv1d, F.conv2d, F.conv3d)[n - 1]
    return fn(x, w, b, stride=s, padding=padding, dilation=d, groups=group)


def _pool_pads(
    op: str, x: Any, k: list[int], s: list[int], d: list[int], auto_pad: str, pads: Any
) -> list[int]:
    n = len(k)
    if auto_pad != "NOTSET":
        return _auto_pads(auto_pad, x.shape[2:], k, s, d)
    return list(pads or [0] * (2 * n))


def maxpool(
    c: _Ctx,
    x: Any,
    auto_pad: str = "NOTSET",
    ceil_mode: int = 0,
    dilations: Any = None,
    kernel_shape: Any = None,
    pads: Any = None,
    storage_order: int = 0,
    strides: Any = None,
) -> Any:
    if c.n_outputs > 1:
        raise _unsupported_attr("MaxPool", "outputs", "Indices")
    k = list(kernel_shape)
    n = len(k)
    s, d = list(strides or [1] * n), list(dilations or [1] * n)
    p = _pool_pads("MaxPool", x, k, s, d, auto_pad, pads)
    fn = (F.max_pool1d, F.max_pool2d, F.max_pool3d)[n - 1]
    if p[:n] != p[n:] or any(p[i] * 2 > k[i] for i in range(n)):
        x = F.pad(x, _pad_pairs([0, 0, *p[:n], 0, 0, *p[n:]], x.dim()), value=-math.inf)
        p = [0] * (2 * n)
    return fn(x, k, s, padding=p[:n], dilation=d, ceil_mode=bool(ceil_mode))


def avgpool(
    c: _Ctx,
    x: Any,
    auto_pad: str = "NOTSET",
    ceil_mode: int = 0,
    count_include_pad: int = 0,
    dilations: Any = None,
    kernel_shape: Any = None,
    pads: Any = None,
    strides: Any = None,
) -> Any:
    k = list(kernel_shape)
    n = len(k)
    s, d = list(strides or [1] * n), list(dilations or [1] * n)
    if any(v != 1 for v in d):
        raise _unsupported_attr("AveragePool", "dilations", d)
    p = _pool_pads("AveragePool", x, k, s, d, auto_pad, pads)
    if p[:n] != p[n:] or any(p[i] * 2 > k[i] for i in range(n)):
        raise _unsupported_attr("AveragePool", "pads", p, "asymmetric or wider than k/2")
    if ceil_mode and n != 2:
        raise _unsupported_attr("AveragePool", "ceil_mode", ceil_mode, "only 2-D")
    fn = (F.avg_pool1d, F.avg_pool2d, F.avg_pool3d)[n - 1]
    return fn(
        x,
        k,
        s,
        padding=p[:n],
        ceil_mode=bool(ceil_mode),
        count_include_pad=bool(count_include_pad),
    )


def pad(
    c: _Ctx,
    x: Any,
    pads: Any = None,
    value: Any = None,
    axes: Any = None,
    mode: str = "constant",
    **a: Any,
) -> Any:
    p = list(pads if pads is not None else a["pads"])
    if axes:
        full = [0] * (2 * x.dim())
        ax = [_axis(v, x.dim()) for v in axes]
        for i, dim in enumerate(ax):
            full[dim], full[x.dim() + dim] = p[i], p[len(ax) + i]
        p = full
    pairs = _pad_pairs(p, x.dim())
    if mode == "constant":
        v = a.get("value", 0.0) if value is None else (fl(value) if value else 0.0)
        return F.pad(x, pairs, mode="constant", value=v)
    torch_mode = {"reflect": "reflect", "edge": "replicate", "wrap": "circular"}.get(mode)
    if torch_mode is None:
        raise _unsupported_attr("Pad", "mode", mode)
    # torch pads the last 1-3 dimensions in these modes: drop the leading dimensions'
    # all-zero pairs (the pairs list runs from the last dimension backwards).
    while len(pairs) > 2 and pairs[-1] == 0 and pairs[-2] == 0:
        pairs = pairs[:-2]
    if len(pairs) // 2 >= x.dim() or len(pairs) > 6:
        raise _unsupported_attr("Pad", "pads", p, f"mode {mode} on the batch dimensions")
    return F.pad(x, pairs, mode=torch_mode)


_RESIZE_CTMS = (
    "half_pixel",
    "half_pixel_symmetric",
    "pytorch_half_pixel",
    "align_corners",
    "asymmetric",
    "tf_half_pixel_for_nn",
)


def _resize_refusals(
    x: Any,
    mode: str,
    ctm: str,
    nearest_mode: str,
    antialias: int,
    axes: Any,
    keep_aspect_ratio_policy: str,
    exclude_outside: int,
) -> None:
    """Raises for what the engine's Resize does not implement."""
    if mode not in ("nearest", "linear"):
        raise _unsupported_attr("Resize", "mode", mode)
    if antialias:
        raise _unsupported_attr("Resize", "antialias", antialias)
    if axes is not None:
        raise _unsupported_attr("Resize", "axes", list(axes))
    if keep_aspect_ratio_policy != "stretch":
        raise _unsupported_attr("Resize", "keep_aspect_ratio_policy", keep_aspect_ratio_policy)
    if exclude_outside:
        raise _unsupported_attr("Resize", "exclude_outside", exclude_outside)
    if ctm not in _RESIZE_CTMS:
        raise _unsupported_attr("Resize", "coordinate_transformation_mode", ctm)
    if mode == "nearest" and ctm == "half_pixel_symmetric":
        # Not checked against ONNX Runtime to agree (its rounding of the offset differs in
        # the node cases): refused rather than guessed.
        raise _unsupported_attr(
            "Resize", "coordinate_transformation_mode", ctm, "with mode nearest"
        )
    if nearest_mode not in ("round_prefer_floor", "round_prefer_ceil", "floor", "ceil"):
        raise _unsupported_attr("Resize", "nearest_mode", nearest_mode)
    if mode == "linear" and not x.is_floating_point():
        raise _unsupported_attr("Resize", "mode", mode, "linear on integer tensors")


def _resize_source(ctm: str, n_in: int, n_out: int, f: float, by_sizes: bool, device: Any) -> Any:
    """Each output index's source coordinate along one axis. Ties in nearest rounding depend on
    the arithmetic, so it is ONNX Runtime's: with given sizes the exact ratio in/out (float64),
    with given scales a float32 division."""
    ratio = n_in / n_out

    def unscale(t: Any) -> Any:
        return t * ratio if by_sizes else t / f

    i = torch.arange(n_out, device=device, dtype=torch.float64 if by_sizes else torch.float32)
    if ctm == "half_pixel":
        return unscale(i + 0.5) - 0.5
    if ctm == "half_pixel_symmetric":
        adj = n_out / (f * n_in)
        return (n_in / 2) * (1 - adj) + unscale(i + 0.5) - 0.5
    if ctm == "pytorch_half_pixel":
        return unscale(i + 0.5) - 0.5 if n_out > 1 else torch.zeros_like(i)
    if ctm == "align_corners":
        return i * ((n_in - 1) / (n_out - 1)) if n_out > 1 else torch.zeros_like(i)
    if ctm == "asymmetric":
        return unscale(i)
    return unscale(i + 0.5)  # tf_half_pixel_for_nn


def _resize_nearest(y: Any, ax: int, src: Any, n_in: int, nearest_mode: str) -> Any:
    frac = src - torch.floor(src)
    if nearest_mode == "floor":
        idx = torch.floor(src)
    elif nearest_mode == "ceil":
        idx = torch.ceil(src)
    elif nearest_mode == "round_prefer_floor":
        idx = torch.where(frac == 0.5, torch.floor(src), torch.round(src))
    else:
        idx = torch.where(frac == 0.5, torch.ceil(src), torch.round(src))
    return y.index_select(ax, idx.clamp(0, n_in - 1).long())


def _resize_linear(y: Any, ax: int, src: Any, n_in: int, n_out: int) -> Any:
    shape = [1] * y.dim()
    shape[ax] = n_out
    lo = torch.floor(src)
    w = (src - lo).to(y.dtype).reshape(shape)
    i0 = lo.long().clamp(0, n_in - 1)
    i1 = (lo.long() + 1).clamp(0, n_in - 1)
    return y.index_select(ax, i0) * (1 - w) + y.index_select(ax, i1) * w


def resize(
    c: _Ctx,
    x: Any,
    roi: Any = None,
    scales: Any = None,
    sizes: Any = None,
    antialias: int = 0,
    axes: Any = None,
    coordinate_transformation_mode: str = "half_pixel",
    cubic_coeff_a: float = -0.75,
    exclude_outside: int = 0,
    extrapolation_value: float = 0.0,
    keep_aspect_ratio_policy: str = "stretch",
    mode: str = "nearest",
    nearest_mode: str = "round_prefer_floor",
) -> Any:
    ctm = coordinate_transformation_mode
    _resize_refusals(
        x, mode, ctm, nearest_mode, antialias, axes, keep_aspect_ratio_policy, exclude_outside
    )
    rank = x.dim()
    if sizes:
        out = [int(v) for v in sizes]
        sc = [o / i for o, i in zip(out, x.shape, strict=True)]
    else:
        sc = [float(v) for v in scales]
        out = [math.floor(i * f) for i, f in zip(x.shape, sc, strict=True)]
    if len(out) != rank:
        raise DetectorError(
            f"Resize: {len(out)} sizes for a rank-{rank} input", code="model_invalid"
        )
    y = x
    for ax in range(rank):
        n_in, n_out, f = int(x.shape[ax]), out[ax], sc[ax]
        if n_in == n_out and f == 1.0 and ctm != "tf_half_pixel_for_nn":
            continue  # every mode maps index i to i
        src = _resize_source(ctm, n_in, n_out, f, bool(sizes), x.device)
        if mode == "nearest":
            y = _resize_nearest(y, ax, src, n_in, nearest_mode)
        else:
            y = _resize_linear(y, ax, src, n_in, n_out)
    return y


def batchnorm(
    c: _Ctx,
    x: Any,
    scale: Any,
    bias: Any,
    mean: Any,
    var: Any,
    epsilon: float = 1e-5,
    momentum: float = 0.9,
    training_mode: int = 0,
    spatial: int = 1,
) -> Any:
    if training_mode or c.n_outputs > 1:
        raise _unsupported_attr("BatchNormalization", "training_mode", training_mode)
    return F.batch_norm(x, mean, var, scale, bias, False, 0.0, float(epsilon))


def layernorm(
    c: _Ctx,
    x: Any,
    scale: Any,
    bias: Any = None,
    axis: int = -1,
    epsilon: float = 1e-5,
    stash_type: int = 1,
) -> Any:
    ax = _axis(axis, x.dim())
    dims = tuple(range(ax, x.dim()))
    xf = x.float() if x.dtype in (torch.float16, torch.bfloat16) else x
    mean = xf.mean(dim=dims, keepdim=True)
    var = ((xf - mean) ** 2).mean(dim=dims, keepdim=True)
    inv = 1 / torch.sqrt(var + epsilon)
    y = ((xf - mean) * inv).to(x.dtype) * scale
    y = y if bias is None else y + bias
    # The optional outputs: Mean and InvStdDev, in the stash type (float), rank kept.
    return [y, mean, inv][: max(c.n_outputs, 1)] if c.n_outputs > 1 else y


def softmax_like(f: Callable[..., Any]) -> Callable[..., Any]:
    def run(c: _Ctx, x: Any, axis: int | None = None) -> Any:
        if c.opset >= 13:
            return f(x, dim=-1 if axis is None else axis)
        # Before opset 13: the input is coerced to 2-D at `axis` (default 1) and normalised
        # over the second dimension.
        ax = _axis(1 if axis is None else axis, x.dim())
        shape = x.shape
        flat = x.reshape(int(math.prod(shape[:ax])), int(math.prod(shape[ax:])))
        return f(flat, dim=1).reshape(shape)

    return run


def grid_sample(
    c: _Ctx,
    x: Any,
    grid: Any,
    align_corners: int = 0,
    mode: str = "bilinear",
    padding_mode: str = "zeros",
) -> Any:
    m = {"bilinear": "bilinear", "linear": "bilinear", "nearest": "nearest"}.get(mode)
    if m is None:
        raise _unsupported_attr("GridSample", "mode", mode)
    if padding_mode not in ("zeros", "border", "reflection"):
        raise _unsupported_attr("GridSample", "padding_mode", padding_mode)
    if x.dim() != 4:
        raise _unsupported_attr("GridSample", "rank", x.dim(), "4-D only")
    return F.grid_sample(
        x, grid, mode=m, padding_mode=padding_mode, align_corners=bool(align_corners)
    )


def dropout(c: _Ctx, x: Any, ratio: Any = None, training: Any = None, seed: int = 0) -> Any:
    if c.n_outputs > 1 or (training and training[0]):
        raise _unsupported_attr("Dropout", "training_mode", True)
    return x


def global_pool(f: Callable[..., Any]) -> _Op:
    return _Op(lambda c, x: f(x, dim=tuple(range(2, x.dim())), keepdim=True))


A = frozenset
#: This family's operators, by ONNX name.
OPS: dict[str, _Op] = {
    "Conv": _Op(conv, A({"auto_pad", "dilations", "group", "kernel_shape", "pads", "strides"})),
    "MaxPool": _Op(
        maxpool,
        A(
            {
                "auto_pad",
                "ceil_mode",
                "dilations",
                "kernel_shape",
                "pads",
                "storage_order",
                "strides",
            }
        ),
    ),
    "AveragePool": _Op(
        avgpool,
        A(
            {
                "auto_pad",
                "ceil_mode",
                "count_include_pad",
                "dilations",
                "kernel_shape",
                "pads",
                "strides",
            }
        ),
    ),
    "GlobalAveragePool": global_pool(torch.mean),
    "GlobalMaxPool": global_pool(torch.amax),
    "Pad": _Op(pad, A({"mode", "pads", "value"}), A({1, 2, 3})),
    "BatchNormalization": _Op(batchnorm, A({"epsilon", "momentum", "training_mode", "spatial"})),
    "LayerNormalization": _Op(layernorm, A({"axis", "epsilon", "stash_type"})),
    "Resize": _Op(
        resize,
        A(
            {
                "antialias",
                "axes",
                "coordinate_transformation_mode",
                "cubic_coeff_a",
                "exclude_outside",
                "extrapolation_value",
                "keep_aspect_ratio_policy",
                "mode",
                "nearest_mode",
            }
        ),
        A({1, 2, 3}),
    ),
    "Dropout": _Op(dropout, A({"seed"}), A({1, 2})),
    "Softmax": _Op(softmax_like(torch.softmax), A({"axis"})),
    "LogSoftmax": _Op(softmax_like(torch.log_softmax), A({"axis"})),
    "GridSample": _Op(grid_sample, A({"align_corners", "mode", "padding_mode"})),
}

"""The torch engine's tensor layout, indexing and constant operators (ONNX default domain), each
following the ONNX specification of the opset the model imports. Imported only where torch is
(see ``graph._ops``)."""

from __future__ import annotations

import math
from typing import Any

import torch

from openral.detectors.torch_onnx.spec import (
    _ONNX_DTYPES,
    _axis,
    _Ctx,
    _Op,
    _unsupported_attr,
)
from openral.errors import DetectorError


def split(
    c: _Ctx,
    x: Any,
    sizes: Any = None,
    axis: int = 0,
    num_outputs: Any = None,
    split: Any = None,
) -> Any:
    dim = _axis(axis, x.dim())
    n = int(x.shape[dim])
    parts = sizes if sizes else split
    if parts:
        return list(torch.split(x, [int(v) for v in parts], dim=dim))
    if num_outputs is not None:  # opset 18: equal chunks, the last one smaller
        chunk = -(-n // int(num_outputs))
        return list(torch.split(x, chunk, dim=dim))
    if n % c.n_outputs:
        raise DetectorError(
            f"Split: {n} does not split into {c.n_outputs} equal parts", code="model_invalid"
        )
    return list(torch.split(x, n // c.n_outputs, dim=dim))


def reshape(c: _Ctx, x: Any, shape: Any, allowzero: int = 0) -> Any:
    s = list(shape)
    if not allowzero:
        s = [x.shape[i] if v == 0 else v for i, v in enumerate(s)]
    return x.reshape(s)


def flatten(c: _Ctx, x: Any, axis: int = 1) -> Any:
    ax = _axis(axis, x.dim())
    return x.reshape(int(math.prod(x.shape[:ax])), int(math.prod(x.shape[ax:])))


def transpose(c: _Ctx, x: Any, perm: Any = None) -> Any:
    return x.permute(*(list(perm) if perm else list(reversed(range(x.dim())))))


def cast(c: _Ctx, x: Any, to: int, saturate: int = 1) -> Any:
    name = _ONNX_DTYPES.get(int(to))
    if name is None:
        raise _unsupported_attr("Cast", "to", to, "ONNX type")
    return x.to(getattr(torch, name))


def cast_like(c: _Ctx, x: Any, like: Any, saturate: int = 1) -> Any:
    return x.to(like.dtype)


def expand(c: _Ctx, x: Any, shape: Any) -> Any:
    s = list(shape)
    n = max(len(s), x.dim())
    xs = [1] * (n - x.dim()) + list(x.shape)
    s = [1] * (n - len(s)) + s
    return x.reshape(xs).expand([max(a, b) for a, b in zip(xs, s, strict=True)])


def tile(c: _Ctx, x: Any, repeats: Any) -> Any:
    return x.repeat(*[int(v) for v in repeats])


def scatter_nd(c: _Ctx, data: Any, indices: Any, updates: Any, reduction: str = "none") -> Any:
    if reduction not in ("none", "add"):
        raise _unsupported_attr("ScatterND", "reduction", reduction)
    k = indices.shape[-1]
    flat_idx = indices.long().reshape(-1, k)
    flat_idx = torch.stack(
        [
            torch.where(flat_idx[:, i] < 0, flat_idx[:, i] + data.shape[i], flat_idx[:, i])
            for i in range(k)
        ],
        1,
    )
    flat_upd = updates.reshape(flat_idx.shape[0], *data.shape[k:])
    out = data.clone()
    out.index_put_(tuple(flat_idx[:, i] for i in range(k)), flat_upd, accumulate=reduction == "add")
    return out


def slice_(
    c: _Ctx,
    x: Any,
    starts: Any = None,
    ends: Any = None,
    axes: Any = None,
    steps: Any = None,
) -> Any:
    st, en = list(starts), list(ends)
    ax = [_axis(v, x.dim()) for v in axes] if axes else list(range(len(st)))
    sp = list(steps) if steps else [1] * len(st)
    for s, e, d, p in zip(st, en, ax, sp, strict=True):
        n = int(x.shape[d])
        s = s + n if s < 0 else s
        e = e + n if e < 0 else e
        if p > 0:
            s, e = min(max(s, 0), n), min(max(e, 0), n)
            x = x.narrow(d, s, max(e - s, 0))[(slice(None),) * d + (slice(None, None, p),)]
        elif p < 0:  # walk backwards: slice the flipped axis forwards
            s, e = min(max(s, 0), n - 1), min(max(e, -1), n - 1)
            fs, fe = n - 1 - s, n - 1 - e
            x = x.flip(d).narrow(d, fs, max(fe - fs, 0))
            x = x[(slice(None),) * d + (slice(None, None, -p),)]
        else:
            raise DetectorError("Slice with step 0", code="model_invalid")
    return x


def unsqueeze(c: _Ctx, x: Any, axes_in: Any = None, axes: Any = None) -> Any:
    ax = list(axes_in if axes_in is not None else axes)
    rank = x.dim() + len(ax)
    for d in sorted(_axis(v, rank) for v in ax):
        x = x.unsqueeze(d)
    return x


def squeeze(c: _Ctx, x: Any, axes_in: Any = None, axes: Any = None) -> Any:
    ax = axes_in if axes_in is not None else axes
    if not ax:
        return x.reshape([d for d in x.shape if d != 1])
    for d in sorted((_axis(v, x.dim()) for v in ax), reverse=True):
        x = x.squeeze(d)
    return x


def constant(c: _Ctx, **a: Any) -> Any:
    from onnx import numpy_helper

    if "value" in a:
        return torch.from_numpy(numpy_helper.to_array(a["value"]).copy())
    if "value_float" in a:
        return torch.tensor(a["value_float"], dtype=torch.float32)
    if "value_int" in a:
        return torch.tensor(a["value_int"], dtype=torch.int64)
    if "value_floats" in a:
        return torch.tensor(list(a["value_floats"]), dtype=torch.float32)
    if "value_ints" in a:
        return torch.tensor(list(a["value_ints"]), dtype=torch.int64)
    name = next(iter(a), "none")
    raise _unsupported_attr("Constant", name, "...")


def constant_of_shape(c: _Ctx, shape: Any, value: Any = None) -> Any:
    from onnx import numpy_helper

    if value is None:
        return torch.zeros([int(v) for v in shape], dtype=torch.float32)
    v = torch.from_numpy(numpy_helper.to_array(value).copy()).reshape(())
    return torch.full([int(v) for v in shape], v.item(), dtype=v.dtype)


def range_(c: _Ctx, start: Any, limit: Any, delta: Any) -> Any:
    s, lim, d = start.reshape(()), limit.reshape(()), delta.reshape(())
    n = max(math.ceil((lim.item() - s.item()) / d.item()), 0)
    return s + d * torch.arange(n, dtype=s.dtype)


def shape(c: _Ctx, x: Any, start: int = 0, end: int | None = None) -> Any:
    return torch.tensor(list(x.shape)[slice(start, end)], dtype=torch.int64)


def size(c: _Ctx, x: Any) -> Any:
    return torch.tensor(int(math.prod(x.shape)), dtype=torch.int64)


def gather(c: _Ctx, x: Any, i: Any, axis: int = 0) -> Any:
    ax = _axis(axis, x.dim())
    i = i.long()
    i = torch.where(i < 0, i + x.shape[ax], i)
    picked = torch.index_select(x, ax, i.flatten())
    return picked.reshape([*x.shape[:ax], *i.shape, *x.shape[ax + 1 :]])


def gather_elements(c: _Ctx, x: Any, i: Any, axis: int = 0) -> Any:
    ax = _axis(axis, x.dim())
    i = i.long()
    return torch.gather(x, ax, torch.where(i < 0, i + x.shape[ax], i))


def topk(c: _Ctx, x: Any, k: Any, axis: int = -1, largest: int = 1, sorted: int = 1) -> Any:
    ax = _axis(axis, x.dim())
    # A stable sort: of equal values the lower index comes first, as the spec says.
    v, i = torch.sort(x, dim=ax, descending=bool(largest), stable=True)
    kk = int(k[0])
    return [v.narrow(ax, 0, kk), i.narrow(ax, 0, kk)]


def concat(c: _Ctx, *xs: Any, axis: int) -> Any:
    return torch.cat(xs, dim=axis)


A = frozenset
#: This family's operators, by ONNX name.
OPS: dict[str, _Op] = {
    "Concat": _Op(concat, A({"axis"})),
    "Split": _Op(split, A({"axis", "num_outputs", "split"}), A({1})),
    "Reshape": _Op(reshape, A({"allowzero"}), A({1})),
    "Flatten": _Op(flatten, A({"axis"})),
    "Transpose": _Op(transpose, A({"perm"})),
    "Cast": _Op(cast, A({"to", "saturate"})),
    "CastLike": _Op(cast_like, A({"saturate"})),
    "Expand": _Op(expand, host=A({1})),
    "Tile": _Op(tile, host=A({1})),
    "ScatterND": _Op(scatter_nd, A({"reduction"})),
    "Shape": _Op(shape, A({"start", "end"}), static=True),
    "Size": _Op(size, static=True),
    "Gather": _Op(gather, A({"axis"})),
    "GatherElements": _Op(gather_elements, A({"axis"})),
    "Unsqueeze": _Op(unsqueeze, A({"axes"}), A({1})),
    "Squeeze": _Op(squeeze, A({"axes"}), A({1})),
    "Slice": _Op(slice_, host=A({1, 2, 3, 4})),
    "Constant": _Op(
        constant, A({"value", "value_float", "value_floats", "value_int", "value_ints"})
    ),
    "ConstantOfShape": _Op(constant_of_shape, A({"value"})),
    "Range": _Op(range_),
    "TopK": _Op(topk, A({"axis", "largest", "sorted"}), A({1})),
}

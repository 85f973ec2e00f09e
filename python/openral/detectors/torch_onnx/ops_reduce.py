"""The torch engine's reduction and arg-extreme operators (ONNX default domain), each
following the ONNX specification of the opset the model imports. Imported only where torch is
(see ``graph._ops``)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch

from openral.detectors.torch_onnx.spec import (
    _axis,
    _Ctx,
    _Op,
)


def reduce(name: str, f: Callable[..., Any], attr_axes_until: int) -> _Op:
    def run(
        c: _Ctx,
        x: Any,
        axes_in: Any = None,
        axes: Any = None,
        keepdims: int = 1,
        noop_with_empty_axes: int = 0,
    ) -> Any:
        ax = axes_in if c.opset >= attr_axes_until else axes
        if not ax:
            if noop_with_empty_axes:
                return x
            ax = list(range(x.dim()))
        dims = sorted(_axis(v, x.dim()) for v in ax)
        return f(x, dims, bool(keepdims))

    return _Op(run, frozenset({"axes", "keepdims", "noop_with_empty_axes"}), frozenset({1}))


def _extreme(f: Callable[..., Any], largest: bool) -> Callable[..., Any]:
    def run(x: Any, dims: list[int], keep: bool) -> Any:
        if any(x.shape[d] == 0 for d in dims):
            # The empty set's identity: -inf for a max, +inf for a min (the type's bounds
            # for integers), as the spec defines it.
            shape = [1 if d in dims else n for d, n in enumerate(x.shape)]
            if not keep:
                shape = [n for d, n in enumerate(shape) if d not in dims]
            v: Any
            if x.is_floating_point():
                v = -math.inf if largest else math.inf
            elif x.dtype == torch.bool:
                v = not largest
            else:
                info = torch.iinfo(x.dtype)
                v = info.min if largest else info.max
            return torch.full(shape, v, dtype=x.dtype, device=x.device)
        return f(x, dim=dims, keepdim=keep)

    return run


def argx(largest: bool) -> _Op:
    def run(c: _Ctx, x: Any, axis: int = 0, keepdims: int = 1, select_last_index: int = 0) -> Any:
        ax = _axis(axis, x.dim())
        f = torch.argmax if largest else torch.argmin
        if select_last_index:
            i = x.shape[ax] - 1 - f(x.flip(ax), dim=ax, keepdim=bool(keepdims))
        else:
            i = f(x, dim=ax, keepdim=bool(keepdims))
        return i

    return _Op(run, frozenset({"axis", "keepdims", "select_last_index"}))


_amax, _amin = _extreme(torch.amax, True), _extreme(torch.amin, False)


A = frozenset
#: This family's operators, by ONNX name.
OPS: dict[str, _Op] = {
    "ReduceSum": reduce("ReduceSum", lambda x, d, k: torch.sum(x, dim=d, keepdim=k), 13),
    "ReduceMean": reduce("ReduceMean", lambda x, d, k: torch.mean(x, dim=d, keepdim=k), 18),
    "ReduceMax": reduce("ReduceMax", _amax, 18),
    "ReduceMin": reduce("ReduceMin", _amin, 18),
    "ArgMax": argx(True),
    "ArgMin": argx(False),
}

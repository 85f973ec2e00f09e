"""The torch engine's element-wise, logical and matrix operators (ONNX default domain), each
following the ONNX specification of the opset the model imports. Imported only where torch is
(see ``graph._ops``)."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from openral.detectors.torch_onnx.spec import (
    _Ctx,
    _Op,
    _unsupported_attr,
    binary,
    unary,
    variadic,
)


def div(c: _Ctx, a: Any, b: Any) -> Any:
    if a.is_floating_point():
        return a / b
    return torch.div(a, b, rounding_mode="trunc")  # C integer division, as ONNX Runtime


def mod(c: _Ctx, a: Any, b: Any, fmod: int = 0) -> Any:
    if a.is_floating_point() and not fmod:
        raise _unsupported_attr("Mod", "fmod", fmod, "floating inputs need fmod=1")
    return torch.fmod(a, b) if fmod else torch.remainder(a, b)


def pow_(c: _Ctx, a: Any, b: Any) -> Any:
    return torch.pow(a, b).to(a.dtype)  # the result has the base's type


def gemm(
    c: _Ctx,
    a_: Any,
    b: Any,
    cc: Any = None,
    alpha: float = 1.0,
    beta: float = 1.0,
    transA: int = 0,
    transB: int = 0,
) -> Any:
    y = (a_.t() if transA else a_) @ (b.t() if transB else b)
    if alpha != 1.0:
        y = alpha * y
    if cc is not None:
        y = y + (beta * cc if beta != 1.0 else cc)
    return y


def clip(c: _Ctx, x: Any, lo: Any = None, hi: Any = None, **a: Any) -> Any:
    lo_v = lo[0] if lo else a.get("min")
    hi_v = hi[0] if hi else a.get("max")
    if lo_v is None and hi_v is None:
        return x
    return torch.clamp(x, lo_v, hi_v)


def where(c: _Ctx, cond: Any, a: Any, b: Any) -> Any:
    return torch.where(cond, a, b)


def einsum(c: _Ctx, *xs: Any, equation: str) -> Any:
    return torch.einsum(equation.replace(" ", ""), *xs)


def leaky(c: _Ctx, x: Any, alpha: float = 0.01) -> Any:
    return F.leaky_relu(x, alpha)


def elu(c: _Ctx, x: Any, alpha: float = 1.0) -> Any:
    return F.elu(x, alpha)


def hard_sigmoid(c: _Ctx, x: Any, alpha: float = 0.2, beta: float = 0.5) -> Any:
    return torch.clamp(alpha * x + beta, 0, 1)


def gelu(c: _Ctx, x: Any, approximate: str = "none") -> Any:
    if approximate not in ("none", "tanh"):
        raise _unsupported_attr("Gelu", "approximate", approximate)
    return F.gelu(x, approximate=approximate)


A = frozenset
#: This family's operators, by ONNX name.
OPS: dict[str, _Op] = {
    "Add": binary(torch.add),
    "Sub": binary(torch.sub),
    "Mul": binary(torch.mul),
    "Div": _Op(div),
    "Mod": _Op(mod, A({"fmod"})),
    "Pow": _Op(pow_),
    "Equal": binary(torch.eq),
    "Greater": binary(torch.gt),
    "Less": binary(torch.lt),
    "GreaterOrEqual": binary(torch.ge),
    "LessOrEqual": binary(torch.le),
    "And": binary(torch.logical_and),
    "Or": binary(torch.logical_or),
    "Xor": binary(torch.logical_xor),
    "Not": unary(torch.logical_not),
    "Where": _Op(where),
    "Max": variadic(torch.maximum),
    "Min": variadic(torch.minimum),
    "Sum": variadic(torch.add),
    "Sqrt": unary(torch.sqrt),
    "Exp": unary(torch.exp),
    "Log": unary(torch.log),
    "Sin": unary(torch.sin),
    "Cos": unary(torch.cos),
    "Erf": unary(torch.erf),
    "Neg": unary(torch.neg),
    "Abs": unary(torch.abs),
    "Reciprocal": unary(torch.reciprocal),
    "Floor": unary(torch.floor),
    "Ceil": unary(torch.ceil),
    "Round": unary(torch.round),
    "Sign": unary(torch.sign),
    "Relu": unary(torch.relu),
    "Sigmoid": unary(torch.sigmoid),
    "Tanh": unary(torch.tanh),
    "Softplus": unary(F.softplus),
    "LeakyRelu": _Op(leaky, A({"alpha"})),
    "Elu": _Op(elu, A({"alpha"})),
    "HardSigmoid": _Op(hard_sigmoid, A({"alpha", "beta"})),
    "HardSwish": unary(F.hardswish),
    "Gelu": _Op(gelu, A({"approximate"})),
    "Identity": unary(lambda x: x),
    "Clip": _Op(clip, A({"min", "max"}), A({1, 2})),
    "MatMul": binary(torch.matmul),
    "Gemm": _Op(gemm, A({"alpha", "beta", "transA", "transB"})),
    "Einsum": _Op(einsum, A({"equation"})),
}

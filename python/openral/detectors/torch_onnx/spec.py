"""What the torch engine implements, and the small pieces its operators share: the opsets, the
operator set, the operator record (:class:`_Op`), the host-read inputs, the ONNX data types.

Imports neither torch nor onnx (the package is importable where they are absent)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from openral.errors import DetectorError

#: The default-domain (``ai.onnx``) opsets the engine implements, inclusive.
OPSETS: tuple[int, int] = (11, 25)

Capture = Literal["auto", "none", "cuda_graph", "compile"]


def torch_onnx_available() -> str | None:
    """``None`` when torch and onnx import, else why not."""
    try:
        import onnx  # noqa: F401
        import torch  # noqa: F401
    except Exception as e:
        return f"{type(e).__name__}: {e}"
    return None


# ONNX TensorProto data types -> torch dtype names.
_ONNX_DTYPES = {
    1: "float32",
    2: "uint8",
    3: "int8",
    5: "int16",
    6: "int32",
    7: "int64",
    9: "bool",
    10: "float16",
    11: "float64",
    16: "bfloat16",
}


def _unsupported_attr(op: str, name: str, value: Any, why: str = "") -> DetectorError:
    more = f" ({why})" if why else ""
    return DetectorError(
        f"{op} with {name}={value!r} is not implemented by the torch engine{more}",
        code="unsupported_attribute",
    )


@dataclass(frozen=True)
class _Op:
    """One operator: its function, the attributes it reads and the input positions it reads as
    host values (shapes, sizes, bounds; they must be known at load)."""

    fn: Callable[..., Any]
    attrs: frozenset[str] = frozenset()
    host: frozenset[int] = frozenset()
    #: A function of the static inputs alone: evaluated at load whatever the graph.
    static: bool = False


@dataclass
class _Ctx:
    """What an operator may need beyond its inputs and attributes."""

    opset: int
    n_outputs: int
    op: str


def _pad_pairs(pads: Sequence[int], ndim: int) -> list[int]:
    """ONNX ``[b0, b1, ..., e0, e1, ...]`` -> torch's last-dimension-first ``(b, e)`` pairs."""
    begins, ends = list(pads[:ndim]), list(pads[ndim:])
    out: list[int] = []
    for d in reversed(range(ndim)):
        out += [begins[d], ends[d]]
    return out


def _axis(a: int, rank: int) -> int:
    return a + rank if a < 0 else a


def _auto_pads(
    mode: str, size: Sequence[int], k: Sequence[int], s: Sequence[int], d: Sequence[int]
) -> list[int]:
    """``auto_pad`` SAME_UPPER / SAME_LOWER / VALID as explicit ``[begins..., ends...]``."""
    n = len(k)
    if mode == "VALID":
        return [0] * (2 * n)
    begins, ends = [], []
    for i in range(n):
        out = -(-size[i] // s[i])
        total = max(0, (out - 1) * s[i] + (k[i] - 1) * d[i] + 1 - size[i])
        small, big = total // 2, total - total // 2
        b, e = (small, big) if mode == "SAME_UPPER" else (big, small)
        begins.append(b)
        ends.append(e)
    return begins + ends


def fl(v: Any) -> float:
    return float(v[0]) if isinstance(v, list) else float(v)


def binary(f: Callable[[Any, Any], Any]) -> _Op:
    return _Op(lambda c, a, b: f(a, b))


def unary(f: Callable[[Any], Any]) -> _Op:
    return _Op(lambda c, x: f(x))


def variadic(f: Callable[[Any, Any], Any]) -> _Op:
    def run(c: _Ctx, *xs: Any) -> Any:
        out = xs[0]
        for x in xs[1:]:
            out = f(out, x)
        return out

    return _Op(run)


#: Operators the torch engine implements (default domain, opsets :data:`OPSETS`).
SUPPORTED_OPS: frozenset[str] = frozenset(
    [
        "Add",
        "Sub",
        "Mul",
        "Div",
        "Mod",
        "Pow",
        "Equal",
        "Greater",
        "Less",
        "GreaterOrEqual",
        "LessOrEqual",
        "And",
        "Or",
        "Xor",
        "Not",
        "Where",
        "Max",
        "Min",
        "Sum",
        "Sqrt",
        "Exp",
        "Log",
        "Sin",
        "Cos",
        "Erf",
        "Neg",
        "Abs",
        "Reciprocal",
        "Floor",
        "Ceil",
        "Round",
        "Sign",
        "Relu",
        "Sigmoid",
        "Tanh",
        "Softplus",
        "LeakyRelu",
        "Elu",
        "HardSigmoid",
        "HardSwish",
        "Gelu",
        "Conv",
        "MaxPool",
        "AveragePool",
        "GlobalAveragePool",
        "GlobalMaxPool",
        "Pad",
        "BatchNormalization",
        "LayerNormalization",
        "Concat",
        "Resize",
        "Split",
        "Reshape",
        "Flatten",
        "Transpose",
        "Cast",
        "CastLike",
        "Expand",
        "Tile",
        "ScatterND",
        "Identity",
        "Dropout",
        "Shape",
        "Size",
        "Gather",
        "GatherElements",
        "Unsqueeze",
        "Squeeze",
        "Slice",
        "Softmax",
        "LogSoftmax",
        "Clip",
        "MatMul",
        "Gemm",
        "Einsum",
        "Constant",
        "ConstantOfShape",
        "Range",
        "TopK",
        "ReduceSum",
        "ReduceMean",
        "ReduceMax",
        "ReduceMin",
        "ArgMax",
        "ArgMin",
        "GridSample",
    ]
)

#: Operators whose every input is read on the host: they must be computable at load.
_STATIC_ONLY = frozenset({"Range", "ConstantOfShape"})

#: Host-read inputs by opset where an operator moved an attribute to an input (the inputs are
#: host values only from that opset on).
_HOST_FROM: dict[tuple[str, int], int] = {
    ("Split", 1): 13,
    ("Unsqueeze", 1): 13,
    ("Squeeze", 1): 13,
    ("ReduceSum", 1): 13,
    ("ReduceMean", 1): 18,
    ("ReduceMax", 1): 18,
    ("ReduceMin", 1): 18,
}

#: Input slot names where a positional input and an attribute share a name in ONNX history.
_INPUT_KW: dict[str, dict[int, str]] = {
    "Unsqueeze": {1: "axes_in"},
    "Squeeze": {1: "axes_in"},
    "ReduceSum": {1: "axes_in"},
    "ReduceMean": {1: "axes_in"},
    "ReduceMax": {1: "axes_in"},
    "ReduceMin": {1: "axes_in"},
    "Gemm": {2: "cc"},
    "Clip": {1: "lo", 2: "hi"},
}

"""Runs an ONNX detector graph with torch operators, on the GPU, fed in place by DLPack.

The GPU tier's engine where ONNX Runtime has no CUDA or TensorRT provider (the PyPI
``onnxruntime`` wheel is CPU-only): the graph is read with ``onnx``, every node whose inputs are
all constant is evaluated once at load (weight casts, splits, shape arithmetic), and the rest
runs as torch operators on the device tensor the preprocessing kernel wrote. No frame byte
crosses to the host.

Only the operators detector graphs use are implemented (the NanoDet-g export needs Conv, Pad,
LeakyRelu, MaxPool, Concat, Add, Resize, Split, Sigmoid, Reshape, Transpose, Cast, Expand,
ScatterND); any other raises :class:`DetectorError` with code ``unsupported_op`` naming it, so
a model the engine can't run is refused at load, never half-run.

``torch`` and ``onnx`` are imported lazily (the ``hf`` extra, or a host that has them).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from openral.errors import DetectorError

__all__ = ["SUPPORTED_OPS", "TorchOnnxGraph", "torch_onnx_available"]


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


def _attrs(node: Any) -> dict[str, Any]:
    from onnx import helper

    out = {}
    for a in node.attribute:
        v = helper.get_attribute_value(a)
        out[a.name] = v.decode() if isinstance(v, bytes) else v
    return out


def _ints(t: Any) -> list[int]:
    return [int(v) for v in t.flatten().tolist()]


def _pad_pairs(pads: Sequence[int], ndim: int) -> list[int]:
    """ONNX ``[b0, b1, ..., e0, e1, ...]`` -> torch's last-dimension-first ``(b, e)`` pairs."""
    begins, ends = list(pads[:ndim]), list(pads[ndim:])
    out: list[int] = []
    for d in reversed(range(ndim)):
        out += [begins[d], ends[d]]
    # Trailing all-zero pairs for leading dims can be dropped.
    while len(out) > 2 and out[-1] == 0 and out[-2] == 0:
        out = out[:-2]
    return out


def _broadcast_shape(a: Sequence[int], b: Sequence[int]) -> list[int]:
    n = max(len(a), len(b))
    a = [1] * (n - len(a)) + list(a)
    b = [1] * (n - len(b)) + list(b)
    return [max(x, y) if 1 in (x, y) else x for x, y in zip(a, b, strict=True)]


def _ops() -> dict[str, Callable[..., Any]]:
    import torch
    import torch.nn.functional as F

    def conv(x: Any, w: Any, b: Any = None, **a: Any) -> Any:
        groups = int(a.get("group", 1))
        strides = a.get("strides", [1, 1])
        dil = a.get("dilations", [1, 1])
        pads = a.get("pads", [0] * (2 * (w.dim() - 2)))
        if a.get("auto_pad", "NOTSET") not in ("NOTSET", "VALID"):
            raise DetectorError(
                f"Conv auto_pad={a['auto_pad']} is not supported", code="unsupported_op"
            )
        half = len(pads) // 2
        if list(pads[:half]) == list(pads[half:]):
            padding = list(pads[:half])
        else:
            x = F.pad(x, _pad_pairs([0, 0, *pads[:half], 0, 0, *pads[half:]], x.dim()))
            padding = [0] * half
        fn = F.conv2d if w.dim() == 4 else F.conv1d
        return fn(x, w, b, stride=strides, padding=padding, dilation=dil, groups=groups)

    def pad(x: Any, pads: Any, value: Any = None, axes: Any = None, **a: Any) -> Any:
        mode = a.get("mode", "constant")
        p = _ints(pads)
        if axes is not None:
            full = [0] * (2 * x.dim())
            ax = [int(v) % x.dim() for v in _ints(axes)]
            for i, d in enumerate(ax):
                full[d], full[x.dim() + d] = p[i], p[len(ax) + i]
            p = full
        pairs = _pad_pairs(p, x.dim())
        if mode == "constant":
            v = 0.0 if value is None or value.numel() == 0 else float(value.flatten()[0])
            return F.pad(x, pairs, mode="constant", value=v)
        if mode in ("reflect", "edge"):
            return F.pad(x, pairs, mode="reflect" if mode == "reflect" else "replicate")
        raise DetectorError(f"Pad mode={mode} is not supported", code="unsupported_op")

    def maxpool(x: Any, **a: Any) -> Any:
        k = a["kernel_shape"]
        s = a.get("strides", [1] * len(k))
        pads = a.get("pads", [0] * (2 * len(k)))
        half = len(pads) // 2
        if list(pads[:half]) != list(pads[half:]):
            x = F.pad(
                x, _pad_pairs([0, 0, *pads[:half], 0, 0, *pads[half:]], x.dim()), value=-math.inf
            )
            pads = [0] * (2 * half)
        return F.max_pool2d(
            x, k, s, padding=list(pads[:half]), ceil_mode=bool(a.get("ceil_mode", 0))
        )

    def resize(x: Any, roi: Any = None, scales: Any = None, sizes: Any = None, **a: Any) -> Any:
        mode = a.get("mode", "nearest")
        ctm = a.get("coordinate_transformation_mode", "half_pixel")
        if sizes is not None and sizes.numel() > 0:
            size = _ints(sizes)[2:]
        else:
            sc = [float(v) for v in scales.flatten().tolist()]
            size = [math.floor(d * f) for d, f in zip(x.shape[2:], sc[2:], strict=True)]
        if mode == "linear":
            if ctm not in ("half_pixel", "pytorch_half_pixel", "align_corners"):
                raise DetectorError(f"Resize {ctm} is not supported", code="unsupported_op")
            m = "bilinear" if x.dim() == 4 else "linear"
            return F.interpolate(x, size=size, mode=m, align_corners=ctm == "align_corners")
        if mode == "nearest":
            return F.interpolate(x, size=size, mode="nearest")
        raise DetectorError(f"Resize mode={mode} is not supported", code="unsupported_op")

    def split(x: Any, sizes: Any = None, **a: Any) -> Any:
        axis = int(a.get("axis", 0))
        if sizes is None:
            sizes = a.get("split")
            if sizes is None:
                n = int(a["num_outputs"])
                return list(torch.tensor_split(x, n, dim=axis))
            return list(torch.split(x, [int(v) for v in sizes], dim=axis))
        return list(torch.split(x, _ints(sizes), dim=axis))

    def reshape(x: Any, shape: Any, **a: Any) -> Any:
        s = _ints(shape)
        if not a.get("allowzero", 0):
            s = [x.shape[i] if v == 0 else v for i, v in enumerate(s)]
        return x.reshape(s)

    def cast(x: Any, **a: Any) -> Any:
        name = _ONNX_DTYPES.get(int(a["to"]))
        if name is None:
            raise DetectorError(
                f"Cast to ONNX type {a['to']} is not supported", code="unsupported_op"
            )
        return x.to(getattr(torch, name))

    def expand(x: Any, shape: Any) -> Any:
        return x.expand(_broadcast_shape(list(x.shape), _ints(shape)))

    def scatter_nd(data: Any, indices: Any, updates: Any, **a: Any) -> Any:
        if a.get("reduction", "none") != "none":
            raise DetectorError(
                "ScatterND with a reduction is not supported", code="unsupported_op"
            )
        out = data.clone()
        idx = indices.long()
        k = idx.shape[-1]
        flat_idx = idx.reshape(-1, k)
        flat_upd = updates.reshape(flat_idx.shape[0], *data.shape[k:])
        out[tuple(flat_idx[:, i] for i in range(k))] = flat_upd
        return out

    def gemm(a_: Any, b: Any, c: Any = None, **a: Any) -> Any:
        if a.get("transA", 0):
            a_ = a_.t()
        if a.get("transB", 0):
            b = b.t()
        y = float(a.get("alpha", 1.0)) * (a_ @ b)
        if c is not None:
            y = y + float(a.get("beta", 1.0)) * c
        return y

    def slice_(x: Any, starts: Any, ends: Any, axes: Any = None, steps: Any = None) -> Any:
        st, en = _ints(starts), _ints(ends)
        ax = _ints(axes) if axes is not None else list(range(len(st)))
        sp = _ints(steps) if steps is not None else [1] * len(st)
        index: list[Any] = [slice(None)] * x.dim()
        for s, e, d, p in zip(st, en, ax, sp, strict=True):
            if p <= 0:
                raise DetectorError(
                    "Slice with a non-positive step is not supported", code="unsupported_op"
                )
            n = x.shape[d]
            index[d] = slice(max(-n, min(s, n)), max(-n, min(e, n)), p)
        return x[tuple(index)]

    def batchnorm(x: Any, scale: Any, bias: Any, mean: Any, var: Any, **a: Any) -> Any:
        return F.batch_norm(x, mean, var, scale, bias, False, 0.0, float(a.get("epsilon", 1e-5)))

    def unsqueeze(x: Any, axes: Any = None, **a: Any) -> Any:
        ax = _ints(axes) if axes is not None else list(a["axes"])
        for d in sorted(v % (x.dim() + len(ax)) for v in ax):
            x = x.unsqueeze(d)
        return x

    def squeeze(x: Any, axes: Any = None, **a: Any) -> Any:
        ax = _ints(axes) if axes is not None else a.get("axes")
        if ax is None:
            return x.squeeze()
        for d in sorted((v % x.dim() for v in ax), reverse=True):
            x = x.squeeze(d)
        return x

    def softmax(x: Any, **a: Any) -> Any:
        return torch.softmax(x, dim=int(a.get("axis", -1)))

    def clip(x: Any, lo: Any = None, hi: Any = None, **a: Any) -> Any:
        lo_v = float(lo) if lo is not None and lo.numel() else a.get("min")
        hi_v = float(hi) if hi is not None and hi.numel() else a.get("max")
        return torch.clamp(x, lo_v, hi_v)

    def constant(**a: Any) -> Any:
        from onnx import numpy_helper

        if "value" in a:
            return torch.from_numpy(numpy_helper.to_array(a["value"]).copy())
        for k in ("value_float", "value_int"):
            if k in a:
                return torch.tensor(a[k])
        for k in ("value_floats", "value_ints"):
            if k in a:
                return torch.tensor(list(a[k]))
        raise DetectorError("Constant without a supported value", code="unsupported_op")

    def div(a: Any, b: Any) -> Any:
        if a.is_floating_point():
            return a / b
        return torch.div(a, b, rounding_mode="trunc")

    def flatten(x: Any, **a: Any) -> Any:
        axis = int(a.get("axis", 1)) % max(x.dim(), 1)
        return x.reshape(int(math.prod(x.shape[:axis])), -1)

    def transpose(x: Any, **a: Any) -> Any:
        perm = a.get("perm") or list(reversed(range(x.dim())))
        return x.permute(*perm)

    def gather(x: Any, i: Any, **a: Any) -> Any:
        axis = int(a.get("axis", 0)) % x.dim()
        picked = torch.index_select(x, axis, i.long().flatten() % x.shape[axis])
        return picked.reshape(*x.shape[:axis], *i.shape, *x.shape[axis + 1 :])

    return {
        "Add": lambda a, b: a + b,
        "Sub": lambda a, b: a - b,
        "Mul": lambda a, b: a * b,
        "Div": div,
        "Pow": lambda a, b: torch.pow(a, b),
        "Sqrt": torch.sqrt,
        "Exp": torch.exp,
        "Relu": torch.relu,
        "Sigmoid": torch.sigmoid,
        "Tanh": torch.tanh,
        "LeakyRelu": lambda x, **a: F.leaky_relu(x, float(a.get("alpha", 0.01))),
        "HardSigmoid": lambda x, **a: torch.clamp(
            float(a.get("alpha", 0.2)) * x + float(a.get("beta", 0.5)), 0, 1
        ),
        "HardSwish": F.hardswish,
        "Conv": conv,
        "Pad": pad,
        "MaxPool": maxpool,
        "GlobalAveragePool": lambda x: x.mean(dim=tuple(range(2, x.dim())), keepdim=True),
        "BatchNormalization": batchnorm,
        "Concat": lambda *xs, **a: torch.cat(xs, dim=int(a["axis"])),
        "Resize": resize,
        "Split": split,
        "Reshape": reshape,
        "Flatten": flatten,
        "Transpose": transpose,
        "Cast": cast,
        "Expand": expand,
        "ScatterND": scatter_nd,
        "Identity": lambda x: x,
        "Shape": lambda x, **a: torch.tensor(list(x.shape), dtype=torch.int64),
        "Gather": gather,
        "Unsqueeze": unsqueeze,
        "Squeeze": squeeze,
        "Slice": slice_,
        "Softmax": softmax,
        "Clip": clip,
        "MatMul": torch.matmul,
        "Gemm": gemm,
        "Constant": constant,
    }


#: Inputs (by position) that operators read as host values (shapes, pads, sizes, axes):
#: constants there stay on the CPU, so no per-frame device->host read-back is needed.
_HOST_INPUTS: dict[str, frozenset[int]] = {
    "Pad": frozenset({1, 2, 3}),
    "Reshape": frozenset({1}),
    "Resize": frozenset({1, 2, 3}),
    "Split": frozenset({1}),
    "Slice": frozenset({1, 2, 3, 4}),
    "Expand": frozenset({1}),
    "Unsqueeze": frozenset({1}),
    "Squeeze": frozenset({1}),
    "Clip": frozenset({1, 2}),
}

#: Operators the torch engine implements.
SUPPORTED_OPS: frozenset[str] = frozenset(
    [
        "Add", "Sub", "Mul", "Div", "Pow", "Sqrt", "Exp", "Relu", "Sigmoid", "Tanh", "LeakyRelu",
        "HardSigmoid", "HardSwish", "Conv", "Pad", "MaxPool", "GlobalAveragePool",
        "BatchNormalization", "Concat", "Resize", "Split", "Reshape", "Flatten", "Transpose",
        "Cast", "Expand", "ScatterND", "Identity", "Shape", "Gather", "Unsqueeze", "Squeeze",
        "Slice", "Softmax", "Clip", "MatMul", "Gemm", "Constant",
    ]
)  # fmt: skip


class TorchOnnxGraph:
    """An ONNX graph as torch operators on one device.

    Args:
        path: The ``.onnx`` file.
        device: A torch device (``"cuda:0"``, ``"cpu"``).

    Raises:
        DetectorError: ``model_invalid`` when the file doesn't parse, ``unsupported_op`` naming
            the first operator (and node) the engine can't run, ``extra_missing`` without torch
            or onnx.
    """

    def __init__(self, path: str | Path, device: str = "cuda:0"):
        why = torch_onnx_available()
        if why is not None:
            raise DetectorError(
                f"the torch engine needs torch and onnx ({why}); install openral[hf]",
                code="extra_missing",
            )
        import onnx
        import torch
        from onnx import numpy_helper

        self.path = Path(path)
        self.device = torch.device(device)
        try:
            model = onnx.load(str(self.path))
        except Exception as e:
            raise DetectorError(
                f"{self.path}: not a loadable ONNX model ({e})", code="model_invalid"
            ) from e
        g = model.graph
        ops = _ops()
        unsupported = sorted({n.op_type for n in g.node if n.op_type not in ops})
        if unsupported:
            first = next(n for n in g.node if n.op_type in unsupported)
            raise DetectorError(
                f"{self.path.name}: the torch engine cannot run {', '.join(unsupported)} "
                f"(first at node '{first.name}'); run it with ONNX Runtime's CUDA provider",
                code="unsupported_op",
            )
        consts: dict[str, Any] = {
            i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in g.initializer
        }
        init_names = set(consts)
        self.input_names = [i.name for i in g.input if i.name not in init_names]
        if len(self.input_names) != 1:
            raise DetectorError(
                f"{self.path.name}: the torch engine runs single-input graphs "
                f"(inputs: {self.input_names})",
                code="model_mismatch",
            )
        self.output_names = [o.name for o in g.output]
        plan: list[tuple[Callable[..., Any], list[str], list[str], dict[str, Any], str]] = []
        with torch.no_grad():
            for n in g.node:
                fn, a = ops[n.op_type], _attrs(n)
                ins, outs = list(n.input), list(n.output)
                if all(x == "" or x in consts for x in ins):
                    try:
                        res = fn(*[consts[x] if x else None for x in ins], **a)
                    except DetectorError:
                        raise
                    except Exception as e:
                        raise DetectorError(
                            f"{self.path.name}: folding {n.op_type} node '{n.name}' failed: {e}",
                            code="model_invalid",
                        ) from e
                    for name, v in zip(outs, res if isinstance(res, list) else [res], strict=False):
                        consts[name] = v
                else:
                    plan.append((fn, ins, outs, a, f"{n.op_type} '{n.name}'"))
        # Constants read as host values stay on the CPU; data constants go to the device once.
        host: set[str] = set()
        on_device: set[str] = set()
        for n in g.node:
            hidx = _HOST_INPUTS.get(n.op_type, frozenset())
            for k, x in enumerate(n.input):
                if x in consts and any(x == p[1][k] for p in plan if k < len(p[1])):
                    (host if k in hidx else on_device).add(x)
        on_device |= {o for o in self.output_names if o in consts}
        self._consts = {k: consts[k].to(self.device) for k in on_device}
        self._host = {k: consts[k] for k in host}
        self._plan = [
            (fn, ins, outs, a, what, _HOST_INPUTS.get(what.split(" ", 1)[0], frozenset()))
            for fn, ins, outs, a, what in plan
        ]
        self.nodes = len(g.node)
        self.folded = len(g.node) - len(plan)

    def __call__(self, x: Any) -> list[Any]:
        """Runs the graph on ``x`` (a tensor on this graph's device); returns its outputs."""
        import torch

        env: dict[str, Any] = dict(self._consts)
        env[self.input_names[0]] = x
        host = self._host
        with torch.no_grad():
            for fn, ins, outs, a, what, hidx in self._plan:
                args = [
                    None if not i else host[i] if k in hidx and i in host else env[i]
                    for k, i in enumerate(ins)
                ]
                try:
                    res = fn(*args, **a)
                except DetectorError:
                    raise
                except Exception as e:
                    raise DetectorError(
                        f"{self.path.name}: {what} failed: {e}", code="inference_failed"
                    ) from e
                for name, v in zip(outs, res if isinstance(res, list) else [res], strict=False):
                    env[name] = v
        return [env[o] for o in self.output_names]

    def __repr__(self) -> str:
        return (
            f"TorchOnnxGraph({self.path.name}, {self.device}, {len(self._plan)} ops "
            f"({self.folded} folded at load))"
        )

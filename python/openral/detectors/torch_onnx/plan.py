"""The torch engine's per-frame plan: its steps, and what is decided about them at load — the
rewrites that keep the numbers (a zero ``Pad`` into the ``Conv`` that reads it; a per-channel
``Mul`` / ``Add`` / ``Sub`` / ``Div`` by a constant, or an inference ``BatchNormalization``, on a
``Conv``'s output into that convolution's weights and bias), the model's
heads (kept in fp32 in an fp16 graph), the weights an fp16 graph casts once, and where each
value is read last."""

from __future__ import annotations

import functools
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from openral.detectors.torch_onnx.spec import _Ctx, _Op, fl

#: The name of the step :func:`_fold_linear` makes (not an ONNX operator: a product by a
#: constant matrix and the constant bias added to it, ``torch.nn.functional.linear``).
LINEAR = "Linear"


@dataclass
class _Step:
    op: _Op
    ctx: _Ctx
    ins: list[str]
    outs: list[str]
    attrs: dict[str, Any]
    what: str
    #: Input position -> the host value, resolved at load.
    host: dict[int, Any] = field(default_factory=dict)
    #: The values no later step reads (and no output is): dropped once this step ran, so that
    #: a run holds its live values only (the CUDA graph's memory is its peak, not its sum).
    last: list[str] = field(default_factory=list)
    #: In fp16, run this step in fp32 all the same (one of the model's heads: :func:`heads`).
    fp32: bool = False


#: The operators autocast runs in fp16, by ONNX name, and the inputs it casts there (Gemm's
#: bias is added after the product, in the product's precision, so it is not one of them).
_AUTOCAST_FP16: dict[str, tuple[int, ...]] = {
    "Conv": (1, 2),
    "MatMul": (0, 1),
    "Gemm": (0, 1),
    LINEAR: (1, 2),  # F.linear: its bias is cast with its weight
}


#: The operators that carry a head's result to the graph's outputs without computing features:
#: they move, select, split, join or squash values element by element (a head's sigmoid or
#: softmax, the boxes' offset added to their anchors, a deploy export's top-k selection).
_HEAD_PATH = frozenset(
    [
        "Reshape",
        "Transpose",
        "Gather",
        "GatherElements",
        "TopK",
        "Split",
        "Concat",
        "Flatten",
        "Squeeze",
        "Unsqueeze",
        "Identity",
        "Cast",
        "Slice",
        "Sigmoid",
        "Softmax",
        "Add",
        "Sub",
        "Mul",
    ]
)


def heads(plan: list[_Step], outputs: Sequence[str]) -> set[int]:
    """The positions in ``plan`` of the model's heads: the products (:data:`_AUTOCAST_FP16`)
    whose results reach the graph's outputs through :data:`_HEAD_PATH` operators only. In fp16
    they run in fp32: their rounding would move the scores and box edges the decoder reads
    straight, where a feature's rounding is averaged out by the layers after it (mixed
    precision's usual exception for the last layer; a few small products, the time unchanged)."""
    made = {o: i for i, s in enumerate(plan) for o in s.outs if o}
    found: set[int] = set()
    seen: set[str] = set()
    todo = list(outputs)
    while todo:
        i = made.get(v := todo.pop(), -1)
        if v in seen or i < 0:
            continue
        seen.add(v)
        op = plan[i].ctx.op
        if op in _AUTOCAST_FP16:
            found.add(i)
        elif op in _HEAD_PATH:
            todo += [x for k, x in enumerate(plan[i].ins) if x and k not in plan[i].host]
    return found


def autocast_weights(plan: list[_Step], consts: dict[str, Any], outputs: Sequence[str]) -> set[str]:
    """The static fp32 values autocast casts to fp16 on every run (inside a CUDA graph, a
    recorded cast kernel each): those read only where :data:`_AUTOCAST_FP16` says autocast
    casts, by a step that runs in fp16 (not a head kept in fp32). A value that any other
    operator, or the graph's output, reads keeps its precision."""
    cast: set[str] = set()
    keep = set(outputs)
    for s in plan:
        where = () if s.fp32 else _AUTOCAST_FP16.get(s.ctx.op, ())
        for k, x in enumerate(s.ins):
            if x and x in consts and k not in s.host:
                (cast if k in where else keep).add(x)
    return {x for x in cast - keep if str(consts[x].dtype) == "torch.float32"}


def _zero_spatial_pads(s: _Step) -> list[int] | None:
    """A constant-zero ``Pad`` step's padding of the spatial dimensions (ONNX ``pads`` order:
    every begin, then every end), or ``None`` where it pads anything else, crops, pads with a
    value other than 0 or names its axes."""
    if s.attrs.get("mode", "constant") != "constant" or s.host.get(3) or len(s.ins) > 3:
        return None
    p = s.host.get(1, s.attrs.get("pads"))
    if len(s.ins) > 2 and s.ins[2] and 2 not in s.host:
        return None  # a fill value computed per run
    value = s.host.get(2, s.attrs.get("value"))
    if p is None or len(p) % 2 or (value and fl(value) != 0.0):
        return None
    r = len(p) // 2
    if r < 3 or any(v < 0 for v in p) or p[0] or p[1] or p[r] or p[r + 1]:
        return None
    return [int(v) for v in (*p[2:r], *p[r + 2 :])]


def _fold_pads(plan: list[_Step], outputs: set[str]) -> list[_Step]:
    """A zero ``Pad`` of the spatial dimensions whose only reader is a ``Conv`` (as its data)
    goes into that convolution's own padding: one kernel and one padded copy of the activation
    fewer per run, the same numbers. (TensorFlow's exports pad before their convolutions: the
    bundled NanoDet has 28 such pairs.)"""
    readers = Counter(x for s in plan for x in s.ins if x)
    convs = {s.ins[0]: s for s in plan if s.ctx.op == "Conv" and s.ins}
    dropped: set[int] = set()
    for s in plan:
        conv = convs.get(s.outs[0]) if s.ctx.op == "Pad" and s.outs else None
        if conv is None or readers[s.outs[0]] != 1 or s.outs[0] in outputs:
            continue
        pads = _zero_spatial_pads(s)
        if pads is None or conv.attrs.get("auto_pad", "NOTSET") != "NOTSET":
            continue
        own = list(conv.attrs.get("pads") or [0] * len(pads))
        if len(own) != len(pads):
            continue
        conv.attrs["pads"] = [a + b for a, b in zip(own, pads, strict=True)]
        conv.ins = [s.ins[0], *conv.ins[1:]]
        dropped.add(id(s))
    return [s for s in plan if id(s) not in dropped]


def _per_channel(value: Any, channels: int, rank: int) -> Any | None:
    """``value`` as one number per output channel (a float64 tensor of ``channels``) where it
    broadcasts against a convolution's ``[N, channels, ...]`` output of ``rank`` dimensions
    channel by channel (a scalar, ``[1, C, 1, 1]``, ``[C, 1, 1]``; not ``[C]``, which numpy's
    broadcasting puts on the last axis), else ``None``."""
    import torch

    if not isinstance(value, torch.Tensor) or not value.is_floating_point():
        return None
    if value.dim() > rank or value.numel() not in (1, channels):
        return None
    shape = [1] * (rank - value.dim()) + list(value.shape)
    if shape[0] != 1 or any(d != 1 for d in shape[2:]) or shape[1] not in (1, channels):
        return None
    return value.reshape(-1).expand(channels).to(torch.float64)


def _affine(s: _Step, y: str, static: dict[str, Any], channels: int, rank: int) -> Any | None:
    """What step ``s``, reading the convolution output ``y``, does to it as ``y * scale +
    shift`` per output channel (float64 tensors), or ``None`` where it is not such a step."""
    import torch

    op = s.ctx.op
    if op == "BatchNormalization":
        if s.ins[0] != y or len(s.ins) != 5 or s.attrs.get("training_mode", 0):
            return None
        if len([o for o in s.outs if o]) != 1:
            return None
        vals = [static.get(x) for x in s.ins[1:]]  # one number per channel, by definition
        params = [v.to(torch.float64) for v in vals if isinstance(v, torch.Tensor)]
        if len(params) != 4 or any(v.shape != (channels,) for v in params):
            return None
        gamma, beta, mean, var = params
        scale = gamma / torch.sqrt(var + float(s.attrs.get("epsilon", 1e-5)))
        return scale, beta - mean * scale
    if op not in ("Mul", "Add", "Sub", "Div") or len(s.ins) != 2 or y not in s.ins:
        return None
    other = s.ins[1] if s.ins[0] == y else s.ins[0]
    if other == y or (op in ("Sub", "Div") and s.ins[0] != y):
        return None  # y - y, c - y, c / y: not a per-channel affine map of y
    v = _per_channel(static.get(other), channels, rank)
    if v is None:
        return None
    one, zero = torch.ones_like(v), torch.zeros_like(v)
    return {"Mul": (v, zero), "Div": (1.0 / v, zero), "Add": (one, v), "Sub": (one, -v)}[op]


def _readers(plan: list[_Step]) -> dict[str, list[_Step]]:
    """Each value -> the steps that read it, once per operand."""
    found: dict[str, list[_Step]] = {}
    for st in plan:
        for x in st.ins:
            if x:
                found.setdefault(x, []).append(st)
    return found


def _fold_affine(
    plan: list[_Step], static: dict[str, Any], consts: dict[str, Any], outputs: set[str]
) -> list[_Step]:
    """A per-channel affine map by constants applied to a ``Conv``'s output (and read nowhere
    else) goes into the convolution: its weights scaled per output channel, its bias scaled
    and shifted. The transformers RT-DETR's frozen batch norm is such a ``Mul`` then ``Add``
    on every backbone activation (memory passes over the whole batch's activations, ≈ 70 % of
    RT-DETR-R50's device time on an H200, bench/RESULTS.md thirteenth session); an exported
    ``BatchNormalization`` likewise. The folded weights are new static values (the model's own
    stay as they are, whoever else reads them), registered in ``consts`` where everything folded
    is the model's own, so that graphs of the same model share their device copy. In an fp16
    graph the folded convolution's output stays fp16 where the product by an fp32 constant
    used to promote what follows to fp32."""
    import torch

    by_input = _readers(plan)
    dropped: set[int] = set()
    for conv in plan:
        if conv.ctx.op != "Conv" or len(conv.ins) < 2 or conv.ins[1] not in static:
            continue
        w = static[conv.ins[1]]
        b = static.get(conv.ins[2]) if len(conv.ins) > 2 and conv.ins[2] else None
        if not isinstance(w, torch.Tensor) or w.dtype != torch.float32 or w.dim() < 3:
            continue
        if len(conv.ins) > 2 and conv.ins[2] and b is None:
            continue  # a bias computed per run
        scale = torch.ones(w.shape[0], dtype=torch.float64)
        shift = torch.zeros(w.shape[0], dtype=torch.float64)
        # Shared between graphs of the model only where every value folded is the model's own
        # (one computed at load may depend on the input shapes each graph is built for).
        own = all(static[x] is consts.get(x) for x in conv.ins[1:] if x)
        folded = 0
        while True:
            y = conv.outs[0]
            nxt = by_input.get(y, [])
            if y in outputs or len(nxt) != 1:
                break
            m = _affine(nxt[0], y, static, w.shape[0], w.dim())
            if m is None:
                break
            own = own and all(static[x] is consts.get(x) for x in nxt[0].ins if x in static)
            scale, shift = scale * m[0], shift * m[0] + m[1]
            conv.outs = [nxt[0].outs[0]]
            dropped.add(id(nxt[0]))
            folded += 1
        if not folded:
            continue
        view = (-1,) + (1,) * (w.dim() - 1)
        bias = shift if b is None else b.to(torch.float64) * scale + shift
        names = [f"{conv.ins[1]}@fold:{conv.outs[0]}", f"{conv.outs[0]}@fold:bias"]
        static[names[0]] = (w.to(torch.float64) * scale.view(view)).float()
        static[names[1]] = bias.float()
        if own:  # its device copy shared by the model's graphs (`weights`), like a weight
            consts[names[0]], consts[names[1]] = static[names[0]], static[names[1]]
        conv.ins = [conv.ins[0], *names]
    return [st for st in plan if id(st) not in dropped]


def _is_vector(static: dict[str, Any], name: str, n: int) -> bool:
    """Whether ``name`` is a static fp32 vector of ``n`` (a bias)."""
    import torch

    b = static.get(name)
    return isinstance(b, torch.Tensor) and b.dtype == torch.float32 and tuple(b.shape) == (n,)


def _fold_linear(
    plan: list[_Step], static: dict[str, Any], consts: dict[str, Any], outputs: set[str]
) -> list[_Step]:
    """A ``MatMul`` by a constant matrix whose product only an ``Add`` of a constant vector
    reads (an exported ``nn.Linear``), or a plain ``Gemm`` with a constant matrix and vector,
    becomes one :data:`LINEAR` step: ``F.linear(x, W^T, b)``, the bias added in the product's
    epilogue. In an fp16 graph that is what autocast does to the model's own ``nn.Linear``: the
    result stays fp16, where the fp32 bias added to the fp16 product widened it, and every
    element-wise step after, to fp32 (≈ 8 % of RT-DETR's memory traffic, bench/RESULTS.md
    fourteenth session). The transposed weight is a new static value (the model's own stays),
    shared by the model's graphs where both values are the model's own."""
    import torch

    readers = _readers(plan)
    dropped: set[int] = set()
    for s in plan:
        op = s.ctx.op
        if op not in ("MatMul", "Gemm") or len(s.ins) < 2 or len(s.outs) != 1:
            continue
        w = static.get(s.ins[1])
        if s.ins[0] in static or not isinstance(w, torch.Tensor) or w.dim() != 2:
            continue
        if w.dtype != torch.float32:
            continue
        if op == "Gemm":
            a = s.attrs
            if a.get("transA", 0) or len(s.ins) != 3:
                continue
            if fl(a.get("alpha", 1.0)) != 1.0 or fl(a.get("beta", 1.0)) != 1.0:
                continue
            weight_t = not a.get("transB", 0)
            add, bias = None, s.ins[2]
            n = w.shape[1] if weight_t else w.shape[0]
        else:
            nxt = readers.get(s.outs[0], [])
            if s.outs[0] in outputs or len(nxt) != 1 or nxt[0].ctx.op != "Add":
                continue
            add, n, weight_t = nxt[0], w.shape[1], True
            bias = add.ins[1] if add.ins[0] == s.outs[0] else add.ins[0]
            if len(add.ins) != 2 or bias == s.outs[0]:
                continue
        if not _is_vector(static, bias, n):
            continue
        name = f"{s.ins[1]}@linear" if weight_t else s.ins[1]
        if weight_t:
            static[name] = w.t().contiguous()
            if static[s.ins[1]] is consts.get(s.ins[1]):
                consts[name] = static[name]
        if add is not None:
            dropped.add(id(add))
            s.outs = [add.outs[0]]
            s.what = f"{s.what} + {add.what}"
        s.ins = [s.ins[0], name, bias]
        s.attrs, s.host = {}, {}
        s.op, s.ctx = linear_op(), _Ctx(s.ctx.opset, 1, LINEAR)
    return [st for st in plan if id(st) not in dropped]


@functools.cache
def linear_op() -> _Op:
    """The :data:`LINEAR` step's operator (imports torch)."""
    import torch.nn.functional as F

    return _Op(lambda c, x, w, b: F.linear(x, w, b))


def _mark_last_uses(plan: list[_Step], keep: set[str]) -> None:
    """Sets each step's :attr:`_Step.last`: the values (not in ``keep``) read last by it, or
    made by it and never read."""
    last: dict[str, int] = {}
    for i, s in enumerate(plan):
        for name in s.outs:
            if name:
                last[name] = i
        for k, name in enumerate(s.ins):
            if name and k not in s.host:
                last[name] = i
    for s in plan:
        s.last = []
    for name, i in last.items():
        if name not in keep:
            plan[i].last.append(name)

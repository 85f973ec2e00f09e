"""The torch engine's per-frame plan: its steps, and what is decided about them at load — the
rewrites that keep the numbers (a zero ``Pad`` into the ``Conv`` that reads it), the model's
heads (kept in fp32 in an fp16 graph), the weights an fp16 graph casts once, and where each
value is read last."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from openral.detectors.torch_onnx.spec import _Ctx, _Op, fl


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
_AUTOCAST_FP16: dict[str, tuple[int, ...]] = {"Conv": (1, 2), "MatMul": (0, 1), "Gemm": (0, 1)}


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

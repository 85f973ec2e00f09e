"""Where RT-DETR-R50's device time goes on the torch engine (the streams benchmark's model:
``bench.gpu.rtdetr_r50``, seeded random weights), on a GPU machine:

    python tools/gpu/rtdetr_profile.py [BATCH]

Prints the time of a batch (fp16, the CUDA graph's replay) with channels-last convolutions
(the linear fold off, then on) and NCHW ones, the fold-off run's traffic summary, then the
kernels of one eager run under torch's profiler, most device time first, then that run's
memory traffic by operator and dtype (:func:`traffic`: what casts and fp32 elementwise passes
on fp16 activations cost). Leaves with ``os._exit`` once printed
(torch 2.11's profiler can abort at interpreter exit: pytorch/pytorch#195207)."""

from __future__ import annotations

import os
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import openral.detectors.torch_onnx.graph as graph_mod
from bench.gpu.rtdetr_r50 import build
from openral.detectors.torch_onnx import TorchOnnxGraph


class _Traffic(TorchDispatchMode):
    """Every ATen operator one run dispatches (below autocast, so its casts are seen): calls
    and bytes read + written, keyed by operator and the dtypes in and out. An operator whose
    output shares an input's storage counts its output read and written where it works in
    place (its name ends in ``_``) and nothing where it is a view."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: Counter[tuple[str, str, str]] = Counter()
        self.bytes: Counter[tuple[str, str, str]] = Counter()

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        out = func(*args, **(kwargs or {}))
        ins = [t for t in tree_flatten((args, kwargs))[0] if isinstance(t, torch.Tensor)]
        outs = [t for t in tree_flatten(out)[0] if isinstance(t, torch.Tensor)]
        storages = {t.untyped_storage().data_ptr() for t in ins if t.numel()}
        views = any(t.untyped_storage().data_ptr() in storages for t in outs if t.numel())

        def dtypes(ts: list[torch.Tensor]) -> str:
            return ",".join(sorted({str(t.dtype).removeprefix("torch.") for t in ts})) or "-"

        name = func.overloadpacket.__name__
        key = (name, dtypes(ins), dtypes(outs))
        written = sum(t.numel() * t.element_size() for t in outs)
        if not views:
            moved = written + sum(t.numel() * t.element_size() for t in ins)
        else:  # in place (``relu_``, ``copy_``): reads and writes its output; a view: nothing
            moved = 2 * written if name.endswith("_") else 0
        self.calls[key] += 1
        self.bytes[key] += moved
        return out


def traffic(run: Any, *inputs: Any, rows: int = 24) -> str:
    """One run of ``run(*inputs)`` under :class:`_Traffic`: a table of the operators that
    move the most bytes, then the casts' share of all."""
    with _Traffic() as t:
        run(*inputs)
    total = sum(t.bytes.values()) or 1
    lines = [f"{'operator':32} {'in':18} {'out':10} {'calls':>6} {'GB':>8} {'share':>6}"]
    for key, b in t.bytes.most_common(rows):
        op, din, dout = key
        n = t.calls[key]
        lines.append(f"{op:32} {din:18} {dout:10} {n:6d} {b / 1e9:8.3f} {b / total:6.1%}")
    copies = ("_to_copy", "copy_")
    casts = sum(b for (op, din, dout), b in t.bytes.items() if op in copies and din != dout)
    widened = sum(
        b
        for (op, din, dout), b in t.bytes.items()
        if "float16" in din and dout == "float32" and op not in copies
    )
    lines.append(
        f"all: {total / 1e9:.3f} GB in {sum(t.calls.values())} calls; dtype casts "
        f"{casts / 1e9:.3f} GB ({casts / total:.1%}); operators reading fp16 and writing fp32 "
        f"{widened / 1e9:.3f} GB ({widened / total:.1%})"
    )
    return "\n".join(lines)


def main() -> None:
    b = int(sys.argv[1]) if len(sys.argv) > 1 else 32
    path = build(Path(os.environ.get("OPENRAL_RTDETR_R50", "/tmp/rtdetr_r50.onnx")))
    shapes = {"images": (b, 3, 640, 640), "orig_target_sizes": (b, 2)}
    x = torch.rand(b, 3, 640, 640, device="cuda")
    sizes = torch.tensor([[1920, 1080]] * b, device="cuda")
    # The linear fold (MatMul + bias Add -> F.linear) off, then on (the default), in one run:
    # the before/after of that rewrite on the same card.
    fold = graph_mod._fold_linear
    for cl, linear in ((True, False), (True, True), (False, True)):
        graph_mod._fold_linear = fold if linear else (lambda plan, *_: plan)
        g = TorchOnnxGraph(path, "cuda:0", input_shapes=shapes, fp16=True, channels_last=cl)
        for _ in range(3):
            g(x, sizes)
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        for _ in range(10):
            g(x, sizes)
        end.record()
        torch.cuda.synchronize()
        ms = start.elapsed_time(end) / 10
        print(
            f"batch {b}, channels_last={cl}, linear fold {'on' if linear else 'off'}, "
            f"{g.capture}: {ms:.2f} ms = {b * 1e3 / ms:.0f} img/s"
        )
        del g
        torch.cuda.empty_cache()
    graph_mod._fold_linear = lambda plan, *_: plan
    g = TorchOnnxGraph(path, "cuda:0", input_shapes=shapes, fp16=True, channels_last=True,
                       capture="none")  # fmt: skip
    print("linear fold off: " + traffic(g, x, sizes, rows=0).splitlines()[-1], flush=True)
    del g
    graph_mod._fold_linear = fold
    g = TorchOnnxGraph(path, "cuda:0", input_shapes=shapes, fp16=True, channels_last=True,
                       capture="none")  # fmt: skip
    print(f"{len(g._plan)} steps a run")
    for _ in range(2):
        g(x, sizes)
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as p:
        g(x, sizes)
        torch.cuda.synchronize()
    table = p.key_averages().table(sort_by="self_cuda_time_total", row_limit=24)
    print(table, flush=True)
    print(traffic(g, x, sizes), flush=True)
    os._exit(0)


if __name__ == "__main__":
    main()

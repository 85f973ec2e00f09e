"""Per-frame latency of each GPU-tier engine, NanoDet and RT-DETR (640x640 where the model allows).

Engines: torch eager (``TorchOnnxGraph.eager``), torch captured (a CUDA graph on CUDA, in fp32 and
in fp16 through autocast, each also as exported — ``optimize=False``, the load-time rewrites left
out — and fp16 in channels-last memory; ``torch.compile`` with ``--compile`` on the CPU), ONNX
Runtime CUDA with and without its CUDA graph, and ONNX Runtime TensorRT (IoBinding on inputs and
outputs bound once, as the GPU tier runs them). The baseline, measured in the same run, is ONNX
Runtime's plain ``session.run`` on the CPU provider; each row's ratio is baseline / row. Rows an
engine can't run here are printed with the reason, never faked.
Target (issue 22), per model: ONNX Runtime's CUDA graph p50 within 10 % of the torch engine's
CUDA graph (not measured where either cannot run).

Run: ``python -m bench.gpu.engines [--iters N] [--device cuda|cpu] [--rtdetr path.onnx]``
(the RT-DETR default is the tiny seeded fixture, exported at 640x640).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import Report, arg_parser, ratio, summary

REPO = Path(__file__).resolve().parents[2]
NANODET = REPO / "python" / "openral" / "rskills" / "nanodet-coco" / "nanodet-g-416-coco.onnx"
RTDETR = REPO / "tests" / "fixtures" / "detect" / "rtdetr_tiny.onnx"


def _feeds(sess: Any) -> dict[str, np.ndarray]:
    """640x640 where the model's input size is free; a fixed-size model (the bundled NanoDet-g
    is exported at 416x416) runs at its own size."""
    first = sess.get_inputs()[0]
    shape = [d if isinstance(d, int) else (1 if i == 0 else 640) for i, d in enumerate(first.shape)]
    x = np.random.default_rng(0).random(shape, dtype=np.float32)
    feeds = {first.name: x}
    if len(sess.get_inputs()) > 1:
        feeds["orig_target_sizes"] = np.array([[shape[3], shape[2]]], np.int64)
    return feeds


def _time(fn: Any, iters: int, sync: Any = None) -> list[float]:
    for _ in range(3):
        fn()
    out = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        if sync is not None:
            sync()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _ort_iobinding(
    path: Path, feeds: dict[str, np.ndarray], provider: str, device: str, cuda_graph: bool = False
) -> Any:
    """The GPU tier's own session (:func:`ort_device_session`: its provider options, TensorRT
    engine cache and refusal of a fallback) on inputs bound once (:class:`OrtIoBinding` with
    ``fixed_inputs``, as the GPU tier runs it), each run fed a device copy of ``feeds``."""
    import torch

    from openral.detectors.gpu import OrtIoBinding, ort_device_session, ort_gpu_providers

    if provider not in ort_gpu_providers():
        raise RuntimeError(f"{provider} not in this onnxruntime (GPU: {ort_gpu_providers()})")
    stream = torch.cuda.Stream()
    made = ort_device_session(
        path, [provider], device=0, stream=stream.cuda_stream, cuda_graph=cuda_graph
    )
    eng = OrtIoBinding(made.session, "cuda", 0, fixed_inputs=True)
    bufs = {k: torch.from_numpy(v).to(device) for k, v in feeds.items()}

    def run() -> Any:
        with torch.cuda.stream(stream):
            for k, t in bufs.items():
                eng.feed(k, t)
            return eng.run()

    return run, stream.synchronize


def main() -> int:
    ap = arg_parser(__doc__)
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--device", default=None, help="cuda or cpu (default: cuda where present)")
    ap.add_argument("--rtdetr", type=Path, default=RTDETR)
    ap.add_argument("--compile", action="store_true", help="torch.compile the CPU captured row")
    args = ap.parse_args()
    rep = Report.of("gpu_engines", args)
    rep.baseline("ONNX Runtime CPU session.run")
    import onnxruntime as ort

    try:
        import torch
    except ImportError:
        torch = None  # type: ignore[assignment]
    cuda = torch is not None and torch.cuda.is_available()
    device = args.device or ("cuda" if cuda else "cpu")
    res: dict[str, Any] = {"device": device, "iters": args.iters, "rows": []}
    rows = []
    for model, path in (("nanodet", NANODET), ("rtdetr", args.rtdetr)):
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        feeds = _feeds(sess)
        model = f"{model} {feeds[sess.get_inputs()[0].name].shape[3]}px"
        base = summary(_time(lambda s=sess, f=feeds: s.run(None, f), args.iters))
        rows.append([model, "ORT CPU session.run (baseline)", f"{base['p50']:.2f}", "1.00", ""])
        res["rows"].append({"model": model, "engine": "ort_cpu", **base})
        cases: list[tuple[str, Any]] = []
        if torch is None:
            cases.append(("torch eager", "torch is not installed"))
        else:
            from openral.detectors.torch_onnx import TorchOnnxGraph

            dev = "cuda:0" if device == "cuda" else "cpu"
            shapes = {k: v.shape for k, v in feeds.items()}
            ins = [torch.from_numpy(v).to(dev) for v in feeds.values()]
            sync = torch.cuda.synchronize if device == "cuda" else None
            g = TorchOnnxGraph(path, dev, input_shapes=shapes, capture="none")
            cases.append(("torch eager", (lambda g=g, i=ins: g.eager(*i), sync)))
            if device == "cuda":
                # Each captured row, and beside it the graph as exported (no load-time
                # rewrites: pads before convolutions, fp16 weights cast per run) and in
                # channels-last memory: what each change buys, measured in the same run.
                variants: list[tuple[str, dict[str, Any]]] = [
                    ("torch captured (CUDA graph)", {}),
                    ("torch captured (CUDA graph), as exported", {"optimize": False}),
                    ("torch captured fp16 (CUDA graph)", {"fp16": True}),
                    ("torch captured fp16 (CUDA graph), as exported",
                     {"fp16": True, "optimize": False}),
                    ("torch captured fp16 (CUDA graph), channels-last",
                     {"fp16": True, "channels_last": True}),
                ]  # fmt: skip
                for label, kw in variants:
                    gc = TorchOnnxGraph(path, dev, input_shapes=shapes, capture="cuda_graph", **kw)
                    cases.append((label, (lambda g=gc, i=ins: g(*i), sync)))
            elif args.compile:
                gc = TorchOnnxGraph(path, dev, input_shapes=shapes, capture="compile")
                cases.append(("torch captured (torch.compile)", (lambda g=gc, i=ins: g(*i), sync)))
            else:
                cases.append(
                    ("torch captured", "CUDA graphs need a GPU (--compile: torch.compile)")
                )
        for provider, graph, label in (
            ("CUDAExecutionProvider", False, "ORT CUDA (IoBinding)"),
            ("CUDAExecutionProvider", True, "ORT CUDA (IoBinding, CUDA graph)"),
            ("TensorrtExecutionProvider", False, "ORT TensorRT fp32 (IoBinding)"),
        ):
            if device != "cuda":
                cases.append((label, "needs a CUDA device"))
                continue
            try:
                cases.append((label, _ort_iobinding(path, feeds, provider, "cuda:0", graph)))
            except Exception as e:
                cases.append((label, f"{type(e).__name__}: {e}"))
        for label, case in cases:
            if isinstance(case, str):
                rows.append([model, label, "-", "-", f"skipped: {case}"])
                res["rows"].append({"model": model, "engine": label, "skipped": case})
                continue
            fn, sync = case
            s = summary(_time(fn, args.iters, sync))
            rows.append([model, label, f"{s['p50']:.2f}", f"{base['p50'] / s['p50']:.2f}", ""])
            res["rows"].append({"model": model, "engine": label, **s})
    rep.table(
        f"GPU-tier engines, {args.iters} frames, device {device}",
        ["model", "engine", "p50 ms", "x baseline", "note"],
        rows,
    )
    p50 = {(r["model"], r["engine"]): r.get("p50") for r in res["rows"]}
    for model in dict.fromkeys(r["model"] for r in res["rows"]):
        ort_graph = p50.get((model, "ORT CUDA (IoBinding, CUDA graph)"))
        torch_graph = p50.get((model, "torch captured (CUDA graph)"))
        over = ratio(ort_graph, torch_graph)
        rep.target(f"{model}: ORT CUDA graph ÷ torch CUDA graph (p50)", over, 1.10, "<=")
    return rep.finish(res)


if __name__ == "__main__":
    raise SystemExit(main())

"""The torch engine's graph: an ONNX model read, checked against what the engine implements,
specialised to fixed input shapes (everything that does not depend on the pixels evaluated at
load) and run per frame, eagerly, as a recorded CUDA graph or through ``torch.compile``."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from openral.detectors.torch_onnx.plan import (
    _fold_affine,
    _fold_linear,
    _fold_pads,
    _mark_last_uses,
    _Step,
    autocast_weights,
    heads,
)
from openral.detectors.torch_onnx.spec import (
    _HOST_FROM,
    _INPUT_KW,
    _ONNX_DTYPES,
    _STATIC_ONLY,
    OPSETS,
    Capture,
    _Ctx,
    _Op,
    torch_onnx_available,
)
from openral.errors import DetectorError


def _ops() -> dict[str, _Op]:
    """Every operator the engine implements, by ONNX name (imports torch)."""
    from openral.detectors.torch_onnx import ops_math, ops_nn, ops_reduce, ops_tensor

    return {**ops_math.OPS, **ops_nn.OPS, **ops_tensor.OPS, **ops_reduce.OPS}


def _attrs(node: Any) -> dict[str, Any]:
    from onnx import AttributeProto, helper

    out = {}
    for a in node.attribute:
        if a.type == AttributeProto.TENSOR:
            out[a.name] = a.t  # kept as a TensorProto (Constant, ConstantOfShape)
            continue
        v = helper.get_attribute_value(a)
        if isinstance(v, bytes):
            v = v.decode()
        elif isinstance(v, list | tuple):
            v = [x.decode() if isinstance(x, bytes) else x for x in v]
        out[a.name] = v
    return out


def _host_value(t: Any) -> list[Any]:
    """A static tensor read as a flat Python list (ints stay ints)."""
    return [v for v in t.flatten().tolist()]


@contextlib.contextmanager
def _typed_errors(what: str, code: str) -> Iterator[None]:
    """An error inside as a :class:`DetectorError` naming ``what`` (``code``, or the inner
    error's own where it is already typed), the original kept as its cause."""
    try:
        yield
    except DetectorError as e:
        raise DetectorError(f"{what}: {e}", code=e.code) from e
    except Exception as e:
        raise DetectorError(f"{what} failed: {type(e).__name__}: {e}", code=code) from e


@contextlib.contextmanager
def full_fp32() -> Iterator[None]:
    """Convolutions and matrix products in full fp32 for the block (no TF32, which cuDNN allows
    by default on Ampere and later): the engine's numbers then stay the CPU tier's, as ONNX
    Runtime's CUDA provider runs with ``use_tf32=0``. A CUDA graph recorded inside keeps the
    kernels chosen here."""
    import torch

    cudnn = torch.backends.cudnn
    matmul = torch.backends.cuda.matmul.allow_tf32
    try:
        torch.backends.cuda.matmul.allow_tf32 = False
        with cudnn.flags(
            enabled=cudnn.enabled,
            benchmark=cudnn.benchmark,
            deterministic=cudnn.deterministic,
            allow_tf32=False,
        ):
            yield
    finally:
        torch.backends.cuda.matmul.allow_tf32 = matmul


class TorchOnnxGraph:
    """An ONNX graph as torch operators on one device, specialised to fixed input shapes.

    Args:
        path: The ``.onnx`` file (or an ``onnx.ModelProto``).
        device: A torch device (``"cuda:0"``, ``"cpu"``).
        input_shapes: The shape each graph input gets (default: the model's, with symbolic
            dimensions as 1). The graph is specialised to them: calling with other shapes is
            refused.
        constants: Graph inputs bound to fixed values (arrays), computed with at load like
            weights (e.g. a ``Reshape`` target a test model takes as an input).
        capture: How the per-frame work runs: ``cuda_graph`` (recorded once, replayed; CUDA
            devices), ``compile`` (``torch.compile``), ``none`` (the operators one by one), or
            ``auto`` (``cuda_graph`` on CUDA, ``none`` on the CPU).
        fp16: Run the operators torch's autocast runs in half precision (convolutions, matrix
            products) in fp16, the rest in fp32, except the model's heads (:func:`heads`: the
            last products before the outputs), which stay in fp32; outputs may then be fp16
            where no head makes them. CUDA devices only. Otherwise every operator runs in full
            fp32 (no TF32).
        weights: The device copies of the model's weights (initializers) to reuse, filled by
            the first graph given it: graphs of one model at several input shapes (batch sizes)
            given the same dict hold one copy of each weight on the device. The graphs only
            read them.
        graph_pool: A CUDA graph memory pool (``torch.cuda.graph_pool_handle()``) to record
            into, shared by graphs that never run at the same time (one model's batch sizes on
            one stream): their working memory is then the largest one's, not their sum.
        optimize: The load-time rewrites that keep the numbers: a zero ``Pad`` into the
            ``Conv`` that reads it, and in fp16 the weights autocast would cast on every run
            cast once. ``False``: the graph node by node as exported (a benchmark's baseline).
        channels_last: Convolution weights and 4-D inputs in channels-last memory (NHWC), the
            layout tensor cores read without transposing; the same numbers up to the
            kernels' rounding. Off by default (``bench.gpu.engines`` times it).
        epilogue: Device work on the outputs (a function of ``{output name: tensor}`` returning
            one tensor of fixed shape, with no host wait: a decoder's rows) run after the model
            in every call, autocast off, and recorded into the same CUDA graph: its tensor
            follows the outputs in what a call returns, with no launch of its own per frame.

    Raises:
        DetectorError: ``model_invalid`` when the file doesn't parse; ``unsupported_op``,
            ``unsupported_attribute`` or ``unsupported_opset`` naming what the engine does not
            implement (and the first node using it); ``dynamic_shape`` when a shape-like operand
            depends on the pixels; ``extra_missing`` without torch or onnx.
    """

    def __init__(
        self,
        path: str | Path | Any,
        device: str = "cuda:0",
        *,
        input_shapes: Mapping[str, Sequence[int]] | None = None,
        constants: Mapping[str, Any] | None = None,
        capture: Capture = "auto",
        fp16: bool = False,
        weights: dict[str, Any] | None = None,
        graph_pool: Any = None,
        optimize: bool = True,
        channels_last: bool = False,
        epilogue: Callable[[dict[str, Any]], Any] | None = None,
    ):
        why = torch_onnx_available()
        if why is not None:
            raise DetectorError(
                f"the torch engine needs torch and onnx ({why}); install openral[hf]",
                code="extra_missing",
            )
        import torch
        from onnx import numpy_helper

        self.device = torch.device(device)
        if fp16 and self.device.type != "cuda":
            raise DetectorError("fp16 needs a CUDA device", code="bad_argument")
        self.fp16 = fp16
        self.optimize = optimize
        self.channels_last = channels_last
        self.epilogue = epilogue
        model = self._load(path)
        g = model.graph
        ops = _ops()
        self.opset = self._check_supported(model, ops)
        consts: dict[str, Any] = {
            i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in g.initializer
        }
        consts.update({k: torch.as_tensor(v) for k, v in (constants or {}).items()})
        self._read_io(g, consts, dict(input_shapes or {}))
        self._specialise(g, ops, consts, {} if weights is None else weights)
        self.nodes = len(g.node)
        self.folded = len(g.node) - len(self._plan)
        self.capture: str = "none"
        self._captured: Any = None
        self._pool = graph_pool
        self._set_capture(capture)

    # --- load ----------------------------------------------------------------------------
    def _load(self, path: str | Path | Any) -> Any:
        """The model from a file (or an ``onnx.ModelProto`` given as it is)."""
        import onnx

        try:
            if isinstance(path, str | Path):
                self.path = Path(path)
                return onnx.load(str(self.path))
            self.path = Path(f"{path.graph.name or 'model'}.onnx")
            return path
        except Exception as e:
            self.path = Path(str(path))
            raise DetectorError(
                f"{self.path}: not a loadable ONNX model ({e})", code="model_invalid"
            ) from e

    def _check_supported(self, model: Any, ops: dict[str, _Op]) -> int:
        """The model's default-domain opset, once every operator, the opset and every
        attribute are known to be implemented."""
        g = model.graph
        unsupported = sorted({n.op_type for n in g.node if n.op_type not in ops or n.domain})
        if unsupported:
            first = next(n for n in g.node if n.op_type in unsupported)
            raise DetectorError(
                f"{self.path.name}: the torch engine cannot run {', '.join(unsupported)} "
                f"(first at node '{first.name}'); run it with ONNX Runtime's CUDA provider",
                code="unsupported_op",
            )
        opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)
        if not OPSETS[0] <= opset <= OPSETS[1]:
            raise DetectorError(
                f"{self.path.name}: opset {opset} of the default domain; the torch engine "
                f"implements opsets {OPSETS[0]} to {OPSETS[1]}",
                code="unsupported_opset",
            )
        for n in g.node:
            extra = sorted(a.name for a in n.attribute if a.name not in ops[n.op_type].attrs)
            if extra:
                raise DetectorError(
                    f"{self.path.name}: {n.op_type} node '{n.name}' has attribute "
                    f"{', '.join(extra)}, which the torch engine does not implement",
                    code="unsupported_attribute",
                )
        return int(opset)

    def _read_io(self, g: Any, consts: dict[str, Any], shapes: dict[str, Sequence[int]]) -> None:
        """The graph's inputs (those not bound to constants) and outputs, their shapes (given,
        else declared with symbolic dimensions as 1) and types."""
        import torch

        graph_inputs = [i for i in g.input if i.name not in consts]
        self.input_names = [i.name for i in graph_inputs]
        self.output_names = [o.name for o in g.output]
        self.input_shapes: dict[str, tuple[int, ...]] = {}
        self.input_dtypes: dict[str, Any] = {}
        for i in [*graph_inputs, *g.output]:
            et = i.type.tensor_type.elem_type if i.type.HasField("tensor_type") else -1
            if et not in _ONNX_DTYPES:
                raise DetectorError(
                    f"{self.path.name}: '{i.name}' is not a tensor of a type the torch engine "
                    f"implements (ONNX type {et}; it runs {sorted(_ONNX_DTYPES.values())})",
                    code="unsupported_type",
                )
        for i in graph_inputs:
            tt = i.type.tensor_type
            declared = [d.dim_value if d.HasField("dim_value") else 1 for d in tt.shape.dim]
            self.input_shapes[i.name] = tuple(int(v) for v in shapes.get(i.name, declared))
            self.input_dtypes[i.name] = getattr(torch, _ONNX_DTYPES.get(tt.elem_type, "float32"))

    def _set_capture(self, capture: Capture) -> None:
        import torch

        mode = capture
        if mode == "auto":
            mode = "cuda_graph" if self.device.type == "cuda" else "none"
        if mode == "cuda_graph":
            self._capture_cuda_graph()
        elif mode == "compile":
            self._compiled = torch.compile(self._run_traced, fullgraph=True, dynamic=False)
            self.capture = "compile"
        elif mode != "none":
            raise DetectorError(
                f"capture {mode!r} is not one of auto, none, cuda_graph, compile",
                code="bad_argument",
            )

    def _specialise(
        self, g: Any, ops: dict[str, _Op], consts: dict[str, Any], weights: dict[str, Any]
    ) -> None:
        """Evaluates every node that does not depend on the pixels (on ``meta`` tensors for the
        pixels' shapes), and keeps the rest as the per-frame plan with its host operands; the
        weights it reads go to the device once for every graph given ``weights``."""
        import torch

        static: dict[str, Any] = dict(consts)
        meta: dict[str, Any] = {
            n: torch.empty(s, dtype=self.input_dtypes[n], device="meta")
            for n, s in self.input_shapes.items()
        }
        plan: list[_Step] = []
        with torch.no_grad():
            for n in g.node:
                op = ops[n.op_type]
                ins, outs = list(n.input), list(n.output)
                ctx = _Ctx(self.opset, len([o for o in outs if o]), n.op_type)
                what = f"{n.op_type} node '{n.name}'"
                attrs = _attrs(n)
                is_static = all(x == "" or x in static for x in ins) or (
                    op.static and all(x == "" or x in static or x in meta for x in ins)
                )
                host_pos = {k for k in op.host if _HOST_FROM.get((n.op_type, k), 0) <= self.opset}
                if is_static:
                    args = [None if not x else static.get(x, meta.get(x)) for x in ins]
                    hosts = {
                        k: _host_value(args[k])
                        for k in host_pos
                        if k < len(args) and args[k] is not None
                    }
                    res = self._call(op, ctx, args, hosts, attrs, what, "model_invalid")
                    for name, v in zip(outs, res if isinstance(res, list) else [res], strict=False):
                        if name:
                            static[name] = v
                    continue
                if n.op_type in _STATIC_ONLY:
                    raise DetectorError(
                        f"{self.path.name}: {what} computes a shape from the pixels: the torch "
                        "engine runs graphs whose shapes are fixed at load",
                        code="dynamic_shape",
                    )
                hosts = {}
                for k in host_pos:
                    if k < len(ins) and ins[k]:
                        if ins[k] not in static:
                            raise DetectorError(
                                f"{self.path.name}: {what} reads input {k} ('{ins[k]}') as a "
                                "shape, and it depends on the pixels: the torch engine runs "
                                "graphs whose shapes are fixed at load",
                                code="dynamic_shape",
                            )
                        hosts[k] = _host_value(static[ins[k]])
                step = _Step(op, ctx, ins, outs, attrs, what, hosts)
                args = [
                    None if not x or k in hosts else meta[x] if x in meta else static[x].to("meta")
                    for k, x in enumerate(ins)
                ]
                res = self._call(op, ctx, args, hosts, attrs, what, "model_invalid")
                for name, v in zip(outs, res if isinstance(res, list) else [res], strict=False):
                    if name:
                        meta[name] = v if v.device.type == "meta" else v.to("meta")
                plan.append(step)
        self._place(plan, static, consts, weights)
        self._out_shapes = {o: tuple(meta[o].shape) for o in self.output_names if o in meta}

    def _place(
        self,
        plan: list[_Step],
        static: dict[str, Any],
        consts: dict[str, Any],
        weights: dict[str, Any],
    ) -> None:
        """The per-frame plan, rewritten where it keeps the numbers (:attr:`optimize`), and the
        static values it reads as tensors on the device once (graph outputs that are static are
        returned as they are), in fp16 or channels-last memory where asked."""
        import torch

        if self.optimize:
            plan = _fold_pads(plan, set(self.output_names))
            plan = _fold_affine(plan, static, consts, set(self.output_names))
            plan = _fold_linear(plan, static, consts, set(self.output_names))
        need = {x for s in plan for k, x in enumerate(s.ins) if x and k not in s.host}
        need |= {o for o in self.output_names if o in static}
        self._consts = {
            k: self._on_device(static[k], consts.get(k), weights, k) for k in need if k in static
        }
        if self.fp16:
            for i in heads(plan, self.output_names):
                plan[i].fp32 = True
        if self.fp16 and self.optimize:  # cast once what autocast would cast every run
            for name in autocast_weights(plan, self._consts, self.output_names):
                self._consts[name] = self._half(self._consts[name], weights, name)
        if self.channels_last:
            for name in {st.ins[1] for st in plan if st.ctx.op == "Conv" and len(st.ins) > 1}:
                w = self._consts.get(name)
                if w is not None and w.dim() == 4:
                    self._consts[name] = w.contiguous(memory_format=torch.channels_last)
        self._plan = plan
        _mark_last_uses(plan, keep={*self.output_names, *self._consts})

    def _on_device(self, value: Any, weight: Any, weights: dict[str, Any], name: str) -> Any:
        """A static value on the device: a weight (``value`` is the model's ``weight``) once
        for every graph sharing ``weights``, a value computed at load for these shapes each
        time."""
        if value is not weight:
            return value.to(self.device)
        w = weights.get(name)
        if w is None or w.shape != value.shape or w.dtype != value.dtype:
            w = weights[name] = value.to(self.device)
        return w

    def _layout(self, x: Any) -> Any:
        """A 4-D input in the graph's memory layout (channels-last where asked; a no-op for a
        tensor already so)."""
        if not self.channels_last or x.dim() != 4:
            return x
        import torch

        return x.contiguous(memory_format=torch.channels_last)

    @staticmethod
    def _half(value: Any, weights: dict[str, Any], name: str) -> Any:
        """``value`` in fp16: once for every graph sharing ``weights`` where ``value`` is their
        shared weight, else for this graph."""
        import torch

        shared = weights.get(name) is value
        if not shared:
            return value.to(torch.float16)
        key = f"{name}@fp16"
        h = weights.get(key)
        if h is None or h.shape != value.shape:
            h = weights[key] = value.to(torch.float16)
        return h

    @staticmethod
    def _bind(
        op_type: str, args: list[Any], hosts: dict[int, Any], attrs: dict[str, Any]
    ) -> tuple[list[Any], dict[str, Any]]:
        """A node's positional and keyword arguments: its inputs (host-read ones from
        ``hosts``) and its attributes."""
        kw = dict(attrs)
        names = _INPUT_KW.get(op_type, {})
        pos: list[Any] = []
        for k, a in enumerate(args):
            v = hosts.get(k, a)
            if k in names:
                kw[names[k]] = v
            else:
                pos.append(v)
        return pos, kw

    @classmethod
    def _call(
        cls,
        op: _Op,
        ctx: _Ctx,
        args: list[Any],
        hosts: dict[int, Any],
        attrs: dict[str, Any],
        what: str,
        code: str,
    ) -> Any:
        pos, kw = cls._bind(ctx.op, args, hosts, attrs)
        with _typed_errors(what, code):
            return op.fn(ctx, *pos, **kw)

    # --- per frame -------------------------------------------------------------------------
    def _run(self, *xs: Any, wrap_errors: bool = True) -> list[Any]:
        """The plan, step by step; ``wrap_errors=False`` leaves out the per-node error wrapping
        (for ``torch.compile`` to trace: errors were surfaced at load, when the plan ran on meta
        tensors)."""
        env: dict[str, Any] = dict(self._consts)
        env.update(zip(self.input_names, map(self._layout, xs), strict=True))
        for s in self._plan:
            args = [None if not i or k in s.host else env[i] for k, i in enumerate(s.ins)]
            res = (self._step_fp32 if s.fp32 else self._step)(s, args, wrap_errors)
            for name, v in zip(s.outs, res if isinstance(res, list) else [res], strict=False):
                if name:
                    env[name] = v
            del args, res
            for name in s.last:
                env.pop(name, None)
        return [env[o] for o in self.output_names]

    def _step(self, s: _Step, args: list[Any], wrap_errors: bool) -> Any:
        """One step of the plan, with or without the per-node error wrapping."""
        if wrap_errors:
            return self._call(s.op, s.ctx, args, s.host, s.attrs, s.what, "inference")
        pos, kw = self._bind(s.ctx.op, args, s.host, s.attrs)
        return s.op.fn(s.ctx, *pos, **kw)

    def _step_fp32(self, s: _Step, args: list[Any], wrap_errors: bool) -> Any:
        """A head's step in an fp16 run (only fp16 graphs mark them): autocast off, its fp16
        inputs widened."""
        import torch

        args = [a.float() if a is not None and a.dtype == torch.float16 else a for a in args]
        with torch.autocast("cuda", enabled=False):
            return self._step(s, args, wrap_errors)

    def _run_traced(self, *xs: Any) -> list[Any]:
        """:meth:`_run` as ``torch.compile`` traces it (no per-node error wrapping)."""
        return self._run(*xs, wrap_errors=False)

    @contextlib.contextmanager
    def _math(self) -> Iterator[None]:
        """The precision the operators run in: full fp32, or autocast to fp16 (``fp16``)."""
        import torch

        if not self.fp16:
            with full_fp32():
                yield
            return
        with full_fp32(), torch.autocast("cuda", dtype=torch.float16):
            yield

    def _capture_cuda_graph(self) -> None:
        import torch

        if self.device.type != "cuda":
            raise DetectorError("capture cuda_graph needs a CUDA device", code="bad_argument")
        # Plain (C-contiguous) inputs, whatever the layout: a channels-last graph records its
        # inputs' layout change, so a producer (the GPU tier's kernel) writes them in place.
        self._static_in = [
            torch.zeros(self.input_shapes[n], dtype=self.input_dtypes[n], device=self.device)
            for n in self.input_names
        ]
        side = torch.cuda.Stream(self.device)
        side.wait_stream(torch.cuda.current_stream(self.device))
        with torch.no_grad(), self._math(), torch.cuda.stream(side):
            for _ in range(2):  # warm up: cuDNN picks its algorithms outside the capture
                self._finish(self._run(*self._static_in))
        torch.cuda.current_stream(self.device).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        # thread_local: the camera bus's streaming threads keep using CUDA while this thread
        # records (a global-mode capture is invalidated by their uploads).
        with (
            torch.no_grad(),
            self._math(),
            torch.cuda.graph(graph, pool=self._pool, capture_error_mode="thread_local"),
        ):
            self._static_out = self._finish(self._run(*self._static_in))
        self._captured = graph
        self.capture = "cuda_graph"

    def _check(self, xs: Sequence[Any]) -> None:
        if len(xs) != len(self.input_names):
            raise DetectorError(
                f"{self.path.name}: {len(xs)} inputs given, the graph takes "
                f"{len(self.input_names)} ({', '.join(self.input_names)})",
                code="bad_argument",
            )
        for n, x in zip(self.input_names, xs, strict=True):
            if tuple(x.shape) != self.input_shapes[n]:
                raise DetectorError(
                    f"{self.path.name}: input '{n}' has shape {tuple(x.shape)}; this graph is "
                    f"specialised to {self.input_shapes[n]}",
                    code="bad_argument",
                )

    @property
    def static_inputs(self) -> list[Any] | None:
        """With ``cuda_graph`` capture, the recorded graph's input buffers (in the order of
        :attr:`input_names`), else ``None``. A caller may write its inputs there and call the
        graph with these very tensors, which spares the copy into them."""
        return self._static_in if self._captured is not None else None

    def __call__(self, *xs: Any) -> list[Any]:
        """Runs the graph on ``xs`` (tensors on this graph's device, in the order of
        :attr:`input_names`); returns its outputs. With ``cuda_graph`` capture the outputs are
        the graph's own buffers: valid until the next call (copy what must outlive it)."""
        import torch

        if self._captured is not None:
            # A caller that wrote into static_inputs has nothing to check or copy (0.02 ms of
            # the host's per-frame time on the H100's host, 2026-12-25).
            if len(xs) != len(self._static_in) or any(
                src is not dst for src, dst in zip(xs, self._static_in, strict=False)
            ):
                self._check(xs)
                for dst, src in zip(self._static_in, xs, strict=True):
                    if src is not dst:
                        dst.copy_(src, non_blocking=True)
            self._captured.replay()
            return list(self._static_out)
        self._check(xs)
        with torch.no_grad(), self._math():
            if self.capture == "compile":
                try:
                    outs = list(self._compiled(*xs))
                except Exception as e:  # torch.compile compiles on the first call
                    raise DetectorError(
                        f"{self.path.name}: torch.compile (torch {torch.__version__}) failed: "
                        f"{type(e).__name__}: {str(e)[:500]}",
                        code="compile_failed",
                    ) from e
                return self._finish(outs)
            return self._finish(self._run(*xs))

    def eager(self, *xs: Any) -> list[Any]:
        """The operators one by one, whatever the capture (for checks and the benchmark)."""
        import torch

        self._check(xs)
        with torch.no_grad(), self._math():
            return self._finish(self._run(*xs))

    def _finish(self, outs: list[Any]) -> list[Any]:
        """The outputs, then the epilogue's tensor where one is given (run with autocast off)."""
        if self.epilogue is None:
            return outs
        import torch

        # As a step's error: typed, an out-of-memory error kept as its cause.
        with (
            _typed_errors(f"{self.path.name}: the epilogue", "inference"),
            torch.autocast(self.device.type, enabled=False),
        ):
            return [*outs, self.epilogue(dict(zip(self.output_names, outs, strict=True)))]

    def __repr__(self) -> str:
        return (
            f"TorchOnnxGraph({self.path.name}, {self.device}, opset {self.opset}, "
            f"{len(self._plan)} ops per frame ({self.folded} evaluated at load), "
            f"capture {self.capture})"
        )

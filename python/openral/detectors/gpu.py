"""The zero-copy GPU tier: CUDA frames from the bus → NVRTC preprocessing → engine → detections.

A ``memory="cuda"`` branch delivers :class:`~openral.bus.CudaFrame` s (device pointers, mapped
in place); :class:`GpuZeroCopyDetector` runs the preprocessing kernel (``crates/nvmm``) on them
into a device tensor and hands that tensor, without a copy, to the engine:

* ONNX Runtime with the CUDA or TensorRT execution provider where the installed ONNX Runtime
  has one (:class:`OrtIoBinding`: the input bound to the tensor's device pointer, the outputs to
  buffers allocated once and reused, the session on our CUDA stream through
  ``user_compute_stream`` with no device-wide sync per run; the active providers are checked
  after the session is made — ONNX Runtime would otherwise fall back to the CPU silently;
  its own CUDA graph only when asked for, ``ort_cuda_graph``, see there).
  Manifest ``runtime: tensorrt`` selects the TensorRT provider (fp16 when the manifest sets
  ``fp16: true``), its engine cached in the user cache folder keyed by model hash, GPU and
  TensorRT version (:func:`tensorrt_cache_dir`); without TensorRT such a skill is refused, or
* torch, running the ONNX graph as torch operators
  (:class:`~openral.detectors.torch_onnx.TorchOnnxGraph`, captured once as a CUDA graph), the
  kernel writing each CUDA frame straight into the graph's input (``run_into``; host frames
  and uncaptured graphs through DLPack, ``torch.from_dlpack``).

Decoding (:mod:`~openral.detectors.gpu_decode`): fixed-size rows on the device, in the torch
engine's CUDA graph; one copy to the host, where the CPU tier's last step finishes them.

Every choice is reported: :attr:`GpuZeroCopyDetector.engine_name` and
:attr:`GpuZeroCopyDetector.why` say which engine runs and why; a session whose first provider
is not the one asked for is refused. Within a session ONNX Runtime may still place single nodes
the GPU providers do not take (shape arithmetic, mostly) on its CPU provider, as it does on every
CUDA session; TensorRT's unsupported subgraphs run on the CUDA provider.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from openral import _native
from openral._native import CudaFrame, Frame
from openral.detectors.base import Detector, DetectorTier, RawDetection
from openral.detectors.gpu_decode import (
    HostStaging,
    decode_nanodet_torch,
    decode_rtdetr_torch,
    device_rows,
    finish_rows,
    nanodet_head,
)
from openral.detectors.gpu_engine_choice import (
    GPU_ENGINES,
    Engine,
    auto_engine,
    choose_engine,
    gpu_tier_unavailable,
    precision,
    precision_tag,
)
from openral.detectors.gpu_session import (
    GPU_PROVIDERS,
    TENSORRT_HINT,
    OrtDeviceSession,
    OrtIoBinding,
    ort_device_session,
    ort_gpu_providers,
    require_tensorrt,
    tensorrt_cache_dir,
)
from openral.detectors.onnx import _weights_path
from openral.errors import DetectorError, GpuError
from openral.schemas import DetectorManifest, ObjectsMetadata

__all__ = [
    "GPU_PROVIDERS",
    "TENSORRT_HINT",
    "GpuZeroCopyDetector",
    "OrtDeviceSession",
    "OrtIoBinding",
    "auto_engine",
    "decode_nanodet_torch",
    "decode_rtdetr_torch",
    "gpu_tier_unavailable",
    "ort_device_session",
    "ort_gpu_providers",
    "require_tensorrt",
    "tensorrt_cache_dir",
]

log = logging.getLogger(__name__)


#: How many times the GPU tier records ONNX Runtime's CUDA graph before running without it.
ORT_GRAPH_TRIES = 3

#: The largest ``max_batch`` of every tier (the Rust core's; the GPU tier records one CUDA graph
#: per power of two below it).
MAX_BATCH: int = _native.MAX_BATCH


def batch_sizes(max_batch: int) -> list[int]:
    """The batch sizes the GPU tier records a graph for: 1, 2, 4, ... below ``max_batch``, and
    ``max_batch`` itself (a batch of ``n`` frames runs on the first size ≥ ``n``)."""
    sizes, b = [], 1
    while b < max_batch:
        sizes.append(b)
        b *= 2
    return [*sizes, max_batch]


class GpuZeroCopyDetector(Detector):
    """A NanoDet or RT-DETR ONNX model on the GPU, fed by CUDA frames without a host copy.

    Args:
        manifest: The skill manifest (engine ``nanodet_onnx`` or ``rtdetr_onnx``; runtime
            ``tensorrt`` selects ONNX Runtime's TensorRT provider).
        weights: Override of the manifest's model file.
        device: CUDA device ordinal.
        engine: ``auto`` (the fastest engine for the model that runs here: the engine table's
            ``gpu_engines``, see :func:`auto_engine`), ``onnxruntime`` or ``torch``.
        fp16: Convolutions and matrix products in half precision (the torch engine, through
            autocast; the model's heads, the products before its outputs, stay in fp32;
            ``True`` with ``auto`` means torch). ``None``: the manifest's ``fp16`` (whether
            its model's detections hold in half precision; the bundled NanoDet's do), on the
            torch engine (see :func:`~openral.detectors.gpu_engine_choice.precision`). ONNX
            Runtime's CUDA provider runs the model as exported; its TensorRT provider takes
            the manifest's ``fp16``.
        max_batch: The most frames :meth:`detect_batch` runs in one inference (frames of
            several cameras; the model must take a batch: NanoDet-g and the RT-DETR deploy
            format do). Above 1 the torch engine runs, one CUDA graph for each batch size of
            1, 2, 4, ... up to ``max_batch``, recorded at load; a batch is padded to the next.
        ort_cuda_graph: On ONNX Runtime's CUDA provider, record the run as a CUDA graph
            (``enable_cuda_graph``; faster per frame). Off by default: ONNX Runtime records in
            CUDA's *global* capture mode, in which every other thread's CUDA call fails while
            it records — a CUDA camera bus streaming in the same process had its upload fail
            and stopped (H100, 2026-12-24). Ask for it only where no CUDA bus streams while
            the detector is built. (The torch engine records in thread-local mode.)
        channels_last: The torch engine's convolutions in channels-last memory (NHWC).
            ``None``: wherever it runs fp16 (measured fastest there: ``bench.gpu.engines``,
            ``bench.gpu.end_to_end``).

    Raises:
        GpuError: no GPU, driver or NVRTC.
        DetectorError: the model can't run on the chosen engine (code says why;
            ``engine_unavailable`` with the install hint for ``runtime: tensorrt`` without
            TensorRT).
    """

    tier = DetectorTier.GPU_ZERO_COPY
    memory = "cuda"

    def __init__(
        self,
        manifest: DetectorManifest,
        weights: Path | None = None,
        *,
        device: int = 0,
        engine: Engine = "auto",
        fp16: bool | None = None,
        max_batch: int = 1,
        ort_cuda_graph: bool = False,
        channels_last: bool | None = None,
    ):
        super().__init__(manifest)
        self.ort_cuda_graph = bool(ort_cuda_graph)
        self.channels_last = False  # set with the engine
        if not 1 <= int(max_batch) <= MAX_BATCH:
            raise DetectorError(
                f"{manifest.name}: max_batch {max_batch} is not within 1..{MAX_BATCH}",
                code="bad_argument",
            )
        self.max_batch = int(max_batch)
        self._closed = False
        self.fp16 = False
        self.why = ""  # which engine runs and why (set with the engine)
        self.engine_cache: Path | None = None  # the TensorRT engine folder, where TensorRT runs
        if manifest.resolved_engine not in GPU_ENGINES:
            raise DetectorError(
                f"{manifest.name}: the GPU tier post-processes NanoDet and RT-DETR only "
                f"(engine {manifest.resolved_engine}); use the CPU tier",
                code="tier_unavailable",
            )
        tensorrt = manifest.runtime == "tensorrt"
        choice = None
        if tensorrt:
            if engine == "torch" or self.max_batch > 1:
                raise DetectorError(
                    f"{manifest.name}: runtime tensorrt runs on ONNX Runtime's TensorRT "
                    "provider, one frame at a time: not the torch engine, not batches",
                    code="engine_unavailable",
                )
            require_tensorrt()  # before any GPU work: the refusal needs no device
        else:
            choice = choose_engine(manifest, engine, fp16, self.max_batch)
        pre = manifest.preprocessing
        if pre is None:
            raise DetectorError(f"{manifest.name}: ONNX engines need a preprocessing block")
        self.weights = weights or _weights_path(manifest)
        c = manifest.detector
        self.input_size = tuple(c.input_size)
        self.nms_iou = float(c.nms_iou if c.nms_iou is not None else 1.0)
        self.device = device
        self.rtdetr = manifest.resolved_engine == "rtdetr_onnx"
        self.letterbox = str(pre.resize) == "letterbox"
        size = (int(self.input_size[0]), int(self.input_size[1]))
        self._rows = device_rows(self.rtdetr, size, len(self.labels))  # holds no self
        self.pre = _native.GpuPreprocessor(pre.native(self.input_size), "float32", device)
        import torch

        # One stream for the kernel, the engine and the decoding: ordered without a device sync.
        self.stream = torch.cuda.Stream(device)
        self._sizes: dict[tuple[Any, ...], Any] = {}  # RT-DETR's orig_target_sizes, made once
        self._staging: HostStaging = {}  # page-locked host rows the decoders copy into
        self._ort: OrtIoBinding | None = None
        self._graph: Any = None
        self._graphs: dict[int, Any] = {}  # batch size -> its torch graph (bucket 1 = _graph)
        #: batch size -> (address, bytes a frame) of its graph's input, the kernel's to write
        self._inputs: dict[int, tuple[int, int]] = {}
        self._start_engine(choice, manifest, fp16, channels_last)
        #: Record each frame's stages (CUDA events, host clock) into :attr:`timings`.
        self.profile = False
        self.timings: dict[str, float] = {}
        self._marks: list[tuple[str, Any, int]] = []

    # --- engines -------------------------------------------------------------------------
    def _start_engine(
        self,
        choice: tuple[Literal["torch", "onnxruntime"], str] | None,
        manifest: DetectorManifest,
        fp16: bool | None,
        channels_last: bool | None,
    ) -> None:
        """Builds the engine chosen (``None``: ONNX Runtime's TensorRT provider) in its
        precision and says in :attr:`why` why, and which options asked for do not apply."""
        if choice is None:
            half, _, notes = precision(manifest, "tensorrt", fp16, channels_last)
            self._init_ort(["TensorrtExecutionProvider"], fp16=half)
            self.why += notes
            return
        chosen, reason = choice
        self.fp16, self.channels_last, notes = precision(manifest, chosen, fp16, channels_last)
        if chosen == "onnxruntime":
            providers = ort_gpu_providers()
            self._init_ort([p for p in providers if p == "CUDAExecutionProvider"] or providers)
        else:
            self._init_torch()
        if self.ort_cuda_graph and chosen != "onnxruntime":
            notes += "; ort_cuda_graph was asked for: it applies to ONNX Runtime only"
        self.why = f"{reason}: {self.why}{notes}"

    def _init_ort(self, providers: list[str], *, fp16: bool = False) -> None:
        graph_refused: str | None = None
        made = None
        if providers and providers[0] == "CUDAExecutionProvider" and not self.ort_cuda_graph:
            graph_refused = (
                "no CUDA graph unless asked for (ort_cuda_graph): ONNX Runtime records in CUDA's "
                "global capture mode, which fails a running camera bus's CUDA calls"
            )
        elif providers and providers[0] == "CUDAExecutionProvider":
            try:
                made = self._ort_graph_session(providers)
            except DetectorError as e:
                graph_refused = str(e)
                log.info("%s: %s; running without a CUDA graph", self.weights.name, e)
        if made is None:
            made = ort_device_session(
                self.weights, providers, device=self.device, stream=self.stream.cuda_stream,
                fp16=fp16,
            )  # fmt: skip
            self._ort = OrtIoBinding(made.session, "cuda", self.device, fixed_inputs=True)
        assert self._ort is not None
        active = made.session.get_providers()
        capture = "CUDA graph" if self._ort.graph else "no CUDA graph"
        self.engine_name = f"onnxruntime {active[0]} ({capture})"
        self.why = (
            f"ONNX Runtime {made.version} with {active[0]}, IoBinding on buffers bound once, "
            + ("recorded as a CUDA graph" if self._ort.graph else "run node by node")
            + (f" ({graph_refused})" if graph_refused else "")
        )
        if made.engine_cache is not None:
            what = "reused the cached" if made.built_before else "built the"
            msg = (
                f"{what} TensorRT engine ({'fp16' if fp16 else 'fp32'}) in {made.build_s:.1f} s, "
                f"{made.engine_cache}"
            )
            log.info("%s: %s", self.weights.name, msg)
            self.why += f"; {msg}"
            self.engine_cache = made.engine_cache

    def _ort_graph_session(self, providers: list[str]) -> Any:
        """A CUDA-graph session, warmed until ONNX Runtime has recorded its graph (its first
        runs are plain), here at load rather than on the first frames.

        ONNX Runtime records in CUDA's global capture mode, which a CUDA call on another thread
        of the process (a camera bus's upload or decoder, a buffer pool allocating) invalidates
        (``cudaErrorStreamCaptureInvalidated``; seen on the H200 in the 20-cycle release test,
        6th cycle). Such a try is dropped with its stream and recorded again on a fresh session
        and stream, :data:`ORT_GRAPH_TRIES` times at most.

        Raises:
            DetectorError: ONNX Runtime refuses the graph for this model, or every try was
                invalidated (the caller then runs without a graph, saying why).
        """
        import torch

        for attempt in range(1, ORT_GRAPH_TRIES + 1):
            made = ort_device_session(
                self.weights, providers, device=self.device, stream=self.stream.cuda_stream,
                cuda_graph=True,
            )  # fmt: skip
            eng = OrtIoBinding(made.session, "cuda", self.device, fixed_inputs=True)
            try:
                with torch.cuda.stream(self.stream):
                    for _ in range(3):
                        eng.run()
                self.stream.synchronize()
            except Exception as e:
                eng.close()
                with torch.cuda.stream(self.stream):
                    stuck = torch.cuda.is_current_stream_capturing()
                if stuck:
                    self.stream = torch.cuda.Stream(self.device)  # the fallback's own
                    raise DetectorError(
                        f"{self.weights.name}: ONNX Runtime left its stream capturing after "
                        f"a failed CUDA graph recording ({str(e)[:300]})",
                        code="inference",
                    ) from e
                if "StreamCaptureInvalidated" not in str(e):
                    raise DetectorError(
                        f"{self.weights.name}: ONNX Runtime failed warming its CUDA graph "
                        f"({type(e).__name__}: {str(e)[:300]})",
                        code="inference",
                    ) from e
                log.warning(
                    "%s: ONNX Runtime's CUDA graph capture was invalidated by other CUDA work "
                    "in the process (try %d of %d)", self.weights.name, attempt, ORT_GRAPH_TRIES,
                )  # fmt: skip
                self.stream = torch.cuda.Stream(self.device)  # the old one may stay capturing
                continue
            self._ort = eng
            return made
        raise DetectorError(
            f"ONNX Runtime's CUDA graph capture was invalidated {ORT_GRAPH_TRIES} times by other "
            "CUDA work in the process (camera buses uploading or decoding)",
            code="inference",
        )

    def _init_torch(self) -> None:
        import torch

        from openral.detectors.torch_onnx import TorchOnnxGraph

        if not torch.cuda.is_available():
            raise GpuError("torch has no CUDA here: the torch engine of the GPU tier needs it")
        w, h = (int(v) for v in self.input_size)
        shapes = {"images": (1, 3, h, w), "orig_target_sizes": (1, 2)} if self.rtdetr else None
        dev = f"cuda:{self.device}"
        # One device copy of the weights and one graph memory pool for every batch size (they
        # run one at a time, on self.stream).
        weights: dict[str, Any] = {}
        pool = torch.cuda.graph_pool_handle()
        with torch.cuda.stream(self.stream):
            self._graph = TorchOnnxGraph(
                self.weights, dev, input_shapes=shapes, fp16=self.fp16, weights=weights,
                graph_pool=pool, channels_last=self.channels_last, epilogue=self._rows,
            )  # fmt: skip
            self._graphs[1] = self._graph
            for b in batch_sizes(self.max_batch)[1:]:
                per = {n: (b, *s[1:]) for n, s in self._graph.input_shapes.items()}
                try:
                    self._graphs[b] = TorchOnnxGraph(
                        self.weights, dev, input_shapes=per, fp16=self.fp16, weights=weights,
                        graph_pool=pool, channels_last=self.channels_last, epilogue=self._rows,
                    )  # fmt: skip
                except DetectorError as e:
                    if isinstance(e.__cause__, torch.OutOfMemoryError):
                        raise DetectorError(
                            f"{self.weights.name}: a batch of {b} does not fit in the GPU's "
                            f"free memory (batches {list(self._graphs)} did); ask for a "
                            f"max_batch below {b}",
                            code="gpu_out_of_memory",
                        ) from e
                    raise DetectorError(
                        f"{self.weights.name}: does not take a batch of {b} ({e}); export it "
                        "with a dynamic first dimension (tools/models/dynamic_batch.py)",
                        code="model_mismatch",
                    ) from e
        for b, g in self._graphs.items():
            x = (g.static_inputs or [None])[0]
            # The kernel writes C-contiguous float32 [1, 3, H, W] frames (channels-last graphs
            # record their layout change: their inputs are plain).
            fits = x is not None and tuple(x.shape) == (b, 3, h, w)
            if fits and x.dtype == torch.float32 and x.is_contiguous():
                self._inputs[b] = (int(x.data_ptr()), int(x.nbytes) // b)
        tag = precision_tag(self.fp16, self.channels_last)
        half = f", {tag}" if tag else ""
        batches = f", batches {list(self._graphs)}" if self.max_batch > 1 else ""
        self.engine_name = f"torch {torch.__version__} (CUDA, {self._graph.capture}{half}{batches})"
        into = "on the input the kernel writes each CUDA frame to" if self._inputs else "via DLPack"
        self.why = (
            f"the ONNX graph runs as torch operators {into}, captured as a {self._graph.capture}"
            + (f" for each batch size of {list(self._graphs)}" if self.max_batch > 1 else "")
        )

    def _stream(self) -> Any:
        """The stream the kernel, the engine and the decoding run on (ours, a torch stream
        object, which the native layer reads the handle from)."""
        return self.stream

    def _target_sizes(self, width: int, height: int) -> Any:
        """RT-DETR's ``orig_target_sizes`` of one frame (see :meth:`_batch_target_sizes`)."""
        return self._batch_target_sizes(1, [(width, height)])

    def _infer(self, x: Any, width: int = 0, height: int = 0) -> list[Any]:
        """The engine on the model input ``x`` (a torch tensor on our device: the recorded
        graph's input the kernel wrote, the kernel's tensor through DLPack, or, in the copy-path
        bench, an uploaded one), on our stream."""
        sizes = self._target_sizes(width, height) if self.rtdetr else None
        if self._graph is not None:
            return list(self._graph(x, sizes) if sizes is not None else self._graph(x))
        eng = self._ort
        assert eng is not None
        eng.feed(eng.input_names[0], x)
        if sizes is not None:
            eng.feed("orig_target_sizes", sizes)
        return list(eng.run())

    def _decode(self, outputs: list[Any], width: int, height: int) -> list[RawDetection]:
        return self._decode_batch(outputs, [(width, height)])[0]

    def _decode_batch(
        self, outputs: list[Any], sizes: Sequence[tuple[int, int]]
    ) -> list[list[RawDetection]]:
        """The detections of the first ``len(sizes)`` images (frame sizes) of the engine's
        outputs, one device-to-host wait for all: the torch engine's outputs end with the
        decoder's rows (recorded into its CUDA graph), ONNX Runtime's are decoded here."""
        names = self._ort.output_names if self._ort is not None else self._graph.output_names
        named = dict(zip(names, outputs[: len(names)], strict=True))
        rows = outputs[len(names)] if len(outputs) > len(names) else self._rows(named)
        thr, iou = (self.score_threshold, None) if self.rtdetr else self._head(named)[2:]
        mapped = self.letterbox or not self.rtdetr  # RT-DETR was fed each frame's own size
        transforms = [self.pre.transform_for(w, h) if mapped else None for w, h in sizes]
        return finish_rows(rows, len(sizes), thr, sizes, transforms, iou, self._staging)

    def _head(self, outputs: dict[str, Any]) -> tuple[Any, int, float, float]:
        """The NanoDet head the outputs' shapes give, with this detector's thresholds."""
        size = (int(self.input_size[0]), int(self.input_size[1]))
        return nanodet_head(
            list(outputs.values()), size, len(self.labels), None, None, self.score_threshold,
            self.nms_iou,
        )  # fmt: skip

    def _mark(self, stage: str) -> None:
        """With :attr:`profile` on, records a CUDA event for ``stage`` on our stream and the
        host's clock (``time.perf_counter_ns``)."""
        if self.profile:
            import torch

            ev = torch.cuda.Event(enable_timing=True)
            ev.record(self.stream)
            self._marks.append((stage, ev, time.perf_counter_ns()))

    def _run(
        self, tensor: _native.DeviceTensor | None, width: int, height: int
    ) -> list[RawDetection]:
        """The engine and the decoder on the kernel's ``tensor``, or, where it is ``None``, on
        the recorded graph's input, which the kernel wrote itself (:meth:`_launch`)."""
        import torch

        with torch.cuda.stream(self.stream):
            self._mark("kernel")
            x = self._graph.static_inputs[0] if tensor is None else torch.from_dlpack(tensor)
            outs = self._infer(x, width, height)
            self._mark("engine")
            boxes = self._decode(outs, width, height)  # copies the detections: waits on our stream
            self._mark("decode")
        if tensor is not None:
            tensor.release_frame()
        return boxes

    def _launch(self, frame: CudaFrame, slot: int = 0, batch: int = 1) -> bool:
        """The kernel on ``frame`` into slot ``slot`` of the input of the graph recorded for a
        batch of ``batch`` (no DLPack view, no copy: the host's two costliest steps per frame
        after the launch); False where there is no such input (ONNX Runtime, no CUDA graph)."""
        if (into := self._inputs.get(batch)) is not None:
            ptr, nbytes = into
            self.pre.run_into(frame, ptr + slot * nbytes, nbytes, self._stream())
        return into is not None

    def _stage_timings(self, t0_ns: int) -> None:
        """:attr:`timings` of the frame just detected: each stage's device time (CUDA events,
        ms: ``kernel_ms``, ``engine_ms``, ``decode_ms``, the last with the detections' copy to
        the host) and host time since :meth:`detect` was called (``*_host_ms``)."""
        marks, self._marks = self._marks, []
        if not self.profile or len(marks) != 4:
            return
        t = {}
        for (_, a, _), (name, b, host) in itertools.pairwise(marks):
            t[f"{name}_ms"] = float(a.elapsed_time(b))
            t[f"{name}_host_ms"] = (host - t0_ns) / 1e6
        t["total_host_ms"] = (time.perf_counter_ns() - t0_ns) / 1e6
        self.timings = t

    def detect(self, frame: Frame | CudaFrame) -> ObjectsMetadata:
        """Detects objects in a frame; boxes are in the frame's pixels. A CUDA frame (from a
        ``memory="cuda"`` branch) stays on the device: no frame byte crosses to the host; a host
        frame (a system bus, a still) is uploaded once. With :attr:`profile` on,
        :attr:`timings` holds the frame's stages afterwards."""
        self._check_open()
        t0 = time.perf_counter_ns()
        if self.profile:
            self._marks = []
            self._mark("start")
        tensor: _native.DeviceTensor | None = None
        if isinstance(frame, CudaFrame):
            if not self._launch(frame):
                tensor = self.pre.run(frame, self._stream())
        else:
            self.source_size(frame)  # refuses a scaled frame: boxes are in the frame's pixels
            # A padded row stride (odd widths) is packed first, as the host path always did.
            pixels = np.ascontiguousarray(frame.array)
            tensor = self.pre.run_host(pixels, frame.format, self._stream())
        boxes = self._run(tensor, frame.width, frame.height)
        meta = self.metadata(boxes, frame)
        self._stage_timings(t0)
        return meta

    def detect_batch(self, frames: Sequence[Frame | CudaFrame]) -> list[ObjectsMetadata]:
        """:meth:`detect` on several frames (of one camera or several), up to
        :attr:`max_batch` in one inference: each frame through the kernel into its slot of the
        batch, the batch size's recorded graph, one wait for every frame's detections. CUDA
        frames stay on the device (held by the caller's list until the detections are back);
        host frames are uploaded one by one. Results in the frames' order."""
        self._check_open()
        if self.max_batch == 1 or len(frames) <= 1:
            return [self.detect(f) for f in frames]
        out: list[ObjectsMetadata] = []
        for at in range(0, len(frames), self.max_batch):
            chunk = frames[at : at + self.max_batch]
            sizes = [(f.width, f.height) for f in chunk]
            boxes = self._run_batch(chunk, sizes)
            out += [self.metadata(b, f) for b, f in zip(boxes, chunk, strict=True)]
        return out

    def _run_batch(
        self, frames: Sequence[Frame | CudaFrame], sizes: list[tuple[int, int]]
    ) -> list[list[RawDetection]]:
        import torch

        b = next(k for k in self._graphs if k >= len(frames))
        graph = self._graphs[b]
        x = graph.static_inputs[0]  # the kernel's frames land in the recorded graph's input
        with torch.cuda.stream(self.stream):
            for i, f in enumerate(frames):
                if isinstance(f, CudaFrame) and self._launch(f, i, b):
                    continue  # written into its slot of the graph's input
                if isinstance(f, CudaFrame):
                    t = self.pre.run(f, self._stream())
                else:
                    self.source_size(f)  # refuses a scaled frame
                    t = self.pre.run_host(np.ascontiguousarray(f.array), f.format, self._stream())
                view = torch.from_dlpack(t)
                x[i].copy_(view[0])  # ordered on our stream before the kernel's next write
                del view, t  # the kernel's buffer is free again; the caller holds the frame
            if self.rtdetr:
                outs = list(graph(x, self._batch_target_sizes(b, sizes)))
            else:
                outs = list(graph(x))
            return self._decode_batch(outs, sizes)

    def _batch_target_sizes(self, b: int, sizes: list[tuple[int, int]]) -> Any:
        """RT-DETR's ``orig_target_sizes`` on the device for a batch of ``b``: each frame's (w,
        h) for stretch, the model input's for letterbox, padded with the last; one small tensor
        per set of sizes, made once."""
        import torch

        if self.letterbox:
            sizes = [(int(self.input_size[0]), int(self.input_size[1]))] * len(sizes)
        padded = tuple([*sizes, *[sizes[-1]] * (b - len(sizes))])
        t = self._sizes.get(padded)
        if t is None:
            if len(self._sizes) > 256:  # many camera sizes and orders: start over
                self._sizes.clear()
            rows = [list(k) for k in padded]
            t = torch.tensor(rows, dtype=torch.int64, device=f"cuda:{self.device}")
            self._sizes[padded] = t
        return t

    def _check_open(self) -> None:
        if self._closed:
            raise DetectorError(f"{self.model_id}: the detector was closed", code="closed")

    def close(self) -> None:
        """Releases the engine, the kernel's buffers and the stream's work, in that order: what
        is queued on the stream finishes first, then ONNX Runtime's session (or the torch
        graph) goes, then the device is synchronized and torch's cache of freed blocks is
        returned to the driver. Idempotent; the detector cannot detect after it."""
        import torch

        if self._closed:
            return
        self._closed = True
        self.stream.synchronize()
        if self._ort is not None:
            self._ort.close()
        self._ort = None
        self._graph = None
        self._graphs.clear()
        self._sizes.clear()
        self._staging.clear()
        self.pre = None  # type: ignore[assignment]
        torch.cuda.synchronize(self.device)
        torch.cuda.empty_cache()

    def __repr__(self) -> str:
        build = "closed" if self._closed else self.pre.build
        return f"GpuZeroCopyDetector({self.model_id}, {self.engine_name}, {build})"

"""The zero-copy GPU tier: CUDA frames from the bus → NVRTC preprocessing → engine → detections.

A ``memory="cuda"`` branch delivers :class:`~openral.bus.CudaFrame` s (device pointers, mapped
in place); :class:`GpuZeroCopyDetector` runs the preprocessing kernel (``crates/nvmm``) on them
into a device tensor and hands that tensor, without a copy, to the engine:

* ONNX Runtime with the CUDA or TensorRT execution provider where the installed ONNX Runtime
  has one (:class:`OrtIoBinding`: the input bound to the tensor's device pointer, the outputs to
  buffers allocated once and reused, the session on our CUDA stream through
  ``user_compute_stream`` with no device-wide sync per run; the active providers are checked
  after the session is made — ONNX Runtime would otherwise fall back to the CPU silently).
  Manifest ``runtime: tensorrt`` selects the TensorRT provider (fp16 when the manifest sets
  ``fp16: true``), its engine cached in the user cache folder keyed by model hash, GPU and
  TensorRT version (:func:`tensorrt_cache_dir`); without TensorRT such a skill is refused, or
* torch, through DLPack (``torch.from_dlpack``), running the ONNX graph as torch operators
  (:class:`~openral.detectors.torch_onnx.TorchOnnxGraph`, captured once as a CUDA graph).

Post-processing runs on the device: NanoDet's DFL decoding, thresholding and per-class NMS, or
RT-DETR's deploy outputs (``images`` + ``orig_target_sizes`` in, ``labels``/``boxes``/``scores``
out) thresholded and mapped to the frame; only the final detections are copied to the host.

Every choice is reported: :attr:`GpuZeroCopyDetector.engine_name` and
:attr:`GpuZeroCopyDetector.why` say which engine runs and why; a session whose first provider
is not the one asked for is refused. Within a session ONNX Runtime may still place single nodes
the GPU providers do not take (shape arithmetic, mostly) on its CPU provider, as it does on every
CUDA session; TensorRT's unsupported subgraphs run on the CUDA provider.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import itertools
import logging
import math
import os
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from openral import _native
from openral._native import CudaFrame, Frame
from openral.detectors.base import Detector, DetectorTier, RawDetection
from openral.detectors.onnx import _weights_path
from openral.engines import ENGINES
from openral.errors import DetectorError, GpuError
from openral.schemas import DetectorManifest, ObjectsMetadata

__all__ = [
    "AUTO_ENGINES",
    "GPU_PROVIDERS",
    "TENSORRT_HINT",
    "GpuZeroCopyDetector",
    "OrtDeviceSession",
    "OrtIoBinding",
    "auto_engine",
    "decode_nanodet_torch",
    "decode_rtdetr_torch",
    "gpu_tier_unavailable",
    "greedy_nms_torch",
    "ort_device_session",
    "ort_gpu_providers",
    "require_tensorrt",
    "tensorrt_cache_dir",
]

log = logging.getLogger(__name__)

#: How to get ONNX Runtime's TensorRT provider (the gpu and tensorrt extras).
TENSORRT_HINT = (
    "pip install 'openral[gpu,tensorrt]' (onnxruntime-gpu with TensorRT 10; not together with "
    "the cpu extra's onnxruntime)"
)
_GPU_ENGINES = tuple(e.name for e in ENGINES if "GPU_ZERO_COPY" in e.tiers)

Engine = Literal["auto", "torch", "onnxruntime"]


#: The ONNX Runtime execution providers that read the device tensor, preferred first.
GPU_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider")


def ort_gpu_providers() -> list[str]:
    """The CUDA/TensorRT execution providers the installed ``onnxruntime`` package offers."""
    try:
        import onnxruntime as ort
    except Exception:
        return []
    return [p for p in ort.get_available_providers() if p in GPU_PROVIDERS]


def gpu_tier_unavailable(engine: str = "nanodet_onnx") -> str | None:
    """``None`` when the zero-copy tier can run ``engine`` here, else why not (one line)."""
    if engine not in _GPU_ENGINES:
        have = " and ".join(e.title for e in ENGINES if e.name in _GPU_ENGINES)
        return f"engine {engine} has no GPU post-processing ({have} have)"
    if not _native.cuda_driver_present():
        return "no CUDA driver (libcuda.so.1) on this host"
    try:
        _native.gpu_info(0)
    except GpuError as e:
        return str(e)
    try:
        _native.nvrtc_info()
    except GpuError as e:
        return f"NVRTC is missing ({e})"
    if not (_native.has_element("cudaupload") and _native.has_element("cudadownload")):
        return "GStreamer's cudaupload/cudadownload are not registered (nvcodec plugin)"
    why = _torch_cuda_missing()
    if why is not None:
        return why
    try:
        auto_engine()
    except DetectorError as e:
        return str(e)
    return None


def _torch_cuda_missing() -> str | None:
    """``None`` when torch with CUDA imports here (the GPU tier's stream, its device-side
    decoding and its torch engine need it), else why not."""
    try:
        import torch
    except Exception as e:
        return (
            f"the GPU tier needs torch with CUDA, which does not import ({type(e).__name__}: "
            f"{e}); pip install torch"
        )
    if not torch.cuda.is_available():
        return "the GPU tier needs torch with CUDA; this torch has none"
    return None


#: The GPU tier's engines in the order ``engine="auto"`` takes them: torch running the ONNX graph
#: as one CUDA graph measured fastest for NanoDet and RT-DETR (``python -m bench.gpu.engines``,
#: bench/RESULTS.md), ahead of ONNX Runtime's CUDA provider with its own CUDA graph.
AUTO_ENGINES: tuple[Literal["torch", "onnxruntime"], ...] = ("torch", "onnxruntime")


def auto_engine() -> tuple[Literal["torch", "onnxruntime"], str]:
    """The engine ``engine="auto"`` runs here, and why (one line).

    Raises:
        DetectorError: neither engine can run here (code ``engine_unavailable``, saying why).
    """
    from openral.detectors.torch_onnx import torch_onnx_available

    missing: list[str] = []
    for name in AUTO_ENGINES:
        if name == "torch":
            why = torch_onnx_available() or _torch_cuda_missing()
        else:
            why = None if ort_gpu_providers() else "ONNX Runtime here has no CUDA provider"
        if why is None:
            first = "the first" if name == AUTO_ENGINES[0] else "the next"
            skipped = f" ({'; '.join(missing)})" if missing else ""
            return name, f"auto: {name} is {first} engine of {list(AUTO_ENGINES)}{skipped}"
        missing.append(f"{name}: {why}")
    raise DetectorError(
        f"no GPU engine can run here ({'; '.join(missing)})", code="engine_unavailable"
    )


def require_tensorrt(gpu_tier_missing: str | None = None) -> None:
    """Raises DetectorError (code ``engine_unavailable``, with the install hint) unless the
    installed ONNX Runtime offers the TensorRT execution provider and the GPU tier can run
    (``gpu_tier_missing``: :func:`gpu_tier_unavailable`'s reason, if any; onnxruntime-gpu lists
    its providers whether or not a GPU is there). A ``runtime: tensorrt`` skill runs there or
    nowhere: never silently on another provider or the CPU tier."""
    try:
        import onnxruntime as ort

        available = list(ort.get_available_providers())
        where = f"onnxruntime {ort.__version__} offers {', '.join(available)}"
    except Exception as e:
        available, where = [], f"onnxruntime does not import ({type(e).__name__}: {e})"
    missing = []
    if "TensorrtExecutionProvider" not in available:
        missing.append(f"ONNX Runtime's TensorrtExecutionProvider ({where})")
    if gpu_tier_missing is not None:
        missing.append(f"the GPU tier, which is unavailable here ({gpu_tier_missing})")
    if missing:
        raise DetectorError(
            f"runtime tensorrt needs {' and '.join(missing)}; the CPU tier would ignore it. "
            f"Install: {TENSORRT_HINT}",
            code="engine_unavailable",
        )


def _tensorrt_version() -> str:
    for dist in ("tensorrt-cu13-libs", "tensorrt-cu12-libs", "tensorrt-libs", "tensorrt"):
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return "unknown"


def _cache_root() -> Path:
    """``$OPENRAL_CACHE_DIR``, else ``$XDG_CACHE_HOME/openral``, else ``~/.cache/openral``."""
    env = os.environ.get("OPENRAL_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "openral"


def tensorrt_cache_dir(weights: Path, gpu_name: str, trt_version: str | None = None) -> Path:
    """Where the TensorRT engine of ``weights`` built for ``gpu_name`` lives: the user cache
    folder, keyed by the model's SHA-256, the GPU and the TensorRT version (a change of any of
    the three builds a new engine instead of loading a stale one)."""
    digest = hashlib.sha256(Path(weights).read_bytes()).hexdigest()[:16]
    gpu = re.sub(r"[^A-Za-z0-9._-]+", "-", gpu_name).strip("-") or "gpu"
    trt = re.sub(r"[^A-Za-z0-9._-]+", "-", trt_version or _tensorrt_version())
    return _cache_root() / "tensorrt" / f"{Path(weights).stem}-{digest}" / gpu / f"trt-{trt}"


_NP_DTYPES = {
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(int64)": np.int64,
    "tensor(int32)": np.int32,
    "tensor(bool)": np.bool_,
}


@dataclass(frozen=True)
class OrtDeviceSession:
    """An ONNX Runtime session made on the GPU (:func:`ort_device_session`).

    Attributes:
        session: The ``onnxruntime.InferenceSession``.
        version: ONNX Runtime's version.
        engine_cache: The TensorRT engine cache folder, where TensorRT runs it.
        built_before: Whether that cache held an engine already (no build this time).
        build_s: How long making the session took (a TensorRT engine build included).
    """

    session: Any
    version: str
    engine_cache: Path | None
    built_before: bool
    build_s: float


def ort_device_session(
    weights: Path,
    providers: Sequence[str],
    *,
    device: int,
    stream: int,
    fp16: bool = False,
    cuda_graph: bool = False,
) -> OrtDeviceSession:
    """The session the GPU tier runs ``weights`` in, on the first of ``providers`` (TensorRT
    with its engine and timing cache in :func:`tensorrt_cache_dir`, else CUDA), on CUDA device
    ``device`` with ``stream`` (a raw ``cudaStream_t``) as its compute stream; the CPU provider
    takes what the GPU ones do not. The TensorRT engines of each precision have a folder of their
    own. ``cuda_graph`` asks the CUDA provider to record the run as a CUDA graph and replay it
    (``enable_cuda_graph``: the bound input and output buffers must then never move, see
    :class:`OrtIoBinding`); ONNX Runtime refuses it for a model whose nodes are not all on the
    CUDA provider (a ``DetectorError``, code ``engine_unavailable``, with its words). Matrix
    products and convolutions run in full fp32 (no TF32), so the GPU tier's numbers stay the
    CPU tier's. Refused (``DetectorError``, code ``engine_unavailable``) when ``providers``
    names no GPU provider first, or where ONNX Runtime puts the session on another provider
    than asked for."""
    import onnxruntime as ort

    if not providers or providers[0] not in GPU_PROVIDERS:
        raise DetectorError(
            f"onnxruntime here has no CUDA or TensorRT execution provider to put the session on "
            f"(asked for {list(providers)}; install onnxruntime-gpu: pip install "
            "'openral[gpu]'), so it cannot read the device tensor",
            code="engine_unavailable",
        )
    cuda: dict[str, Any] = {
        "device_id": device,
        "user_compute_stream": str(stream),
        "use_tf32": "0",
    }
    if cuda_graph:
        cuda["enable_cuda_graph"] = "1"
    opts: list[Any] = []
    cache: Path | None = None
    built_before = False
    if providers[0] == "TensorrtExecutionProvider":
        gpu = str(_native.gpu_info(device).get("name", f"cuda{device}"))
        cache = tensorrt_cache_dir(weights, gpu) / ("fp16" if fp16 else "fp32")
        cache.mkdir(parents=True, exist_ok=True)
        built_before = any(cache.glob("*.engine"))
        opts.append(
            (
                "TensorrtExecutionProvider",
                {
                    **cuda,
                    "trt_fp16_enable": fp16,
                    "trt_engine_cache_enable": True,
                    "trt_engine_cache_path": str(cache),
                    "trt_timing_cache_enable": True,
                    "trt_timing_cache_path": str(cache),
                },
            )
        )
        if not built_before:
            log.info("building the TensorRT engine of %s into %s", weights.name, cache)
    opts.append(("CUDAExecutionProvider", cuda))
    t0 = time.perf_counter()
    try:
        sess = ort.InferenceSession(str(weights), providers=[*opts, "CPUExecutionProvider"])
    except Exception as e:
        if not cuda_graph:
            raise
        raise DetectorError(
            f"ONNX Runtime cannot record {weights.name} as a CUDA graph: {e}",
            code="engine_unavailable",
        ) from e
    took = time.perf_counter() - t0
    active = sess.get_providers()
    if active[0] != providers[0]:
        raise DetectorError(
            f"ONNX Runtime made the session on {active} instead of {providers[0]}: refusing "
            "to run the GPU tier on another provider"
            + (f" ({TENSORRT_HINT})" if cache is not None else ""),
            code="engine_unavailable",
        )
    return OrtDeviceSession(sess, str(ort.__version__), cache, built_before, took)


class OrtIoBinding:
    """An ONNX Runtime session run through IoBinding on buffers that are never reallocated.

    Outputs are bound to buffers this object allocates once, at the shapes the session declares
    (symbolic dimensions as 1), and that every run writes again. Inputs are either bound by
    pointer to memory the caller owns (:meth:`bind_input`, or :meth:`feed` with a tensor), or,
    with ``fixed_inputs``, allocated here once too and bound for good, :meth:`feed` copying each
    frame's values into them on the stream: what a session recorded as a CUDA graph needs, since
    its replay reads the addresses it recorded. On a CUDA device the buffers are torch tensors
    and the session's stream is the caller's (the provider option ``user_compute_stream``); on
    ``device_type="cpu"`` they are numpy arrays and the calls are the same (so the binding code
    runs in tests on any host).

    Every run ends with ONNX Runtime's own end-of-run step (no
    ``disable_synchronize_execution_providers``): that step is where the CUDA provider hands the
    page-locked host buffers its kernels borrowed during the run back to their pool. Skipped,
    they pile up for the life of the session (host memory that grows with every frame), and the
    session's release then returns them from a CUDA host callback that can outlive the session
    and free the pool inside the callback, where CUDA forbids it (``cudaFreeHost`` error 800,
    "operation not permitted", and ONNX Runtime's ``std::terminate``: the process aborts). With
    the caller's stream the step costs one wait for that stream, which the detections' copy to
    the host waits for anyway. A CUDA-graph replay borrows no host buffers, so such a session
    (``graph``) runs without the step.

    Args:
        session: An ``onnxruntime.InferenceSession``.
        device_type: ``"cuda"`` or ``"cpu"``.
        device_id: The CUDA device ordinal (0 on the CPU).
        fixed_inputs: Allocate and bind the inputs once; :meth:`feed` copies into them.
    """

    def __init__(
        self,
        session: Any,
        device_type: str = "cuda",
        device_id: int = 0,
        *,
        fixed_inputs: bool = False,
    ):
        import onnxruntime as ort

        self.session = session
        self.device_type = device_type
        self.device_id = device_id
        self.binding = session.io_binding()
        self.graph = _cuda_graph_enabled(session)
        self.run_options = ort.RunOptions()
        if self.graph:
            self.run_options.add_run_config_entry("disable_synchronize_execution_providers", "1")
        self.input_names = [i.name for i in session.get_inputs()]
        self.output_names = [o.name for o in session.get_outputs()]
        self.outputs: list[Any] = []
        self.inputs: dict[str, Any] = {}
        self._fed: dict[str, Any] = {}
        self._dtypes = [self._dtype(o) for o in session.get_outputs()]
        if fixed_inputs:
            for i in session.get_inputs():
                shape = [d if isinstance(d, int) and d > 0 else 1 for d in i.shape]
                buf, ptr = self._alloc(self._dtype(i), shape)
                self.binding.bind_input(i.name, device_type, device_id, self._dtype(i), shape, ptr)
                self.inputs[i.name] = buf
        shapes = [o.shape for o in session.get_outputs()]
        if all(isinstance(d, int) and d > 0 for s in shapes for d in s):
            self._allocate([list(s) for s in shapes])
        else:  # symbolic dimensions: the first run's shapes decide, then the buffers are fixed
            for name in self.output_names:
                self.binding.bind_output(name, device_type, device_id)

    @staticmethod
    def _dtype(arg: Any) -> Any:
        dtype = _NP_DTYPES.get(arg.type)
        if dtype is None:
            raise DetectorError(
                f"{arg.name} has type {arg.type}, which the GPU tier does not bind",
                code="model_mismatch",
            )
        return dtype

    def _alloc(self, dtype: Any, shape: list[int]) -> tuple[Any, int]:
        if self.device_type == "cpu":
            buf: Any = np.zeros(shape, dtype)
            return buf, int(buf.ctypes.data)
        import torch

        buf = torch.zeros(shape, dtype=_torch_dtype(dtype), device=f"cuda:{self.device_id}")
        return buf, int(buf.data_ptr())

    def _allocate(self, shapes: list[list[int]]) -> None:
        for name, dtype, shape in zip(self.output_names, self._dtypes, shapes, strict=True):
            buf, ptr = self._alloc(dtype, shape)
            self.binding.bind_output(name, self.device_type, self.device_id, dtype, shape, ptr)
            self.outputs.append(buf)

    def bind_input(
        self, name: str, ptr: int, shape: list[int] | tuple[int, ...], dtype: Any
    ) -> None:
        """Binds input ``name`` to ``ptr`` (memory the caller keeps alive until the run ends).
        Refused for a fixed input (its address is recorded)."""
        if name in self.inputs:
            raise DetectorError(
                f"input {name} is bound for good (fixed_inputs): feed() copies into it",
                code="bad_argument",
            )
        self.binding.bind_input(name, self.device_type, self.device_id, dtype, list(shape), ptr)

    def feed(self, name: str, value: Any) -> None:
        """Gives input ``name`` this frame's values: a torch tensor on the device (a numpy array
        on the CPU) of the input's shape and type, copied into the fixed input, or bound by
        pointer and kept alive until the next feed."""
        fixed = self.inputs.get(name)
        if fixed is None:
            ptr = value.ctypes.data if self.device_type == "cpu" else value.data_ptr()
            self.bind_input(name, ptr, list(value.shape), self._np_dtype(value))
            self._fed[name] = value
        elif self.device_type == "cpu":
            np.copyto(fixed, value.reshape(fixed.shape))
        else:
            fixed.copy_(value.reshape(fixed.shape), non_blocking=True)

    def _np_dtype(self, value: Any) -> Any:
        if self.device_type == "cpu":
            return value.dtype.type
        return {v: k for k, v in _torch_dtypes().items()}[value.dtype]

    def run(self) -> list[Any]:
        """Runs the session on the bound inputs; returns the output buffers (the same objects
        every run: valid until the next run)."""
        self.session.run_with_iobinding(self.binding, self.run_options)
        if not self.outputs:  # the first run of a graph with symbolic output shapes
            shapes = [list(v.shape()) for v in self.binding.get_outputs()]
            self._allocate(shapes)
            self.session.run_with_iobinding(self.binding, self.run_options)
        return self.outputs

    def close(self) -> None:
        """Drops the binding and the session (ONNX Runtime frees their memory); the buffers
        stay valid as long as the caller holds them."""
        self._fed.clear()
        self.binding = None
        self.session = None


def _cuda_graph_enabled(session: Any) -> bool:
    """Whether ``session`` runs on the CUDA provider with ``enable_cuda_graph``."""
    try:
        opts = session.get_provider_options().get("CUDAExecutionProvider", {})
    except Exception:
        return False
    return str(opts.get("enable_cuda_graph", "0")) == "1"


def _torch_dtypes() -> dict[Any, Any]:
    import torch

    return {
        np.float32: torch.float32,
        np.float16: torch.float16,
        np.int64: torch.int64,
        np.int32: torch.int32,
        np.bool_: torch.bool,
    }


def _torch_dtype(dtype: Any) -> Any:
    return _torch_dtypes()[dtype]


def decode_rtdetr_torch(
    labels: Any,
    boxes: Any,
    scores: Any,
    *,
    score_threshold: float,
    frame_size: tuple[int, int],
    transform: tuple[float, float, float, float] | None = None,
) -> list[RawDetection]:
    """RT-DETR / D-FINE deploy outputs of one image (``labels [1, Q]``, ``boxes [1, Q, 4]`` xyxy
    in the pixels of the ``orig_target_sizes`` fed, ``scores [1, Q]``) → detections in frame
    pixels, the CPU tier's rules (``crates/detect`` ``decode_rtdetr``): strict threshold,
    negative labels dropped, ``transform`` (scale x, scale y, pad x, pad y) maps to the frame
    when the sizes fed were the model input's (letterbox; ``None`` = identity), clipped to the
    frame, empty boxes dropped, sorted by score (stable). Everything but the final list stays on
    the device."""
    import torch

    lab, box, sc = labels.reshape(-1), boxes.reshape(-1, 4).float(), scores.reshape(-1).float()
    if not (lab.shape[0] == sc.shape[0] == box.shape[0]):
        raise DetectorError(
            f"RT-DETR outputs disagree: {lab.shape[0]} labels, {sc.shape[0]} scores, "
            f"{box.shape[0]} boxes",
            code="model_mismatch",
        )
    keep = (sc > score_threshold) & (lab >= 0)
    lab, box, sc = lab[keep], box[keep], sc[keep]
    box, ok = _boxes_in_frame(box, transform, frame_size)
    lab, box, sc = lab[ok], box[ok], sc[ok]
    order = torch.sort(sc, descending=True, stable=True).indices
    return _raw_detections(lab[order], sc[order], box[order])


def _boxes_in_frame(
    box: Any, transform: tuple[float, float, float, float] | None, frame_size: tuple[int, int]
) -> tuple[Any, Any]:
    """``[n, 4]`` xyxy device boxes in model-input pixels → frame pixels (``transform`` = (scale
    x, scale y, pad x, pad y), ``None`` = identity), clipped to the frame; and which of them
    have an area (both decoders drop the rest)."""
    import torch

    if transform is not None:
        sx, sy, px, py = transform
        box = torch.stack(
            [
                (box[:, 0] - px) / sx,
                (box[:, 1] - py) / sy,
                (box[:, 2] - px) / sx,
                (box[:, 3] - py) / sy,
            ],
            1,
        )
    fw, fh = frame_size
    box = torch.stack(
        [
            box[:, 0].clamp(0, fw),
            box[:, 1].clamp(0, fh),
            box[:, 2].clamp(0, fw),
            box[:, 3].clamp(0, fh),
        ],
        1,
    )
    return box, (box[:, 2] > box[:, 0]) & (box[:, 3] > box[:, 1])


def _raw_detections(classes: Any, scores: Any, boxes: Any) -> list[RawDetection]:
    """Device class ids, scores and boxes → ``(class, score, x1, y1, x2, y2)`` rows on the host
    (one copy), in the order given."""
    import torch

    out = torch.cat([classes[:, None].float(), scores[:, None], boxes], 1).cpu()
    return [
        (int(r[0]), float(r[1]), float(r[2]), float(r[3]), float(r[4]), float(r[5]))
        for r in out.tolist()
    ]


def _nms_keep(boxes: Any, scores: Any, classes: Any, iou: float) -> Any:
    """Greedy per-class NMS on the device (torchvision's when present); returns kept indices,
    highest score first."""
    try:
        from torchvision.ops import batched_nms

        return batched_nms(boxes, scores, classes, iou)
    except Exception:  # torchvision missing or built for another torch: same rule in torch
        return greedy_nms_torch(boxes, scores, classes, iou)


def greedy_nms_torch(boxes: Any, scores: Any, classes: Any, iou: float) -> Any:
    """``torchvision.ops.batched_nms`` in plain torch, for installs without torchvision: the IoU
    matrix of the candidates is computed on their device, and only its N x N booleans (N = the
    candidates above threshold, tens) reach the host for the greedy pass."""
    import torch

    order = torch.sort(scores, descending=True, stable=True).indices
    b, c = boxes[order], classes[order]
    x1, y1, x2, y2 = b.unbind(1)
    area = (x2 - x1).clamp(min=0) * (y2 - y1).clamp(min=0)
    iw = (torch.minimum(x2[:, None], x2[None]) - torch.maximum(x1[:, None], x1[None])).clamp(min=0)
    ih = (torch.minimum(y2[:, None], y2[None]) - torch.maximum(y1[:, None], y1[None])).clamp(min=0)
    inter = iw * ih
    union = area[:, None] + area[None] - inter
    overlap = (inter / union.clamp(min=1e-12) > iou) & (c[:, None] == c[None])
    overlap = torch.triu(overlap, diagonal=1).cpu().numpy()  # N x N booleans, N = candidates
    keep: list[int] = []
    removed = np.zeros(len(order), bool)
    for i in range(len(order)):
        if removed[i]:
            continue
        keep.append(i)
        removed |= overlap[i]
    return order[torch.as_tensor(keep, device=order.device, dtype=torch.long)]


_ANCHORS: dict[tuple[Any, ...], Any] = {}


def _nanodet_anchors(
    input_size: tuple[int, int], strides: tuple[int, ...], device: Any
) -> tuple[Any, list[int]]:
    """The centre (x, y) and stride of every NanoDet anchor, all levels in output order, as one
    ``[n, 3]`` float tensor on ``device`` (made once per size and device), and each level's
    anchor count."""
    import torch

    key = (input_size, strides, str(device))
    iw, ih = input_size
    counts = [math.ceil(iw / s) * math.ceil(ih / s) for s in strides]
    if key not in _ANCHORS:
        rows = []
        for s in strides:
            cols, n = math.ceil(iw / s), math.ceil(iw / s) * math.ceil(ih / s)
            i = torch.arange(n, device=device)
            cx = ((i % cols).float() + 0.5) * s
            cy = (torch.div(i, cols, rounding_mode="floor").float() + 0.5) * s
            rows.append(torch.stack([cx, cy, torch.full_like(cx, float(s))], 1))
        _ANCHORS[key] = torch.cat(rows)
    return _ANCHORS[key], counts


def decode_nanodet_torch(
    outputs: list[Any],
    *,
    input_size: tuple[int, int],
    num_classes: int,
    transform: tuple[float, float, float, float],
    frame_size: tuple[int, int],
    strides: tuple[int, ...] = (8, 16, 32),
    reg_max: int = 10,
    score_threshold: float = 0.35,
    nms_iou: float = 0.5,
) -> list[RawDetection]:
    """NanoDet's outputs (device tensors ``[1, n, C]`` scores and ``[1, n, 4*(reg_max+1)]``
    boxes per stride) → detections in frame pixels, the same rules as the CPU tier's decoder
    (strict threshold, DFL expectation, clip, drop empty boxes, per-class NMS, by score).

    One pass over every level's anchors at once: the candidates above the threshold are found
    with one device-to-host wait, their boxes decoded and mapped together, boxes left empty by
    the clip dropped with the final rows (an empty box overlaps nothing, so NMS is the same),
    and only the final rows are copied to the host."""
    import torch

    bins = reg_max + 1
    anchors, counts = _nanodet_anchors(input_size, tuple(strides), outputs[0].device)
    by_level: dict[int, dict[str, Any]] = {}
    for t in outputs:
        if t.dim() != 3 or t.shape[0] != 1 or int(t.shape[1]) not in counts:
            continue
        n, cols = int(t.shape[1]), int(t.shape[2])
        key = "scores" if cols == num_classes else "boxes" if cols == 4 * bins else None
        if key is not None:
            by_level.setdefault(counts.index(n), {})[key] = t[0]
    if any(len(by_level.get(k, {})) != 2 for k in range(len(strides))):
        raise DetectorError(
            f"NanoDet outputs do not match: expected [1, n, {num_classes}] and [1, n, {4 * bins}] "
            f"for n in {counts}, got {[tuple(t.shape) for t in outputs]}",
            code="model_mismatch",
        )
    sc = torch.cat([by_level[k]["scores"] for k in range(len(strides))]).float()
    bx = torch.cat([by_level[k]["boxes"] for k in range(len(strides))])
    best, cls = sc.max(dim=1)
    idx = torch.nonzero(best > score_threshold).flatten()  # the one wait for the candidates
    if idx.numel() == 0:
        return []
    a = anchors[idx]
    prob = torch.softmax(bx[idx].float().reshape(-1, 4, bins), dim=-1)
    dist = (prob * torch.arange(bins, device=bx.device, dtype=prob.dtype)).sum(-1) * a[:, 2:3]
    boxes = torch.stack(
        [a[:, 0] - dist[:, 0], a[:, 1] - dist[:, 1], a[:, 0] + dist[:, 2], a[:, 1] + dist[:, 3]], 1
    )
    scores, classes = best[idx], cls[idx]
    boxes, ok = _boxes_in_frame(boxes, transform, frame_size)
    scores = torch.where(ok, scores, torch.full_like(scores, -1.0))  # dropped with the rows
    keep = _nms_keep(boxes, scores, classes, nms_iou)
    keep = keep[torch.sort(scores[keep], descending=True, stable=True).indices]
    return [r for r in _raw_detections(classes[keep], scores[keep], boxes[keep]) if r[1] >= 0]


class GpuZeroCopyDetector(Detector):
    """A NanoDet or RT-DETR ONNX model on the GPU, fed by CUDA frames without a host copy.

    Args:
        manifest: The skill manifest (engine ``nanodet_onnx`` or ``rtdetr_onnx``; runtime
            ``tensorrt`` selects ONNX Runtime's TensorRT provider).
        weights: Override of the manifest's model file.
        device: CUDA device ordinal.
        engine: ``auto`` (the first of :data:`AUTO_ENGINES` that runs here, see
            :func:`auto_engine`), ``onnxruntime`` or ``torch``.
        fp16: Convolutions and matrix products in half precision (the torch engine, through
            autocast; ``auto`` then means torch). ONNX Runtime's CUDA provider runs the model as
            exported; its TensorRT provider takes the manifest's ``fp16`` instead.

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
        fp16: bool = False,
    ):
        super().__init__(manifest)
        self._closed = False
        self.fp16 = False
        self.why = ""  # which engine runs and why (set with the engine)
        self.engine_cache: Path | None = None  # the TensorRT engine folder, where TensorRT runs
        if manifest.resolved_engine not in _GPU_ENGINES:
            raise DetectorError(
                f"{manifest.name}: the GPU tier post-processes NanoDet and RT-DETR only "
                f"(engine {manifest.resolved_engine}); use the CPU tier",
                code="tier_unavailable",
            )
        tensorrt = manifest.runtime == "tensorrt"
        if tensorrt:
            if engine == "torch":
                raise DetectorError(
                    f"{manifest.name}: runtime tensorrt runs on ONNX Runtime's TensorRT "
                    "provider, not the torch engine",
                    code="engine_unavailable",
                )
            require_tensorrt()  # before any GPU work: the refusal needs no device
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
        self.pre = _native.GpuPreprocessor(pre.native(self.input_size), "float32", device)
        import torch

        # One stream for the kernel, the engine and the decoding: ordered without a device sync.
        self.stream = torch.cuda.Stream(device)
        self._sizes: dict[tuple[int, int], Any] = {}
        self._ort: OrtIoBinding | None = None
        self._graph: Any = None
        if tensorrt:
            self._init_ort(["TensorrtExecutionProvider"], fp16=bool(manifest.fp16))
        else:
            if fp16 and engine == "onnxruntime":
                raise DetectorError(
                    f"{manifest.name}: fp16 runs on the torch engine; ONNX Runtime's CUDA "
                    "provider runs the model as exported (fp32)",
                    code="engine_unavailable",
                )
            if engine != "auto":
                chosen, reason = engine, "asked for"
            elif fp16:
                chosen, reason = "torch", "fp16 asked for (the torch engine's)"
            else:
                chosen, reason = auto_engine()
            self.fp16 = fp16
            if chosen == "onnxruntime":
                providers = ort_gpu_providers()
                self._init_ort([p for p in providers if p == "CUDAExecutionProvider"] or providers)
            else:
                self._init_torch()
            self.why = f"{reason}: {self.why}"
        #: Record each frame's stages (CUDA events, host clock) into :attr:`timings`.
        self.profile = False
        self.timings: dict[str, float] = {}
        self._marks: list[tuple[str, Any, int]] = []

    # --- engines -------------------------------------------------------------------------
    def _init_ort(self, providers: list[str], *, fp16: bool = False) -> None:
        stream = self.stream.cuda_stream
        graph_refused: str | None = None
        if providers and providers[0] == "CUDAExecutionProvider":
            try:
                made = ort_device_session(
                    self.weights, providers, device=self.device, stream=stream, cuda_graph=True
                )
            except DetectorError as e:
                graph_refused = str(e)
                log.info("%s: %s; running without a CUDA graph", self.weights.name, e)
        if providers[:1] != ["CUDAExecutionProvider"] or graph_refused is not None:
            made = ort_device_session(
                self.weights, providers, device=self.device, stream=stream, fp16=fp16
            )
        active = made.session.get_providers()
        self._ort = OrtIoBinding(made.session, "cuda", self.device, fixed_inputs=True)
        if self._ort.graph:
            self._warm_ort()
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

    def _warm_ort(self) -> None:
        """Runs the CUDA-graph session until ONNX Runtime has recorded its graph (its first
        runs are plain), here at load rather than on the first frames."""
        import torch

        eng = self._ort
        assert eng is not None
        with torch.cuda.stream(self.stream):
            for _ in range(3):
                eng.run()
        self.stream.synchronize()

    def _init_torch(self) -> None:
        import torch

        from openral.detectors.torch_onnx import TorchOnnxGraph

        if not torch.cuda.is_available():
            raise GpuError("torch has no CUDA here: the torch engine of the GPU tier needs it")
        w, h = (int(v) for v in self.input_size)
        shapes = {"images": (1, 3, h, w), "orig_target_sizes": (1, 2)} if self.rtdetr else None
        with torch.cuda.stream(self.stream):
            self._graph = TorchOnnxGraph(
                self.weights, f"cuda:{self.device}", input_shapes=shapes, fp16=self.fp16
            )
        half = ", fp16" if self.fp16 else ""
        self.engine_name = f"torch {torch.__version__} (CUDA, {self._graph.capture}{half})"
        self.why = (
            "the ONNX graph runs as torch operators on the device tensor through DLPack, "
            f"captured as a {self._graph.capture}"
        )

    def _stream(self) -> Any:
        """The stream the kernel, the engine and the decoding run on (ours, a torch stream
        object, which the native layer reads the handle from)."""
        return self.stream

    def _target_sizes(self, width: int, height: int) -> Any:
        """RT-DETR's ``orig_target_sizes`` on the device, one small tensor per frame size
        (made once): the frame's (w, h) for stretch, the model input's for letterbox."""
        import torch

        key = (
            (int(self.input_size[0]), int(self.input_size[1]))
            if self.letterbox
            else (width, height)
        )
        t = self._sizes.get(key)
        if t is None:
            t = torch.tensor([list(key)], dtype=torch.int64, device=f"cuda:{self.device}")
            self._sizes[key] = t
        return t

    def _infer(self, x: Any, width: int = 0, height: int = 0) -> list[Any]:
        """The engine on the model input ``x`` (a torch tensor on our device: the kernel's
        tensor through DLPack, or, in the copy-path bench, an uploaded one), on our stream."""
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
        if self.rtdetr:
            names = self._ort.output_names if self._ort is not None else self._graph.output_names
            out = dict(zip(names, outputs, strict=True))
            return decode_rtdetr_torch(
                out["labels"],
                out["boxes"],
                out["scores"],
                score_threshold=self.score_threshold,
                frame_size=(width, height),
                transform=self.pre.transform_for(width, height) if self.letterbox else None,
            )
        return decode_nanodet_torch(
            outputs,
            input_size=(int(self.input_size[0]), int(self.input_size[1])),
            num_classes=len(self.labels),
            transform=self.pre.transform_for(width, height),
            frame_size=(width, height),
            score_threshold=self.score_threshold,
            nms_iou=self.nms_iou,
        )

    def _mark(self, stage: str) -> None:
        """With :attr:`profile` on, records a CUDA event for ``stage`` on our stream and the
        host's clock (``time.perf_counter_ns``)."""
        if self.profile:
            import torch

            ev = torch.cuda.Event(enable_timing=True)
            ev.record(self.stream)
            self._marks.append((stage, ev, time.perf_counter_ns()))

    def _run(self, tensor: _native.DeviceTensor, width: int, height: int) -> list[RawDetection]:
        import torch

        with torch.cuda.stream(self.stream):
            self._mark("kernel")
            outs = self._infer(torch.from_dlpack(tensor), width, height)
            self._mark("engine")
            boxes = self._decode(outs, width, height)  # copies the detections: waits on our stream
            self._mark("decode")
        tensor.release_frame()
        return boxes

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
        if isinstance(frame, CudaFrame):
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
        self._sizes.clear()
        self.pre = None  # type: ignore[assignment]
        torch.cuda.synchronize(self.device)
        torch.cuda.empty_cache()

    def __repr__(self) -> str:
        build = "closed" if self._closed else self.pre.build
        return f"GpuZeroCopyDetector({self.model_id}, {self.engine_name}, {build})"

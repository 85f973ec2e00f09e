"""ONNX Runtime on the GPU for the zero-copy tier: which providers exist, the session on our CUDA
stream (TensorRT's engine cached per model, GPU and TensorRT version), and IoBinding on buffers
allocated once.

:class:`~openral.detectors.gpu.GpuZeroCopyDetector` runs its ONNX Runtime engine through these;
the benchmarks and tests use them directly.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import logging
import os
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from openral import _native
from openral.errors import DetectorError

__all__ = [
    "GPU_PROVIDERS",
    "TENSORRT_HINT",
    "OrtDeviceSession",
    "OrtIoBinding",
    "ort_device_session",
    "ort_gpu_providers",
    "require_tensorrt",
    "tensorrt_cache_dir",
    "torch_dtype",
]

log = logging.getLogger("openral.detectors.gpu")

#: How to get ONNX Runtime's TensorRT provider (the gpu and tensorrt extras).
TENSORRT_HINT = (
    "pip install 'openral[gpu,tensorrt]' (onnxruntime-gpu with TensorRT 10; not together with "
    "the cpu extra's onnxruntime)"
)

#: The ONNX Runtime execution providers that read the device tensor, preferred first.
GPU_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider")


def ort_gpu_providers() -> list[str]:
    """The CUDA/TensorRT execution providers the installed ``onnxruntime`` package offers."""
    try:
        import onnxruntime as ort
    except Exception:
        return []
    return [p for p in ort.get_available_providers() if p in GPU_PROVIDERS]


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
    names no GPU provider first, or ONNX Runtime puts the session on another one."""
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

    Outputs are bound to buffers this object allocates once and that every run writes again: at
    the shapes the session declares, where the inputs fix them (with ``fixed_inputs``, a symbolic
    dimension an input shares, such as a dynamic batch ``N``, is the input's 1), else at the
    first run's shapes. A CUDA-graph session needs them bound before its first run (the replay
    writes where the recording did), so one whose outputs the inputs do not fix is refused.
    Inputs are either bound by pointer to memory the caller owns (:meth:`bind_input`, or
    :meth:`feed` with a tensor), or, with ``fixed_inputs``, allocated here once too and bound for
    good, :meth:`feed` copying each frame's values into them on the stream: what a session recorded
    as a CUDA graph needs, since its replay reads the addresses it recorded. On a CUDA device the
    buffers are torch tensors and the session's stream is the caller's (the provider option
    ``user_compute_stream``); on ``device_type="cpu"`` they are numpy arrays and the calls are the
    same (so the binding code runs in tests on any host).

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

    Raises:
        DetectorError: code ``engine_unavailable`` for a CUDA-graph session whose outputs the
            inputs do not fix (see above); ``model_mismatch`` for a type it does not bind.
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
        # What the inputs fix of the outputs' symbolic dimensions ("N" of a dynamic batch): the
        # inputs allocated here have their symbolic dimensions as 1.
        known: dict[str, int] = {}
        if fixed_inputs:
            for i in session.get_inputs():
                shape = [d if isinstance(d, int) and d > 0 else 1 for d in i.shape]
                known |= {d: 1 for d in i.shape if isinstance(d, str) and d}
                buf, ptr = self._alloc(self._dtype(i), shape)
                self.binding.bind_input(i.name, device_type, device_id, self._dtype(i), shape, ptr)
                self.inputs[i.name] = buf
        shapes = [[d if isinstance(d, int) and d > 0 else known.get(d) for d in o.shape]
                  for o in session.get_outputs()]  # fmt: skip
        unresolved = [n for n, s in zip(self.output_names, shapes, strict=True) if None in s]
        if not unresolved:
            self._allocate([[int(d) for d in s if d is not None] for s in shapes])
        elif self.graph:
            # A replay writes where the recording wrote: outputs that ONNX Runtime allocated on
            # a first run and we bound anew afterwards would stay zero (seen on the H200 with the
            # bundled NanoDet's dynamic batch before its "N" was taken from the input).
            raise DetectorError(
                f"outputs {unresolved} have dimensions the inputs do not fix, so their buffers "
                "cannot be bound before ONNX Runtime records its CUDA graph",
                code="engine_unavailable",
            )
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

        buf = torch.zeros(shape, dtype=torch_dtype(dtype), device=f"cuda:{self.device_id}")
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


def torch_dtype(dtype: Any) -> Any:
    """The torch dtype of a numpy scalar type (float32, float16, int64, int32, bool)."""
    return _torch_dtypes()[dtype]

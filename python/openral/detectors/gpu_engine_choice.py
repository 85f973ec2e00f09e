"""Which engine the zero-copy GPU tier runs, in which precision, and whether it can run here.

:func:`gpu_tier_unavailable` says why the tier cannot run (``None`` where it can);
:func:`auto_engine` picks the fastest engine installed from the engine table's
:attr:`~openral.engines.EngineSpec.gpu_engines`; :func:`choose_engine` and :func:`precision`
turn a detector's arguments and its manifest into the engine, fp16 and channels-last it runs,
with the reasons :attr:`~openral.detectors.gpu.GpuZeroCopyDetector.why` gives.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

from openral import _native
from openral.detectors.gpu_session import ort_gpu_providers
from openral.engines import ENGINES, engine_spec
from openral.errors import DetectorError, GpuError
from openral.schemas import DetectorManifest

__all__ = [
    "Engine",
    "auto_engine",
    "choose_engine",
    "gpu_tier_unavailable",
    "precision",
    "precision_tag",
]

GPU_ENGINES = tuple(e.name for e in ENGINES if "GPU_ZERO_COPY" in e.tiers)
"""The engines with a zero-copy GPU tier (their decoders run on the device)."""

Engine = Literal["auto", "torch", "onnxruntime"]


def gpu_tier_unavailable(engine: str = "nanodet_onnx") -> str | None:
    """``None`` when the zero-copy tier can run ``engine`` here, else why not (one line)."""
    if engine not in GPU_ENGINES:
        have = " and ".join(e.title for e in ENGINES if e.name in GPU_ENGINES)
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
        auto_engine(engine_spec(engine).gpu_engines)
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


def auto_engine(
    order: Sequence[Literal["torch", "onnxruntime"]],
) -> tuple[Literal["torch", "onnxruntime"], str]:
    """The engine ``engine="auto"`` runs here, and why (one line): the first of ``order`` (the
    engine table's :attr:`~openral.engines.EngineSpec.gpu_engines`, fastest first as measured)
    that can run on this host.

    Raises:
        DetectorError: none of them can run here (code ``engine_unavailable``, saying why).
    """
    from openral.detectors.torch_onnx import torch_onnx_available

    missing: list[str] = []
    for name in order:
        if name == "torch":
            why = torch_onnx_available() or _torch_cuda_missing()
        else:
            why = None if ort_gpu_providers() else "ONNX Runtime here has no CUDA provider"
        if why is None:
            first = "the fastest" if name == order[0] else "the next fastest"
            skipped = f" ({'; '.join(missing)})" if missing else ""
            return name, f"auto: {name} is {first} engine of {list(order)} here{skipped}"
        missing.append(f"{name}: {why}")
    raise DetectorError(
        f"no GPU engine can run here ({'; '.join(missing)})", code="engine_unavailable"
    )


def choose_engine(
    manifest: DetectorManifest, engine: Engine, fp16: bool | None, max_batch: int
) -> tuple[Literal["torch", "onnxruntime"], str]:
    """The engine the GPU tier runs (not TensorRT) and why, before any GPU work. ``fp16``:
    asked for (``True``), refused (``False``) or the manifest's (``None``, which never picks
    the engine: see :func:`precision`).

    Raises:
        DetectorError: ``engine_unavailable`` for fp16 or a batch asked of ONNX Runtime, or
            when no engine of ``auto`` can run here.
    """
    for wanted, what in ((fp16 is True, "fp16"), (max_batch > 1, "a batch")):
        if wanted and engine == "onnxruntime":
            raise DetectorError(
                f"{manifest.name}: {what} runs on the torch engine; ONNX Runtime's CUDA "
                "provider runs the model as exported (fp32, one fixed shape)",
                code="engine_unavailable",
            )
    if engine != "auto":
        return engine, "asked for"
    if fp16:
        return "torch", "fp16 asked for (the torch engine's)"
    if max_batch > 1:
        return "torch", f"max_batch {max_batch} (the torch engine's)"
    return auto_engine(manifest.engine_spec.gpu_engines)


def precision(
    manifest: DetectorManifest,
    engine: Literal["torch", "onnxruntime", "tensorrt"],
    fp16: bool | None,
    channels_last: bool | None,
) -> tuple[bool, bool, str]:
    """Whether the chosen ``engine`` runs in half precision and with channels-last
    convolutions, and what :attr:`~GpuZeroCopyDetector.why` adds about it.

    ``None`` takes the defaults: half precision where the manifest says its model's detections
    hold there (``fp16: true``; the bundled NanoDet's: IoU >= 0.9989 against fp32 on every
    photo, 0.9795 against the CPU tier on live NV12 frames as fp32 gives, H100 2026-12-25),
    channels-last wherever the torch engine runs fp16 (the fastest configuration measured:
    ``bench.gpu.engines``, ``bench.gpu.end_to_end``). ONNX Runtime's CUDA provider runs the
    model as exported (fp32); its TensorRT provider builds its engine in the manifest's
    precision, whatever ``fp16`` asks.
    """
    torch_engine = engine == "torch"
    if engine == "tensorrt":
        half = bool(manifest.fp16)
    else:
        half = (bool(manifest.fp16) if fp16 is None else fp16) and torch_engine
    cl = (half if channels_last is None else channels_last) and torch_engine
    notes = []
    if engine == "tensorrt" and fp16 is not None and fp16 != manifest.fp16:
        notes.append("fp16 is the manifest's on TensorRT (its engine is built for it)")
    if engine == "onnxruntime" and fp16 is None and manifest.fp16:
        notes.append("the manifest's fp16 applies to the torch engine only (this runs fp32)")
    if channels_last and not torch_engine:
        notes.append("channels_last was asked for: it applies to the torch engine only")
    return half, cl, "".join(f"; {n}" for n in notes)


def precision_tag(fp16: bool, channels_last: bool) -> str:
    """How engine names and tier reasons say a precision: ``fp16, channels-last``, ``fp16``,
    ``channels-last`` or nothing (fp32 NCHW)."""
    return ", ".join(t for t, on in (("fp16", fp16), ("channels-last", channels_last)) if on)

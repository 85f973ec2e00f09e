"""The engine table: every detector engine openral runs, one :class:`EngineSpec` entry each.

An engine is a model family with its decoder: NanoDet and RT-DETR (ONNX graphs the Rust core
runs and decodes), OmDet-Turbo (transformers, in this process) and the LocateAnything grounding
VLM (its own venv, over ZMQ). The manifest schema (``detector.engine``, ``output_format`` and the
rules between them and the other fields), tier selection (:func:`openral.detectors.select_tier`),
the default rate of a detector's branch, the palette's wording, ``openral doctor`` and
``openral skills list`` read these entries; none of them spells an engine's name. Adding an
engine is adding an entry here (and, for one the Rust core decodes, its entry in
``crates/detect/src/engine.rs``), plus the code that runs it.

Why these facts live in Python: each is used by Python alone. The manifest fields are pydantic's,
the tiers and their reasons are the detector factory's, the rate is the consumer loop's and the
wording is the palette's and the CLI's. What the Rust core needs to run a model — which decoder,
the graph's inputs and outputs, the default preprocessing — lives in Rust
(``crates/detect/src/engine.rs``, the ``Engine`` table), which knows only the engines it
decodes; ``openral._native.onnx_engines()`` gives its names and output formats, and the tests
check that the entries here with ``native=True`` are exactly those. This module imports nothing
of openral, so ``openral.schemas`` stays importable without the native module.

Example:
    >>> engine_spec("vlm_sidecar").tiers, engine_spec("vlm_sidecar").default_max_fps
    (('VLM_SIDECAR',), 0.5)
    >>> [e.name for e in implied_engines("pytorch")]
    ['zeroshot_hf']
    >>> names_where(lambda e: e.vocabulary == "query")
    'vlm_sidecar'
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

__all__ = [
    "DETECTOR_RUNTIMES",
    "ENGINES",
    "ENGINE_NAMES",
    "GPU_ONLY_RUNTIMES",
    "OUTPUT_FORMATS",
    "DetectorRuntime",
    "EngineSpec",
    "TierName",
    "engine_spec",
    "implied_engines",
    "names_where",
    "tiers_for",
]

DetectorRuntime = Literal["onnx", "tensorrt", "pytorch"]
"""What runs a model: ONNX Runtime (CPU or CUDA), its TensorRT provider, or torch."""

DETECTOR_RUNTIMES: tuple[DetectorRuntime, ...] = ("onnx", "tensorrt", "pytorch")

#: Runtimes that exist only on a GPU: a model on one never falls back to the CPU tier.
GPU_ONLY_RUNTIMES: frozenset[DetectorRuntime] = frozenset({"tensorrt"})

TierName = Literal["GPU_ZERO_COPY", "CPU_ONNX", "ZEROSHOT_HF", "VLM_SIDECAR"]
"""A :class:`openral.detectors.DetectorTier` value (the enum is the detectors' own)."""


@dataclass(frozen=True)
class EngineSpec:
    """One engine: what the rest of openral needs to know about it.

    Attributes:
        name: Its name in a manifest's ``detector.engine`` (and in results' ``engine``).
        title: The model family, as messages name it.
        runtimes: The manifest ``runtime`` values it runs on.
        output_format: The ``detector.output_format`` it decodes (one per engine).
        implied: Whether a manifest gets it without naming it: ``runtime`` and
            ``output_format`` pick it (see :func:`openral.schemas.resolve_engine`).
        tiers: Where it can run, in order of preference.
        default_max_fps: Frames per second its branch gets unless the manifest or goal says.
        native: Whether the Rust core runs and decodes it: one ONNX file, a ``preprocessing``
            block (frame to tensor in Rust or the GPU kernel). Otherwise the model's own
            processor prepares frames.
        vocabulary: ``fixed`` (class labels), ``open`` (text labels, fixed when it loads) or
            ``query`` (free text changed at run time by ``SetDetectorQuery``: it needs a
            ``default_query`` instead of labels).
        sidecar: Whether it runs in a sidecar process (``sidecar`` settings apply).
        scoreless: Whether its model may emit no scores (``scores: none``).
        runs: For a single-tier engine, how it runs, as the tier's reason says it.
        on_cuda: Added to :attr:`runs` on a host with a CUDA driver.
        on_cpu: Added to :attr:`runs` on a host without one.
        gpu_engines: For an engine with the GPU tier, what runs its graph there, fastest first
            as measured (``python -m bench.gpu.engines``, bench/RESULTS.md) in the way the GPU
            tier runs them by default (ONNX Runtime without its CUDA graph, which is opt-in):
            ``engine="auto"`` takes the first one that runs on the host.
    """

    name: str
    title: str
    runtimes: tuple[DetectorRuntime, ...]
    output_format: str
    implied: bool
    tiers: tuple[TierName, ...]
    default_max_fps: float
    native: bool
    vocabulary: Literal["fixed", "open", "query"] = "fixed"
    sidecar: bool = False
    scoreless: bool = False
    runs: str = ""
    on_cuda: str = ""
    on_cpu: str = ""
    gpu_engines: tuple[Literal["torch", "onnxruntime"], ...] = ()

    @property
    def open_vocabulary(self) -> bool:
        """Whether its vocabulary is text (``open`` or ``query``)."""
        return self.vocabulary != "fixed"

    @property
    def retargetable(self) -> bool:
        """Whether ``SetDetectorQuery`` can change what it looks for."""
        return self.vocabulary == "query"


def _native_engine(
    name: str,
    title: str,
    output_format: str,
    gpu_engines: tuple[Literal["torch", "onnxruntime"], ...],
) -> EngineSpec:
    """An engine the Rust core runs and decodes: an ONNX graph on ONNX Runtime or TensorRT,
    implied by its output format, GPU tier first, at 5 frames per second by default."""
    return EngineSpec(
        name=name,
        title=title,
        runtimes=("onnx", "tensorrt"),
        output_format=output_format,
        implied=True,
        tiers=("GPU_ZERO_COPY", "CPU_ONNX"),
        default_max_fps=5.0,
        native=True,
        gpu_engines=gpu_engines,
    )


ENGINES: tuple[EngineSpec, ...] = (
    # H100, 2026-12-24: torch's CUDA graph 1.58 ms p50, ONNX Runtime 1.92 ms. ONNX Runtime's own
    # CUDA graph (1.38 ms) is opt-in (GpuZeroCopyDetector's ort_cuda_graph): it records in CUDA's
    # global capture mode, which stopped a CUDA camera bus streaming in the same process.
    _native_engine("nanodet_onnx", "NanoDet", "nanodet_dfl", ("torch", "onnxruntime")),
    # H200, 2026-12-24, the seeded RT-DETR fixture at 640: torch's CUDA graph 1.88 ms p50;
    # ONNX Runtime 4.86 ms (its CUDA graph cannot record the model)
    _native_engine("rtdetr_onnx", "RT-DETR", "rtdetr_deploy", ("torch", "onnxruntime")),
    EngineSpec(
        name="zeroshot_hf",
        title="OmDet-Turbo",
        runtimes=("pytorch",),
        output_format="hf_zeroshot",
        implied=True,
        tiers=("ZEROSHOT_HF",),
        default_max_fps=2.0,
        native=False,
        vocabulary="open",
        runs="runs OmDet-Turbo in process",
        on_cuda=" on CUDA",
        on_cpu=" on the CPU",
    ),
    EngineSpec(
        name="vlm_sidecar",
        title="LocateAnything",
        runtimes=("pytorch",),
        output_format="grounding_text",
        implied=False,  # a grounding VLM is a deliberate choice: never implied, always named
        tiers=("VLM_SIDECAR",),
        default_max_fps=0.5,
        native=False,
        vocabulary="query",
        sidecar=True,
        scoreless=True,
        runs="runs in its own venv over ZMQ",
        on_cpu=" (its NF4 model needs a CUDA GPU, which this host lacks)",
    ),
)
"""Every engine, in the order manifests' enums list them."""

ENGINE_NAMES: tuple[str, ...] = tuple(e.name for e in ENGINES)
OUTPUT_FORMATS: tuple[str, ...] = tuple(e.output_format for e in ENGINES)

_BY_NAME: dict[str, EngineSpec] = {e.name: e for e in ENGINES}


def engine_spec(name: str) -> EngineSpec:
    """The entry of engine ``name``.

    Raises:
        KeyError: No engine has that name (a validated manifest always names one).
    """
    return _BY_NAME[name]


def implied_engines(runtime: str) -> list[EngineSpec]:
    """The engines a manifest on ``runtime`` may get without naming one."""
    return [e for e in ENGINES if e.implied and runtime in e.runtimes]


def names_where(predicate: Callable[[EngineSpec], bool], sep: str = " or ") -> str:
    """The names of the engines ``predicate`` holds for, joined for a message."""
    return sep.join(e.name for e in ENGINES if predicate(e))


def tiers_for(spec: EngineSpec, runtime: str) -> tuple[TierName, ...]:
    """The tiers ``spec`` can get on ``runtime``: a GPU-only runtime keeps only the GPU tier."""
    if runtime in GPU_ONLY_RUNTIMES:
        return tuple(t for t in spec.tiers if t == "GPU_ZERO_COPY")
    return spec.tiers

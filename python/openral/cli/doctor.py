"""``openral doctor``: what this host offers the perception bus, and what each skill would get."""

from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from openral.detectors import select_tier
from openral.detectors.onnx import find_onnxruntime_library, load_onnxruntime
from openral.errors import DetectorError, GpuError
from openral.nvrtc import nvrtc_info
from openral.platform import GST_ELEMENTS, Platform, detect_platform
from openral.schemas import DetectorManifest
from openral.skills import SkillRegistry

__all__ = ["RuntimeReport", "doctor", "nvdec_report", "onnxruntime_report"]

#: The distributions that install the ``onnxruntime`` folder (the extra that brings each).
_ORT_DISTRIBUTIONS = {"onnxruntime": "cpu", "onnxruntime-gpu": "gpu"}


@dataclass
class RuntimeReport:
    """Which ONNX Runtime this environment has, as ``openral doctor`` prints it.

    Attributes:
        packages: Installed distributions that provide the ``onnxruntime`` folder, with versions
            (more than one is a broken install: they overwrite each other's files).
        library: The ``libonnxruntime.so`` the CPU tier loads (``$ORT_DYLIB_PATH`` wins).
        version: The version that library reports once loaded.
        providers: The execution providers of the Python ``onnxruntime`` module.
        native_providers: The providers the loaded library reports to the Rust side.
        problem: Why no runtime can be loaded, with the install hint; ``None`` when one can.
    """

    packages: dict[str, str] = field(default_factory=dict)
    library: str | None = None
    version: str | None = None
    providers: list[str] = field(default_factory=list)
    native_providers: list[str] = field(default_factory=list)
    problem: str | None = None


def _ort_distributions() -> dict[str, str]:
    found: dict[str, str] = {}
    for dist in importlib.metadata.packages_distributions().get("onnxruntime", []):
        name = dist.lower()
        try:
            found[name] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:  # a stale .dist-info without files
            continue
    return found


def onnxruntime_report() -> RuntimeReport:
    """Probes the installed ONNX Runtime: the package, the library the CPU tier loads (it is
    loaded here, as the CPU tier would), its version and its providers."""
    r = RuntimeReport(packages=_ort_distributions())
    try:
        r.library = str(find_onnxruntime_library())
        info = load_onnxruntime()
    except DetectorError as e:
        r.problem = str(e)
        return r
    r.version = str(info.get("version"))
    r.native_providers = [str(p) for p in info.get("providers", [])]
    try:
        import onnxruntime

        r.providers = list(onnxruntime.get_available_providers())
    except Exception as e:  # the library loads from $ORT_DYLIB_PATH, the module may be absent
        r.problem = f"the onnxruntime Python module does not import ({type(e).__name__}: {e})"
    return r


def _print_runtime(console: Console, r: RuntimeReport) -> None:
    pkgs = ", ".join(
        f"{n} {v} (openral[{_ORT_DISTRIBUTIONS.get(n, '?')}])" for n, v in r.packages.items()
    )
    console.print(f"[bold]ONNX Runtime package[/bold] {escape(pkgs) or '[dim]none[/dim]'}")
    if len(r.packages) > 1:
        console.print(
            "  [red]both runtimes are installed[/red]: they share one onnxruntime folder and "
            "overwrite each other; `pip uninstall -y onnxruntime onnxruntime-gpu`, then install "
            "one extra"
        )
    if r.library is not None:
        console.print(
            f"[bold]ONNX Runtime library[/bold] {escape(r.library)} (version {r.version})"
        )
    if r.providers:
        console.print(f"[bold]ONNX Runtime providers[/bold] {', '.join(r.providers)}")
    if r.native_providers and r.native_providers != r.providers:
        console.print(f"  as the loaded library reports them: {', '.join(r.native_providers)}")
    if r.problem is not None:
        console.print(f"[bold]ONNX Runtime[/bold] [yellow]{escape(r.problem)}[/yellow]")


def nvdec_report(p: Platform) -> str:
    """One line: which NVDEC decoders GStreamer registered and what a CUDA bus decodes each
    stream kind with (NVDEC keeps the frames on the GPU; a CPU decoder is the fallback, its
    frames uploaded).

    Example:
        >>> nvdec_report(Platform("1.22", {}, None, cuda_bus_decoders={"H.264": "avdec_h264"}))
        'none: a CUDA bus decodes on the CPU and uploads each frame (H.264: avdec_h264)'
        >>> print(nvdec_report(Platform("1.22", {}, None, cuda_decoders=["nvh264dec"],
        ...     cuda_bus_decoders={"H.264": "nvh264dec", "H.265": "avdec_h265"})))
        ... # doctest: +NORMALIZE_WHITESPACE
        nvh264dec (a CUDA bus decodes H.264 with nvh264dec, frames stay on the GPU;
        H.265 with avdec_h265 on the CPU)
    """
    choice = p.cuda_bus_decoders
    if not p.cuda_decoders:
        cpu = ", ".join(f"{k}: {d or 'no decoder installed'}" for k, d in choice.items())
        return "none: a CUDA bus decodes on the CPU and uploads each frame" + (
            f" ({cpu})" if cpu else ""
        )
    on_gpu = [f"{k} with {d}" for k, d in choice.items() if d in p.cuda_decoders]
    on_cpu = [f"{k} with {d or 'nothing'} on the CPU" for k, d in choice.items()
              if d not in p.cuda_decoders]  # fmt: skip
    said = "a CUDA bus decodes " + ", ".join(on_gpu) + ", frames stay on the GPU"
    if not on_gpu:
        said = "a CUDA bus decodes no video stream on them"
    return f"{', '.join(p.cuda_decoders)} ({'; '.join([said, *on_cpu])})"


def doctor(
    config: Annotated[
        Path | None,
        typer.Option("--config", help="Also check this robot file and start each of its cameras"),
    ] = None,
) -> None:
    """Report GStreamer, its elements, the CUDA driver, ONNX Runtime and optional packages."""
    console = Console()
    p = detect_platform()
    console.print(f"[bold]GStreamer[/bold] {p.gstreamer}")
    t = Table("group", "element", "available", title="GStreamer elements")
    for group, names in GST_ELEMENTS.items():
        for n in names:
            t.add_row(group, n, "[green]yes[/green]" if p.elements[n] else "[dim]no[/dim]")
    console.print(t)
    if p.has_cuda:
        console.print(f"[bold]CUDA driver[/bold] {p.cuda_driver}")
        for d in p.cuda_devices:
            cc = f"{d.compute_capability[0]}.{d.compute_capability[1]}"
            console.print(f"  GPU {d.index}: {d.name}, compute {cc}, {d.total_memory_mb} MiB")
    else:
        console.print(f"[bold]CUDA[/bold] [dim]{p.cuda_error}[/dim]")
    try:
        nv = nvrtc_info()
        archs = ", ".join(f"sm_{a}" for a in nv["archs"])
        nv_version = f"{nv['version'][0]}.{nv['version'][1]}"
        console.print(f"[bold]NVRTC[/bold] {nv_version} at {nv['path']} (targets {archs})")
    except GpuError as e:
        console.print(f"[bold]NVRTC[/bold] [dim]{escape(str(e))}[/dim]")
    console.print(
        f"[bold]GStreamer CUDA memory[/bold] {'yes' if p.gst_cuda else 'no'}; "
        f"[bold]DeepStream/NVMM[/bold] {'yes' if p.deepstream else 'no'}"
    )
    console.print(f"[bold]NVDEC decoders[/bold] {escape(nvdec_report(p))}")
    _print_runtime(console, onnxruntime_report())
    for name, version in p.packages.items():
        if name == "rclpy" and version:
            version += f" (ROS 2 {p.ros_distro})"
        console.print(f"[bold]{name}[/bold] {version or '[dim]not installed[/dim]'}")
    skills = Table("skill", "engine", "tier", "why", title="Detector skills on this host")
    registry = SkillRegistry.default()
    for m in registry.list():
        if isinstance(m, DetectorManifest):
            tier, why = select_tier(m, p)
            skills.add_row(m.name, str(m.resolved_engine), tier.value, why)
    console.print(skills)
    for err in registry.errors:
        console.print(f"[red]invalid manifest[/red] {err}")
    if config is not None:
        from openral.cli.robotcheck import check_robot

        check_robot(console, config)

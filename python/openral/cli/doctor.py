"""``openral doctor``: what this host offers the perception bus, and what each skill would get."""

from __future__ import annotations

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from openral.detectors import select_tier
from openral.errors import GpuError
from openral.nvrtc import nvrtc_info
from openral.platform import GST_ELEMENTS, detect_platform
from openral.schemas import DetectorManifest
from openral.skills import SkillRegistry

__all__ = ["doctor"]


def doctor() -> None:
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
    ort = p.onnxruntime or "not installed (pip install onnxruntime)"
    console.print(
        f"[bold]ONNX Runtime[/bold] {ort}; providers: {', '.join(p.ort_providers) or '-'}"
    )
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

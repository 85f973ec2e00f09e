"""NVRTC for the GPU tier, found and used without a GPU: where the compiler library is, and
compiling the preprocessing kernel with it (the GPU tier itself is :mod:`openral.detectors.gpu`).

NVRTC (a compiler library) comes from the ``nvidia-cuda-nvrtc`` wheel or a CUDA install; it
compiles the preprocessing kernel for any architecture without a GPU present.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Any

from openral import _native

__all__ = ["compile_kernel", "nvrtc_info", "wheel_nvrtc"]


def wheel_nvrtc() -> Path | None:
    """``libnvrtc.so.13`` from the installed ``nvidia-cuda-nvrtc`` wheel, if any."""
    spec = importlib.util.find_spec("nvidia")
    for loc in (spec.submodule_search_locations or []) if spec else []:
        for sub in ("cu13/lib", "cuda_nvrtc/lib"):
            p = Path(loc) / sub / "libnvrtc.so.13"
            if p.is_file():
                return p
    return None


def nvrtc_info() -> dict[str, Any]:
    """Loads NVRTC ($OPENRAL_NVRTC, else the pip wheel, else CUDA's usual places) and describes
    it; raises :class:`openral.GpuError` saying where it looked."""
    if os.environ.get("OPENRAL_NVRTC"):
        return _native.nvrtc_info()
    found = wheel_nvrtc()
    return _native.nvrtc_info(str(found) if found else None)


def compile_kernel(major: int, minor: int) -> int:
    """Compiles the preprocessing kernel for ``sm_<major><minor>``; the cubin's size in bytes."""
    nvrtc_info()
    return _native.compile_kernel(major, minor)

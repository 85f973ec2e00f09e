"""ONNX Runtime as a choice of extras (``openral[cpu]`` / ``openral[gpu]``) and what doctor says.

Each check runs a real ``python`` process: ``openral doctor`` on this venv's runtime, and
``import openral`` plus the CPU tier in an environment that has the venv's packages except
``onnxruntime`` (its site-packages mirrored with symlinks, one entry left out), as a base install
with neither extra would be.
"""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from helpers import REPO

PYTHON_DIR = REPO / "python"


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("ORT_DYLIB_PATH", "PYTHONPATH")}
    env.update(COLUMNS="240", NO_COLOR="1", **extra)
    return env


def _installed_runtime() -> tuple[str, str] | None:
    for dist in ("onnxruntime", "onnxruntime-gpu"):
        try:
            return dist, importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return None


def test_doctor_shows_the_runtime_package_library_version_and_providers():
    found = _installed_runtime()
    if found is None:
        pytest.skip("no ONNX Runtime in this venv (neither extra installed)")
    import onnxruntime

    r = subprocess.run(
        [sys.executable, "-m", "openral", "doctor"],
        env=_env(PYTHONPATH=str(PYTHON_DIR)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    out = " ".join(r.stdout.split())  # rich wraps long lines
    dist, version = found
    extra = "cpu" if dist == "onnxruntime" else "gpu"
    assert f"ONNX Runtime package {dist} {version} (openral[{extra}])" in out, out
    assert "ONNX Runtime library" in out and "libonnxruntime.so" in out, out
    assert f"(version {onnxruntime.__version__})" in out, out
    providers = ", ".join(onnxruntime.get_available_providers())
    assert f"ONNX Runtime providers {providers}" in out, out
    assert "both runtimes are installed" not in out


def test_doctor_report_names_the_library_the_cpu_tier_loads():
    if _installed_runtime() is None:
        pytest.skip("no ONNX Runtime in this venv (neither extra installed)")
    from openral.cli.doctor import onnxruntime_report
    from openral.detectors import find_onnxruntime_library, load_onnxruntime

    r = onnxruntime_report()
    assert r.problem is None
    assert r.library == str(find_onnxruntime_library())
    info = load_onnxruntime()
    assert r.version == info["version"] and r.native_providers == list(info["providers"])
    assert "CPUExecutionProvider" in r.providers


@pytest.fixture(scope="module")
def site_without_onnxruntime(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """This venv's site-packages as symlinks, minus the onnxruntime folder and its dist-info."""
    site = Path(sysconfig.get_paths()["purelib"])
    mirror = tmp_path_factory.mktemp("site-no-ort")
    for entry in site.iterdir():
        name = entry.name.lower()
        if name == "onnxruntime" or name.startswith(("onnxruntime-", "onnxruntime_gpu-")):
            continue
        if name.startswith("openral"):  # the tests import the checkout's package
            continue
        (mirror / entry.name).symlink_to(entry)
    return mirror


def _run_without_runtime(site: Path, code: str) -> subprocess.CompletedProcess[str]:
    # -S: no site-packages but the mirror (and the checkout) on PYTHONPATH.
    return subprocess.run(
        [sys.executable, "-S", "-c", code],
        env=_env(PYTHONPATH=f"{PYTHON_DIR}{os.pathsep}{site}"),
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_without_a_runtime_openral_imports_and_the_cpu_tier_says_how_to_install(
    site_without_onnxruntime: Path,
):
    code = (
        "import importlib.util, openral\n"
        "from openral.detectors import build_manifest_detector\n"
        "from openral.skills import SkillRegistry\n"
        "print('ORT', importlib.util.find_spec('onnxruntime'))\n"
        "try:\n"
        "    build_manifest_detector(SkillRegistry.default().get('nanodet-coco'))\n"
        "except openral.DetectorError as e:\n"
        "    print('CODE', e.code); print('MSG', e)\n"
    )
    r = _run_without_runtime(site_without_onnxruntime, code)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "ORT None" in r.stdout, r.stdout  # the mirror really lacks the package
    assert "CODE runtime_missing" in r.stdout, r.stdout + r.stderr
    assert "the onnxruntime package is not installed" in r.stdout
    assert "pip install 'openral[cpu]'" in r.stdout and "openral[gpu]" in r.stdout


def test_without_a_runtime_doctor_reports_none_and_the_hint(site_without_onnxruntime: Path):
    r = _run_without_runtime(
        site_without_onnxruntime,
        "import sys; sys.argv = ['openral', 'doctor']; import openral.cli; openral.cli.main()",
    )
    assert r.returncode == 0, r.stdout + r.stderr
    out = " ".join(r.stdout.split())
    assert "ONNX Runtime package none" in out, out
    assert "pip install 'openral[cpu]'" in out, out


def test_the_two_runtime_extras_are_alternatives():
    tool = [sys.executable, str(REPO / "tools" / "pydeps.py")]
    both = subprocess.run([*tool, "cpu", "gpu"], capture_output=True, text=True, timeout=60)
    assert both.returncode != 0 and "alternatives" in both.stderr
    base = subprocess.run(tool, capture_output=True, text=True, timeout=60, check=True)
    assert "onnxruntime" not in base.stdout  # the base install names no runtime
    cpu = subprocess.run([*tool, "cpu"], capture_output=True, text=True, timeout=60, check=True)
    gpu = subprocess.run([*tool, "gpu"], capture_output=True, text=True, timeout=60, check=True)
    assert any(line.startswith("onnxruntime>=") for line in cpu.stdout.splitlines())
    assert not any(line.startswith("onnxruntime-gpu") for line in cpu.stdout.splitlines())
    assert any(line.startswith("onnxruntime-gpu[cuda,cudnn]") for line in gpu.stdout.splitlines())
    assert not any(line.startswith("onnxruntime>=") for line in gpu.stdout.splitlines())

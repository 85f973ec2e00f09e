"""Prints the Python requirements of pyproject.toml (base + the extras named on the command line).

The Makefile installs these into the venv before maturin builds the extension, so that building
never needs network access through an isolated build environment.

The ONNX Runtime extras (``cpu``, ``gpu``) are alternatives: both wheels install the same
``onnxruntime`` folder, so naming both is refused here rather than left to whichever pip installs
last.
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

RUNTIMES = ("cpu", "gpu")

project = tomllib.loads((Path(__file__).parent.parent / "pyproject.toml").read_text())["project"]
extras = project["optional-dependencies"]
wanted = sys.argv[1:]
unknown = [e for e in wanted if e not in extras]
if unknown:
    sys.exit(
        f"pydeps: unknown extra(s) {', '.join(unknown)}; pyproject.toml has {', '.join(extras)}"
    )
if len([e for e in wanted if e in RUNTIMES]) > 1:
    sys.exit("pydeps: the cpu and gpu extras are alternatives (one onnxruntime folder); name one")
if "tensorrt" in wanted and "gpu" not in wanted:
    sys.exit("pydeps: the tensorrt extra is the GPU runtime's TensorRT provider; name gpu with it")
reqs = list(project["dependencies"])
for extra in wanted:
    reqs += extras[extra]
print("\n".join(reqs))

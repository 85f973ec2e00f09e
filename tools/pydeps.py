"""Prints the Python requirements of pyproject.toml (base + the extras named on the command line).

The Makefile installs these into the venv before maturin builds the extension, so that building
never needs network access through an isolated build environment.
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

project = tomllib.loads((Path(__file__).parent.parent / "pyproject.toml").read_text())["project"]
reqs = list(project["dependencies"])
for extra in sys.argv[1:]:
    reqs += project["optional-dependencies"][extra]
print("\n".join(reqs))

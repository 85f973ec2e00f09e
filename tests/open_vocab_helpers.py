"""What the open-vocabulary tests share: where the fixtures are, which extras are installed,
the bundled skills' manifests and edited copies of them."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest

from helpers import REPO
from openral.schemas import DetectorManifest, load_manifest
from openral.skills import SkillRegistry

FIXTURES = REPO / "tests" / "fixtures"
RECORDED = FIXTURES / "omdet" / "coffee_results.json"
HAS_HF = all(importlib.util.find_spec(m) for m in ("torch", "transformers", "torchvision"))
HAS_SIDECAR = all(importlib.util.find_spec(m) for m in ("zmq", "msgpack"))

needs_hf = pytest.mark.skipif(
    not HAS_HF,
    reason="needs the hf extra (torch, transformers, torchvision): pip install 'openral[hf]'",
)
needs_sidecar = pytest.mark.skipif(
    not HAS_SIDECAR,
    reason="needs the sidecar extra (pyzmq, msgpack): pip install 'openral[sidecar]'",
)


def manifest_of(registry: SkillRegistry, name: str) -> DetectorManifest:
    m = registry.get(name)
    assert isinstance(m, DetectorManifest)
    return m


def skill_copy(tmp: Path, name: str, **replace: str) -> DetectorManifest:
    """A copy of a bundled skill with some of its YAML lines replaced."""
    dst = tmp / name
    shutil.copytree(REPO / "rskills" / name, dst)
    y = (dst / "rskill.yaml").read_text()
    for old, new in replace.items():
        assert old in y
        y = y.replace(old, new)
    (dst / "rskill.yaml").write_text(y)
    m = load_manifest(dst)
    assert isinstance(m, DetectorManifest)
    return m

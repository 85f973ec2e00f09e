"""Small helpers shared by the tests."""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent


def load_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a recorded ``.npz`` fixture, with the file closed again (``np.load`` keeps it
    open until the archive object is closed, which the suite's ``error`` warning filter catches)."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def wait_for(cond: Callable[[], bool], timeout: float = 10.0, what: str = "condition") -> None:
    """Polls ``cond`` until it holds or fails the test after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


def gst_launch(description: str) -> None:
    """Runs a gst-launch-1.0 pipeline to completion (used to make fixture media)."""
    exe = shutil.which("gst-launch-1.0")
    if exe is None:
        pytest.skip("gst-launch-1.0 is not installed (apt install gstreamer1.0-tools)")
    subprocess.run([exe, "-q", *description.split()], check=True, timeout=60)

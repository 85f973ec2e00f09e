"""Small helpers shared by the tests."""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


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

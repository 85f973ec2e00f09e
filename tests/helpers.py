"""Small helpers shared by the tests."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from openral.schemas import BBox, ObjectDetection2D, ObjectsMetadata

REPO = Path(__file__).resolve().parent.parent

# The IR version of the ONNX models the tests build (onnx_model), unless their opset needs a newer
# one: onnx writes its own newest IR by default (14 from onnx 1.24, which ONNX Runtime 1.30 refuses
# at load), and 10 is the newest that ONNX Runtime 1.20, the cpu extra's floor, reads.
ONNX_IR_CAP = 10


def load_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a recorded ``.npz`` fixture, with the file closed again (``np.load`` keeps it
    open until the archive object is closed, which the suite's ``error`` warning filter catches)."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def onnx_model(graph: Any, opset: int) -> Any:
    """``onnx.helper.make_model`` of ``graph`` in the default domain at ``opset``, its IR version
    pinned to ONNX_IR_CAP, or to the oldest IR that carries ``opset`` where that is newer (onnx's
    VERSION_TABLE; an opset the installed onnx does not know gets the cap). Every model a test
    builds comes from here (test_torch_engine checks)."""
    from onnx import helper

    opsets = [helper.make_opsetid("", opset)]
    ir = max(ONNX_IR_CAP, helper.find_min_ir_version_for(opsets, ignore_unknown=True))
    return helper.make_model(graph, opset_imports=opsets, ir_version=ir)


def wait_for(cond: Callable[[], bool], timeout: float = 10.0, what: str = "condition") -> None:
    """Polls ``cond`` until it holds or fails the test after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


def sample_objects() -> ObjectsMetadata:
    """One ``ObjectsMetadata`` for the message tests (JSON, ROS, MCAP): two detections, one box
    at a negative x and of zero height, a stamp whose nanoseconds do not round to a second;
    every number exact in float32 (the ROS forms carry float32, and round trips compare)."""
    return ObjectsMetadata(
        stamp_ns=1_700_000_000_123_456_789,
        frame_id="cam0_optical",
        sensor_id="cam0",
        model_id="nanodet-coco",
        detections=[
            ObjectDetection2D(
                label="cup", class_id=41, confidence=0.625, bbox=BBox.from_xyxy(10, 20, 110, 70)
            ),
            ObjectDetection2D(
                label="person", class_id=0, confidence=1.0, bbox=BBox(x=-3, y=0, width=5, height=0)
            ),
        ],
    )


def openral_cli(
    *args: str, timeout: float, cwd: Path | None = None
) -> subprocess.CompletedProcess[str]:
    """``python -m openral ARGS`` to its end, its output captured as text, on a console 200
    columns wide (so rich wraps no line a test reads)."""
    return subprocess.run(
        [sys.executable, "-m", "openral", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "COLUMNS": "200"},
        cwd=cwd,
    )


def gst_launch(description: str) -> None:
    """Runs a gst-launch-1.0 pipeline to completion (used to make fixture media)."""
    exe = shutil.which("gst-launch-1.0")
    if exe is None:
        pytest.skip("gst-launch-1.0 is not installed (apt install gstreamer1.0-tools)")
    subprocess.run([exe, "-q", *description.split()], check=True, timeout=60)


def modules_with_examples(prefix: str = "openral") -> list[str]:
    """Every module of the package under ``prefix`` whose source holds a docstring example
    (``>>>``), found from the files, not imported: a new module's examples cannot be left out."""
    package = REPO / "python" / "openral"
    names = []
    for path in sorted(package.rglob("*.py")):
        if path.name == "__main__.py" or ">>>" not in path.read_text(encoding="utf-8"):
            continue
        parts = ["openral", *path.relative_to(package).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts.pop()
        name = ".".join(parts)
        if name == prefix or name.startswith(prefix + "."):
            names.append(name)
    return names


def run_examples(module: str) -> None:
    """Runs ``module``'s docstring examples; fails on any that fails or if it has none."""
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0, f"{module} has no examples"
    assert result.failed == 0, f"{result.failed} of {module}'s examples failed"


def raw_http(
    port: int,
    head: str,
    body: bytes = b"",
    *,
    host: str = "127.0.0.1",
    source: str | None = None,
) -> tuple[int, dict[str, str], bytes]:
    """Sends ``head`` (request line and headers, without the blank line) and ``body`` exactly
    as given, sends nothing more, and reads the answer: (status, headers with lowercase names,
    body).

    For what a well-behaved client library would not send: a ``Content-Length`` with no body
    behind it, a chunked body that never ends. ``source``: the client address to connect from
    (any 127.x address is this host's).
    """
    import http.client
    import socket

    with socket.create_connection(
        (host, port), timeout=30, source_address=(source, 0) if source else None
    ) as sock:
        sock.sendall(head.replace("\n", "\r\n").encode("latin-1") + b"\r\n\r\n" + body)
        answer = http.client.HTTPResponse(sock)
        answer.begin()
        return answer.status, {k.lower(): v for k, v in answer.getheaders()}, answer.read()


def native_hook(name: str) -> Callable[..., Any]:
    """A test hook of the dev build's ``openral._native`` (the openral-py crate's ``test-hooks``
    feature, which ``make build`` turns on and the release wheel lacks); fails the test, naming
    the fix, on a build without it."""
    from openral import _native

    fn = getattr(_native, name, None)
    if fn is None:
        pytest.fail(
            f"openral._native has no {name}: it was built without the test-hooks feature "
            "(`make build` builds it with them)"
        )
    assert callable(fn)
    return fn  # type: ignore[no-any-return]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listened on a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def can_connect(port: int) -> bool:
    """Whether something accepts connections on 127.0.0.1:``port``."""
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def mjpeg_server(port: int, fps: int = 30, frames: int = 100000) -> subprocess.Popen[bytes]:
    """A camera in another process (``mjpeg_server.py``) serving ``frames`` frames a connection
    at ``fps`` on ``port``, once it accepts connections (killed again if it never does)."""
    server = subprocess.Popen(
        [
            sys.executable,
            str(Path(__file__).parent / "mjpeg_server.py"),
            str(port),
            str(fps),
            str(frames),
        ]
    )
    try:
        wait_for(lambda: can_connect(port), what="the MJPEG server")
    except BaseException:
        server.kill()
        server.wait()
        raise
    return server

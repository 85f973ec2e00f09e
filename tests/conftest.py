"""Shared fixtures: real media files made with GStreamer itself."""

from __future__ import annotations

from pathlib import Path

import pytest

from helpers import gst_launch


@pytest.fixture(scope="session")
def video_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2 s, 30 fps, 320x240 MJPEG AVI file."""
    path = tmp_path_factory.mktemp("media") / "clip.avi"
    gst_launch(
        "videotestsrc num-buffers=60 pattern=ball ! "
        "video/x-raw,width=320,height=240,framerate=30/1 ! jpegenc ! avimux ! "
        f"filesink location={path}"
    )
    return path

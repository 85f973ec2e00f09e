"""Shared fixtures: real media files made with GStreamer itself, and the bundled skills."""

from __future__ import annotations

from pathlib import Path

import pytest

from helpers import gst_launch
from openral.skills import SkillRegistry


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


@pytest.fixture(scope="session")
def h264_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """What camera and NVR recordings often are: H.264 4:4:4 in MP4, H.264 in MPEG-TS."""
    d = tmp_path_factory.mktemp("h264")
    out = {"444.mp4": d / "h444.mp4", "ts": d / "h264.ts"}
    gst_launch(
        "videotestsrc num-buffers=20 ! video/x-raw,format=Y444,width=320,height=240,"
        f"framerate=30/1 ! x264enc ! h264parse ! mp4mux ! filesink location={out['444.mp4']}"
    )
    gst_launch(
        "videotestsrc num-buffers=20 ! video/x-raw,format=I420,width=320,height=240,"
        f"framerate=30/1 ! x264enc ! h264parse ! mpegtsmux ! filesink location={out['ts']}"
    )
    return out


@pytest.fixture(scope="module")
def registry() -> SkillRegistry:
    """The bundled skills (a module of tests shares one registry)."""
    return SkillRegistry.default()

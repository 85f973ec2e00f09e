"""The annotated preview of ``openral run``: PNGs of the distinct frames and an MP4 encoded in the
process (fragmented, so a killed run leaves a file that plays). Real runs of the CLI on the
embedded photos and a test pattern; the MP4s are read back by a real bus."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from PIL import Image

from helpers import REPO, openral_cli, wait_for
from openral.bus import BranchSpec, CameraBus, Source, default_photos_dir
from openral.schemas import ObjectsMetadata


def _size(path: Path) -> tuple[int, int]:
    with Image.open(path) as im:
        return im.size


def _decoded(mp4: Path) -> tuple[int, set[tuple[int, int]], str]:
    """Frames a bus decodes from ``mp4`` (to its end), their sizes, and the bus's final state."""
    bus = CameraBus(Source.file(mp4))
    with bus:
        # The first frame was decoded by start(); count from the policy leg's view of the source.
        branch = bus.attach(BranchSpec(name="all", format="GRAY8", queue_depth=64))
        sizes = {(f.width, f.height) for f in branch.frames(timeout=3.0)}
        wait_for(lambda: bus.state in ("eos", "error"), timeout=30, what="the end of the MP4")
        return bus.source_frames, sizes, bus.state


def test_a_run_writes_annotated_pngs_and_an_mp4_of_every_result(tmp_path: Path):
    out = tmp_path / "run"
    r = openral_cli("run", "--duration", "8", "--out", str(out), timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stdout + r.stderr
    results = (out / "detections.jsonl").read_text().splitlines()
    assert results
    photos = {
        _size(p)
        for p in default_photos_dir().iterdir()
        if p.suffix.lower() in (".jpg", ".jpeg", ".png")
    }
    pngs = sorted((out / "preview").glob("*.png"))
    # One PNG per distinct frame: the photos the detector saw, each at its own size.
    assert 1 <= len(pngs) <= len(photos) + 1 and {_size(p) for p in pngs} <= photos
    written = re.search(r"MP4 \S+ \((\d+) frames", " ".join(r.stdout.split()))
    assert written, r.stdout
    n = int(written.group(1))
    # One MP4 frame per result (each has its own frame's capture time).
    stamps = {ObjectsMetadata.from_json_line(line).stamp_ns for line in results}
    assert n == len(stamps)
    frames, sizes, state = _decoded(out / "preview.mp4")
    assert state == "eos" and frames == n and sizes <= {(960, 720)}


def test_a_killed_run_leaves_an_mp4_that_plays(tmp_path: Path):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "openral",
            "run",
            "--source",
            "test:320x240@15",
            "--duration",
            "120",
            "--out",
            str(out),
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        results = out / "detections.jsonl"
        wait_for(
            lambda: results.exists() and len(results.read_text().splitlines()) >= 10,
            timeout=60,
            what="ten results",
        )
        time.sleep(2.5)  # two more fragments
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    frames, sizes, state = _decoded(out / "preview.mp4")
    assert state == "eos" and frames >= 5 and sizes <= {(960, 720)}


def test_an_mp4_that_cannot_be_written_is_reported_and_the_pngs_still_come(tmp_path: Path):
    out = tmp_path / "run"
    (out / "preview.mp4").mkdir(parents=True)  # a folder where the file should go
    r = openral_cli("run", "--duration", "4", "--out", str(out), timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stdout + r.stderr
    text = " ".join(r.stdout.split())
    assert "no MP4:" in text and "preview.mp4" in text, text
    assert list((out / "preview").glob("*.png"))


def test_sigint_and_sigterm_stop_a_run_cleanly_even_when_sigint_was_ignored(tmp_path: Path):
    """A launcher (or a shell's background job) may start us with SIGINT ignored; a
    supervisor's SIGINT or SIGTERM must still stop the run with its results and preview done."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        out = tmp_path / sig.name
        proc = subprocess.Popen(
            [sys.executable, "-m", "openral", "run", "--source", "test:320x240@15",
             "--duration", "120", "--out", str(out)],
            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        )  # fmt: skip
        try:
            results = out / "detections.jsonl"
            wait_for(
                lambda r=results: r.exists() and len(r.read_text().splitlines()) >= 3,
                timeout=60,
                what="three results",
            )
            proc.send_signal(sig)
            assert proc.wait(30) == 0, sig
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
        frames, _, state = _decoded(out / "preview.mp4")
        assert state == "eos" and frames >= 3

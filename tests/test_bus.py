"""The camera bus through its Python API: real GStreamer pipelines, no mocks."""

from __future__ import annotations

import itertools
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import openral
from helpers import can_connect, free_port, native_hook, wait_for
from openral import _native
from openral.bus import BranchSpec, CameraBus, Consumer, Source, Wait, default_photos_dir


def det(name: str = "det", w: int = 64, h: int = 64, **kw: object) -> BranchSpec:
    return BranchSpec(name=name, format="RGB", width=w, height=h, **kw)  # type: ignore[arg-type]


@pytest.fixture
def live60():
    with CameraBus(Source.test_pattern(320, 240, 60, pattern="ball"), sensor_id="cam0") as bus:
        wait_for(lambda: bus.policy.stats().received >= 3, what="first policy frames")
        yield bus


def policy_saw_every_frame(bus: CameraBus, since_seq: int) -> None:
    """The policy leg received every source frame after ``since_seq`` (no gaps)."""
    s = bus.policy.stats()
    assert s.gaps == 0, s
    assert s.last_seq is not None and s.last_seq > since_seq


def test_contract_of_the_issue_example():
    with CameraBus(Source.test_pattern(width=1280, height=720, fps=60), sensor_id="cam0") as bus:
        f = bus.policy.latest(timeout=1.0)
        assert f is not None and f.sensor_id == "cam0" and (f.width, f.height) == (1280, 720)
        s = bus.policy.stats()
        assert s.received >= 1 and s.gaps == 0
        assert s.max_interarrival_ms >= 0 and s.p99_interarrival_ms >= 0
        b = bus.attach(
            BranchSpec(name="det", format="RGB", width=640, height=640, max_fps=None, queue_depth=2)
        )
        f = b.pull(timeout=1.0)
        assert f is not None
        assert (f.width, f.height, f.format) == (640, 640, "RGB")
        assert f.array.shape == (640, 640, 3) and f.array.dtype == np.uint8
        assert not f.array.flags.writeable
        assert f.seq >= 0 and f.pts_ns is not None and f.capture_ns > 1.6e18
        st = b.stats()
        assert st.received >= 1 and st.delivered == 1 and st.dropped >= 0
        assert [x.name for x in bus.branches()] == ["det"]
        # The bus's own list (no registry in Python): the same attachment, the same spec.
        (listed,) = bus.branches()
        assert listed == b and listed.spec == b.spec and hash(listed) == hash(b)
        bus.detach(b)
        with pytest.raises(openral.BranchNotAttached):
            bus.detach(b)
        assert bus.branches() == []


def test_a_spec_comes_back_as_the_bus_holds_it(live60: CameraBus):
    """Names canonical, Rust's defaults filled in (one definition: teebus's); a second
    attachment of the same name is another branch, not equal to the first."""
    b = live60.attach(BranchSpec("spec-rt", format="bgrx", jpeg_quality=None))
    try:
        assert b.spec == BranchSpec("spec-rt", format="BGRx")
        assert b.spec.queue_depth == BranchSpec("x").queue_depth == 2
        assert b.spec.jpeg_quality == _native.DEFAULT_JPEG_QUALITY
        assert b.spec.convert == "on_pull"
        assert BranchSpec("x", convert="ON_ARRIVAL").convert == "on_arrival"
        with pytest.raises(openral.SpecError, match="on_pull or on_arrival"):
            BranchSpec("x", convert="later")  # type: ignore[arg-type]
        assert live60.branches()[0].spec == b.spec
        assert "test pattern" in live60.source_description
    finally:
        live60.detach(b)
    again = live60.attach(BranchSpec("spec-rt"))
    try:
        assert again != b and again == live60.branches()[0]
    finally:
        live60.detach(again)


def test_a_branch_spec_is_a_value():
    """Equal specs are equal and hash alike, replace() changes one field (and refuses a field
    there is not), and a pickled spec comes back equal: teebus's BranchSpec as a value."""
    import pickle

    a = BranchSpec("v", format="rgba", width=64, height=48, max_fps=5.0)
    assert a == BranchSpec("v", "RGBA", 64, 48, 5.0) and hash(a) == hash(
        BranchSpec("v", "RGBA", 64, 48, 5.0)
    )
    b = a.replace(queue_depth=4)
    assert (b.queue_depth, b.format, b.width, a.queue_depth) == (4, "RGBA", 64, 2) and b != a
    with pytest.raises(TypeError, match="no field 'depth'"):
        a.replace(depth=4)
    with pytest.raises(openral.SpecError, match="resize 'crop'"):
        a.replace(resize="crop")
    assert pickle.loads(pickle.dumps(b)) == b
    assert repr(b).startswith("BranchSpec(name='v', format='RGBA', width=64")


def test_thousand_attach_detach_cycles_zero_gaps_no_leaks(live60: CameraBus):
    bus = live60
    base_elements = sorted(bus.element_names())
    base_pads = bus.tee_src_pads()
    bus.policy.reset_stats()
    seq0 = bus.source_frames
    for i in range(1000):
        b = bus.attach(det(f"c{i % 4}"))
        if i % 200 == 0:
            assert b.pull(timeout=5.0) is not None
        bus.detach(b)
    wait_for(lambda: bus.policy.stats().received >= 5, what="policy frames")
    policy_saw_every_frame(bus, seq0)
    assert bus.settle(timeout=10)
    assert sorted(bus.element_names()) == base_elements
    assert bus.tee_src_pads() == base_pads == 2


def test_isolation_unread_slow_and_raising_consumers(live60: CameraBus):
    bus = live60
    unread = bus.attach(det("unread"))
    slow = bus.attach(det("slow"))
    raising = bus.attach(det("raising"))

    def boom(_frame: object) -> None:
        raise RuntimeError("consumer bug")

    consumer = raising.consume(boom)
    bus.policy.reset_stats()
    seq0 = bus.source_frames
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2.0:  # 10x slower than the 60 fps source
        slow.pull(timeout=0.01)
        time.sleep(1 / 6)
    s = bus.policy.stats()
    frames_made = bus.source_frames - seq0
    assert s.gaps == 0, s
    # Every frame the source made in the window reached the policy leg (allow those in flight).
    assert s.received >= frames_made - 3, (s, frames_made)
    assert unread.stats().dropped > 50 and unread.stats().delivered == 0
    assert slow.stats().dropped > 50 and slow.stats().delivered >= 5
    assert consumer.calls > 10 and consumer.error_count == consumer.calls
    assert len(consumer.errors) == min(consumer.calls, consumer.KEEP_ERRORS)
    assert consumer.running
    consumer.stop()
    for b in (unread, slow, raising):
        bus.detach(b)


def test_concurrent_attach_detach_from_four_threads(live60: CameraBus):
    bus = live60
    bus.policy.reset_stats()
    errors: list[BaseException] = []

    def churn(t: int) -> None:
        try:
            for i in range(100):
                b = bus.attach(det(f"t{t}-{i % 2}", 32, 32))
                bus.detach(b)
        except BaseException as e:
            errors.append(e)

    threads = [threading.Thread(target=churn, args=(t,)) for t in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert bus.branches() == []
    wait_for(lambda: bus.policy.stats().received >= 3, what="policy frames")
    assert bus.policy.stats().gaps == 0
    assert bus.tee_src_pads() == 2


def test_detach_after_stop_and_stop_detaches_everything():
    bus = CameraBus(Source.test_pattern(160, 120, 30)).start()
    a, b = bus.attach(det("a")), bus.attach(det("b"))
    bus.stop()
    assert not a.attached and not b.attached and bus.state == "stopped"
    with pytest.raises(openral.BranchNotAttached):
        bus.detach(a)
    with pytest.raises(openral.BranchNotAttached):
        a.pull(timeout=0.01)
    bus.stop()  # idempotent


def test_detach_during_eos(video_file: Path):
    with CameraBus(Source.file(video_file)) as bus:
        b = bus.attach(det("eos"))
        wait_for(lambda: bus.state == "eos", timeout=15, what="end of stream")
        assert bus.source_frames == 60
        assert any(e.kind == "eos" for e in bus.events())
        bus.detach(b)
        assert bus.tee_src_pads() == 2


def test_file_source_delivers_and_loops(video_file: Path):
    with CameraBus(Source.file(video_file, loop=True)) as bus:
        b = bus.attach(det("f", 32, 32))
        assert b.pull(timeout=5.0) is not None
        wait_for(lambda: bus.source_frames > 75, timeout=15, what="second pass of the file")
        kinds = {e.kind for e in bus.events()}
        assert "looped" in kinds and bus.state == "playing"
        assert bus.policy.stats().gaps == 0


def test_images_source_plays_photos_as_a_live_stream():
    photos = sorted(default_photos_dir().glob("*.jpg"))
    assert len(photos) >= 4
    with CameraBus(Source.images(photos, fps=20)) as bus:
        sizes = set()
        wait_for(lambda: bus.source_frames >= len(photos) + 1, what="a full pass over the photos")
        for _ in range(len(photos) * 2):
            f = bus.policy.latest(timeout=1.0)
            assert f is not None
            sizes.add((f.width, f.height))
        assert len(sizes) >= 3  # each photo keeps its own size
        b = bus.attach(det("d", 96, 96))
        f = b.pull(timeout=2.0)
        assert f is not None and f.array.shape == (96, 96, 3)
        assert (f.source_width, f.source_height) in sizes


def test_appsrc_push_delivers_exactly_what_was_pushed():
    with CameraBus(Source.appsrc(width=64, height=48, fps=30, format="RGB")) as bus:
        b = bus.attach(BranchSpec(name="same", format="RGB"))
        rng = np.random.default_rng(0)
        frame = rng.integers(0, 255, size=(48, 64, 3), dtype=np.uint8)
        bus.push(frame, capture_ns=123_456_789)
        f = b.pull(timeout=2.0)
        assert f is not None
        assert np.array_equal(f.array, frame)
        assert f.capture_ns == 123_456_789 and f.seq == 0
        bus.push(np.ascontiguousarray(frame[::-1]))
        f2 = b.pull(timeout=2.0)
        assert f2 is not None and f2.seq == 1 and np.array_equal(f2.array, frame[::-1])


@pytest.mark.parametrize(
    ("bad", "needle"),
    [
        (np.zeros((48, 64, 4), np.uint8), "48x64x3"),
        (np.zeros((64, 48, 3), np.uint8), "48x64x3"),
        (np.zeros((48, 64, 3), np.float32), "uint8"),
        (np.zeros((48, 64), np.uint8), "48x64x3"),
        (np.zeros((48, 128, 3), np.uint8)[:, ::2], "contiguous"),
        ("not an array", "numpy uint8 array"),
    ],
)
def test_appsrc_rejects_wrongly_shaped_frames(bad: object, needle: str):
    with CameraBus(Source.appsrc(width=64, height=48, fps=30)) as bus:
        with pytest.raises(openral.FrameError, match=needle):
            bus.push(bad)
        bus.push(np.zeros((48, 64, 3), np.uint8))  # and the bus still works


@pytest.mark.parametrize(
    ("make", "exc", "needle"),
    [
        (
            lambda: CameraBus(Source.test_pattern(320, 240, 30, format="YUV9000")),
            openral.SpecError,
            "YUV9000",
        ),
        (lambda: CameraBus(Source.test_pattern(0, 240, 30)), openral.SpecError, "0x240"),
        (
            lambda: CameraBus(Source.appsrc(64, 48, format="NV12")),
            openral.SpecError,
            r"NV12 is not a packed format .*; push one of RGB, BGR, RGBA, BGRA, RGBx, BGRx, GRAY8",
        ),
        (lambda: CameraBus(Source.test_pattern(-5, 240, 30)), openral.SpecError, "-5"),
        (lambda: CameraBus(Source.test_pattern(320, 240, 0)), openral.SpecError, "frame rate"),
        (
            lambda: CameraBus(Source.file("/nonexistent/clip.mp4")),
            openral.SourceError,
            "/nonexistent/clip.mp4",
        ),
        (
            lambda: CameraBus(Source.images("/nonexistent/photos")),
            openral.SourceError,
            "/nonexistent/photos",
        ),
        (lambda: CameraBus(Source.uri("not a uri")), openral.SpecError, "not a uri"),
        (
            lambda: CameraBus(Source.v4l2("/dev/video-missing")),
            openral.SourceError,
            "/dev/video-missing",
        ),
    ],
)
def test_bad_sources_are_typed_errors(make, exc, needle):
    with pytest.raises(exc, match=needle):
        make()


def test_unreachable_uri_fails_start_with_a_source_error():
    bus = CameraBus(Source.uri("rtsp://127.0.0.1:9/cam"), start_timeout=10)
    with pytest.raises(openral.SourceError, match="rtsp://127.0.0.1:9/cam"):
        bus.start()
    bus = CameraBus(Source.uri("http://127.0.0.1:9/stream.mjpg"), start_timeout=10)
    with pytest.raises(openral.SourceError, match="127.0.0.1:9"):
        bus.start()


def test_corrupt_file_is_reported_not_swallowed(tmp_path: Path):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"garbage" * 100)
    bus = CameraBus(Source.file(bad), start_timeout=10)
    with pytest.raises(openral.SourceError, match="bad.mp4"):
        bus.start()
    assert bus.last_error


@pytest.mark.parametrize(
    ("fields", "needle"),
    [
        ({"format": "NOPE"}, "NOPE"),
        ({"width": 0, "height": 10}, "0x10"),
        ({"width": -1, "height": 10}, "-1"),
        ({"width": 10}, "both"),
        ({"queue_depth": 0}, "queue_depth"),
        ({"max_fps": 0}, "max_fps"),
        ({"name": "no spaces"}, "name"),
        ({"resize": "crop"}, "resize"),
    ],
)
def test_bad_branch_specs_are_spec_errors(live60: CameraBus, fields: dict[str, Any], needle: str):
    """Whether the spec refuses it (a name that is no format, resize or memory; a negative
    size) or the bus does at attach (the rest), it is a SpecError naming the problem and
    nothing is attached."""
    with pytest.raises(openral.SpecError, match=needle):
        live60.attach(BranchSpec(**{"name": "x", **fields}))
    assert live60.tee_src_pads() == 2


def test_duplicate_branch_name(live60: CameraBus):
    b = live60.attach(det("same"))
    with pytest.raises(openral.BranchExists):
        live60.attach(det("same"))
    live60.detach(b)


def test_max_fps_and_letterbox(live60: CameraBus):
    b = live60.attach(det("lb", 128, 128, max_fps=5.0, resize="letterbox"))
    got = [next(b.frames(timeout=2.0))]
    t0, n = time.monotonic(), 0
    while time.monotonic() - t0 < 2.0:
        if b.pull(timeout=0.05) is not None:
            n += 1
    assert 7 <= n <= 13, n
    assert got and got[0].array.shape == (128, 128, 3)
    a = got[0].array
    # 320x240 letterboxed into 128x128: rows at the top and bottom are black borders.
    assert a[:8].max() == 0 and a[-8:].max() == 0 and a[40:88].max() > 0
    assert b.stats().rate_limited > 0


def test_observability_leg_is_rate_limited(live60: CameraBus):
    live60.observability.reset_stats()
    time.sleep(1.5)
    s = live60.observability.stats()
    assert 8 <= s.received <= 20, s  # 10 fps default
    assert live60.observability.latest(timeout=1.0) is not None


def test_images_source_capture_times_increase():
    with CameraBus(Source.images(default_photos_dir(), fps=20)) as bus:
        frames = [bus.policy.latest(timeout=1.0) for _ in range(4)]
    stamps = [(f.seq, f.capture_ns) for f in frames if f is not None]
    assert len(stamps) == 4
    assert all(b[0] > a[0] and b[1] > a[1] for a, b in itertools.pairwise(stamps)), stamps


def test_live_camera_that_drops_is_reconnected_with_backoff():
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, str(Path(__file__).parent / "mjpeg_server.py"), str(port), "20", "30"]
    )
    try:
        wait_for(lambda: can_connect(port), what="the MJPEG server")
        bus = CameraBus(Source.uri(f"http://127.0.0.1:{port}/cam.mjpg", live=True))
        with bus:
            # 30 frames per connection: the camera drops every 1.5 s; the bus reconnects.
            wait_for(lambda: bus.source_frames > 75, timeout=30, what="frames after reconnects")
            kinds = [e.kind for e in bus.events()]
            assert "source_lost" in kinds and "reconnecting" in kinds and "reconnected" in kinds
            assert bus.state == "playing"
            s = bus.policy.stats()
            assert s.gaps == 0 and s.received > 60
    finally:
        server.kill()
        server.wait()


def _cpu_seconds_over(seconds: float) -> float:
    """CPU time this whole process (every thread) uses over ``seconds`` of wall time."""
    c0 = time.process_time()
    time.sleep(seconds)
    return time.process_time() - c0


def test_after_eos_consumers_sleep_instead_of_spinning(video_file: Path):
    """End of stream is a state: pull and latest wait out their timeouts, so the branch and the
    legs cost next to nothing once the file ends (before, every pull returned at once and each
    consumer loop took a whole core), and the detector's thread (the one consumer loop) notices
    that no frame will come and ends, reporting camera_lost."""
    from openral.detectors import DetectorRunner, OnnxCpuDetector, build_manifest_detector
    from openral.skills import SkillRegistry

    det = build_manifest_detector(SkillRegistry.default().get("nanodet-coco"))
    assert isinstance(det, OnnxCpuDetector)
    with CameraBus(Source.file(video_file)) as bus:
        runner = DetectorRunner(bus, det, max_fps=30).start()
        wait_for(lambda: bus.state == "eos", timeout=20, what="end of stream")
        wait_for(lambda: not runner.running, timeout=20, what="the detector to end")
        assert runner.last_error_code == "camera_lost", runner.last_error
        assert runner.stats().frames_processed > 0
        idle = _cpu_seconds_over(2.0)
        runner.stop()
    assert idle < 0.2, f"{idle:.2f} CPU-seconds in 2 s after EOS"


def _cpu_seconds_of(fn: Any) -> tuple[float, Any]:
    """CPU time this whole process uses while ``fn`` runs, and what it returned."""
    c0 = time.process_time()
    got = fn()
    return time.process_time() - c0, got


def test_a_spinning_pull_takes_every_frame_and_sleeps_at_end_of_stream(
    live60: CameraBus, video_file: Path
):
    """``wait="spin"`` waits on the core instead of asleep: every frame in order (no gaps) as a
    sleeping pull takes them, a timeout still returns None, the wait spends CPU where a
    sleeping pull spends next to none, and at end of stream it sleeps out its timeout instead
    of spinning."""
    b = live60.attach(BranchSpec(name="spin", format="RGB", queue_depth=8))
    seqs = [f.seq for f in (b.pull(timeout=5, wait="spin") for _ in range(30)) if f]
    assert len(seqs) == 30 and all(y - x == 1 for x, y in itertools.pairwise(seqs)), seqs
    live60.detach(b)
    # One frame in 5 s (the rate limit lets a frame through at most half a period early).
    slow = live60.attach(BranchSpec(name="slow", format="RGB", max_fps=0.2, queue_depth=1))
    assert slow.pull(timeout=5) is not None
    spun, got = _cpu_seconds_of(lambda: slow.pull(timeout=0.5, wait="spin"))
    slept, _ = _cpu_seconds_of(lambda: slow.pull(timeout=0.5))
    assert got is None
    # The process's CPU time (the bus's own threads run in both): the spinning wait adds a
    # good share of a core even on a loaded 2-core machine; the sleeping one next to nothing.
    assert spun - slept > 0.1, (spun, slept)
    live60.detach(slow)
    with CameraBus(Source.file(video_file)) as bus:
        end = bus.attach(BranchSpec(name="end", format="RGB", queue_depth=1))
        wait_for(lambda: bus.state == "eos", timeout=20, what="end of stream")
        while end.pull(timeout=0.1) is not None:
            pass
        at_eos, got = _cpu_seconds_of(lambda: end.pull(timeout=0.5, wait="spin"))
        assert got is None and at_eos < 0.1, at_eos


def test_a_near_pull_takes_every_frame_spinning_only_near_each_one(live60: CameraBus):
    """``wait="near"`` sleeps until just before the next frame is due (the period its waits
    measured), then spins: every frame in order, as a sleeping pull takes them, for little more
    CPU time than the sleeping pull (a spinning one adds most of a core); a branch whose frames
    stopped coming costs it nothing more; a wait that is not one of the names is refused with
    them."""
    near = live60.attach(BranchSpec(name="near", format="RGB", queue_depth=8))
    assert near.pull(timeout=5) is not None

    def pulls(how: Wait) -> list[int]:
        while near.pull(timeout=0) is not None:  # every pull below waits for its frame
            pass
        return [f.seq for f in (near.pull(timeout=5, wait=how) for _ in range(60)) if f]

    slept, slept_seqs = _cpu_seconds_of(lambda: pulls("sleep"))
    neared, seqs = _cpu_seconds_of(lambda: pulls("near"))
    for got in (slept_seqs, seqs):
        assert len(got) == 60 and all(y - x == 1 for x, y in itertools.pairwise(got)), got
    # The process's CPU time over one second of 60 fps frames (the bus's threads run in
    # both): the near pull spins about 1 ms of each 16.7 ms period, 0.06 s in all.
    assert neared - slept < 0.3, (neared, slept)
    with pytest.raises(openral.SpecError, match="sleep, spin, near"):
        near.pull(timeout=0.1, wait="busy")  # type: ignore[arg-type]
    with pytest.raises(openral.SpecError, match="sleep, spin, near"):  # before its thread
        Consumer(near, lambda f: None, wait="busy", start=False)  # type: ignore[arg-type]
    live60.detach(near)
    # A frame every 5 s: a near wait that times out in between sleeps, as a sleeping one.
    slow = live60.attach(BranchSpec(name="slow", format="RGB", max_fps=0.2, queue_depth=1))
    assert slow.pull(timeout=5, wait="near") is not None
    slept, _ = _cpu_seconds_of(lambda: slow.pull(timeout=0.5))
    idle, got = _cpu_seconds_of(lambda: slow.pull(timeout=0.5, wait="near"))
    assert got is None and idle - slept < 0.1, (idle, slept)
    live60.detach(slow)


def test_a_branch_queue_has_a_byte_budget():
    """A 1024-deep queue of 4K frames would hold 24 GiB: refused with the numbers."""
    with CameraBus(Source.test_pattern(3840, 2160, 2)) as bus:
        assert bus.policy.latest(timeout=10) is not None
        numbers = r"3840x2160 RGB frames \(23.7 MiB each\).*256 MiB; use queue_depth <= 10"
        with pytest.raises(openral.SpecError, match=numbers):
            bus.attach(BranchSpec(name="deep", format="RGB", width=64, height=64, queue_depth=1024))
        b = bus.attach(BranchSpec(name="ok", format="RGB", width=64, height=64, queue_depth=8))
        assert b.pull(timeout=10) is not None
        bus.detach(b)


@pytest.mark.parametrize("kind", ["444.mp4", "ts"])
def test_the_h264_files_people_have_play(h264_files: dict[str, Path], kind: str):
    with CameraBus(Source.file(h264_files[kind])) as bus:
        f = bus.policy.latest(timeout=10)
        assert f is not None and (f.width, f.height) == (320, 240)


def test_what_feeds_the_tee_is_reported(h264_files: dict[str, Path]):
    """A decoded file names its decoder; neither it nor a raw source has anything working
    between source and tee on a system-memory bus (branches convert for themselves)."""
    with CameraBus(Source.file(h264_files["ts"])) as bus:
        assert bus.policy.latest(timeout=10) is not None
        feed = bus.feed()
    want = _native.decoder_for("video/x-h264, stream-format=byte-stream, alignment=au", False)
    assert feed.decoders == [want], feed
    assert feed.working == [] and feed.decoders_share_context is None, feed
    assert feed.caps is not None and feed.caps.startswith("video/x-raw, format=(string)"), feed
    assert "Feed(decoders=[" in repr(feed)


def test_a_cuda_bus_prefers_nvdec_decoders_and_nv12_by_default():
    """The defaults come from Rust: a CUDA bus carries NV12 (NVDEC's format). Where NVDEC's
    decoders are registered a CUDA bus picks them over the CPU ones; here, without a driver,
    the CPU decoder is what a CUDA bus falls back to."""
    assert _native.BusOptions().device_format == "NV12"
    assert CameraBus.__init__.__kwdefaults__["device_format"] == "NV12"
    nvdec = _native.cuda_decoders()
    h264 = "video/x-h264, stream-format=avc, alignment=au, profile=high"
    on_cuda, on_system = _native.decoder_for(h264, True), _native.decoder_for(h264, False)
    if any(d.startswith("nvh264") for d in nvdec):
        assert on_cuda is not None and on_cuda.startswith("nvh264"), (on_cuda, nvdec)
    else:
        assert on_cuda == on_system, (on_cuda, on_system)
    assert _native.decoder_for("video/x-nothing", True) is None
    assert _native.decoder_for("not caps ((", True) is None


def test_a_device_policy_leg_is_refused_on_a_system_bus_and_host_legs_refuse_device_reads():
    """``policy_memory="cuda"`` (the tee's device frame for a GPU policy) needs a CUDA bus; a
    host leg read as a device one says which read to use. The default comes from Rust."""
    assert _native.BusOptions().policy_memory == "system"
    assert CameraBus.__init__.__kwdefaults__["policy_memory"] == "system"
    with pytest.raises(openral.SpecError, match="policy_memory 'cuda' needs a CUDA bus"):
        CameraBus(Source.test_pattern(160, 120, 30), policy_memory="cuda")
    with pytest.raises(openral.SpecError, match="policy_memory: memory 'sideways' is invalid"):
        CameraBus(Source.test_pattern(160, 120, 30), policy_memory="sideways")  # type: ignore[arg-type]
    with CameraBus(Source.test_pattern(160, 120, 30)) as bus:
        assert bus.policy.memory == "system" and bus.observability.memory == "system"
        with pytest.raises(
            openral.SpecError, match="the policy leg delivers system memory: read it with latest$"
        ):
            bus.policy.latest_cuda(timeout=0.1)
        assert bus.policy.latest(timeout=10) is not None


def test_a_missing_decoder_is_a_source_error_naming_caps_element_and_package(
    h264_files: dict[str, Path],
):
    """With every H.264 decoder ranked out (as on a host without gstreamer1.0-libav),
    GStreamer's bare "not-linked" becomes an error a user can act on."""
    code = (
        "import sys\nfrom openral.bus import CameraBus, Source\n"
        "try:\n    CameraBus(Source.file(sys.argv[1])).start()\n"
        "except Exception as e:\n    print(type(e).__name__, e)\n"
    )
    ranks = "avdec_h264:NONE,openh264dec:NONE,nvh264dec:NONE,vah264dec:NONE,vaapih264dec:NONE"
    r = subprocess.run(
        [sys.executable, "-c", code, str(h264_files["444.mp4"])],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "GST_PLUGIN_FEATURE_RANK": ranks},
    )
    out = r.stdout
    assert out.startswith("SourceError"), out + r.stderr
    for part in ("video/x-h264", "high-4:4:4", "avdec_h264", "gstreamer1.0-libav"):
        assert part in out, out


@pytest.mark.parametrize("call", ["start", "pull", "latest"])
def test_ctrl_c_interrupts_a_blocking_call(call: str):
    """start (waiting for a first frame that never comes), pull and latest (60 s timeouts)
    wake for Ctrl-C: KeyboardInterrupt comes out instead of the call running its course."""
    helper = Path(__file__).parent / "ros_helpers" / "interrupt_helper.py"
    with socket.socket() as server:  # accepts, never answers: an HTTP camera that hangs
        server.bind(("127.0.0.1", 0))
        server.listen(4)
        url = f"http://127.0.0.1:{server.getsockname()[1]}/stream.mjpg"
        with subprocess.Popen(
            [sys.executable, str(helper), call, url],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        ) as proc:
            assert proc.stdout is not None
            assert proc.stdout.readline().strip() == "BLOCKING"
            time.sleep(1.0)  # well inside the blocking call
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=30)  # the call itself would block 60 s
    assert "INTERRUPTED" in out, out + err
    assert proc.returncode == 0, err


def test_a_jpeg_branch_gives_compressed_frames_that_decode_to_their_size():
    import io

    from PIL import Image

    with CameraBus(Source.images(default_photos_dir(), fps=10)) as bus:
        sizes = {}
        for q in (30, 90):
            b = bus.attach(
                BranchSpec(name=f"jpeg{q}", format="JPEG", width=640, height=480, jpeg_quality=q)
            )
            f = b.pull(timeout=10)
            assert f is not None and f.format == "JPEG" and (f.width, f.height) == (640, 480)
            data = f.array
            assert data.ndim == 1 and data.dtype == np.uint8
            with Image.open(io.BytesIO(data.tobytes())) as im:
                assert im.format == "JPEG" and im.size == (640, 480)
            sizes[q] = len(data)
            bus.detach(b)
        assert sizes[30] < sizes[90] < 640 * 480 * 3 // 4
        with pytest.raises(openral.SpecError, match="jpeg_quality"):
            bus.attach(BranchSpec(name="bad", format="JPEG", jpeg_quality=101))


# -- branches that exist only while wanted (openral.ondemand) -----------------------------------


def test_on_demand_branch_follows_wanted_replaces_on_a_new_spec_and_counts_errors():
    from openral.ondemand import OnDemandBranch

    wanted = threading.Event()
    fps = [5.0]
    got: list[Any] = []

    def deliver(frame: Any) -> None:
        got.append(frame)
        if len(got) == 3:
            raise ValueError("a bad frame")  # counted, not fatal

    detached: list[str] = []
    with CameraBus(Source.test_pattern(width=64, height=48, fps=30)) as bus:
        tap = OnDemandBranch(
            bus,
            lambda: BranchSpec(name="tap", format="GRAY8", max_fps=fps[0]),
            wanted=wanted.is_set,
            deliver=deliver,
            on_detach=lambda b: detached.append(b.name),
        ).start()
        time.sleep(0.5)
        assert tap.branch is None and not got  # nobody wants it: no branch
        wanted.set()
        tap.wake()
        assert tap.wait_attached(True, timeout=5)
        wait_for(lambda: len(got) >= 5, timeout=10, what="five frames")
        assert tap.errors == 1 and tap.delivered == len(got) - 1
        first = tap.branch
        fps[0] = 10.0  # a new rate: a new branch
        wait_for(lambda: tap.branch is not None and tap.branch is not first, 5, "a new branch")
        assert detached == ["tap"] and tap.attaches == 2
        wanted.clear()
        assert tap.wait_attached(False, timeout=5)
        assert [b.name for b in bus.branches()] == []
        # A name the bus refuses (taken): counted, retried, and attached once it is free.
        squatter = bus.attach(BranchSpec(name="tap", format="GRAY8"))
        errors = tap.errors
        wanted.set()
        wait_for(lambda: tap.errors > errors, timeout=5, what="a refused attach")
        bus.detach(squatter)
        assert tap.wait_attached(True, timeout=5)
        tap.stop()
        assert tap.branch is None and [b.name for b in bus.branches()] == []


def test_on_demand_branch_reports_a_failing_wanted_and_a_thread_that_outlives_stop(
    caplog: pytest.LogCaptureFixture,
):
    """A wanted() that raises is a fault, not a "no": counted, kept, logged once however often
    it repeats; a deliver that blocks past stop()'s wait leaves a thread that is logged, counted
    and listed until it ends, and that detaches its branch then."""
    from openral.lifecycle import lingering_threads
    from openral.ondemand import OnDemandBranch

    broken, stuck, entered, release = (threading.Event() for _ in range(4))

    def wanted() -> bool:
        if broken.is_set():
            raise RuntimeError("context gone")
        return True

    def deliver(frame: Any) -> None:
        if stuck.is_set():
            entered.set()
            release.wait(60)

    caplog.set_level(logging.WARNING, logger="openral")
    with CameraBus(Source.test_pattern(width=64, height=48, fps=30)) as bus:
        tap = OnDemandBranch(
            bus, lambda: BranchSpec(name="tap", format="GRAY8"), wanted=wanted, deliver=deliver
        ).start()
        assert tap.wait_attached(True, timeout=5)
        broken.set()
        assert tap.wait_attached(False, timeout=5)  # detached meanwhile
        wait_for(lambda: tap.errors >= 2, timeout=10, what="wanted() asked again")
        assert tap.last_error == "tap: asking whether it is wanted: RuntimeError: context gone"
        assert sum("context gone" in r.getMessage() for r in caplog.records) == 1
        broken.clear()
        assert tap.wait_attached(True, timeout=5)
        stuck.set()
        assert entered.wait(10)
        tap.stop(timeout=0.2)
        assert tap.lingering == 1 and "openral-ondemand-tap" in lingering_threads()
        assert any("openral-ondemand-tap did not end" in r.getMessage() for r in caplog.records)
        assert [b.name for b in bus.branches()] == ["tap"]  # its thread still holds it
        release.set()
        wait_for(lambda: not bus.branches(), timeout=10, what="the thread to detach its branch")
        wait_for(lambda: "openral-ondemand-tap" not in lingering_threads(), 10, "the thread")


def test_on_demand_branch_follows_the_bus_a_function_returns():
    """Given a function returning the camera's bus now, the branch follows it: the first bus
    stops (its branch ends with it), the function raises while there is none (a fault, retried),
    then returns a new bus, and the branch is attached there and delivers its frames."""
    from openral.errors import BusError
    from openral.ondemand import OnDemandBranch

    buses: list[CameraBus | None] = [CameraBus(Source.test_pattern(64, 48, 30)).start()]

    def current() -> CameraBus:
        bus = buses[-1]
        if bus is None:
            raise BusError("the camera is restarting")
        return bus

    got: list[int] = []
    tap = OnDemandBranch(
        current,
        lambda: BranchSpec(name="tap", format="GRAY8"),
        wanted=lambda: True,
        deliver=lambda f: got.append(f.seq),
    ).start()
    try:
        first = buses[0]
        assert first is not None and tap.wait_attached(True, timeout=5)
        assert tap.bus is first and [b.name for b in first.branches()] == ["tap"]
        wait_for(lambda: len(got) >= 3, 10, "frames from the first bus")
        buses.append(None)
        first.stop()
        wait_for(lambda: tap.last_error is not None and "restarting" in tap.last_error, 10,
                 "the function's fault")  # fmt: skip
        second = CameraBus(Source.test_pattern(64, 48, 30)).start()
        buses.append(second)
        n = len(got)
        wait_for(lambda: len(got) > n + 3, 10, "frames from the second bus")
        assert tap.bus is second and [b.name for b in second.branches()] == ["tap"]
        tap.stop()
        assert second.branches() == []
        second.stop()
    finally:
        tap.stop()
        for b in buses:
            if b is not None:
                b.stop()


def test_the_everyday_api_is_at_the_top_and_import_stays_light():
    code = (
        "import sys, openral\n"
        "assert 'openral.bus' not in sys.modules and 'openral.skills' not in sys.modules\n"
        "missing = [n for n in openral.__all__ if getattr(openral, n, None) is None]\n"
        "assert not missing, missing\n"
        "from openral import CameraBus, SkillRunner, Source\n"
        "from openral.bus import CameraBus as C\n"
        "assert CameraBus is C and 'openral.bus' in sys.modules\n"
        "try:\n"
        "    openral.NoSuchThing\n"
        "except AttributeError as e:\n"
        "    assert 'NoSuchThing' in str(e)\n"
        "else:\n"
        "    raise AssertionError('no error')\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_errors_carry_a_code_from_python_and_from_rust():
    from openral.errors import DetectorError, OpenralError, SidecarError, SpecError

    e = DetectorError("no weights", code="weights_missing")
    assert (str(e), e.code, e.args) == ("no weights", "weights_missing", ("no weights",))
    assert OpenralError("plain").code == "error" and isinstance(SidecarError("x"), OpenralError)
    assert SidecarError("x").code == "sidecar_error"  # each class its own default
    with pytest.raises(SpecError) as info:
        CameraBus(Source.test_pattern(width=0, height=48))
    assert info.value.code == "invalid_spec"


def test_every_core_error_variant_has_its_class_and_a_distinct_code():
    from openral import errors as E

    gpu = ("NoDriver", "NvrtcMissing", "Compile", "Cuda", "BadSurface", "Unsupported")
    detect = ("RuntimeMissing", "RuntimeTooOld", "RuntimeLoad", "RuntimeConflict", "ModelLoad",
              "ModelMismatch", "BadFrame", "BadConfig", "BadOutput", "Inference")  # fmt: skip
    want = {
        ("teebus", "Init"): E.BusError,
        ("teebus", "Spec"): E.SpecError,
        ("teebus", "Source"): E.SourceError,
        ("teebus", "SourceNotFound"): E.SourceError,
        ("teebus", "Frame"): E.FrameError,
        ("teebus", "BranchNotAttached"): E.BranchNotAttached,
        ("teebus", "BranchExists"): E.BranchExists,
        ("teebus", "BranchFailed"): E.BranchFailed,
        ("teebus", "MissingElement"): E.BusError,
        ("teebus", "State"): E.BusError,
        ("teebus", "Cuda"): E.GpuError,
        ("teebus", "Gst"): E.BusError,
        **{("nvmm", v): E.GpuError for v in gpu},
        **{("detect", v): E.DetectorError for v in detect},
    }
    samples = native_hook("_core_error_samples")()
    assert {(c, v) for c, v, _ in samples} == set(want)
    codes: dict[str, set[str]] = {}
    for crate, variant, exc in samples:
        assert type(exc) is want[(crate, variant)], (crate, variant, type(exc))
        assert isinstance(exc.code, str) and re.fullmatch(r"[a-z][a-z0-9_]*", exc.code)
        codes.setdefault(crate, set()).add(exc.code)
        if variant == "MissingElement":
            assert "gstreamer1.0-plugins-ugly" in str(exc), exc  # the package that has it
    for crate, found in codes.items():  # one code per variant within a crate
        assert len(found) == sum(1 for c, _ in want if c == crate), (crate, found)

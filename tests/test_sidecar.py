"""The VLM grounding sidecar (VLM_SIDECAR): its protocol, and the real server process started by
the client's auto-spawn with the scripted backend (the one permitted seam: a process boundary;
``tests/scripted_sidecar.py`` runs the shipped server with it, which the shipped server's own
command line cannot select); they need pyzmq and msgpack (the ``sidecar`` extra). Provisioning is
checked as commands only.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from helpers import REPO, wait_for
from open_vocab_helpers import (
    manifest_of,
    needs_sidecar,
)
from openral.bus import Frame
from openral.detectors import (
    CallbackSink,
    LocateAnythingDetector,
)
from openral.errors import DetectorError, SidecarError
from openral.schemas import ObjectsMetadata
from openral.skills import SkillRegistry
from photos import photo
from scripted_sidecar import SCRIPT as SCRIPTED_SIDECAR

# ----------------------------------------------------------------------------------------------
# Sidecar protocol (msgpack)
# ----------------------------------------------------------------------------------------------


@needs_sidecar
def test_protocol_round_trips_and_is_bounded():
    import msgpack

    from openral.sidecar import protocol as p

    req = p.DetectRequest(
        id=3, image=b"\x01\x02\x03" * 4, encoding="rgb8", width=2, height=2, query=["mug"]
    )
    assert p.decode_request(p.encode(req)) == req
    assert p.decode_request(p.encode(p.PingRequest())) == p.PingRequest()
    for resp in (
        p.PingResponse(backend="scripted", model="a.json", pid=7),
        p.DetectResponse(id=3, text="<ref>mug</ref>", timings={"infer_ms": 2.5}),
        p.ErrorResponse(code="model_error", message="boom"),
    ):
        assert p.decode_response(p.encode(resp)) == resp
    with pytest.raises(p.ProtocolError) as e:
        p.encode(req, max_bytes=10)
    assert e.value.code == "message_too_large"
    # The size check comes before unpacking: an oversize frame is refused unread.
    with pytest.raises(p.ProtocolError) as e:
        p.decode_request(b"\xc1" * 101, max_bytes=100)
    assert e.value.code == "message_too_large"

    def code(data: bytes) -> str:
        with pytest.raises(p.ProtocolError) as e:
            p.decode_request(data)
        return e.value.code

    assert code(b"\xc1garbage") == "malformed"
    assert code(msgpack.packb([1, 2])) == "malformed"
    assert code(msgpack.packb({"v": 99, "op": "ping"})) == "version_mismatch"
    assert code(msgpack.packb({"v": 1, "op": "exec"})) == "unknown_op"
    good = {"v": 1, "op": "detect", "id": 1, "image": b"\0" * 12, "encoding": "rgb8",
            "width": 2, "height": 2, "query": ["mug"]}  # fmt: skip
    assert p.decode_request(msgpack.packb(good, use_bin_type=True)).query == ["mug"]
    for bad in (
        {"image": b"\0" * 11},
        {"encoding": "png"},
        {"width": True},
        {"width": 0},
        {"query": []},
        {"query": ["mug", 3]},
        {"id": "1"},
        {"image": "not bytes"},
    ):
        assert code(msgpack.packb({**good, **bad}, use_bin_type=True)) == "bad_request", bad
    # Only the integer 1 is version 1 (True and 1.0 compare equal to it).
    for v in (True, 1.0):
        assert code(msgpack.packb({"v": v, "op": "ping"})) == "version_mismatch", v
    # The declared size is bounded before any image is looked at: per side and in pixels.
    jpeg = {**good, "encoding": "jpeg", "image": b"\xff\xd8"}
    for w, h in ((p.MAX_IMAGE_SIDE + 1, 1), (5000, 5000), (2**40, 2**40)):
        assert code(msgpack.packb({**jpeg, "width": w, "height": h})) == "image_too_large", (w, h)
    with pytest.raises(p.ProtocolError) as e:
        p.decode_response(msgpack.packb({"v": 1, "ok": True, "op": "detect", "id": 1}))
    assert e.value.code == "malformed"
    src = "".join(
        (REPO / "python" / "openral" / "sidecar" / f).read_text()
        for f in ("protocol.py", "server.py")
    )
    assert "import pickle" not in src and "pickle." not in src


@needs_sidecar
def test_endpoints_are_private_or_loopback(tmp_path: Path):
    from openral.sidecar import protocol as p

    assert p.check_endpoint("tcp://127.0.0.1:5557") == "tcp://127.0.0.1:5557"
    assert p.check_endpoint(f"ipc://{tmp_path}/s.sock")
    for bad in (
        "tcp://0.0.0.0:5557",
        "tcp://*:5557",
        "tcp://192.168.1.20:5557",
        "tcp://localhost:5557",
        "tcp://127.0.0.1:0",
        "inproc://sidecar",
        "ipc://relative/s.sock",
        "ipc:///" + "x" * 200,
    ):
        with pytest.raises(p.ProtocolError) as e:
            p.check_endpoint(bad)
        assert e.value.code == "bad_endpoint", bad
    folder = p.prepare_ipc_dir(f"ipc://{tmp_path}/private/s.sock")
    assert folder.stat().st_mode & 0o777 == 0o700
    open_dir = tmp_path / "open"
    open_dir.mkdir(mode=0o755)
    open_dir.chmod(0o755)
    with pytest.raises(p.ProtocolError, match="0700"):
        p.prepare_ipc_dir(f"ipc://{open_dir}/s.sock")
    # The socket file is looked at, never followed: only this user's socket is one.
    private = tmp_path / "private"
    assert p.check_ipc_socket(f"ipc://{private}/s.sock") is False
    for name, make in _NOT_SOCKETS.items():
        make(private / name)
        with pytest.raises(p.ProtocolError) as e:
            p.check_ipc_socket(f"ipc://{private}/{name}")
        assert e.value.code == "not_a_socket" and "not a socket" in str(e.value), name
    link = tmp_path / "linked"
    link.symlink_to(private, target_is_directory=True)
    with pytest.raises(p.ProtocolError, match="not a folder"):
        p.check_ipc_dir(f"ipc://{link}/s.sock")


def _make_file(path: Path) -> None:
    path.write_text("precious")


def _make_symlink(path: Path) -> None:
    target = path.parent.parent / f"{path.name}.target"
    target.write_text("precious")
    path.symlink_to(target)


def _make_folder(path: Path) -> None:
    path.mkdir()


#: Things that may sit at an ipc socket's path and are not sockets.
_NOT_SOCKETS = {
    "file.sock": _make_file,
    "link.sock": _make_symlink,
    "fifo.sock": lambda path: os.mkfifo(path),
    "folder.sock": _make_folder,
}


def _jpeg(w: int, h: int) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (w, h), (200, 30, 30)).save(buf, "JPEG")
    return buf.getvalue()


def _with_jpeg_size(jpeg: bytes, w: int, h: int) -> bytes:
    """The JPEG with the size in its frame header (SOF0) replaced: what a bomb looks like."""
    at = jpeg.index(b"\xff\xc0") + 5  # marker, length (2), precision (1): height, width
    return jpeg[:at] + h.to_bytes(2, "big") + w.to_bytes(2, "big") + jpeg[at + 4 :]


def test_images_are_decoded_only_as_declared_and_bounded_before_decoding():
    import io

    from PIL import Image

    from openral.sidecar import protocol as p

    def req(image: bytes, w: int, h: int, encoding: str = "jpeg") -> p.DetectRequest:
        return p.DetectRequest(
            id=1, image=image, encoding=encoding, width=w, height=h, query=["mug"]
        )

    def code(r: p.DetectRequest) -> str:
        with pytest.raises(p.ProtocolError) as e:
            p.decode_image(r)
        return e.value.code

    img = p.decode_image(req(_jpeg(64, 48), 64, 48))
    assert img.size == (64, 48) and img.mode == "RGB"
    raw = p.decode_image(req(bytes(range(6)) * 2, 2, 2, "rgb8"))
    assert raw.size == (2, 2) and raw.getpixel((1, 0)) == (3, 4, 5)
    # Another format declared as JPEG is not tried: Pillow opens it with the JPEG plug-in only.
    png = io.BytesIO()
    Image.new("RGB", (64, 48)).save(png, "PNG")
    assert code(req(png.getvalue(), 64, 48)) == "bad_image"
    assert code(req(b"not an image at all", 64, 48)) == "bad_image"
    # The header's size must be the declared one.
    assert code(req(_jpeg(64, 48), 48, 64)) == "bad_image"
    # A bomb: a few hundred bytes whose header claims 5000x5000 (25 MP, under Pillow's own
    # limit) or 60000x60000. Refused from the header: decoding would fail on the missing scan
    # data (bad_image) instead.
    small = _jpeg(8, 8)
    for w, h in ((5000, 5000), (60000, 60000)):
        assert code(req(_with_jpeg_size(small, w, h), 4096, 4096)) == "image_too_large", (w, h)
    assert code(req(_jpeg(8, 8), 4097, 4096)) == "image_too_large"
    # Truncated scan data of the declared size: an error, not a crash or a half image.
    assert code(req(_jpeg(64, 48)[:-200], 64, 48)) == "bad_image"


# ----------------------------------------------------------------------------------------------
# Sidecar: the real server process, started by the client, with the scripted backend
# ----------------------------------------------------------------------------------------------

MUG = "<ref>mug</ref><box><100><200><300><400></box>"
JAR = "<ref>jar</ref><box><500><500><600><700></box>"


def _script(tmp: Path, answers: list[Any], **opts: Any) -> Path:
    path = tmp / "answers.json"
    path.write_text(json.dumps({"answers": answers, **opts}))
    return path


@pytest.fixture
def make_client(tmp_path: Path, registry: SkillRegistry) -> Iterator[Any]:
    """Builds LocateAnythingDetector clients on a private ipc socket; closes them after."""
    made: list[LocateAnythingDetector] = []

    def make(answers: list[Any], **kw: Any) -> LocateAnythingDetector:
        opts = kw.pop("script_opts", {})
        script = _script(tmp_path, answers, **opts)
        kw.setdefault("endpoint", f"ipc://{tmp_path}/sock/la.sock")
        kw.setdefault("timeout_s", 10.0)
        kw.setdefault("startup_timeout_s", 30.0)
        kw.setdefault("restart_backoff_s", 0.05)
        kw.setdefault("python", sys.executable)
        kw.setdefault("server_script", SCRIPTED_SIDECAR)
        det = LocateAnythingDetector(
            manifest_of(registry, "locateanything-3b-nf4"), backend=f"scripted:{script}", **kw
        )
        made.append(det)
        return det

    yield make
    for det in made:
        det.close()


FRAME = np.zeros((480, 640, 3), np.uint8)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie child still answers kill(0); look at its state.
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split()[2] == "Z")


@needs_sidecar
def test_sidecar_round_trip_through_auto_spawn(make_client: Any):
    det = make_client([MUG + JAR], script_opts={"startup_delay_s": 0.3})
    assert det.status().pid is None, "nothing starts before the first frame"
    frame = photo("coffee")  # 600x400: fits inside 640x480, sent as is
    meta = det.detect(Frame(frame, sensor_id="kitchen"))
    st = det.status()
    assert st.pid is not None and st.running and st.backend == "scripted"
    assert [(d.label, d.class_id, d.confidence) for d in meta.detections] == [("mug", 0, 1.0)]
    assert meta.detections[0].bbox.xyxy == pytest.approx((60.0, 80.0, 180.0, 160.0))
    assert meta.sensor_id == "kitchen" and meta.model_id == "locateanything-3b-nf4@1.0.0"
    assert st.unmatched_labels == 1, "jar is not in the default query"
    det.set_query("bread, jar")
    assert det.labels == ["bread", "jar"]
    meta = det.detect(Frame(frame))
    assert [(d.label, d.class_id) for d in meta.detections] == [("jar", 1)]
    with pytest.raises(DetectorError) as e:
        det.set_query(" ,, ")
    assert e.value.code == "bad_query"
    assert det.status().requests == 2 and det.status().restarts == 0
    pid = st.pid
    det.close()
    wait_for(lambda: not _alive(pid), timeout=10, what="the sidecar to stop on close()")
    with pytest.raises(SidecarError) as e2:
        det.detect(Frame(frame))
    assert e2.value.code == "closed"


@pytest.mark.parametrize(("src", "size"), [((1280, 720), (640, 480)), ((333, 500), (640, 480))])
def test_letterbox_rect_is_where_the_bus_puts_the_picture(
    src: tuple[int, int], size: tuple[int, int]
):
    """A grey source frame through a real letterbox branch: the picture (non-black) lies
    exactly where letterbox_rect says, the borders (black) everywhere else — one case with
    borders above and below, one with an odd border split left and right."""
    from openral.bus import BranchSpec, CameraBus, Source, letterbox_rect

    (sw, sh), (dw, dh) = src, size
    with CameraBus(Source.appsrc(sw, sh, fps=30)) as bus:
        b = bus.attach(
            BranchSpec(name="vlm", format="RGB", width=dw, height=dh, resize="letterbox")
        )
        f = None
        for _ in range(50):
            bus.push(np.full((sh, sw, 3), 128, np.uint8))
            f = b.pull(timeout=0.2)
            if f is not None:
                break
        assert f is not None and f.array.shape == (dh, dw, 3)
        assert (f.source_width, f.source_height) == src
        picture = f.array.max(axis=2) > 64
    x, y, w, h = letterbox_rect(src, size)
    want = np.zeros((dh, dw), bool)
    want[y : y + h, x : x + w] = True
    assert (picture == want).all(), (np.argwhere(picture).min(0), np.argwhere(picture).max(0))


@needs_sidecar
def test_the_vlm_branch_is_letterboxed_by_the_bus_and_boxes_come_back_in_source_pixels(
    tmp_path: Path, registry: SkillRegistry
):
    """Through the runner the sidecar gets frames the bus letterboxed to input_size (640x480)
    from a 1280x720 source; the answer, normalised to that image, comes back in source pixels,
    stamped with the frame's capture time."""
    from openral.bus import CameraBus, Source
    from openral.detectors import DetectorRunner

    # The picture sits at y 60..420 of the 640x480 image, at half scale: the source rectangle
    # (320, 180)-(960, 540) is (160, 150)-(480, 330) there, i.e. 250..750 x 312.5..687.5 of 1000.
    answer = "<ref>mug</ref><box><250><312.5><750><687.5></box>"
    _, factory = _sidecar_factory(tmp_path, [answer])
    det = factory(manifest_of(registry, "locateanything-3b-nf4"))
    assert det.frame_size == (640, 480)
    step = 1_000_000_007  # capture times a second apart, far from the clock's
    seen: list[tuple[ObjectsMetadata, int, tuple[int, ...], tuple[int, int]]] = []

    def sink(meta: ObjectsMetadata, frame: Any) -> None:
        src = (frame.source_width, frame.source_height)
        seen.append((meta, frame.capture_ns, frame.array.shape, src))

    try:
        with (
            CameraBus(Source.appsrc(1280, 720, fps=30), sensor_id="head") as bus,
            DetectorRunner(bus, det, frame_sinks=[sink], max_fps=10) as runner,
        ):
            spec = runner.branch.spec if runner.branch else None
            assert spec is not None and (spec.width, spec.height) == (640, 480)
            assert spec.resize == "letterbox"
            img = np.full((720, 1280, 3), 90, np.uint8)
            for i in range(1, 200):
                bus.push(img, capture_ns=i * step)
                time.sleep(0.05)
                if len(seen) >= 2:
                    break
            wait_for(lambda: len(seen) >= 2, timeout=30, what="two sidecar results")
            assert runner.last_error is None
    finally:
        det.close()
    for meta, capture_ns, shape, src in seen:
        assert shape == (480, 640, 3) and src == (1280, 720)
        assert meta.stamp_ns == capture_ns and capture_ns % step == 0
        assert meta.sensor_id == "head"
        assert [(d.label, d.class_id) for d in meta.detections] == [("mug", 0)]
        assert meta.detections[0].bbox.xyxy == pytest.approx((320.0, 180.0, 960.0, 540.0))


def test_the_preview_draws_source_boxes_where_they_are_in_a_letterboxed_frame(tmp_path: Path):
    """A frame sink gets the branch's letterboxed frame with boxes in source pixels: the
    annotated preview moves them into the frame before drawing."""
    from PIL import Image

    from openral.bus import BranchSpec, CameraBus, Source
    from openral.preview import PreviewWriter
    from openral.schemas import BBox, ObjectDetection2D

    with CameraBus(Source.appsrc(1280, 720, fps=30)) as bus:
        b = bus.attach(
            BranchSpec(name="vlm", format="RGB", width=640, height=480, resize="letterbox")
        )
        f = None
        for _ in range(50):
            bus.push(np.full((720, 1280, 3), 90, np.uint8))
            f = b.pull(timeout=0.2)
            if f is not None:
                break
        assert f is not None
        mug = ObjectDetection2D(
            label="mug", class_id=0, confidence=1.0, bbox=BBox.from_xyxy(320, 180, 960, 540)
        )
        meta = ObjectsMetadata(
            stamp_ns=f.capture_ns, frame_id="cam0", sensor_id="cam0", model_id="la@1",
            detections=[mug],
        )  # fmt: skip
        preview = PreviewWriter(tmp_path)
        preview(meta, f)
        preview.close()
    png = np.asarray(Image.open(preview.pngs[0]))
    assert png.shape == (480, 640, 3)
    outline = png[240, 160]  # the box's left edge at half scale, 60 px below the border
    assert tuple(outline) != (90, 90, 90) and tuple(png[240, 320]) == (90, 90, 90)
    assert (png[240, 161] == outline).all() and tuple(png[240, 150]) == (90, 90, 90)


def test_unletterboxed_boxes_stay_inside_the_source_frame():
    """A box reaching into the borders is clipped to the source frame by the builder."""
    from openral.bus import unletterbox
    from openral.detectors import metadata_from_boxes

    box = unletterbox((0.0, 0.0, 640.0, 240.0), (640, 480), (1280, 720))
    assert box == (0.0, -120.0, 1280.0, 360.0)
    meta = metadata_from_boxes(
        [("mug", 1.0, *box)],
        ["mug"],
        stamp_ns=1,
        sensor_id="cam0",
        model_id="la@1",
        frame_size=(1280, 720),
    )
    assert meta.detections[0].bbox.xyxy == (0.0, 0.0, 1280.0, 360.0)


@needs_sidecar
def test_sidecar_timeout_resets_the_socket(make_client: Any):
    det = make_client([MUG, {"answer": MUG, "delay_s": 1.5}, MUG], timeout_s=0.4)
    det.detect(Frame(FRAME))  # starts the server
    t0 = time.monotonic()
    with pytest.raises(SidecarError) as e:
        det.detect(Frame(FRAME))  # answer 1 takes 1.5 s: past the timeout
    assert e.value.code == "timeout"
    assert 0.4 <= time.monotonic() - t0 < 2.5
    time.sleep(2.0)  # the server finishes the hung request (its reply goes nowhere)
    meta = det.detect(Frame(FRAME))  # a fresh REQ socket: no "cannot send" state error
    assert [d.label for d in meta.detections] == ["mug"]
    st = det.status()
    assert st.timeouts == 1 and st.running and st.restarts == 0
    assert st.last_error is not None and st.last_error.startswith("timeout")


@needs_sidecar
def test_sidecar_restarts_after_sigkill(make_client: Any):
    det = make_client([MUG])
    det.detect(Frame(FRAME))
    first = det.status().pid
    assert first is not None
    os.kill(first, signal.SIGKILL)
    wait_for(lambda: not det.status().running, timeout=5, what="the sidecar to die")
    meta = det.detect(Frame(FRAME))
    st = det.status()
    assert [d.label for d in meta.detections] == ["mug"]
    assert st.restarts == 1 and st.pid not in (None, first) and st.running


@needs_sidecar
def test_sidecar_crash_mid_request_is_retried_on_a_new_server(make_client: Any):
    det = make_client([MUG, {"exit": 3}])
    det.detect(Frame(FRAME))
    meta = det.detect(Frame(FRAME))  # answer 1 kills the server; the retry gets answer 0 again
    assert [d.label for d in meta.detections] == ["mug"]
    assert det.status().restarts == 1


@needs_sidecar
def test_sidecar_gives_up_after_repeated_crashes(make_client: Any):
    det = make_client([{"exit": 5}], max_restarts=2)
    codes = []
    for _ in range(4):
        with pytest.raises(SidecarError) as e:
            det.detect(Frame(FRAME))
        codes.append(e.value.code)
    assert codes == ["crashed"] * 4
    assert det.status().restarts == 2 and "in a row" in str(e.value)


@needs_sidecar
def test_sidecar_malformed_and_junk_replies_are_safe(make_client: Any):
    det = make_client([{"raw_reply": "this is not msgpack"}, "I see nothing <box>None</box>", MUG])
    with pytest.raises(SidecarError) as e:
        det.detect(Frame(FRAME))
    assert e.value.code == "malformed"
    assert det.detect(Frame(FRAME)).detections == []  # junk grounding text: no boxes, no error
    assert [d.label for d in det.detect(Frame(FRAME)).detections] == ["mug"]
    assert det.status().restarts == 0


@needs_sidecar
def test_sidecar_oversize_messages_are_refused(make_client: Any):
    # The client refuses to send a request over its limit (raw 640x480 RGB is 921 600 bytes).
    det = make_client([MUG], image_encoding="rgb8", max_message_bytes=200_000)
    with pytest.raises(SidecarError) as e:
        det.detect(Frame(FRAME))
    assert e.value.code == "message_too_large"
    assert det.status().pid is None, "nothing was sent"
    # A reply over the server's limit becomes a typed error reply.
    big = make_client([{"answer": MUG, "repeat": 10_000}, MUG], max_message_bytes=200_000)
    with pytest.raises(SidecarError) as e:
        big.detect(Frame(FRAME))
    assert e.value.code == "response_too_large"
    assert [d.label for d in big.detect(Frame(FRAME)).detections] == ["mug"]


@needs_sidecar
def test_sidecar_server_drops_oversize_requests_unread(tmp_path: Path):
    import msgpack
    import zmq

    from openral.sidecar import protocol as p
    from openral.sidecar.provision import server_command, server_env

    endpoint = f"ipc://{tmp_path}/sock/s.sock"
    cmd = server_command(
        python=sys.executable,
        socket=endpoint,
        backend=f"scripted:{_script(tmp_path, [MUG])}",
        script=SCRIPTED_SIDECAR,
        max_message_bytes=64 * 1024,
    )
    proc = subprocess.Popen(cmd, env=server_env(), stderr=subprocess.PIPE)
    ctx = zmq.Context()
    try:

        def ask(data: bytes, timeout_ms: int) -> bytes | None:
            s = ctx.socket(zmq.REQ)
            s.setsockopt(zmq.LINGER, 0)
            s.connect(endpoint)
            s.send(data)
            got = s.recv() if s.poll(timeout_ms) else None
            s.close(0)
            return got

        assert ask(p.encode(p.PingRequest()), 10_000) is not None
        assert ask(b"\x00" * (256 * 1024), 1000) is None, "libzmq drops the oversize peer"
        reply = ask(msgpack.packb({"v": 2, "op": "ping"}), 5000)
        assert reply is not None
        err = p.decode_response(reply)
        assert isinstance(err, p.ErrorResponse) and err.code == "version_mismatch"
        assert isinstance(
            p.decode_response(ask(p.encode(p.PingRequest()), 5000) or b""), p.PingResponse
        )
        # SIGTERM: a clean exit that removes the socket file.
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert not p.ipc_path(endpoint).exists()
    finally:
        ctx.term()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        assert proc.stderr is not None
        proc.stderr.close()


class _Server:
    """A server process started by hand (not by a client) with the scripted backend."""

    def __init__(self, tmp: Path, endpoint: str, answers: list[Any], **opts: Any):
        from openral.sidecar.provision import server_command, server_env

        self.endpoint = endpoint
        script = tmp / f"answers-{len(list(tmp.glob('answers-*')))}.json"
        script.write_text(json.dumps({"answers": answers, **opts}))
        cmd = server_command(
            python=sys.executable,
            socket=endpoint,
            backend=f"scripted:{script}",
            script=SCRIPTED_SIDECAR,
        )
        self.proc = subprocess.Popen(
            cmd, env=server_env(), stderr=subprocess.PIPE, text=True, errors="replace"
        )

    def stderr(self, timeout: float = 30) -> tuple[int, str]:
        """Its exit status and log, once it has exited."""
        _, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, err

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.communicate(timeout=10)


def _ask(endpoint: str, frames: list[bytes], timeout_ms: int = 10_000) -> bytes | None:
    """One request (as these frames) on a fresh REQ socket; the reply, or ``None``."""
    import zmq

    ctx = zmq.Context()
    s = ctx.socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    try:
        s.connect(endpoint)
        s.send_multipart(frames)
        reply: bytes | None = s.recv() if s.poll(timeout_ms) else None
        return reply
    finally:
        s.close(0)
        ctx.term()


def _reply_code(endpoint: str, frames: list[bytes]) -> str:
    from openral.sidecar import protocol as p

    reply = _ask(endpoint, frames)
    assert reply is not None, f"no reply to {frames!r:.80}"
    resp = p.decode_response(reply)
    if isinstance(resp, p.ErrorResponse):
        return resp.code
    return resp.op


@needs_sidecar
def test_sidecar_server_survives_hostile_requests(tmp_path: Path):
    """Garbage, multipart frames, wrong msgpack types, bad images and oversize frames against
    the real server: each gets an error reply (or, oversize, a dropped peer), and it lives on."""
    import socket

    import msgpack

    from openral.sidecar import protocol as p

    endpoint = f"ipc://{tmp_path}/sock/s.sock"
    server = _Server(tmp_path, endpoint, [MUG], decode_images=True)
    try:
        assert _reply_code(endpoint, [p.encode(p.PingRequest())]) == "ping"
        good = {"v": 1, "op": "detect", "id": 1, "image": _jpeg(64, 48), "encoding": "jpeg",
                "width": 64, "height": 48, "query": ["mug"]}  # fmt: skip

        def pack(obj: Any) -> bytes:
            return bytes(msgpack.packb(obj, use_bin_type=True))

        assert _reply_code(endpoint, [pack(good)]) == "detect"
        deep = b"\x91" * 100_000 + b"\x00"  # [[[...[0]...]]]: 100 000 one-element arrays

        def bomb(w: int, h: int) -> bytes:
            return _with_jpeg_size(_jpeg(8, 8), w, h)

        cases: list[tuple[list[bytes], str]] = [
            ([b"\xc1 definitely not msgpack"], "malformed"),
            ([b""], "malformed"),
            ([pack(good), pack(good)], "malformed"),  # multipart: two frames
            ([b"", b"", b""], "malformed"),
            ([pack([1, 2, 3])], "malformed"),
            ([pack({1: "int keys"})], "malformed"),
            ([deep], "malformed"),
            ([pack({"v": True, "op": "ping"})], "version_mismatch"),
            ([pack({"v": 1, "op": ["ping"]})], "unknown_op"),
            ([pack({**good, "query": "mug"})], "bad_request"),
            ([pack({**good, "query": [{"a": 1}]})], "bad_request"),
            ([pack({**good, "image": ["not", "bytes"]})], "bad_request"),
            ([pack({**good, "width": 2**63})], "image_too_large"),
            ([pack({**good, "id": 2**64 - 1})], "detect"),
            ([pack({**good, "image": _jpeg(48, 64)})], "bad_image"),
            ([pack({**good, "image": b"GIF89a not a jpeg"})], "bad_image"),
            # Declared 64x48, the header says 5000x5000 or 60000x60000: a bomb, refused unread.
            ([pack({**good, "image": bomb(5000, 5000)})], "image_too_large"),
            ([pack({**good, "image": bomb(60000, 60000)})], "image_too_large"),
        ]
        for frames, want in cases:
            assert _reply_code(endpoint, frames) == want, frames[0][:40]
            assert server.proc.poll() is None, f"the server died on {frames[0][:40]!r}"
        # Oversize: libzmq drops the peer unread; the server is not disturbed.
        assert _ask(endpoint, [b"\0" * (p.DEFAULT_MAX_MESSAGE_BYTES + 1)], 1000) is None
        # Not even ZMTP: raw bytes on the socket file.
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        raw.connect(str(p.ipc_path(endpoint)))
        raw.sendall(b"GET / HTTP/1.1\r\n\r\n" + os.urandom(4096))
        raw.close()
        assert _reply_code(endpoint, [p.encode(p.PingRequest())]) == "ping"
        assert server.proc.poll() is None
    finally:
        server.stop()


@needs_sidecar
@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", sorted(_NOT_SOCKETS))
def test_sidecar_server_never_deletes_what_is_not_its_socket(tmp_path: Path, name: str):
    folder = tmp_path / "sock"
    folder.mkdir(mode=0o700)
    path = folder / name
    _NOT_SOCKETS[name](path)
    before = os.lstat(path)
    server = _Server(tmp_path, f"ipc://{path}", [MUG])
    code, err = server.stderr()
    assert code == 2 and "not a socket" in err, err
    after = os.lstat(path)
    assert (after.st_ino, after.st_mode) == (before.st_ino, before.st_mode), "it was replaced"
    if path.is_file():
        assert path.read_text() == "precious"


@needs_sidecar
def test_sidecar_server_clears_only_a_stale_socket(tmp_path: Path):
    """A socket nobody listens on (a crashed server's) is replaced; a live server's is not."""
    import socket

    from openral.sidecar import protocol as p

    folder = tmp_path / "sock"
    folder.mkdir(mode=0o700)
    endpoint = f"ipc://{folder}/s.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(p.ipc_path(endpoint)))
    stale.close()  # the file stays, nobody listens
    first = _Server(tmp_path, endpoint, [MUG])
    try:
        reply = p.decode_response(_ask(endpoint, [p.encode(p.PingRequest())]) or b"")
        assert isinstance(reply, p.PingResponse) and reply.pid == first.proc.pid
        second = _Server(tmp_path, endpoint, [MUG])
        code, err = second.stderr()
        assert code == 2 and "another server is listening" in err, err
        reply = p.decode_response(_ask(endpoint, [p.encode(p.PingRequest())]) or b"")
        assert isinstance(reply, p.PingResponse) and reply.pid == first.proc.pid
    finally:
        first.stop()


@needs_sidecar
def test_client_checks_the_ipc_folder_before_connecting(tmp_path: Path, registry: SkillRegistry):
    """Before it connects to a server it did not start, the client checks that the socket's
    folder is its own alone and the path holds its socket."""
    m = manifest_of(registry, "locateanything-3b-nf4")
    folder = tmp_path / "sock"
    folder.mkdir(mode=0o700)
    endpoint = f"ipc://{folder}/la.sock"
    server = _Server(tmp_path, endpoint, [MUG])
    try:
        wait_for(lambda: (folder / "la.sock").exists(), timeout=30, what="the server's socket")
        det = LocateAnythingDetector(m, endpoint=endpoint, spawn=False, timeout_s=10)
        try:
            assert [d.label for d in det.detect(Frame(FRAME)).detections] == ["mug"]
        finally:
            det.close()
        folder.chmod(0o755)  # now anyone could have put their socket here
        det = LocateAnythingDetector(m, endpoint=endpoint, spawn=False, timeout_s=10)
        try:
            with pytest.raises(SidecarError) as e:
                det.detect(Frame(FRAME))
            assert e.value.code == "bad_endpoint" and "0700" in str(e.value)
            assert det.status().requests == 0
        finally:
            det.close()
    finally:
        folder.chmod(0o700)
        server.stop()
    (folder / "la.sock").unlink(missing_ok=True)
    (folder / "la.sock").write_text("not a socket")
    det = LocateAnythingDetector(m, endpoint=endpoint, spawn=False, timeout_s=10)
    try:
        with pytest.raises(SidecarError) as e:
            det.detect(Frame(FRAME))
        assert e.value.code == "not_a_socket"
    finally:
        det.close()
    assert (folder / "la.sock").read_text() == "not a socket"


@needs_sidecar
def test_remote_code_runs_only_from_a_pinned_commit(tmp_path: Path, registry: SkillRegistry):
    from openral.sidecar import protocol as p
    from openral.sidecar import provision as prov
    from openral.sidecar import server

    m = manifest_of(registry, "locateanything-3b-nf4")
    assert m.sidecar is not None and m.sidecar.trust_remote_code
    assert prov.model_args(m) == (prov.DEFAULT_MODEL, prov.DEFAULT_REVISION)
    assert p.is_commit_hash(prov.DEFAULT_REVISION)
    det = LocateAnythingDetector(m, endpoint=f"ipc://{tmp_path}/s/la.sock")
    assert (det.model_ref, det.revision, det.trust_remote_code) == (
        prov.DEFAULT_MODEL,
        prov.DEFAULT_REVISION,
        True,
    )
    det.close()
    # The server refuses remote code from a branch, a tag or the default branch...
    for revision in (None, "main", "v1.0", prov.DEFAULT_REVISION[:12]):
        with pytest.raises(p.ProtocolError) as e:
            server.make_backend("locateanything", prov.DEFAULT_MODEL, "nf4", revision, None, True)
        assert e.value.code == "unpinned_revision", revision
    # ...but not from a commit, a local folder, or without remote code.
    server.make_backend("locateanything", "org/m", "nf4", prov.DEFAULT_REVISION, None, True)
    server.make_backend("locateanything", str(tmp_path), "nf4", None, None, True)
    server.make_backend("locateanything", "org/m", "nf4", "main", None, False)
    # The real server process says so and exits before loading anything.
    cmd = prov.server_command(
        python=sys.executable,
        socket=f"ipc://{tmp_path}/s2/la.sock",
        model="nvidia/LocateAnything-3B",
        revision="main",
        trust_remote_code=True,
    )
    out = subprocess.run(cmd, env=prov.server_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "40-hex commit" in out.stderr, out.stderr
    # A manifest built without the loader's checks still cannot start it unpinned.
    unpinned = m.model_copy(update={"weights_uri": "hf://nvidia/LocateAnything-3B@main"})
    with pytest.raises(SidecarError) as e2:
        prov.model_args(unpinned)
    assert e2.value.code == "unpinned_revision"


@needs_sidecar
def test_sidecar_refuses_other_hosts_and_reports_start_failures(
    tmp_path: Path, registry: SkillRegistry, make_client: Any
):
    from openral.sidecar.provision import server_command, server_env

    cmd = server_command(
        python=sys.executable,
        socket="tcp://0.0.0.0:5557",
        backend=f"scripted:{_script(tmp_path, [MUG])}",
        script=SCRIPTED_SIDECAR,
    )
    out = subprocess.run(cmd, env=server_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "127.0.0.1" in out.stderr
    m = manifest_of(registry, "locateanything-3b-nf4")
    with pytest.raises(SidecarError) as e:
        LocateAnythingDetector(m, endpoint="tcp://10.0.0.5:5557")
    assert e.value.code == "bad_endpoint"
    # A server that cannot load: start_failed, with its log.
    det = make_client([MUG])
    (tmp_path / "answers.json").write_text("[]")
    with pytest.raises(SidecarError) as e:
        det.detect(Frame(FRAME))
    assert e.value.code == "start_failed" and "no answers" in str(e.value)
    # No sidecar venv: a clear pointer to `openral sidecar provision`.
    det = LocateAnythingDetector(
        m, endpoint=f"ipc://{tmp_path}/sock2/la.sock", python=tmp_path / "no" / "python"
    )
    with pytest.raises(SidecarError) as e:
        det.detect(Frame(FRAME))
    det.close()
    assert e.value.code == "sidecar_missing" and "openral sidecar provision" in str(e.value)


@needs_sidecar
def test_the_shipped_server_cannot_be_told_to_run_the_scripted_backend(tmp_path: Path):
    """Production configuration cannot select the tests' backend: the shipped server refuses it
    before binding, and ``openral sidecar serve`` has no option to name a backend."""
    from typer.testing import CliRunner

    from openral.cli.sidecar import sidecar_app
    from openral.sidecar.provision import server_command, server_env

    endpoint = f"ipc://{tmp_path}/sock/s.sock"
    cmd = server_command(
        python=sys.executable, socket=endpoint, backend=f"scripted:{_script(tmp_path, [MUG])}"
    )
    out = subprocess.run(cmd, env=server_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert "unknown backend 'scripted:" in out.stderr and "this server has: locateanything)" in (
        out.stderr
    )
    assert not (tmp_path / "sock" / "s.sock").exists()
    # The same arguments through the tests' program reach a serving scripted backend.
    proc = subprocess.Popen(
        server_command(
            python=sys.executable,
            socket=endpoint,
            backend=f"scripted:{_script(tmp_path, [MUG])}",
            script=SCRIPTED_SIDECAR,
        ),
        env=server_env(),
        stderr=subprocess.DEVNULL,
    )
    try:
        from openral.sidecar import protocol as p

        reply = _ask(endpoint, [p.encode(p.PingRequest())])
        assert reply is not None
        ping = p.decode_response(reply)
        assert isinstance(ping, p.PingResponse) and ping.backend == "scripted"
    finally:
        proc.terminate()
        proc.wait(10)
    out = CliRunner().invoke(sidecar_app, ["serve", "--backend", "scripted:a.json"])
    assert out.exit_code == 2 and "No such option" in out.output, out.output


@needs_sidecar
def test_sidecar_server_exits_when_its_parent_is_gone(tmp_path: Path):
    from openral.sidecar.provision import server_command, server_env

    parent = subprocess.Popen([sys.executable, "-c", "pass"])
    parent.wait()
    cmd = server_command(
        python=sys.executable,
        socket=f"ipc://{tmp_path}/sock/s.sock",
        backend=f"scripted:{_script(tmp_path, [MUG])}",
        script=SCRIPTED_SIDECAR,
        parent_pid=parent.pid,
    )
    proc = subprocess.run(cmd, env=server_env(), capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0 and "is gone" in proc.stderr


def _sidecar_factory(
    tmp: Path, answers: list[Any], *, socket_each: bool = False
) -> tuple[list[Any], Any]:
    """A detector factory for SkillRunner: scripted-sidecar clients on a private socket (one
    socket each with ``socket_each``, for sidecars alive at once), and the list of those it
    made."""
    script = _script(tmp, answers)
    made: list[LocateAnythingDetector] = []

    def factory(m: Any) -> LocateAnythingDetector:
        n = len(made) if socket_each else ""
        made.append(
            LocateAnythingDetector(
                m,
                endpoint=f"ipc://{tmp}/sock/la{n}.sock",
                backend=f"scripted:{script}",
                python=sys.executable,
                server_script=SCRIPTED_SIDECAR,
            )
        )
        return made[-1]

    return made, factory


@contextlib.contextmanager
def _sidecar_runner(
    tmp: Path, registry: SkillRegistry, **options: Any
) -> Iterator[tuple[Any, list[Any], list[ObjectsMetadata]]]:
    """A SkillRunner on a photo camera whose detectors are scripted sidecars (each answer: a mug
    and a jar): the runner, the detectors it made and the results."""
    from openral.bus import CameraBus, Source, default_photos_dir
    from openral.skills import SkillRunner

    made, factory = _sidecar_factory(tmp, [MUG + JAR])
    got: list[ObjectsMetadata] = []
    with (
        CameraBus(Source.images(default_photos_dir(), fps=10), sensor_id="cam0") as bus,
        SkillRunner(
            bus,
            registry,
            [CallbackSink(got.append)],
            allow_noncommercial=True,
            detector_factory=factory,
            max_fps=10,
            **options,
        ) as runner,
    ):
        yield runner, made, got


@needs_sidecar
def test_set_query_through_the_skill_runner(tmp_path: Path, registry: SkillRegistry):
    from openral.skills import build_tool_palette
    from openral.skills.palette import SetDetectorQuery

    with _sidecar_runner(tmp_path, registry) as (runner, made, got):
        palette = build_tool_palette(registry, allow_noncommercial=True)
        runner.handle(palette.parse_call("ExecuteSkill", {"skill": "locateanything-3b-nf4"}))
        wait_for(lambda: any(m.detections for m in got), timeout=30, what="mug results")
        assert {d.label for m in got for d in m.detections} == {"mug"}
        runner.handle(SetDetectorQuery(query="jar, bread"))
        n = len(got)
        wait_for(
            lambda: any(d.label == "jar" for m in got[n:] for d in m.detections),
            timeout=30,
            what="jar results after SetDetectorQuery",
        )
        assert made[0].status().running
    assert made and made[0].status().pid is None, "closing the runner stopped the sidecar"


@needs_sidecar
def test_an_idle_sidecar_is_released_and_comes_back(tmp_path: Path, registry: SkillRegistry):
    """The goal's query retargets the sidecar at activation; after cancel and the idle time the
    sidecar process has exited; the next activation starts a new one."""
    with _sidecar_runner(tmp_path, registry, idle_release_s=0.5) as (runner, made, got):
        runner.activate("locateanything-3b-nf4", goal={"query": "jar"})
        wait_for(lambda: any(m.detections for m in got), timeout=30, what="jar results")
        assert {d.label for m in got for d in m.detections} == {"jar"}
        pid = made[0].status().pid
        assert pid is not None and _alive(pid)
        runner.deactivate()
        wait_for(lambda: not _alive(pid), timeout=15, what="the idle sidecar to exit")
        assert runner.status().loaded == ()
        got.clear()
        runner.activate("locateanything-3b-nf4")
        wait_for(lambda: any(m.detections for m in got), timeout=30, what="results again")
        assert len(made) == 2 and made[1].status().pid not in (None, pid)


# ----------------------------------------------------------------------------------------------
# Provisioning (commands only: provisioning downloads several GB)
# ----------------------------------------------------------------------------------------------


def test_provision_installs_the_hash_locked_requirements(tmp_path: Path):
    from openral.sidecar import provision as prov

    venv = tmp_path / "sc"
    cmds = prov.provision_commands(venv, python="/usr/bin/python3", extra=["einops"])
    assert cmds[0] == ["/usr/bin/python3", "-m", "venv", str(venv)]
    py = str(venv / "bin" / "python")
    locked = cmds[1]
    assert locked[:4] == [py, "-m", "pip", "install"]
    # Everything from the lock, every file checked against its hash, no sdist build scripts,
    # and no package named loose on the command line (that would be installed unhashed).
    assert "--require-hashes" in locked and locked[-2:] == ["--requirement", str(prov.LOCK_FILE)]
    assert locked[locked.index("--only-binary") + 1] == ":all:"
    assert not any("==" in a for a in locked)
    # An extra requirement is a step of its own after the locked install, never mixed in.
    assert cmds[2][:4] == [py, "-m", "pip", "install"] and cmds[2][-1] == "einops"
    assert "--require-hashes" not in cmds[2] and len(cmds) == 3
    assert len(prov.provision_commands(venv)) == 2, "no pip self-upgrade from PyPI, unhashed"


def test_the_lock_file_pins_and_hashes_every_requirement():
    from openral.sidecar import provision as prov

    pins = prov.lock_pins()  # raises bad_lock for any entry without == and a hash
    for req in prov.SIDECAR_REQUIREMENTS:
        name, _, version = req.partition("==")
        name = name.split(">")[0].split("<")[0]
        assert name in pins, req
        if version:
            assert pins[name] == version, req
    for dep in ("torch", "triton", "nvidia-cudnn-cu12", "tokenizers", "huggingface-hub"):
        assert dep in pins, f"{dep} (a dependency) is locked too"
    # requirements.in, SIDECAR_REQUIREMENTS and the lock's own header agree, and the header is
    # the command that regenerates it.
    lines = prov.REQUIREMENTS_IN.read_text().splitlines()
    assert [x for x in lines if x and not x.startswith("#")] == list(prov.SIDECAR_REQUIREMENTS)
    assert prov.LOCK_COMMAND in prov.LOCK_FILE.read_text()
    assert prov.LOCK_COMMAND in prov.REQUIREMENTS_IN.read_text()


def test_a_lock_without_hashes_is_refused(tmp_path: Path):
    from openral.sidecar import provision as prov

    bad = tmp_path / "bad.lock"
    bad.write_text("torch==2.9.1 \\\n    --hash=sha256:00\ntransformers==4.57.1\n")
    with pytest.raises(SidecarError) as e:
        prov.provision_steps(tmp_path / "v", lock=bad)
    assert e.value.code == "bad_lock" and "transformers" in str(e.value)
    with pytest.raises(SidecarError) as e:
        prov.provision_steps(tmp_path / "v", lock=tmp_path / "missing.lock")
    assert e.value.code == "lock_missing"


class _RecordedProgress:
    def __init__(self) -> None:
        self.events: list[tuple[str, str]] = []

    def begin(self, step: Any, index: int, count: int) -> None:
        self.events.append(("begin", f"{index}/{count} {step.title}"))

    def output(self, step: Any, line: str) -> None:
        self.events.append(("output", line))

    def end(self, step: Any) -> None:
        self.events.append(("end", step.title))


PIP_OUTPUT = [
    "Ignoring colorama: markers 'sys_platform == \"win32\"' don't match your environment",
    "Collecting accelerate==1.11.0 (from -r requirements.lock (line 3))",
    "  Downloading accelerate-1.11.0-py3-none-any.whl (375 kB)",
    "Collecting torch==2.9.1 (from -r requirements.lock (line 90))",
    "Installing collected packages: accelerate, torch",
]


def test_provision_runs_the_steps_with_progress(tmp_path: Path):
    from openral.sidecar import provision as prov

    venv = tmp_path / "sc"
    ran: list[tuple[list[str], dict[str, str]]] = []

    def run(cmd: Any, env: Any, on_line: Any) -> int:
        ran.append((list(cmd), dict(env)))
        for line in PIP_OUTPUT if "pip" in cmd else []:
            on_line(line)
        return 0

    progress = _RecordedProgress()
    os.environ["PYTHONPATH"] = "/somewhere"
    try:
        assert prov.provision(venv, run=run, progress=progress) == venv / "bin" / "python"
    finally:
        del os.environ["PYTHONPATH"]
    assert [c for c, _ in ran] == prov.provision_commands(venv)
    assert all("PYTHONPATH" not in env for _, env in ran)
    assert progress.events[0] == ("begin", "0/2 create the venv")
    assert ("output", PIP_OUTPUT[1]) in progress.events and progress.events[-1][0] == "end"
    assert [prov.pip_event(x) for x in PIP_OUTPUT] == [
        ("skip", "colorama"),
        ("collect", "accelerate==1.11.0"),
        ("download", "accelerate-1.11.0-py3-none-any.whl (375 kB)"),
        ("collect", "torch==2.9.1"),
        ("install", "accelerate, torch"),
    ]

    # The rich display: one bar per step, advanced per package collected.
    from rich.console import Console
    from rich.progress import Progress

    from openral.cli.sidecar import _RichProgress

    with Progress(console=Console(file=io.StringIO())) as bar:
        prov.provision(venv, run=run, progress=_RichProgress(bar))
        tasks = bar.tasks
    assert len(tasks) == 2 and all(t.finished for t in tasks)
    assert tasks[1].total == len(prov.lock_pins()) - 1, "the skipped entry left the total"

    def fail(cmd: Any, env: Any, on_line: Any) -> int:
        on_line("ERROR: THESE PACKAGES DO NOT MATCH THE HASHES FROM THE REQUIREMENTS FILE.")
        return 1 if "pip" in cmd else 0

    with pytest.raises(SidecarError) as e:
        prov.provision(venv, run=fail)
    assert e.value.code == "provision_failed" and "DO NOT MATCH THE HASHES" in str(e.value)

    def cannot(cmd: Any, env: Any, on_line: Any) -> int:
        raise FileNotFoundError(cmd[0])

    with pytest.raises(SidecarError) as e:
        prov.provision(venv, run=cannot)
    assert e.value.code == "provision_failed"


def test_provision_helpers(tmp_path: Path):
    from openral.sidecar import provision as prov

    env = prov.server_env({"PATH": "/bin", "PYTHONPATH": "x", "PYTHONHOME": "y", "HOME": "/h"})
    assert env == {"PATH": "/bin", "HOME": "/h"}
    venv = tmp_path / "sc"
    assert prov.sidecar_python(venv) == venv / "bin" / "python"
    assert (
        prov.default_endpoint().startswith("ipc://") and str(os.getuid()) in prov.default_endpoint()
    )
    lines: list[str] = []
    code = prov.run_streaming([sys.executable, "-c", "print('a'); print('b')"], {}, lines.append)
    assert code == 0 and lines == ["a", "b"]
    assert prov.run_streaming([sys.executable, "-c", "raise SystemExit(3)"], {}, print) == 3


def test_sidecar_cli(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    from typer.testing import CliRunner

    from openral.cli.sidecar import sidecar_app
    from openral.sidecar import provision as prov

    runner = CliRunner()
    out = runner.invoke(
        sidecar_app, ["provision", "--venv", str(tmp_path / "v"), "--with", "einops", "--dry-run"]
    )
    assert out.exit_code == 0, out.output
    assert "-m venv" in out.output and "--require-hashes" in out.output
    assert str(prov.LOCK_FILE) in out.output and "not hash-checked" in out.output
    assert not (tmp_path / "v").exists()
    out = runner.invoke(sidecar_app, ["provision", "--lock", str(tmp_path / "no.lock")])
    assert out.exit_code == 66 and "cannot read the sidecar lock file" in out.output
    assert "[lock_missing]" in out.output
    out = runner.invoke(
        sidecar_app,
        ["serve", "--python", str(tmp_path / "missing"), "--socket", "tcp://127.0.0.1:5999"],
    )
    assert out.exit_code == 69 and "openral sidecar provision" in out.output
    assert "[sidecar_missing]" in out.output
    # serve's defaults run the bundled skill's pinned commit, trusting its code.
    started: list[list[str]] = []
    monkeypatch.setattr(prov, "exec_server", lambda cmd: started.append(list(cmd)))
    out = runner.invoke(sidecar_app, ["serve", "--socket", "tcp://127.0.0.1:5999"])
    assert out.exit_code == 0, out.output
    cmd = started[-1]
    assert cmd[cmd.index("--revision") + 1] == prov.DEFAULT_REVISION
    assert "--trust-remote-code" in cmd
    out = runner.invoke(sidecar_app, ["serve", "--model", "org/other", "--no-trust-remote-code"])
    assert "--revision" not in started[-1] and "--trust-remote-code" not in started[-1]


@needs_sidecar
def test_set_detector_query_retargets_one_camera_or_every_one(
    tmp_path: Path, registry: SkillRegistry
):
    """Two cameras run the open-vocabulary skill (a sidecar each): SetDetectorQuery naming a
    camera retargets that camera's only; without one, every camera running it."""
    from openral.bus import CameraBus, Source, default_photos_dir
    from openral.errors import OpenralError
    from openral.skills import SkillRouter
    from openral.skills.doors import PlannerTools
    from openral.skills.palette import SetDetectorQuery

    made, factory = _sidecar_factory(tmp_path, [MUG + JAR], socket_each=True)
    got: dict[str, list[ObjectsMetadata]] = {"head": [], "wrist": []}
    photos = Source.images(default_photos_dir(), fps=10)
    with (
        CameraBus(photos, sensor_id="head") as head,
        CameraBus(photos, sensor_id="wrist") as wrist,
        SkillRouter(
            {"head": head, "wrist": wrist},
            registry,
            [CallbackSink(lambda m: got[m.sensor_id].append(m))],
            allow_noncommercial=True,
            detector_factory=factory,
            max_fps=10,
        ) as router,
    ):
        for cam in ("head", "wrist"):
            router.activate("locateanything-3b-nf4", camera=cam)

        def labels_after(cam: str, n: int) -> set[str]:
            return {d.label for m in got[cam][n:] for d in m.detections}

        for cam in ("head", "wrist"):
            wait_for(lambda c=cam: "mug" in labels_after(c, 0), timeout=30, what=f"{cam} mugs")
        router.handle(SetDetectorQuery(query="jar", camera="wrist"))
        n_head, n_wrist = len(got["head"]), len(got["wrist"])
        wait_for(lambda: "jar" in labels_after("wrist", n_wrist), timeout=30, what="wrist jars")
        wait_for(lambda: len(got["head"]) > n_head + 3, timeout=30, what="head results")
        assert labels_after("head", n_head) == {"mug"}, "the head camera was not retargeted"

        tools = PlannerTools(router)
        result = tools.call("SetDetectorQuery", {"query": "jar"})
        assert result.ok and result.data["cameras"] == ["head", "wrist"], result.data
        n_head = len(got["head"])
        wait_for(lambda: "jar" in labels_after("head", n_head), timeout=30, what="head jars")

        refused = tools.call("SetDetectorQuery", {"query": "jar", "camera": "nope"})
        assert not refused.ok and refused.data["error"]["code"] == "unknown_camera"
        router.cancel("head")
        with pytest.raises(OpenralError) as e:
            router.handle(SetDetectorQuery(query="mug", camera="head"))
        assert e.value.code == "query_unsupported"
    assert len(made) == 2

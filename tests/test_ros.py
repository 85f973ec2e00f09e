"""ROS 2: openral_msgs and a real rclpy node, checked against a second, independent ROS process.

Each test gets a random ``ROS_DOMAIN_ID`` and keeps discovery on this host. The peer
(``tests/ros_helpers/ros_peer.py``) is plain rclpy: it subscribes and publishes like any ROS user,
with Fast DDS defaults, and reports what it received as JSON.
"""

from __future__ import annotations

import itertools
import json
import os
import random
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from helpers import (
    REPO,
    modules_with_examples,
    openral_cli,
    run_examples,
    sample_objects,
    wait_for,
)
from openral.errors import CalibrationError, OpenralError

try:
    import openral.ros as ros
except OpenralError as e:  # RosUnavailable: the ros extra or openral_msgs is not installed
    ros = None  # type: ignore[assignment]
    WHY = str(e)
else:
    WHY = ""

needs_ros = pytest.mark.skipif(ros is None, reason=WHY)
PEER = REPO / "tests" / "ros_helpers" / "ros_peer.py"
OBJECTS = "/openral/perception/objects"
DETECTIONS = "/openral/perception/detections"
QUERY = "/openral/perception/detector_query"


def _ros_distro() -> str:
    """The ROS 2 distribution of the installed rclpy wheel."""
    from openral.platform import detect_platform

    return detect_platform().ros_distro or "none"


_USED_DOMAINS: set[int] = set()


def _fresh_domain() -> int:
    """A ROS domain no earlier test of this session used (a peer of an earlier test that is still
    shutting down must not be discovered by this one)."""
    d = random.choice([d for d in range(100, 201) if d not in _USED_DOMAINS])
    _USED_DOMAINS.add(d)
    return d


@pytest.fixture
def domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A fresh ROS domain for this test (see :func:`_fresh_domain`), discovery on this host only."""
    d = _fresh_domain()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(d))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return d


def _peer_env() -> dict[str, str]:
    """The peer's environment: this one without openral's Fast DDS profile (a plain ROS user)."""
    from openral.ros.fastdds import PROFILE_VARS

    return {k: v for k, v in os.environ.items() if k not in PROFILE_VARS}


class Peer:
    """The second process, listening; :meth:`result` stops it and reads what it received."""

    def __init__(self, out: Path, *args: str, duration: float = 40.0):
        self.out = out
        cmd = [sys.executable, str(PEER), "listen", "--out", str(out), "--duration", str(duration)]
        self.proc = subprocess.Popen(
            [*cmd, *args],
            stdout=subprocess.PIPE,
            text=True,
            env=_peer_env(),
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        assert line.strip() == "READY", f"peer did not start: {line!r}"

    def result(self) -> dict[str, list[dict[str, Any]]]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout=20)
        self._close()
        assert rc == 0
        data: dict[str, list[dict[str, Any]]] = json.loads(self.out.read_text())
        return data

    def kill(self) -> None:
        """Stops the peer, cleanly where it can (a SIGKILLed participant leaves its Fast DDS
        shared-memory segments behind)."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._close()

    def _close(self) -> None:
        if self.proc.stdout is not None:
            self.proc.stdout.close()


@pytest.fixture
def peer_factory(tmp_path: Path) -> Iterator[Any]:
    peers: list[Peer] = []

    def make(*args: str) -> Peer:
        p = Peer(tmp_path / f"peer{len(peers)}.json", *args)
        peers.append(p)
        return p

    yield make
    for p in peers:
        p.kill()


# -- without the extra ------------------------------------------------------------------------


# Runs Python with the named modules made unimportable, as on an install without the ros extra.
_BLOCKED = "import sys\nfor m in {mods!r}: sys.modules[m] = None\n"


def _python_without(
    mods: list[str], code: str, timeout: float = 60
) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}
    return subprocess.run(
        [sys.executable, "-c", _BLOCKED.format(mods=mods) + code],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=REPO,
    )


def test_import_without_rclpy_raises_a_typed_error_naming_the_fix():
    r = _python_without(
        ["rclpy"],
        "from openral.errors import OpenralError\n"
        "try:\n    import openral.ros\n"
        "except OpenralError as e:\n    print(type(e).__name__, isinstance(e, ImportError), e)\n",
    )
    assert r.returncode == 0, r.stderr
    out = " ".join(r.stdout.split())
    assert out.startswith("RosUnavailable True")
    assert "pip install 'openral[ros]'" in out and "make ros" in out


def test_import_without_openral_msgs_points_at_make_ros():
    r = _python_without(
        ["openral_msgs", "openral_msgs.msg"],
        "from openral.errors import OpenralError\n"
        "try:\n    import openral.ros\n"
        "except OpenralError as e:\n    print(type(e).__name__, e)\n",
    )
    assert r.returncode == 0, r.stderr
    out = " ".join(r.stdout.split())
    assert out.startswith("RosUnavailable") and "make ros" in out


def test_cli_ros_without_the_extra_fails_fast_with_the_fix(tmp_path: Path):
    run = tmp_path / "run"
    r = _python_without(
        ["rclpy"],
        "from openral.cli import main\nsys.argv = ['openral', 'run', '--ros', '--duration', '5',"
        f" '--no-preview', '--out', {str(run)!r}]\nmain()\n",
    )
    assert r.returncode == 69, (r.stdout, r.stderr)  # ros_unavailable's status (docs/errors.md)
    out = " ".join((r.stdout + r.stderr).split())
    assert "pip install 'openral[ros]'" in out and "make ros" in out
    assert "[ros_unavailable]" in out and "Traceback" not in out
    # It fails before any detector is chosen or camera opened: no output folder was made.
    assert "detector:" not in out and not run.exists()


# -- pure parts -----------------------------------------------------------------------------


@needs_ros
def test_fastdds_profile_is_sized_from_the_frame():
    from openral.ros import fastdds

    root = ET.fromstring(fastdds.SHIPPED_PROFILE.read_text())
    ns = {"d": "http://www.eprosima.com"}
    seg = root.find(".//d:transport_descriptor[d:type='SHM']/d:segment_size", ns)
    assert seg is not None and int(seg.text or 0) == fastdds.SHIPPED_SEGMENT_BYTES
    assert fastdds.segment_bytes_for(1280 * 720 * 3) >= 12 * fastdds.MIB
    big = fastdds.segment_bytes_for(1920 * 1080 * 4)
    assert big >= 4 * 1920 * 1080 * 4 and big % fastdds.MIB == 0
    gen = ET.fromstring(fastdds.profile_xml(big))
    assert int(gen.find(".//d:segment_size", ns).text) == big  # type: ignore[union-attr]


@needs_ros
def test_fastdds_profile_applies_once_and_respects_the_users_choice(tmp_path: Path):
    code = (
        "import os\nfrom openral.ros import fastdds\n"
        "print(fastdds.apply_fastdds_profile(3840 * 2160 * 3))\n"
        "print(os.environ.get('FASTDDS_DEFAULT_PROFILES_FILE'))\n"
    )
    mine = tmp_path / "mine.xml"
    mine.write_text("<dds/>")
    env = {**_peer_env(), "FASTDDS_DEFAULT_PROFILES_FILE": str(mine)}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["None", str(mine)]
    env.pop("FASTDDS_DEFAULT_PROFILES_FILE")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    applied, in_env = r.stdout.split()
    assert applied == in_env and applied.endswith("openral-fastdds-96mib.xml")
    assert "<segment_size>100663296</segment_size>" in Path(applied).read_text()


@needs_ros
def test_messages_convert_both_ways():
    meta = sample_objects()
    msg = ros.objects_to_ros(meta)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert msg.header.frame_id == "cam0_optical" and msg.detections[0].class_id == 41
    assert ros.objects_from_ros(msg) == meta
    assert ros.objects_to_ros(meta, "base_camera").header.frame_id == "base_camera"
    px = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)
    img = ros.image_msg(px, format="RGB", stamp_ns=5, frame_id="cam0")
    assert (img.width, img.height, img.step, img.encoding) == (6, 4, 18, "rgb8")
    assert bytes(img.data) == px.tobytes() and img.header.stamp.nanosec == 5
    gray = ros.image_msg(px[:, :, 0], format="GRAY8", stamp_ns=5, frame_id="cam0")
    assert gray.encoding == "mono8" and gray.step == 6
    with pytest.raises(ValueError, match="NV12"):
        ros.image_msg(px, format="NV12", stamp_ns=5, frame_id="cam0")


@needs_ros
@pytest.mark.parametrize("module", modules_with_examples("openral.ros"))
def test_docstring_examples_run(module: str, domain: int):
    run_examples(module)


# -- real ROS 2 traffic ---------------------------------------------------------------------


@needs_ros
def test_detections_reach_a_second_process(domain: int, peer_factory: Any):
    from openral.bus import CameraBus, Source
    from openral.detectors import CallbackSink
    from openral.schemas import ObjectsMetadata
    from openral.skills import SkillRegistry, SkillRunner

    peer = peer_factory("--objects", OBJECTS, "--detections", DETECTIONS)
    seen: list[ObjectsMetadata] = []
    with CameraBus(Source.default(), sensor_id="cam0") as bus:
        runner = SkillRunner(bus, SkillRegistry.default(), [CallbackSink(seen.append)])
        bridge = ros.start_ros(bus, runner, image_fps=None)
        try:
            assert bridge.topics["detections"] == DETECTIONS
            wait_for(lambda: bridge.stats().objects_subscribers >= 1, 10, "the peer to match")
            wait_for(
                lambda: bridge.node.detections_pub.get_subscription_count() >= 1,
                10,
                "the peer's vision_msgs subscription to match",
            )
            runner.activate("nanodet-coco")
            wait_for(
                lambda: {"person", "cup"} <= {d.label for m in seen for d in m.detections},
                timeout=20,
                what="a person and a cup",
            )
        finally:
            runner.close()  # the detector's last results reach the bridge...
            bridge.stop()  # ...which publishes them and waits for the peer's acknowledgements
    data = peer.result()
    got = data["objects"]
    st = bridge.stats()
    assert st.objects_published == len(seen) and st.objects_dropped == 0
    assert len(got) == len(seen)  # nothing lost, the last ones included
    stamps = [g["stamp_ns"] for g in got]
    assert stamps == [m.stamp_ns for m in seen]  # the frames' capture times, in order
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert {lab for g in got for lab in g["labels"]} >= {"person", "cup"}
    assert {(g["sensor_id"], g["frame_id"]) for g in got} == {("cam0", "cam0")}
    assert {g["model_id"] for g in got} == {m.model_id for m in seen}
    assert seen[0].model_id.startswith("nanodet-coco")
    # The same results as vision_msgs/Detection2DArray: same header, label as class_id, the
    # confidence as score, the box as centre and size in pixels.
    std = data["detections"]
    assert [d["stamp_ns"] for d in std] == stamps
    assert {d["frame_id"] for d in std} == {"cam0"}
    for m, d in zip(seen, std, strict=True):
        assert len(d["detections"]) == len(m.detections)
        for want, have in zip(m.detections, d["detections"], strict=True):
            b = want.bbox
            assert have["class_id"] == want.label and have["stamp_ns"] == m.stamp_ns
            assert have["score"] == pytest.approx(want.confidence)
            assert have["center"] == pytest.approx([b.x + b.width / 2, b.y + b.height / 2])
            assert have["size"] == pytest.approx([b.width, b.height]) and have["theta"] == 0


@needs_ros
def test_our_vision_msgs_have_upstreams_type_hashes():
    """interfaces/vision_msgs defines the same types as upstream vision_msgs 4.1.1: the type
    hashes rosidl computed for them here equal upstream's (recorded from its definitions under
    the same distribution), so a node built against upstream talks to ours."""
    import vision_msgs

    recorded = json.loads((REPO / "tests/data/vision_msgs_upstream_hashes.json").read_text())
    if _ros_distro() != recorded["distro"]:
        pytest.skip(f"upstream hashes recorded under {recorded['distro']}, not {_ros_distro()}")
    # The type descriptions rosidl generated beside the package: <prefix>/share/vision_msgs/msg.
    prefix = Path(vision_msgs.__file__).resolve().parents[4]
    share = prefix / "share" / "vision_msgs" / "msg"
    ours = {}
    for f in sorted(share.glob("*.json")):
        first = json.loads(f.read_text())["type_hashes"][0]
        ours[first["type_name"]] = first["hash_string"]
    assert ours == recorded["hashes"]


@needs_ros
def test_recording_image_stamps_stops_at_its_bound(
    domain: int,
    peer_factory: Any,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
):
    """The stamps of published images are recorded up to IMAGE_STAMPS_KEPT, then recording stops
    with a warning while the images go on."""
    import openral.ros.bridge
    from openral.bus import CameraBus, Source

    monkeypatch.setattr(openral.ros.bridge, "IMAGE_STAMPS_KEPT", 5)
    peer_factory("--images", "/openral/camera/cam0/image_raw")
    with CameraBus(Source.test_pattern(64, 48, 30), sensor_id="cam0") as bus:
        bridge = ros.start_ros(bus, None, image_fps=30.0)
        try:
            wait_for(lambda: bridge.stats().image_subscribers >= 1, 10, "the peer to match")
            bridge.record_image_stamps()
            published = bridge.stats().images_published
            wait_for(lambda: bridge.stats().images_published >= published + 10, 20, "images")
            stamps = bridge.image_stamps()
            assert len(stamps) == 5 and stamps == sorted(stamps)
            assert "5 image stamps recorded; recording stops" in caplog.text
        finally:
            bridge.stop()


@needs_ros
def test_images_arrive_at_the_configured_rate_without_loss(domain: int, peer_factory: Any):
    from openral.bus import CameraBus, Source

    image_topic = "/openral/camera/front_cam/image_raw"
    info_topic = "/openral/camera/front_cam/camera_info"
    peer = peer_factory("--images", image_topic, "--camera-info", info_topic)
    fps, seconds = 30.0, 4.0
    with CameraBus(
        Source.test_pattern(1280, 720, 30), sensor_id="front-cam", observability_fps=None
    ) as bus:
        bridge = ros.start_ros(bus, None, image_fps=fps)
        try:
            assert bridge.topics["image"] == image_topic
            assert bridge.topics["camera_info"] == info_topic
            wait_for(lambda: bridge.stats().image_subscribers >= 1, 10, "the peer to match")
            time.sleep(0.3)  # past the first frames after matching
            bridge.record_image_stamps()
            time.sleep(seconds)
            bridge.record_image_stamps(False)
            published = bridge.image_stamps()
            time.sleep(0.3)  # the last ones in flight
        finally:
            bridge.stop()
    data = peer.result()
    got = data["images"]
    received = {g["stamp_ns"] for g in got}
    lost = [s for s in published if s not in received]
    rate = (len(published) - 1) / ((published[-1] - published[0]) / 1e9)
    assert abs(rate - fps) < 0.1 * fps, f"published at {rate:.1f} Hz"
    assert len(published) >= 0.9 * fps * seconds
    assert len(lost) <= 0.01 * len(published), f"lost {len(lost)} of {len(published)}"
    g = got[-1]
    assert (g["width"], g["height"], g["encoding"], g["step"]) == (1280, 720, "rgb8", 3840)
    assert g["bytes"] == 1280 * 720 * 3 and g["frame_id"] == "front-cam"
    # A CameraInfo with every image, the same header; uncalibrated: zeros, no model.
    infos = {i["stamp_ns"]: i for i in data["infos"]}
    with_info = [s for s in received if s in infos]
    assert len(with_info) >= 0.99 * len(received)
    # The newest image with its CameraInfo (the very last one's may be lost as the peer stops).
    i = infos[max(with_info)]
    assert (i["width"], i["height"], i["frame_id"]) == (1280, 720, "front-cam")
    assert i["distortion_model"] == "" and set(i["k"]) == {0.0} and i["d"] == []


@needs_ros
def test_image_branches_exist_only_while_someone_subscribes(domain: int, peer_factory: Any):
    """No subscriber, no branch: the compressed topic's JPEG branch is attached when a peer
    subscribes, rate-limited in the bus, and detached when it leaves; the raw topic, which
    nobody subscribes, never gets one; the policy leg loses nothing through it all."""
    from openral.bus import CameraBus, Source

    topic = "/openral/camera/cam0/image_raw/compressed"
    with CameraBus(Source.test_pattern(640, 480, 30)) as bus:
        bridge = ros.start_ros(bus, None, image_fps=10)
        try:
            assert bridge.topics["compressed"] == topic
            time.sleep(1.0)
            assert bridge.image_branches() == {} and bus.branches() == []
            bus.policy.reset_stats()
            peer = peer_factory("--compressed", topic)
            wait_for(lambda: "compressed" in bridge.image_branches(), 5, "the JPEG branch")
            assert [b.name for b in bus.branches()] == ["ros-compressed-cam0"]
            time.sleep(2.0)
            got = peer.result()["compressed"]  # the peer leaves
            wait_for(lambda: bus.branches() == [], 5, "the branch to be detached")
            assert bridge.image_branches() == {}
            gaps = bus.policy.stats().gaps
        finally:
            bridge.stop()
    assert gaps == 0
    assert len(got) >= 10, len(got)
    stamps = [g["stamp_ns"] for g in got]
    rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
    assert abs(rate - 10) < 1.5, f"{rate:.1f} Hz"  # the branch's max_fps, not 30
    assert {g["format"] for g in got} == {"jpeg"} and {tuple(g["size"]) for g in got} == {
        (640, 480)
    }
    assert max(g["bytes"] for g in got) < 640 * 480 * 3 // 10  # under a tenth of raw rgb8
    assert bridge.stats().images_throttled > 0


@needs_ros
def test_queries_from_another_process_reach_the_callback(domain: int):
    got: list[str] = []

    def on_query(text: str) -> None:
        if text == "boom":
            raise RuntimeError("a callback bug")
        got.append(text)

    with ros.RosBridge(None, on_query=on_query) as bridge:
        assert bridge.topics["query"] == QUERY
        r = subprocess.run(
            [
                sys.executable,
                str(PEER),
                "publish",
                "--topic",
                QUERY,
                "boom",
                "red mug, bread knife",
            ],
            capture_output=True,
            text=True,
            timeout=30,
            env=_peer_env(),
        )
        assert r.returncode == 0, r.stderr
        wait_for(lambda: got == ["red mug, bread knife"], 10, "the query")
        # The node survived the callback's exception; the helper's one-shot node reaches it too.
        assert ros.publish_detector_query("bread knife") >= 1
        wait_for(lambda: got[-1:] == ["bread knife"], 10, "the helper's query")
        st = bridge.stats()
        assert (st.queries_received, st.query_errors, st.last_query) == (3, 1, "bread knife")


@needs_ros
def test_a_query_for_a_closed_vocabulary_detector_is_logged_not_fatal(
    domain: int, caplog: pytest.LogCaptureFixture
):
    from openral.bus import CameraBus, Source
    from openral.skills import SkillRegistry, SkillRunner

    with (
        CameraBus(Source.default(fps=10)) as bus,
        SkillRunner(bus, SkillRegistry.default()) as runner,
    ):
        bridge = ros.start_ros(bus, runner, image_fps=None)
        try:
            runner.activate("nanodet-coco")
            bridge.publish_detector_query("a red mug")
            wait_for(lambda: bridge.stats().query_errors == 1, 10, "the query to be refused")
            assert "SetDetectorQuery needs an active open-vocabulary" in caplog.text
            bridge.publish_detector_query("still alive")
            wait_for(lambda: bridge.stats().queries_received == 2, 10, "the second query")
            wait_for(lambda: bridge.stats().objects_published > 0, 20, "the detector's results")
        finally:
            runner.close()
            bridge.stop()
    assert bridge.stats().query_errors == 2


@needs_ros
def test_bridge_stops_cleanly_and_drops_late_results(domain: int):
    from openral.schemas import ObjectsMetadata

    meta = ObjectsMetadata(stamp_ns=1, frame_id="cam0", sensor_id="cam0", model_id="m")
    bridge = ros.RosBridge(None, ros.RosBridgeConfig(node_name="stopper", namespace="robot1"))
    bridge.start()
    assert bridge.topics["objects"] == "/robot1/openral/perception/objects"
    bridge(meta)
    bridge.stop()
    bridge.stop()  # idempotent
    bridge(meta)  # a runner still holding the sink: dropped, not an error
    st = bridge.stats()
    assert (st.objects_published, st.objects_dropped) == (1, 1)
    with pytest.raises(OpenralError):
        bridge.publish_detector_query("late")


@needs_ros
def test_ctrl_c_stops_cleanly_without_losing_the_last_messages(domain: int, peer_factory: Any):
    peer = peer_factory("--objects", OBJECTS)
    script = REPO / "tests" / "ros_helpers" / "publish_until_interrupted.py"
    with subprocess.Popen(
        [sys.executable, str(script), "200"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_peer_env(),
    ) as proc:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "PUBLISHING"
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR1)  # faulthandler: every thread's stack to stderr
            time.sleep(2.0)
            proc.kill()
            out, err = proc.communicate()
            pytest.fail(f"the publisher did not stop after Ctrl-C; its stacks:\n{err}")
    assert proc.returncode == 0, out + err
    published = int(out.split("PUBLISHED")[-1])
    got = peer.result()["objects"]
    # Ctrl-C may land between a publish and its count: one more received than counted is fine.
    assert published > 50 and published <= len(got) <= published + 1


@needs_ros
def test_cli_run_ros_publishes_to_a_second_process(domain: int, peer_factory: Any, tmp_path: Path):
    peer = peer_factory("--objects", OBJECTS)
    args = ["run", "--ros", "--duration", "6", "--no-preview", "--out", str(tmp_path / "run")]
    r = openral_cli(*args, timeout=60, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    got = peer.result()["objects"]
    lines = (tmp_path / "run" / "detections.jsonl").read_text().splitlines()
    written = [json.loads(line)["stamp_ns"] for line in lines]
    stamps = [g["stamp_ns"] for g in got]
    # Results published before the peer matched reach nobody (volatile QoS); from then on
    # every one arrives, in order, the last ones included.
    assert 0 < len(stamps) <= len(written) and stamps == written[-len(stamps) :]
    assert {lab for g in got for lab in g["labels"]} >= {"person", "cup"}
    assert {g["sensor_id"] for g in got} == {"cam0"}


# -- the planner's doors: the ExecuteSkill action and the ListSkills service ------------------

PLANNER = REPO / "tests" / "ros_helpers" / "planner_peer.py"


@needs_ros
def test_a_planner_in_another_process_drives_openral_run(domain: int, tmp_path: Path):
    """`openral run --ros --no-detector` plays the photos with no skill; a plain rclpy planner
    lists the skills, activates NanoDet through the action, gets feedback and objects, cancels
    (nothing arrives after the result), preempts, and sends goals that cannot run."""
    cli = [sys.executable, "-m", "openral", "run", "--ros", "--no-detector", "--no-preview"]
    server = subprocess.Popen(
        [*cli, "--duration", "120", "--out", str(tmp_path / "run")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "COLUMNS": "200"},
        cwd=tmp_path,
    )
    out = tmp_path / "planner.json"
    try:
        planner = subprocess.run(
            [sys.executable, str(PLANNER), "scenario", "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=150,
            env=_peer_env(),
        )
    finally:
        server.send_signal(signal.SIGINT)
        try:
            _, err = server.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            server.send_signal(signal.SIGUSR1)  # every thread's stack to stderr
            time.sleep(1.0)
            server.kill()  # not left to a later test
            _, err = server.communicate(timeout=10)
            err = f"openral run did not stop within 30 s of SIGINT\n{err}"
    assert planner.returncode == 0, planner.stdout + planner.stderr + err
    assert server.returncode == 0, err
    r = json.loads(out.read_text())

    assert r["skills"]["names"] == ["nanodet-coco", "omdet-turbo-indoor", "rtdetr-coco-r18"]
    assert [t["function"]["name"] for t in r["skills"]["tools"]] == ["ExecuteSkill", "CancelSkill"]
    assert r["skills"]["active"] == ""

    # What the activation did before the cancel, should it come short (once in CI: 0 objects).
    seen = {k: r[k] for k in ("accepted", "objects_before_cancel", "listed_while_running")}
    assert r["accepted"] and r["objects_before_cancel"] >= 3, (
        seen,
        r["feedback"][-3:],
        err[-2000:],
    )
    assert r["listed_while_running"] == "nanodet-coco"
    states = {f["state"] for f in r["feedback"]}
    assert states == {"running"} and r["feedback"][-1]["frames"] >= 1
    # Feedback follows the activation's events: started (nothing processed yet), then progress.
    frames = [f["frames"] for f in r["feedback"]]
    assert frames[0] == 0 and frames == sorted(frames)
    assert r["cancel_goals"] == 1
    c = r["cancelled"]
    assert (c["status"], c["state"], c["stop_reason"]) == ("canceled", "stopped", "cancelled")
    assert c["frames"] >= 3 and c["last_error"] == "" and c["error_code"] == ""
    assert r["objects_after_result"] == 0
    assert r["listed_after_cancel"] == ""

    p = r["preempted"]
    assert (p["status"], p["stop_reason"]) == ("aborted", "switch")
    assert r["preempting"]["status"] == "canceled"

    # Goals that cannot run end with a SkillState, stop reason "rejected" and the error's code.
    for key, why, code in (
        ("unknown", "'yolo-world' is not in the palette", "unknown_skill"),
        ("excluded", "non-commercial licence", "licence_refused"),
        ("bad_params", "goal_params_json.fps: unknown key", "invalid_goal"),
    ):
        g = r[key]
        assert (g["status"], g["state"], g["stop_reason"]) == ("aborted", "failed", "rejected")
        assert why in g["last_error"] and g["error_code"] == code, g
        assert g["frames"] == 0

    d = r["deadline"]
    assert (d["status"], d["state"], d["stop_reason"]) == ("succeeded", "stopped", "deadline")

    # Every activation's results went to the same JSON lines: the first, the preempted pair and
    # the deadline goal (the sinks stayed open across every switch and cancel).
    lines = (tmp_path / "run" / "detections.jsonl").read_text().splitlines()
    assert len(lines) >= r["cancelled"]["frames"] + d["frames"]


class _Holder:
    """A ``planner_peer.py hold`` process: one goal, held until it ends."""

    def __init__(self, out: Path):
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, str(PLANNER), "hold", "--out", str(out)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=_peer_env(),
        )

    def expect(self, word: str) -> None:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if line.strip() != word:
            self.proc.kill()
            _, err = self.proc.communicate(timeout=10)
            raise AssertionError(f"planner: expected {word}, got {line!r}\n{err}")

    def result(self) -> dict[str, Any]:
        out, err = self.proc.communicate(timeout=60)
        assert self.proc.returncode == 0, out + err
        data: dict[str, Any] = json.loads(self.out.read_text())
        return data

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate(timeout=10)


@needs_ros
def test_the_action_in_process_with_any_number_of_planners(domain: int, tmp_path: Path):
    """A SkillRunner behind RosBridge, two planner processes: the second one's goal preempts the
    first one's, whose result says so (ABORTED, stop reason ``switch``); the in-process door sees
    the same runner all along."""
    from openral.bus import CameraBus, Source, default_photos_dir
    from openral.skills import SkillRegistry, SkillRunner, SkillState

    with (
        CameraBus(Source.images(default_photos_dir(), fps=10)) as bus,
        SkillRunner(bus, SkillRegistry.default()) as runner,
    ):
        bridge = ros.start_ros(bus, runner, image_fps=None)
        planners: list[_Holder] = []
        try:
            assert bridge.topics["execute"] == "/openral/skills/execute"
            assert bridge.topics["list"] == "/openral/skills/list"
            first = _Holder(tmp_path / "first.json")
            planners.append(first)
            first.expect("READY")
            first.expect("RUNNING")
            st = runner.status()
            assert (st.skill, st.state, st.activation) == ("nanodet-coco", SkillState.RUNNING, 1)

            second = _Holder(tmp_path / "second.json")
            planners.append(second)
            second.expect("READY")
            second.expect("RUNNING")
            preempted = first.result()
            assert preempted["accepted"] and not preempted["cancel_sent"]
            assert (preempted["status"], preempted["state"], preempted["stop_reason"]) == (
                "aborted",
                "stopped",
                "switch",
            )
            assert preempted["last_error"] == "" and preempted["frames"] >= 1
            st = runner.status()
            assert (st.state, st.activation) == (SkillState.RUNNING, 2)
            a1, a2 = runner.history()
            assert (a1.stop_reason, a1.frames) == ("switch", preempted["frames"])
            assert a2.stop_reason is None

            assert second.proc.stdin is not None
            second.proc.stdin.write("cancel\n")
            second.proc.stdin.flush()
            cancelled = second.result()
            assert cancelled["cancel_sent"]
            assert (cancelled["status"], cancelled["state"], cancelled["stop_reason"]) == (
                "canceled",
                "stopped",
                "cancelled",
            )
        finally:
            for planner in planners:
                planner.kill()
            bridge.stop()
        st = runner.status()
        assert (st.state, st.stop_reason, st.activation) == (SkillState.STOPPED, "cancelled", 2)
        assert bus.branches() == []


# -- Fast DDS shared memory: who can read the frames, and what killed processes leave --------


@needs_ros
def test_stale_segments_are_removed_and_live_ones_kept(tmp_path: Path):
    import fcntl

    from openral.ros import fastdds

    for name in ("fastrtps_dead", "fastdds_port7011", "fastrtps_live", "other"):
        (tmp_path / name).write_bytes(b"x" * 64)
        (tmp_path / f"{name}_el").write_bytes(b"")
    (tmp_path / "sem.fastdds_port7011_mutex").write_bytes(b"")
    live = os.open(tmp_path / "fastrtps_live_el", os.O_RDWR)
    try:
        fcntl.flock(live, fcntl.LOCK_EX)  # what a live participant holds
        removed = fastdds.clean_stale_segments(tmp_path)
    finally:
        os.close(live)
    assert sorted(removed) == sorted(
        [
            "fastrtps_dead",
            "fastrtps_dead_el",
            "fastdds_port7011",
            "fastdds_port7011_el",
            "sem.fastdds_port7011_mutex",
        ]
    )
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["fastrtps_live", "fastrtps_live_el", "other", "other_el"]


@needs_ros
def test_the_bridges_segments_are_readable_by_its_user_only(domain: int, peer_factory: Any):
    """Fast DDS makes them 0644; after start the ones this process owns are 0600, and a peer of
    the same user still gets every message."""
    import stat

    from openral.bus import CameraBus, Source

    peer = peer_factory("--objects", OBJECTS)
    with CameraBus(Source.test_pattern(320, 240, 10)) as bus:
        bridge = ros.start_ros(bus, None, image_fps=5)
        try:
            from openral.schemas import ObjectsMetadata

            wait_for(lambda: bridge.stats().objects_subscribers >= 1, 10, "the peer to match")

            def world_readable() -> list[Path]:
                mapped = {
                    Path(line.split()[-1])
                    for line in Path("/proc/self/maps").read_text().splitlines()
                    if "/dev/shm/fast" in line
                }
                assert mapped, "no shared-memory segment mapped"
                return [
                    p
                    for p in mapped
                    if p.exists()
                    and p.stat().st_uid == os.getuid()
                    and stat.S_IMODE(p.stat().st_mode) & 0o077
                ]

            wait_for(lambda: not world_readable(), 10, "every segment of ours to be 0600")
            meta = ObjectsMetadata(stamp_ns=1, frame_id="cam0", sensor_id="cam0", model_id="m")
            for _ in range(5):
                bridge.publish_objects(meta)
        finally:
            bridge.stop()
    assert len(peer.result()["objects"]) == 5


# -- CameraInfo from a calibration file --------------------------------------------------------

CALIBRATION = """\
image_width: 640
image_height: 480
camera_name: front
camera_matrix:
  rows: 3
  cols: 3
  data: [525.0, 0.0, 319.5, 0.0, 525.0, 239.5, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.1, -0.2, 0.001, 0.002, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [525.0, 0.0, 319.5, 0.0, 0.0, 525.0, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0]
"""


@needs_ros
def test_camera_info_from_a_calibration_file(tmp_path: Path):
    from openral.calibration import load_calibration
    from openral.ros.convert import camera_info_msg

    path = tmp_path / "front.yaml"
    path.write_text(CALIBRATION)
    cal = load_calibration(path)
    msg = camera_info_msg(cal, width=640, height=480, stamp_ns=1_500_000_001, frame_id="front")
    assert (msg.width, msg.height, msg.distortion_model) == (640, 480, "plumb_bob")
    assert list(msg.k) == [525.0, 0.0, 319.5, 0.0, 525.0, 239.5, 0.0, 0.0, 1.0]
    assert list(msg.d) == [0.1, -0.2, 0.001, 0.002, 0.0]
    assert list(msg.p)[2] == 319.5 and list(msg.r)[4] == 1.0
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1, 500_000_001)
    with pytest.raises(CalibrationError, match="640x480 images, these are 1280x720"):
        camera_info_msg(cal, width=1280, height=720, stamp_ns=1, frame_id="front")
    for broken, what in (
        (CALIBRATION.replace("image_width: 640\n", ""), "image_width"),
        (CALIBRATION.replace("  data: [0.1, -0.2, 0.001, 0.002, 0.0]", "  data: [1]"), "1x5"),
        (
            CALIBRATION.replace("cols: 4", "cols: 3").replace(
                "[525.0, 0.0, 319.5, 0.0, 0.0, 525.0, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0]",
                "[525.0, 0.0, 319.5, 0.0, 525.0, 239.5, 0.0, 0.0, 1.0]",
            ),
            "projection_matrix must be 3x4",
        ),
        ("{unclosed", "not YAML"),
    ):
        path.write_text(broken)
        with pytest.raises(CalibrationError, match=what) as info:
            load_calibration(path)
        assert str(path) in str(info.value)
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.yaml")
    path.write_text(CALIBRATION)
    ros.RosBridge(None, ros.RosBridgeConfig(calibration=path))  # reads it now
    path.write_text("{unclosed")
    with pytest.raises(CalibrationError):  # at construction, not in the image loop
        ros.RosBridge(None, ros.RosBridgeConfig(calibration=path))


@needs_ros
def test_cli_run_ros_takes_a_calibration_file(domain: int, tmp_path: Path):
    cli = ["run", "--ros", "--no-preview", "--duration", "2"]
    missing = ["--camera-info", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "a")]
    bad = openral_cli(*cli, *missing, timeout=60)
    assert bad.returncode == 66, bad.stdout + bad.stderr  # file_not_found (docs/errors.md)
    assert "cannot read the calibration file" in bad.stderr and "[file_not_found]" in bad.stderr
    assert "Traceback" not in bad.stdout + bad.stderr
    good = tmp_path / "cam.yaml"
    good.write_text(CALIBRATION.replace("640", "1280").replace("480", "720"))
    source = ["--source", "test:1280x720@10", "--no-detector"]
    ok = openral_cli(
        *cli, *source, "--camera-info", str(good), "--out", str(tmp_path / "b"), timeout=60
    )
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "camera_info /openral/camera/cam0/camera_info" in " ".join(ok.stdout.split())


@needs_ros
def test_diagnostics_report_a_stalled_consumer_as_warn(domain: int, peer_factory: Any):
    """/diagnostics at 1 Hz: the legs, each branch, the skill; a branch whose consumer takes
    nothing while frames arrive turns WARN."""
    from openral.bus import BranchSpec, CameraBus, Source
    from openral.skills import SkillRegistry, SkillRunner

    peer = peer_factory("--diagnostics")
    with (
        CameraBus(Source.test_pattern(320, 240, 30), sensor_id="cam0") as bus,
        SkillRunner(bus, SkillRegistry.default()) as runner,
    ):
        bridge = ros.start_ros(bus, runner, image_fps=None)
        try:
            bus.attach(BranchSpec(name="never-read", format="RGB"))
            time.sleep(6.0)  # the stall window plus a few reports
        finally:
            bridge.stop()
    reports = peer.result()["diagnostics"]
    assert len(reports) >= 3, len(reports)
    last = {st["name"]: st for st in reports[-1]}
    branch = last["openral: branch never-read"]
    assert branch["level"] == 1 and "stalled" in branch["message"], branch
    assert int(branch["values"]["received"]) > 30 and branch["values"]["delivered"] == "0"
    assert last["openral: leg policy"]["level"] == 0
    assert last["openral: camera cam0"]["level"] == 0
    assert last["openral: skill"]["values"]["state"] == "idle"
    assert reports[0][0]["name"] == "openral: camera cam0"


@needs_ros
def test_cli_run_ros_serves_standard_messages_to_a_plain_ros_node(
    domain: int, peer_factory: Any, tmp_path: Path
):
    """`openral run --ros` on the default photos: a plain rclpy node gets Detection2DArray,
    CameraInfo and compressed images, each JPEG the size its CameraInfo says."""
    peer = peer_factory(
        "--detections",
        DETECTIONS,
        "--camera-info",
        "/openral/camera/cam0/camera_info",
        "--compressed",
        "/openral/camera/cam0/image_raw/compressed",
    )
    args = ["run", "--ros", "--no-preview", "--duration", "8", "--out", str(tmp_path / "run")]
    r = openral_cli(*args, timeout=90, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    data = peer.result()
    assert data["detections"] and any(d["detections"] for d in data["detections"])
    labels = {x["class_id"] for d in data["detections"] for x in d["detections"]}
    assert labels >= {"person"}, labels
    assert len(data["compressed"]) >= 5
    infos = {i["stamp_ns"]: i for i in data["infos"]}
    matched = [c for c in data["compressed"] if c["stamp_ns"] in infos]
    assert len(matched) >= 0.9 * len(data["compressed"])
    for c in matched:
        info = infos[c["stamp_ns"]]
        assert c["size"] == [info["width"], info["height"]], (c, info)


@needs_ros
def test_ros_args_move_the_topics_and_set_the_rate(domain: int, peer_factory: Any, tmp_path: Path):
    """`openral run --ros --ros-args -r __ns:=/robot1 -p image_fps:=2.0`, as any ROS node."""
    peer = peer_factory("--compressed", "/robot1/openral/camera/cam0/image_raw/compressed")
    cli = ["run", "--ros", "--no-preview", "--no-detector"]
    ros_args = ["--ros-args", "-r", "__ns:=/robot1", "-p", "image_fps:=2.0"]
    run_args = ["--source", "test:320x240@30", "--duration", "6", "--out", str(tmp_path / "r")]
    r = openral_cli(*cli, *run_args, *ros_args, timeout=90)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "objects /robot1/openral/perception/objects" in " ".join(r.stdout.split())
    got = peer.result()["compressed"]
    assert len(got) >= 4, len(got)
    stamps = [g["stamp_ns"] for g in got]
    rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
    assert abs(rate - 2.0) < 0.5, f"{rate:.2f} Hz"
    bad_args = ["--duration", "1", "--out", str(tmp_path / "b"), "--ros-args", "-p", "image_fps"]
    bad = openral_cli(*cli, *bad_args, timeout=60)
    assert bad.returncode != 0 and "ROS arguments" in bad.stdout + bad.stderr


@needs_ros
def test_parameters_change_the_images_while_running(domain: int, peer_factory: Any):
    from rclpy.parameter import Parameter

    from openral.bus import CameraBus, Source

    topic = "/openral/camera/cam0/image_raw/compressed"
    peer = peer_factory("--compressed", topic)
    with CameraBus(Source.test_pattern(640, 480, 30)) as bus:
        bridge = ros.start_ros(bus, None, image_fps=10)
        try:
            node = bridge.node
            assert node.get_parameter("sensor_id").value == "cam0"
            desc = node.describe_parameters(["image_fps"])[0]
            assert "Images per second" in desc.description
            wait_for(lambda: "compressed" in bridge.image_branches(), 5, "the JPEG branch")
            time.sleep(1.5)
            t_switch = time.time_ns()
            results = node.set_parameters(
                [Parameter("image_fps", value=3.0), Parameter("jpeg_quality", value=20)]
            )
            assert all(r.successful for r in results)
            assert not node.set_parameters([Parameter("jpeg_quality", value=500)])[0].successful
            assert not node.set_parameters([Parameter("sensor_id", value="x")])[0].successful
            time.sleep(2.5)
        finally:
            bridge.stop()
    got = peer.result()["compressed"]
    before = [g for g in got if g["stamp_ns"] < t_switch]
    after = [g for g in got if g["stamp_ns"] > t_switch + 500_000_000]
    assert len(before) >= 8 and len(after) >= 4, (len(before), len(after))
    rate = (len(after) - 1) / ((after[-1]["stamp_ns"] - after[0]["stamp_ns"]) / 1e9)
    assert abs(rate - 3.0) < 1.0, f"{rate:.2f} Hz after the change"
    assert max(g["bytes"] for g in after) < min(g["bytes"] for g in before)  # quality 85 → 20


@needs_ros
def test_every_camera_has_its_topics_and_its_frame_in_the_detections(
    domain: int, peer_factory: Any
):
    """Two cameras, a bridge each: a second process sees each camera's images on its own topics
    and every camera's detections on the shared objects topic, each with its camera's sensor_id
    and frame_id (the robot file's)."""
    from openral.robot import Robot
    from openral.ros.cameras import start_ros_cameras
    from openral.schemas.robot import RobotConfig
    from openral.skills import SkillRegistry, SkillRouter

    frames = {"head": "head_optical", "wrist": "wrist_optical"}
    peer = peer_factory(
        "--objects", OBJECTS,
        "--images", "/openral/camera/head/image_raw",
        "--compressed", "/openral/camera/wrist/image_raw/compressed",
        "--camera-info", "/openral/camera/wrist/camera_info",
    )  # fmt: skip
    cfg = RobotConfig.from_options(["head=test:160x120@15", "wrist=test:160x120@15"])
    with Robot(cfg) as robot:
        router = SkillRouter(robot, SkillRegistry.default())
        bridges = start_ros_cameras(router, image_fps=5, frame_ids=frames)
        try:
            assert bridges["head"].topics["execute"] == "/openral/skills/execute"
            assert bridges["wrist"].topics["execute"] == "/openral/cameras/wrist/skills/execute"
            assert bridges["wrist"].topics["image"] == "/openral/camera/wrist/image_raw"
            for b in bridges.values():
                wait_for(lambda b=b: b.stats().objects_subscribers >= 1, 10, "the peer to match")
            for cam in frames:
                router.activate("nanodet-coco", camera=cam, goal={"max_fps": 5})
            wait_for(
                lambda: (
                    all(b.stats().objects_published >= 3 for b in bridges.values())
                    and all(b.stats().images_published >= 3 for b in bridges.values())
                ),
                30,
                "results and images of both cameras",
            )
        finally:
            router.close()
            for b in bridges.values():
                b.stop()
    data = peer.result()
    assert {(g["sensor_id"], g["frame_id"]) for g in data["objects"]} == {
        ("head", "head_optical"),
        ("wrist", "wrist_optical"),
    }
    assert data["images"] and {i["frame_id"] for i in data["images"]} == {"head_optical"}
    assert data["compressed"] and {i["frame_id"] for i in data["compressed"]} == {"wrist_optical"}
    assert data["infos"] and {i["frame_id"] for i in data["infos"]} == {"wrist_optical"}


@needs_ros
def test_a_restarted_cameras_image_topics_go_on_from_its_new_bus(domain: int, peer_factory: Any):
    """Two cameras, one an MJPEG server in another process that is killed and started again:
    once the robot has restarted it, its image topic (a subscriber in a second process all the
    while) is fed from its new bus, and /diagnostics says it was not running, then reports its
    new bus; the other camera's images never stop."""
    from helpers import free_port, mjpeg_server
    from openral.robot import Robot
    from openral.ros.cameras import start_ros_cameras
    from openral.schemas.robot import RobotConfig
    from openral.skills import SkillRegistry, SkillRouter

    port = free_port()
    server = mjpeg_server(port)
    peer = peer_factory(
        "--compressed", "/openral/camera/c/image_raw/compressed",
        "--images", "/openral/camera/a/image_raw", "--diagnostics",
    )  # fmt: skip
    cfg = RobotConfig.from_options(["a=test:160x120@15", f"c=http://127.0.0.1:{port}/cam.mjpg"])
    try:
        with Robot(cfg) as robot:
            router = SkillRouter(robot, SkillRegistry.default())
            bridges = start_ros_cameras(router, image_fps=10)
            try:
                a, c = bridges["a"], bridges["c"]
                wait_for(lambda: c.stats().images_published >= 3, 20, "c's first images")
                old_bus = robot.bus("c")
                server.kill()
                server.wait()
                wait_for(lambda: robot.status()["c"].state == "failed", 20, "c to fail")
                n_a, n_c = a.stats().images_published, c.stats().images_published
                time.sleep(2.5)  # the camera stays down for more than two 1 s /diagnostics reports
                server = mjpeg_server(port)
                wait_for(lambda: robot.status()["c"].restarts >= 1, 30, "c restarted")
                wait_for(lambda: c.stats().images_published > n_c + 3, 30, "c's new images")
                new_bus = robot.bus("c")
                assert new_bus is not old_bus
                branch = c.image_branches()["compressed"]
                assert branch in [b.name for b in new_bus.branches()]
                assert a.stats().images_published > n_a + 3
                time.sleep(2.5)  # two more diagnostics reports of the new bus
            finally:
                router.close()
                for b in bridges.values():
                    b.stop()
    finally:
        server.kill()
        server.wait()
    data = peer.result()
    assert len(data["compressed"]) > 6 and data["images"]
    c_states = [
        (st["level"], st["message"])
        for report in data["diagnostics"]
        for st in report
        if st["name"] == "openral: camera c"
    ]
    failed = [i for i, (level, msg) in enumerate(c_states) if level == 2 and "not running" in msg]
    assert failed, c_states
    assert c_states[-1] == (0, "playing"), c_states[failed[-1] :]

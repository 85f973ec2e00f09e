"""A robot with several cameras: the robot file, the Robot runtime, observations across cameras,
and many buses in one process."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import REPO, free_port, mjpeg_server, wait_for
from openral.bus import BranchSpec, CameraBus, Source
from openral.errors import ObservationIncomplete, RobotConfigError, SpecError
from openral.observe import Observer, observation_spec
from openral.robot import Robot
from openral.schemas.robot import CameraConfig, RobotConfig, load_robot, parse_camera_option

# -- the robot file ---------------------------------------------------------------------------


def test_the_example_robot_file_loads():
    robot = load_robot(REPO / "robots" / "two-cameras.yaml")
    assert robot.default == "head"
    assert [c.sensor_id for c in robot.cameras] == ["head", "wrist"]
    wrist = robot.camera("wrist")
    assert (wrist.width, wrist.height, wrist.fps, wrist.frame) == (
        160,
        120,
        30.0,
        "wrist_camera_optical",
    )
    assert wrist.source_spec().kind == "test_pattern"


def _problems(tmp_path: Path, text: str) -> list[tuple[str, int | None, str]]:
    f = tmp_path / "robot.yaml"
    f.write_text(text)
    with pytest.raises(RobotConfigError) as e:
        load_robot(f)
    assert e.value.code == "invalid_robot_file" and str(f) in str(e.value)
    return [(p.loc, p.line, p.code) for p in e.value.errors]


def test_every_problem_is_named_with_its_key_and_line(tmp_path: Path):
    text = (
        "name: arm\n"  # 1
        "default_camera: base\n"  # 2
        "cameras:\n"  # 3
        "  - sensor_id: head\n"  # 4
        "    source: test:64\n"  # 5
        "    colour: red\n"  # 6
        "  - sensor_id: wrist\n"  # 7
        "    source: test\n"  # 8
        "    width: 320\n"  # 9
        "    memory: gpu\n"  # 10
    )
    got = _problems(tmp_path, text)
    assert ("cameras[0].source", 5, "bad_value") in got
    assert ("cameras[0].colour", 6, "extra_forbidden") in got
    assert ("cameras[1].memory", 10, "bad_value") in got
    # The source's own error (teebus's parser) says what syntax it breaks.
    f = tmp_path / "robot.yaml"
    with pytest.raises(RobotConfigError) as e:
        load_robot(f)
    assert "WIDTHxHEIGHT" in str(e.value) and "line 5" in str(e.value)


def test_a_camera_s_policy_format_is_its_policy_leg_s(tmp_path: Path):
    """``policy_format`` (NV12 for a policy that reads the decoder's format) reaches the
    camera's bus: its policy frames come in that format; a name that is no format is refused
    with its key and line, in the format table's words."""
    f = tmp_path / "robot.yaml"
    f.write_text(
        "cameras:\n"
        "  - sensor_id: a\n"
        "    source: test:64x48@30\n"
        "    policy_format: nv12\n"
        "  - sensor_id: b\n"
        "    source: test:64x48@30\n"
    )
    cfg = load_robot(f)
    assert [c.policy_format for c in cfg.cameras] == ["NV12", "RGB"]
    with Robot(cfg) as robot:
        a = robot.bus("a").policy.latest(timeout=5)
        b = robot.bus("b").policy.latest(timeout=5)
        assert a is not None and b is not None
        assert (a.format, b.format) == ("NV12", "RGB")
        assert a.array.nbytes == 64 * 48 * 3 // 2
    got = _problems(
        tmp_path, "cameras:\n  - sensor_id: a\n    source: test\n    policy_format: XYZ\n"
    )
    assert got == [("cameras[0].policy_format", 4, "bad_value")]
    with pytest.raises(RobotConfigError, match="unknown pixel format 'XYZ'.*NV12"):
        load_robot(tmp_path / "robot.yaml")


def test_a_device_policy_leg_is_for_cuda_cameras_only(tmp_path: Path):
    """``policy_memory: cuda`` (a GPU policy reads the device frame) on a system-memory camera
    is refused with its key and line; the default is the host (from Rust)."""
    assert CameraConfig.model_fields["policy_memory"].default == "system"
    got = _problems(
        tmp_path, "cameras:\n  - sensor_id: a\n    source: test\n    policy_memory: cuda\n"
    )
    assert got == [("cameras[0]", 2, "bad_value")], got
    with pytest.raises(RobotConfigError, match="policy_memory cuda needs memory cuda"):
        load_robot(tmp_path / "robot.yaml")
    got = _problems(
        tmp_path, "cameras:\n  - sensor_id: a\n    source: test\n    policy_memory: gpu\n"
    )
    assert got == [("cameras[0].policy_memory", 4, "bad_value")], got


def test_names_sizes_and_defaults_are_checked_across_cameras(tmp_path: Path):
    text = (
        "default_camera: base\n"
        "cameras:\n"
        "  - {sensor_id: head, source: test}\n"
        "  - {sensor_id: head, source: test}\n"
    )
    ((loc, _line, code),) = _problems(tmp_path, text)
    assert (loc, code) == ("", "bad_value")
    text = "cameras:\n  - {sensor_id: a, source: test, width: 10}\n"
    assert _problems(tmp_path, text)[0][0] == "cameras[0]"
    text = "cameras:\n  - {sensor_id: a, source: test, memory: cuda, width: 10, height: 10}\n"
    assert _problems(tmp_path, text)[0][0] == "cameras[0]"
    text = "cameras:\n  - {sensor_id: a, source: test, calibration: nowhere.yaml}\n"
    assert _problems(tmp_path, text) == [("cameras[0].calibration", 2, "bad_value")]
    assert _problems(tmp_path, "cameras: []\n") == [("cameras", 1, "bad_length")]
    assert _problems(tmp_path, "- a\n") == [("", None, "not_a_mapping")]
    assert _problems(tmp_path, "cameras: [\n")[0][2] == "yaml_syntax"
    with pytest.raises(RobotConfigError) as e:
        load_robot(tmp_path / "none.yaml")
    assert e.value.code == "file_not_found"


def test_repeated_source_options_make_a_robot():
    robot = RobotConfig.from_options(["head=test:64x48@30", "wrist=/dev/video2"])
    assert robot.default == "head"
    assert robot.camera("wrist").source_spec().kind == "v4l2"
    assert RobotConfig.from_options(["test"]).cameras[0].sensor_id == "cam0"
    assert parse_camera_option("rtsp://cam/s?a=b") == (None, "rtsp://cam/s?a=b")
    with pytest.raises(RobotConfigError, match="name each camera"):
        RobotConfig.from_options(["test", "test"])
    with pytest.raises(RobotConfigError, match="repeated"):
        RobotConfig.from_options(["a=test", "a=test"])


# -- observations -----------------------------------------------------------------------------


def test_observations_go_on_when_one_of_three_cameras_dies_and_it_comes_back():
    """Three real pipelines, one a camera in another process that is killed mid-run: every
    observation keeps the two others; the dead one is marked as soon as the others' frames are
    more than max_skew past its last; the robot reports it, restarts it, and it is back."""
    port = free_port()
    server = mjpeg_server(port)
    url = f"http://127.0.0.1:{port}/cam.mjpg"
    cfg = RobotConfig.from_options(["a=test:160x120@30", "b=test:160x120@30", f"c={url}"])
    skew_ms = 100.0
    try:
        with Robot(cfg) as robot:
            first = robot.observe(
                max_skew_ms=skew_ms, max_age_ms=1000, timeout=5, on_missing="wait"
            )
            assert first.complete, first.missing
            seqs = {k: f.seq for k, f in first.frames.items()}
            server.kill()
            server.wait()
            last_c = first.frames["c"].capture_ns
            marked = 0
            for _ in range(60):
                o = robot.observe(max_skew_ms=skew_ms, max_age_ms=1000, on_missing="omit")
                assert "a" in o.frames and "b" in o.frames, o.missing
                assert o.skew_ms <= skew_ms and all(a >= 0 for a in o.ages_ms.values())
                for k in "ab":
                    assert o.frames[k].seq >= seqs[k]  # never back in time
                    seqs[k] = o.frames[k].seq
                if "c" in o.frames:
                    last_c = max(last_c, o.frames["c"].capture_ns)
                elif o.reference_ns is not None:
                    marked += 1
                    assert o.missing_kinds["c"] in ("unmatched", "stale", "ended", "not_running")
                # Once a and b are past c's last frame by more than max_skew, c is left out.
                assert o.reference_ns is None or (
                    o.reference_ns - last_c <= skew_ms * 1e6 or "c" not in o.frames
                )
                robot.bus("a").policy.latest(timeout=1.0)  # one frame period on
            assert marked > 0
            wait_for(
                lambda: any(e.kind == "camera_failed" and e.camera == "c" for e in robot.events()),
                timeout=10,
                what="the robot to report camera c",
            )
            assert robot.status()["a"].state == "playing"
            server = mjpeg_server(port)
            wait_for(lambda: robot.status()["c"].restarts >= 1, timeout=30, what="c restarted")
            back = robot.observe(max_skew_ms=skew_ms, max_age_ms=1000, timeout=5, on_missing="wait")
            assert back.complete, back.missing
            for k in "ab":
                assert robot.bus(k).policy.stats().gaps == 0
    finally:
        server.kill()
        server.wait()


def test_observations_pair_frames_by_capture_time_and_stay_borrowed():
    buses = [CameraBus(Source.test_pattern(160, 120, 30), sensor_id=n).start() for n in "ab"]
    try:
        obs = Observer(["a", "b"], depth=8)
        for b in buses:
            obs.tap(b.sensor_id, b.attach(observation_spec(b, 80, 60)))
        o = obs.observe(max_skew_ms=40, max_age_ms=1000, timeout=5, on_missing="wait")
        assert o.complete and o.cameras == ["a", "b"]
        fa, fb = o.frames["a"], o.frames["b"]
        assert (fa.sensor_id, fb.sensor_id) == ("a", "b")
        assert fa.array.shape == (60, 80, 3) and not fa.array.flags.writeable
        assert abs(fa.capture_ns - fb.capture_ns) / 1e6 == pytest.approx(o.skew_ms, abs=1e-3)
        # A camera that is not there is a typed error, an impossible age leaves everything out.
        with pytest.raises(SpecError):
            obs.observe(["z"], max_skew_ms=40, max_age_ms=1000)
        with pytest.raises(SpecError):
            obs.observe(max_skew_ms=-1, max_age_ms=1000)
        stale = obs.observe(max_skew_ms=40, max_age_ms=0)
        assert not stale.frames and set(stale.missing_kinds.values()) == {"stale"}
        with pytest.raises(ObservationIncomplete) as e:
            obs.observe(max_skew_ms=40, max_age_ms=0, timeout=0.05, on_missing="fail")
        assert e.value.code == "observation_incomplete" and set(e.value.missing) == {"a", "b"}
        untapped = Observer(["x"]).observe(
            max_skew_ms=40, max_age_ms=100, timeout=0.05, on_missing="wait"
        )
        assert untapped.missing_kinds == {"x": "not_running"}
    finally:
        for b in buses:
            b.stop()


def test_an_observed_frame_is_the_kept_buffer_not_a_copy():
    bus = CameraBus(Source.appsrc(32, 24, fps=30), sensor_id="sim").start()
    try:
        obs = Observer(["sim"])
        spec = observation_spec(bus)
        # Converted as frames arrive: the ring holds the converter's frames, not the source's.
        assert spec.convert == "on_arrival"
        obs.tap("sim", bus.attach(spec))
        bus.push(np.full((24, 32, 3), 7, np.uint8))
        one = obs.observe(max_skew_ms=10, max_age_ms=60_000, timeout=5, on_missing="wait")
        two = obs.observe(max_skew_ms=10, max_age_ms=60_000)
        f1, f2 = one.frames["sim"], two.frames["sim"]
        assert f1.seq == f2.seq and int(f1.array[0, 0, 0]) == 7
        ptr = lambda f: f.array.__array_interface__["data"][0]  # noqa: E731
        assert ptr(f1) == ptr(f2)
    finally:
        bus.stop()


# -- many buses in one process (issue 25, item 5's first step) --------------------------------


def _slow_detector(frame: object) -> None:
    """Detector-like work on every frame (CPU-bound numpy, as a detector's), and at least
    0.1 s a frame whatever the host's speed: slower than the cameras' 33 ms frame period, so
    every branch must drop."""
    t0 = time.perf_counter()
    a = np.asarray(frame.array, dtype=np.float32)  # type: ignore[attr-defined]
    for _ in range(20):
        a = np.sqrt(a * a + 1.0)
    m = np.random.default_rng(0).random((160, 160))
    for _ in range(6):
        m = m @ m
        m /= m.max()
    time.sleep(max(0.0, 0.1 - (time.perf_counter() - t0)))


@pytest.mark.slow
def test_sixteen_buses_with_slow_detectors_keep_every_policy_frame():
    buses = [
        CameraBus(Source.test_pattern(160, 120, 30), sensor_id=f"cam{i}").start() for i in range(16)
    ]
    consumers = []
    try:
        branches = [
            b.attach(BranchSpec(name="det", format="RGB", width=64, height=64)) for b in buses
        ]
        consumers = [br.consume(_slow_detector) for br in branches]
        for b in buses:
            b.policy.reset_stats()
        wait_for(
            lambda: min(b.policy.stats().received for b in buses) >= 150,
            timeout=120,
            what="150 policy frames on every bus",
        )
        for b, br in zip(buses, branches, strict=True):
            s = b.policy.stats()
            assert s.gaps == 0, (b.sensor_id, s)
            assert br.stats().dropped > 0, (b.sensor_id, br.stats())  # it could not keep up
    finally:
        for c in consumers:
            c.stop()
        for b in buses:
            b.stop()


# -- the command line -------------------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "openral", *args], capture_output=True, text=True, timeout=120
    )


def test_run_takes_a_robot_file_and_repeated_sources(tmp_path: Path):
    r = _cli(
        "run", "--source", "a=test:160x120@10", "--source", "b=test:160x120@10",
        "--duration", "3", "--no-preview", "--out", str(tmp_path / "two"),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "default camera a" in r.stdout and "gaps" in r.stdout
    lines = (tmp_path / "two" / "detections.jsonl").read_text().splitlines()
    assert lines and all('"sensor_id":"a"' in x.replace(" ", "") for x in lines)
    r = _cli("run", "--config", str(REPO / "robots" / "two-cameras.yaml"), "--no-detector",
             "--duration", "2", "--out", str(tmp_path / "file"))  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "default camera head" in r.stdout and "wrist" in r.stdout


def test_run_and_doctor_refuse_a_bad_robot_file_naming_key_and_line(tmp_path: Path):
    bad = tmp_path / "robot.yaml"
    bad.write_text("cameras:\n  - sensor_id: head\n    source: test:1\n")
    for args in (
        ["run", "--config", str(bad), "--out", str(tmp_path)],
        ["doctor", "--config", str(bad)],
    ):
        r = _cli(*args)
        assert r.returncode == 78, (args, r.stdout, r.stderr)
        assert "[invalid_robot_file]" in r.stderr
        assert "cameras[0].source: " in r.stdout + r.stderr and "(line 3)" in r.stdout + r.stderr
    r = _cli("run", "--source", "test", "--source", "test", "--out", str(tmp_path))
    assert r.returncode == 78 and "name each camera" in r.stderr


def test_doctor_starts_each_camera_of_the_robot_file(tmp_path: Path):
    f = tmp_path / "robot.yaml"
    f.write_text(
        "cameras:\n"
        "  - {sensor_id: ok, source: 'test:64x48@30'}\n"
        f"  - {{sensor_id: gone, source: 'http://127.0.0.1:{free_port()}/x.mjpg'}}\n"
    )
    r = _cli("doctor", "--config", str(f))
    assert r.returncode != 0 and "camera gone does not start" in r.stderr, r.stderr
    assert "64x48" in r.stdout and "starts" in r.stdout

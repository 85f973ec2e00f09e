"""Skills per camera: one SkillRouter over a robot's cameras (real pipelines, real detectors,
a camera in another process that is killed mid-run)."""

from __future__ import annotations

import functools
from collections.abc import Iterator
from pathlib import Path

import pytest

from helpers import free_port, mjpeg_server, wait_for
from openral.bus import CameraBus, Source
from openral.detectors import CallbackSink
from openral.errors import SkillError, ToolCallError
from openral.robot import Robot
from openral.schemas import ObjectsMetadata
from openral.schemas.robot import RobotConfig
from openral.skills import SkillRegistry, SkillRouter, SkillState
from openral.skills.doors import PlannerTools

SKILL = "nanodet-coco"
SLOW = '{"max_fps": 5}'


@pytest.fixture
def two() -> Iterator[tuple[Robot, SkillRouter, list[ObjectsMetadata]]]:
    seen: list[ObjectsMetadata] = []
    cfg = RobotConfig.from_options(["head=test:320x240@15", "wrist=test:320x240@15"])
    with Robot(cfg) as robot:
        router = SkillRouter(robot, SkillRegistry.default(), [CallbackSink(seen.append)])
        with router:
            yield robot, router, seen


def _running(router: SkillRouter) -> dict[str, str | None]:
    return {
        c: s.skill if s.state is SkillState.RUNNING else None for c, s in router.statuses().items()
    }


def test_a_skill_on_each_camera_at_once_and_each_cameras_rule_is_its_own(two):
    _, router, seen = two
    tools = PlannerTools(router)
    head = tools.call("ExecuteSkill", {"skill": SKILL, "goal_params_json": SLOW})
    wrist = tools.call(
        "ExecuteSkill", {"skill": SKILL, "camera": "wrist", "goal_params_json": SLOW}
    )
    assert head.ok and wrist.ok, (head.data, wrist.data)
    assert head.data["activation"]["camera"] == "head"
    assert wrist.data["activation"]["camera"] == "wrist"
    assert _running(router) == {"head": SKILL, "wrist": SKILL}
    wait_for(lambda: {m.sensor_id for m in seen} == {"head", "wrist"}, 30, "results of both")
    first_wrist = router.current("wrist")
    assert first_wrist is not None
    # Activating again on head switches head's skill only: wrist's activation runs on.
    again = router.activate(SKILL, camera="head", goal={"max_fps": 5})
    assert again.camera == "head" and first_wrist.ended is None
    assert router.current("wrist") is first_wrist
    assert router.history("head")[-2].stop_reason == "switch"
    assert [a.camera for a in router.history("wrist")] == ["wrist"]
    # GetDetections per camera: each camera's own result.
    for cam in ("head", "wrist"):
        got = tools.call("GetDetections", {"camera": cam, "wait_s": 10})
        assert got.ok, got.data
        assert got.data["camera"] == cam and got.data["sensor_id"] == cam
        assert got.data["frame_id"] == cam  # no frame_id in the robot file: the sensor id
    status = tools.status()
    assert set(status["cameras"]) == {"head", "wrist"} and status["default_camera"] == "head"
    assert status["cameras"]["wrist"]["camera"]["sensor_id"] == "wrist"
    assert status["skill"] == SKILL and status["camera"]["sensor_id"] == "head"


def test_a_camera_the_robot_file_has_spin_runs_its_detector_spinning():
    """``wait: spin`` on one camera of the robot file: that camera's skill runner and the
    detector it starts wait for frames spinning; the other camera's sleep; both give results."""
    from openral.schemas.robot import parse_robot

    cfg = parse_robot(
        {
            "cameras": [
                {"sensor_id": "head", "source": "test:320x240@15", "wait": "spin"},
                {"sensor_id": "wrist", "source": "test:320x240@15"},
            ]
        },
        source="test",
    )
    assert [c.wait for c in cfg.cameras] == ["spin", None]
    seen: list[ObjectsMetadata] = []
    sinks = [CallbackSink(seen.append)]
    with Robot(cfg) as robot, SkillRouter(robot, SkillRegistry.default(), sinks) as router:
        for cam in ("head", "wrist"):
            router.activate(SKILL, camera=cam, goal={"max_fps": 5})
        wait_for(lambda: {m.sensor_id for m in seen} == {"head", "wrist"}, 30, "results of both")
        runners = {cam: router.runner(cam) for cam in ("head", "wrist")}
        assert {c: r.wait for c, r in runners.items()} == {"head": "spin", "wrist": None}
        active = {c: r._runner for c, r in runners.items()}
        assert {c: r.wait for c, r in active.items() if r} == {"head": "spin", "wrist": "sleep"}


def test_cancel_by_camera_then_on_every_camera(two):
    _, router, _ = two
    tools = PlannerTools(router)
    for cam in ("head", "wrist"):
        router.activate(SKILL, camera=cam, goal={"max_fps": 5})
    one = tools.call("CancelSkill", {"camera": "wrist"})
    assert one.ok and one.data["ended"]["camera"] == "wrist", one.data
    assert _running(router) == {"head": SKILL, "wrist": None}
    router.activate(SKILL, camera="wrist", goal={"max_fps": 5})
    every = tools.call("CancelSkill", {})
    assert every.ok
    assert sorted(e["camera"] for e in every.data["ended_all"]) == ["head", "wrist"]
    assert _running(router) == {"head": None, "wrist": None}
    nothing = tools.call("CancelSkill", {"skill": SKILL})
    assert not nothing.ok and nothing.data["error"]["code"] == "not_active"


def test_an_unknown_camera_is_a_typed_error_with_a_code(two):
    _, router, _ = two
    tools = PlannerTools(router)
    execute = next(s for s in tools.specs() if s.name == "ExecuteSkill")
    camera = execute.parameters["properties"]["camera"]
    assert camera["enum"] == ["head", "wrist"] and "default: head" in camera["description"]
    get = next(s for s in tools.specs() if s.name == "GetDetections")
    assert get.parameters["properties"]["camera"]["enum"] == ["head", "wrist"]
    for tool, args in (
        ("ExecuteSkill", {"skill": SKILL, "camera": "tail"}),
        ("CancelSkill", {"camera": "tail"}),
        ("GetDetections", {"camera": "tail"}),
    ):
        r = tools.call(tool, args)
        assert not r.ok and r.data["error"]["code"] == "unknown_camera", (tool, r.data)
    with pytest.raises(ToolCallError) as e:
        router.palette.check_call("ExecuteSkill", {"skill": SKILL, "camera": "tail"})
    assert e.value.code == "unknown_camera"
    with pytest.raises(SkillError) as e2:
        router.activate(SKILL, camera="tail")
    assert e2.value.code == "unknown_camera"
    assert _running(router) == {"head": None, "wrist": None}


def test_a_single_runner_keeps_its_one_camera_api():
    """The single-camera API: PlannerTools over one SkillRunner, calls without a camera."""
    from openral.skills import SkillRunner

    pattern = Source.test_pattern(320, 240, 15)
    with (
        CameraBus(pattern, sensor_id="cam0") as bus,
        SkillRunner(bus, SkillRegistry.default()) as runner,
    ):
        tools = PlannerTools(runner)
        r = tools.call("ExecuteSkill", {"skill": SKILL, "goal_params_json": SLOW})
        assert r.ok and runner.status().state is SkillState.RUNNING
        assert tools.call("ExecuteSkill", {"skill": SKILL, "camera": "cam0"}).ok
        bad = tools.call("ExecuteSkill", {"skill": SKILL, "camera": "cam1"})
        assert bad.data["error"]["code"] == "unknown_camera"
        c = tools.call("CancelSkill", {})
        assert c.data["did"] == f"stopped {SKILL}" and c.data["ended"]["camera"] == "cam0"


# -- a camera that fails ------------------------------------------------------------------


def test_a_camera_killed_mid_run_leaves_the_others_skill_running_and_comes_back():
    """Two cameras, one an MJPEG server in another process that is killed while both run a
    skill: the other camera's activation never ends and keeps producing; the dead camera's ends
    failed with camera_lost; once the robot has restarted it, an activation on it runs on its new
    bus."""
    port = free_port()
    server = mjpeg_server(port)
    seen: list[ObjectsMetadata] = []
    cfg = RobotConfig.from_options(["a=test:320x240@15", f"c=http://127.0.0.1:{port}/cam.mjpg"])
    try:
        sinks = [CallbackSink(seen.append)]
        with Robot(cfg) as robot, SkillRouter(robot, SkillRegistry.default(), sinks) as router:
            a = router.activate(SKILL, camera="a", goal={"max_fps": 5})
            c = router.activate(SKILL, camera="c", goal={"max_fps": 5})
            wait_for(lambda: {m.sensor_id for m in seen} == {"a", "c"}, 30, "both cameras")
            old_bus = robot.bus("c")
            server.kill()
            server.wait()
            ended = c.wait(timeout=30)
            assert ended is not None and ended.error_code == "camera_lost", ended
            assert ended.camera == "c"
            n = sum(m.sensor_id == "a" for m in seen)
            wait_for(lambda: sum(m.sensor_id == "a" for m in seen) > n + 2, 20, "a goes on")
            assert a.ended is None and router.status("a").state is SkillState.RUNNING
            server = mjpeg_server(port)
            wait_for(lambda: robot.status()["c"].restarts >= 1, 30, "c restarted")
            again = router.activate(SKILL, camera="c", goal={"max_fps": 5})
            assert router.runner("c").bus is robot.bus("c") is not old_bus
            k = sum(m.sensor_id == "c" for m in seen)
            wait_for(lambda: sum(m.sensor_id == "c" for m in seen) > k, 30, "c's new results")
            assert again.ended is None and a.ended is None
            assert robot.bus("a").policy.stats().gaps == 0
    finally:
        server.kill()
        server.wait()


# -- one recording of every camera ----------------------------------------------------------


def test_one_mcap_holds_every_cameras_topics_and_replays_into_as_many_buses(tmp_path: Path):
    pytest.importorskip("mcap", reason="the record extra is not installed")
    from mcap.reader import make_reader

    from openral.record import McapRecorder, recording_topics

    path = tmp_path / "two.mcap"
    cfg = RobotConfig.from_options(["head=test:160x120@30", "wrist=test:160x120@30"])
    with Robot(cfg) as robot:
        with SkillRouter(robot, SkillRegistry.default()) as router:
            rec = McapRecorder(robot.bus("head"), path, image_fps=None)
            rec.add_camera(robot.bus("wrist"), frame_id="wrist_optical")
            router.add_sink(rec)
            for cam in robot.cameras:
                router.activate(SKILL, camera=cam, goal={"max_fps": 5})
            want = [recording_topics(c)["compressed"] for c in robot.cameras]
            wait_for(
                lambda: (
                    all(rec.stats().messages.get(t, 0) >= 20 for t in want)
                    and rec.stats().messages.get("/openral/perception/objects", 0) >= 4
                ),
                30,
                "images of both cameras and results",
            )
        rec.close()
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {ch.topic for ch in summary.channels.values()}
    for cam in ("head", "wrist"):
        t = recording_topics(cam)
        assert {t["compressed"], t["camera_info"]} <= topics
    assert "/openral/perception/objects" in topics
    # Replays into two buses, each its camera's topic.
    buses = [
        CameraBus(Source.mcap(path, topic=recording_topics(c)["compressed"]), sensor_id=c)
        for c in ("head", "wrist")
    ]
    try:
        for b in buses:
            b.start()
        for b in buses:
            frame = b.policy.latest(timeout=10)
            assert frame is not None and (frame.width, frame.height) == (160, 120)
    finally:
        for b in buses:
            b.stop()


def test_a_restarted_camera_is_recorded_again_from_its_new_bus(tmp_path: Path):
    """A recording of two cameras, one an MJPEG server in another process that is killed and
    started again: once the robot has restarted that camera, its images go into the same file
    from its new bus (the recorder follows the robot's bus); the other camera's never stop."""
    pytest.importorskip("mcap", reason="the record extra is not installed")
    from openral.record import McapRecorder, recording_topics

    port = free_port()
    server = mjpeg_server(port)
    cfg = RobotConfig.from_options(["a=test:160x120@15", f"c=http://127.0.0.1:{port}/cam.mjpg"])
    path = tmp_path / "restart.mcap"
    topic = {cam: recording_topics(cam)["compressed"] for cam in ("a", "c")}
    try:
        with Robot(cfg) as robot:
            rec = McapRecorder(
                robot.bus("a"), path, image_fps=None, follow=functools.partial(robot.bus, "a")
            )
            rec.add_camera(robot.bus("c"), follow=functools.partial(robot.bus, "c"))

            def count(cam: str) -> int:
                return rec.stats().messages.get(topic[cam], 0)

            wait_for(lambda: count("c") >= 5, 20, "c's first images")
            old_bus = robot.bus("c")
            server.kill()
            server.wait()
            wait_for(lambda: robot.status()["c"].state == "failed", 20, "c to fail")
            n_a, n_c = count("a"), count("c")
            server = mjpeg_server(port)
            wait_for(lambda: robot.status()["c"].restarts >= 1, 30, "c restarted")
            wait_for(lambda: count("c") > n_c + 5, 30, "c's images from its new bus")
            new_bus = robot.bus("c")
            assert new_bus is not old_bus
            assert any(b.name.startswith("record-") for b in new_bus.branches())
            assert count("a") > n_a + 5
            rec.close()
            assert not any(b.name.startswith("record-") for b in new_bus.branches())
    finally:
        server.kill()
        server.wait()

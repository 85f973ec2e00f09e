"""A robot's cameras on ROS 2: one :class:`~openral.ros.RosBridge` per camera.

::

    camera head (default)  node openral        /openral/camera/head/{image_raw,camera_info,...}
                                               action /openral/skills/execute, /openral/skills/list
                                               query  /openral/perception/detector_query
    camera wrist           node openral_wrist  /openral/camera/wrist/{image_raw,camera_info,...}
                                               action /openral/cameras/wrist/skills/execute
                                               query  /openral/cameras/wrist/detector_query
    every camera                               /openral/perception/objects, .../detections
                                               (each message's sensor_id and header.frame_id
                                               name its camera)

Each camera's bridge is the single-camera bridge, fed by that camera's skill runner
(:meth:`SkillRouter.runner`) and stamping its results and images with the camera's ``frame_id``
(the robot file's, else its sensor id); the ``ExecuteSkill`` action of a camera activates on that
camera. The default camera keeps the single-camera names, so a one-camera robot looks as before.
A camera the robot restarts keeps its topics: its image branches attach to the new bus (the
router's :meth:`SkillRouter.bus`), its ``/diagnostics`` report it (ERROR while it has none), and
its skill runner is rebound by the router.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

from openral.errors import SkillError
from openral.ros.bridge import RosBridge, start_ros
from openral.ros.config import RosBridgeConfig
from openral.rosmsg import ros_name
from openral.skills.router import SkillRouter

__all__ = ["camera_config", "start_ros_camera", "start_ros_cameras"]

log = logging.getLogger("openral.ros")


def camera_config(
    base: RosBridgeConfig,
    camera: str,
    *,
    default: bool,
    frame_id: str | None = None,
    calibration: str | Path | None = None,
) -> RosBridgeConfig:
    """The bridge configuration of one camera: ``base`` as it is for the default camera, else
    its own node, query topic, action and service under ``openral/cameras/<camera>/``; its
    ``frame_id`` and ``calibration`` where given (``base``'s otherwise).

    Example:
        >>> c = camera_config(RosBridgeConfig(), "wrist-1", default=False)
        >>> c.node_name, c.execute_action
        ('openral_wrist_1', 'openral/cameras/wrist_1/skills/execute')
    """
    cfg = replace(
        base,
        frame_id=frame_id or base.frame_id,
        calibration=calibration if calibration is not None else base.calibration,
    )
    if default:
        return cfg
    name = ros_name(camera)
    under = f"openral/cameras/{name}"
    return replace(
        cfg,
        node_name=f"{base.node_name}_{name}",
        query_topic=f"{under}/detector_query",
        execute_action=f"{under}/skills/execute",
        list_service=f"{under}/skills/list",
    )


def start_ros_cameras(
    router: SkillRouter,
    *,
    image_fps: float | None = 10.0,
    config: RosBridgeConfig | None = None,
    frame_ids: Mapping[str, str] | None = None,
    calibrations: Mapping[str, str | Path | None] | None = None,
) -> dict[str, RosBridge]:
    """Starts one bridge per camera of ``router`` (see the module's docstring), before any skill
    is activated (a running skill keeps the sinks it started with).

    Args:
        router: The cameras' skill runners.
        image_fps: Images per second at most on each camera's image topics (``None``/0: none).
        config: What every bridge shares (names, QoS, ROS arguments); the default camera's as
            given.
        frame_ids: Camera → its ``frame_id`` (default: its sensor id).
        calibrations: Camera → its ``camera_calibration`` YAML (default: ``config``'s, or
            uncalibrated).

    Returns:
        Camera → its started bridge (a camera not running now has none yet: logged; start it
        with :func:`start_ros_camera` once it runs). Stop each with :meth:`RosBridge.stop`
        after the router closed and before the cameras stop.

    Raises:
        OpenralError: A bridge did not start (the ones started are stopped again).
    """
    bridges: dict[str, RosBridge] = {}
    try:
        for cam in router.cameras:
            try:
                bridges[cam] = start_ros_camera(
                    router,
                    cam,
                    image_fps=image_fps,
                    config=config,
                    frame_id=(frame_ids or {}).get(cam),
                    calibration=(calibrations or {}).get(cam),
                )
            except SkillError as e:  # not running now (the robot restarts it)
                log.warning("ROS: no bridge for camera %s yet: %s", cam, e)
    except BaseException:
        for b in bridges.values():
            b.stop()
        raise
    return bridges


def start_ros_camera(
    router: SkillRouter,
    camera: str,
    *,
    image_fps: float | None = 10.0,
    config: RosBridgeConfig | None = None,
    frame_id: str | None = None,
    calibration: str | Path | None = None,
) -> RosBridge:
    """Starts the bridge of one camera of ``router`` (:func:`start_ros_cameras`' for each; also
    for a camera that was not running when the others' bridges started and runs now).

    Raises:
        SkillError: The camera is not running now (``camera_lost``) or unknown.
        OpenralError: The bridge did not start.
    """
    bus = router.bus(camera)
    cfg = camera_config(
        config or RosBridgeConfig(),
        camera,
        default=camera == router.default,
        frame_id=frame_id,
        calibration=calibration,
    )
    return start_ros(
        bus,
        router.runner(camera),
        sensor_id=camera,
        image_fps=image_fps,
        config=cfg,
        current_bus=functools.partial(router.bus, camera),  # follows a restart
    )

"""openral's messages as rclpy messages: :mod:`openral.rosmsg`'s builders with rclpy's classes.

``ObjectsMetadata`` (pydantic) ↔ ``openral_msgs/ObjectsMetadata`` and →
``vision_msgs/Detection2DArray``; a camera frame → ``sensor_msgs/Image``; a calibration →
``sensor_msgs/CameraInfo``. Stamps are the frame's capture time (Unix ns) in ``header.stamp``.
"""

from __future__ import annotations

import array
import functools
import importlib
from typing import Any

import numpy as np
import numpy.typing as npt

from openral import rosmsg
from openral.calibration import CameraCalibration
from openral.rosmsg import IMAGE_ENCODINGS
from openral.schemas import ObjectsMetadata

__all__ = [
    "IMAGE_ENCODINGS",
    "camera_info_msg",
    "detections_to_ros",
    "image_msg",
    "objects_from_ros",
    "objects_to_ros",
    "ros_message",
    "stamp_ns",
    "stamp_to_ros",
]


@functools.cache
def _ros_class(type_name: str) -> Any:
    package, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


def ros_message(type_name: str, /, **fields: Any) -> Any:
    """The rclpy message factory for :mod:`openral.rosmsg`: ``type_name``'s class, made with
    ``fields``."""
    return _ros_class(type_name)(**fields)


def _bytes_array(view: memoryview) -> array.array[int]:
    data = array.array("B")
    data.frombytes(view)
    return data


def stamp_to_ros(ns: int) -> Any:
    """Unix nanoseconds → ``builtin_interfaces/Time``."""
    sec, nanosec = rosmsg.split_stamp(ns)
    return ros_message(rosmsg.TIME, sec=sec, nanosec=nanosec)


def stamp_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` → Unix nanoseconds."""
    return rosmsg.stamp_of(stamp)


def objects_to_ros(meta: ObjectsMetadata, frame_id: str | None = None) -> Any:
    """``ObjectsMetadata`` → ``openral_msgs/ObjectsMetadata`` (``frame_id`` overrides the
    message's)."""
    return rosmsg.objects(meta, frame_id, ros_message)


def detections_to_ros(meta: ObjectsMetadata, frame_id: str | None = None) -> Any:
    """``ObjectsMetadata`` → ``vision_msgs/Detection2DArray`` (see
    :func:`openral.rosmsg.detections`)."""
    return rosmsg.detections(meta, frame_id, ros_message)


def objects_from_ros(msg: Any) -> ObjectsMetadata:
    """``openral_msgs/ObjectsMetadata`` → ``ObjectsMetadata`` (float32 values as received)."""
    return rosmsg.objects_from(msg)


def image_msg(pixels: npt.NDArray[np.uint8], *, format: str, stamp_ns: int, frame_id: str) -> Any:
    """An ``HxW[xC]`` uint8 array → ``sensor_msgs/Image`` (one copy into the message).

    Raises:
        ValueError: ``format`` has no ROS encoding here (see :data:`IMAGE_ENCODINGS`) or the
            array's shape does not fit it.
    """
    return rosmsg.image(
        pixels,
        format=format,
        stamp_ns=stamp_ns,
        frame_id=frame_id,
        make=ros_message,
        buffer=_bytes_array,
    )


def camera_info_msg(
    calibration: CameraCalibration | None,
    *,
    width: int,
    height: int,
    stamp_ns: int,
    frame_id: str,
) -> Any:
    """The ``sensor_msgs/CameraInfo`` of one image (see :func:`openral.rosmsg.camera_info`).

    Raises:
        CalibrationError: The calibration was made at another image size.
    """
    return rosmsg.camera_info(
        calibration,
        width=width,
        height=height,
        stamp_ns=stamp_ns,
        frame_id=frame_id,
        make=ros_message,
    )

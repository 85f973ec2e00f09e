"""Conversions between openral's messages and their ROS 2 forms.

``ObjectsMetadata`` (pydantic) ↔ ``openral_msgs/ObjectsMetadata``, and a camera frame →
``sensor_msgs/Image``. Stamps are the frame's capture time (Unix ns) in ``header.stamp``.
"""

from __future__ import annotations

import array
from typing import Any

import numpy as np
import numpy.typing as npt
from builtin_interfaces.msg import Time
from openral_msgs.msg import ObjectDetection2D as RosDetection
from openral_msgs.msg import ObjectsMetadata as RosObjects
from sensor_msgs.msg import Image
from std_msgs.msg import Header
from vision_msgs.msg import (
    BoundingBox2D,
    Detection2D,
    Detection2DArray,
    ObjectHypothesis,
    ObjectHypothesisWithPose,
    Point2D,
    Pose2D,
)

from openral.schemas import BBox, ObjectDetection2D, ObjectsMetadata

__all__ = [
    "IMAGE_ENCODINGS",
    "detections_to_ros",
    "image_msg",
    "objects_from_ros",
    "objects_to_ros",
    "stamp_ns",
    "stamp_to_ros",
]

#: Bus pixel formats that ``sensor_msgs/Image`` carries as they are, and their ROS encodings.
IMAGE_ENCODINGS: dict[str, tuple[str, int]] = {
    "RGB": ("rgb8", 3),
    "BGR": ("bgr8", 3),
    "RGBA": ("rgba8", 4),
    "BGRA": ("bgra8", 4),
    "GRAY8": ("mono8", 1),
}


def stamp_to_ros(ns: int) -> Time:
    """Unix nanoseconds → ``builtin_interfaces/Time``."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def stamp_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` → Unix nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def objects_to_ros(meta: ObjectsMetadata, frame_id: str | None = None) -> Any:
    """``ObjectsMetadata`` → ``openral_msgs/ObjectsMetadata`` (``frame_id`` overrides the
    message's)."""
    msg = RosObjects()
    msg.header = Header(stamp=stamp_to_ros(meta.stamp_ns), frame_id=frame_id or meta.frame_id)
    msg.sensor_id = meta.sensor_id
    msg.model_id = meta.model_id
    msg.detections = [
        RosDetection(
            label=d.label,
            class_id=d.class_id,
            confidence=d.confidence,
            x=d.bbox.x,
            y=d.bbox.y,
            width=d.bbox.width,
            height=d.bbox.height,
        )
        for d in meta.detections
    ]
    return msg


def detections_to_ros(meta: ObjectsMetadata, frame_id: str | None = None) -> Any:
    """``ObjectsMetadata`` → ``vision_msgs/Detection2DArray``, the header the same as
    :func:`objects_to_ros` gives: one hypothesis per detection (``class_id`` = the label,
    ``score`` = the confidence), the box as centre and size in pixels (no rotation)."""
    header = Header(stamp=stamp_to_ros(meta.stamp_ns), frame_id=frame_id or meta.frame_id)
    msg = Detection2DArray(header=header)
    msg.detections = [
        Detection2D(
            header=header,
            results=[
                ObjectHypothesisWithPose(
                    hypothesis=ObjectHypothesis(class_id=d.label, score=float(d.confidence))
                )
            ],
            bbox=BoundingBox2D(
                center=Pose2D(
                    position=Point2D(x=d.bbox.x + d.bbox.width / 2, y=d.bbox.y + d.bbox.height / 2),
                    theta=0.0,
                ),
                size_x=d.bbox.width,
                size_y=d.bbox.height,
            ),
        )
        for d in meta.detections
    ]
    return msg


def objects_from_ros(msg: Any) -> ObjectsMetadata:
    """``openral_msgs/ObjectsMetadata`` → ``ObjectsMetadata`` (float32 values as received)."""
    return ObjectsMetadata(
        stamp_ns=stamp_ns(msg.header.stamp),
        frame_id=msg.header.frame_id,
        sensor_id=msg.sensor_id,
        model_id=msg.model_id,
        detections=[
            ObjectDetection2D(
                label=d.label,
                class_id=d.class_id,
                confidence=min(1.0, max(0.0, float(d.confidence))),
                bbox=BBox(x=d.x, y=d.y, width=max(0.0, d.width), height=max(0.0, d.height)),
            )
            for d in msg.detections
        ],
    )


def image_msg(pixels: npt.NDArray[np.uint8], *, format: str, stamp_ns: int, frame_id: str) -> Any:
    """An ``HxW[xC]`` uint8 array → ``sensor_msgs/Image`` (one copy into the message).

    Raises:
        ValueError: ``format`` has no ROS encoding here (see :data:`IMAGE_ENCODINGS`) or the
            array's shape does not fit it.
    """
    try:
        encoding, channels = IMAGE_ENCODINGS[format]
    except KeyError:
        raise ValueError(
            f"pixel format {format!r} has no sensor_msgs/Image encoding here; use one of "
            + ", ".join(IMAGE_ENCODINGS)
        ) from None
    height, width = int(pixels.shape[0]), int(pixels.shape[1])
    if pixels.size != height * width * channels:
        raise ValueError(f"a {format} image of {width}x{height} cannot have shape {pixels.shape}")
    data = array.array("B")
    data.frombytes(np.ascontiguousarray(pixels).data)
    msg = Image()
    msg.header = Header(stamp=stamp_to_ros(stamp_ns), frame_id=frame_id)
    msg.height, msg.width = height, width
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = width * channels
    msg.data = data
    return msg

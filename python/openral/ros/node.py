"""The ROS 2 bridge's rclpy node (its parameters, publishers and the query subscription), and the
short-lived node that publishes one detector query from another process."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import rclpy
from openral_msgs.msg import ObjectsMetadata as RosObjects
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
)
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import String
from vision_msgs.msg import Detection2DArray

from openral.errors import OpenralError
from openral.ros.config import OBJECTS_QOS, QUERY_QOS, RosBridgeConfig, image_qos
from openral.rosmsg import ros_name
from openral.skills.palette import DETECTOR_QUERY_TOPIC

__all__ = ["OpenralNode", "publish_detector_query"]

log = logging.getLogger("openral.ros")

_P_SENSOR = "The camera's id (the image topics' <sensor> part); set at start."
_P_FPS = "Images per second at most on the image topics (0: none); takes effect at once."
_P_JPEG = "JPEG quality (1..100) of image_raw/compressed; takes effect at once."
_P_RELIABILITY = "QoS reliability of the image topics: best_effort or reliable; set at start."
_P_DETECTIONS = "The vision_msgs/Detection2DArray topic ('' for none); set at start."


class OpenralNode(Node):  # type: ignore[misc,unused-ignore]  # Any where rclpy is absent
    """The rclpy node: the objects and image publishers and the query subscription.

    Args:
        config: Names, rates, QoS choices.
        sensor_id: The camera, for the image topic.
        on_query: Called with each query's text on the executor thread.
        context: The rclpy context it lives in.
        images: Whether to create the image publisher.
    """

    def __init__(
        self,
        config: RosBridgeConfig,
        *,
        sensor_id: str,
        on_query: Callable[[String], None],
        context: Context,
        images: bool,
    ):
        super().__init__(config.node_name, namespace=config.namespace or None, context=context)
        # Parameters first: a -p override (--ros-args) decides the QoS the publishers get.
        self.declare_parameter(
            "sensor_id", sensor_id, ParameterDescriptor(description=_P_SENSOR, read_only=True)
        )
        self.declare_parameter(
            "image_fps",
            float(config.image_fps or 0.0),
            ParameterDescriptor(
                description=_P_FPS,
                floating_point_range=[FloatingPointRange(from_value=0.0, to_value=240.0)],
            ),
        )
        self.declare_parameter(
            "jpeg_quality",
            int(config.jpeg_quality),
            ParameterDescriptor(
                description=_P_JPEG,
                integer_range=[IntegerRange(from_value=1, to_value=100, step=1)],
            ),
        )
        self.declare_parameter(
            "image_reliability",
            config.image_reliability,
            ParameterDescriptor(description=_P_RELIABILITY, read_only=True),
        )
        self.declare_parameter(
            "detections_topic",
            config.detections_topic,
            ParameterDescriptor(description=_P_DETECTIONS, read_only=True),
        )
        reliability = self.get_parameter("image_reliability").value
        if reliability not in ("best_effort", "reliable"):
            raise OpenralError(
                f"parameter image_reliability {reliability!r}: best_effort or reliable",
                code="bad_argument",
            )
        config = replace(
            config,
            image_reliability=reliability,
            detections_topic=str(self.get_parameter("detections_topic").value),
        )
        self.objects_pub = self.create_publisher(RosObjects, config.objects_topic, OBJECTS_QOS)
        self.detections_pub = (
            self.create_publisher(Detection2DArray, config.detections_topic, OBJECTS_QOS)
            if config.detections_topic
            else None
        )

        def camera_pub(msg_type: Any, topic: str) -> Any:
            # The camera's image topics: named per sensor, the images' QoS; none without images.
            if not images:
                return None
            name = topic.format(sensor_id=ros_name(sensor_id))
            return self.create_publisher(msg_type, name, image_qos(config.image_reliability))

        self.image_pub = camera_pub(Image, config.image_topic)
        self.compressed_pub = camera_pub(CompressedImage, config.compressed_topic)
        self.camera_info_pub = camera_pub(CameraInfo, config.camera_info_topic)
        self.query_sub = self.create_subscription(String, config.query_topic, on_query, QUERY_QOS)
        self._query_topic = config.query_topic
        self._query_pub: Any = None

    @property
    def query_pub(self) -> Any:
        """A publisher on the query topic (made on first use)."""
        if self._query_pub is None:
            self._query_pub = self.create_publisher(String, self._query_topic, QUERY_QOS)
        return self._query_pub

    def publishers_to_flush(self) -> list[Any]:
        """Every publisher this node made."""
        pubs = (
            self.objects_pub,
            self.detections_pub,
            self.image_pub,
            self.compressed_pub,
            self.camera_info_pub,
            self._query_pub,
        )
        return [p for p in pubs if p is not None]


def publish_detector_query(
    text: str,
    *,
    topic: str = DETECTOR_QUERY_TOPIC,
    domain_id: int | None = None,
    wait_for_subscribers: float = 5.0,
    min_subscribers: int = 1,
) -> int:
    """Publishes one query on the detector query topic from a short-lived node of its own.

    This is the ``SetDetectorQuery`` path for a reasoner living in another process than the
    perception bus. It waits up to ``wait_for_subscribers`` s for ``min_subscribers`` to match
    (a message published before discovery would reach nobody), publishes, and waits for the
    reliable delivery to be acknowledged.

    Returns:
        How many subscriptions were matched when it published (``0``: nobody heard it).
    """
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = Node("openral_query", context=ctx)
        try:
            pub = node.create_publisher(String, topic, QUERY_QOS)
            deadline = time.monotonic() + wait_for_subscribers
            while pub.get_subscription_count() < min_subscribers and time.monotonic() < deadline:
                time.sleep(0.01)
            matched = int(pub.get_subscription_count())
            pub.publish(String(data=text))
            pub.wait_for_all_acked(Duration(nanoseconds=int(max(0.5, wait_for_subscribers) * 1e9)))
            if matched == 0:
                log.warning("detector query %r: no subscriber on %s", text, topic)
            return matched
        finally:
            node.destroy_node()
    finally:
        ctx.try_shutdown()

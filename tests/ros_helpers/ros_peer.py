"""A second, independent ROS 2 process for the tests: plain rclpy, no openral.

    ros_peer.py listen --out FILE [--objects TOPIC] [--detections TOPIC] [--images TOPIC]
                       [--camera-info TOPIC] [--compressed TOPIC] [--diagnostics]
                       [--duration S] [--count N]
    ros_peer.py publish --topic TOPIC TEXT [TEXT ...]

``listen`` subscribes like any ROS user would (objects: reliable, depth 10; images: the sensor
data QoS), prints ``READY`` once its subscriptions exist, and writes what it received as JSON to
FILE when it ends: after ``--duration`` s, after ``--count`` objects messages, or on SIGTERM.
``publish`` waits for a subscriber, publishes each text as ``std_msgs/String`` and waits until
they are acknowledged. The domain comes from ``ROS_DOMAIN_ID``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import Any

import rclpy
from rclpy.duration import Duration
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def listen(args: argparse.Namespace) -> int:
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("openral_test_peer")
    objects: list[dict[str, Any]] = []
    detections: list[dict[str, Any]] = []
    images: list[dict[str, Any]] = []
    infos: list[dict[str, Any]] = []
    compressed: list[dict[str, Any]] = []
    diagnostics: list[list[dict[str, Any]]] = []
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())

    def on_objects(m: Any) -> None:
        objects.append(
            {
                "stamp_ns": _ns(m.header.stamp),
                "frame_id": m.header.frame_id,
                "sensor_id": m.sensor_id,
                "model_id": m.model_id,
                "labels": [d.label for d in m.detections],
                "boxes": [[d.x, d.y, d.width, d.height] for d in m.detections],
                "recv_ns": time.time_ns(),
            }
        )
        if args.count and len(objects) >= args.count:
            done.set()

    def on_detections(m: Any) -> None:
        detections.append(
            {
                "stamp_ns": _ns(m.header.stamp),
                "frame_id": m.header.frame_id,
                "detections": [
                    {
                        "stamp_ns": _ns(d.header.stamp),
                        "class_id": d.results[0].hypothesis.class_id if d.results else None,
                        "score": d.results[0].hypothesis.score if d.results else None,
                        "center": [d.bbox.center.position.x, d.bbox.center.position.y],
                        "theta": d.bbox.center.theta,
                        "size": [d.bbox.size_x, d.bbox.size_y],
                    }
                    for d in m.detections
                ],
            }
        )

    def on_image(m: Any) -> None:
        images.append(
            {
                "stamp_ns": _ns(m.header.stamp),
                "frame_id": m.header.frame_id,
                "width": m.width,
                "height": m.height,
                "encoding": m.encoding,
                "step": m.step,
                "bytes": len(m.data),
                "recv_ns": time.time_ns(),
            }
        )

    if args.objects:
        from openral_msgs.msg import ObjectsMetadata

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(ObjectsMetadata, args.objects, on_objects, qos)
    if args.detections:
        from vision_msgs.msg import Detection2DArray

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(Detection2DArray, args.detections, on_detections, qos)
    if args.camera_info:
        from sensor_msgs.msg import CameraInfo

        def on_info(m: Any) -> None:
            infos.append(
                {
                    "stamp_ns": _ns(m.header.stamp),
                    "frame_id": m.header.frame_id,
                    "width": m.width,
                    "height": m.height,
                    "distortion_model": m.distortion_model,
                    "d": list(m.d),
                    "k": list(m.k),
                    "p": list(m.p),
                }
            )

        node.create_subscription(CameraInfo, args.camera_info, on_info, qos_profile_sensor_data)
    if args.diagnostics:
        from diagnostic_msgs.msg import DiagnosticArray

        def on_diagnostics(m: Any) -> None:
            diagnostics.append(
                [
                    {
                        "name": st.name,
                        "level": int.from_bytes(st.level, "little")
                        if isinstance(st.level, bytes)
                        else int(st.level),
                        "message": st.message,
                        "values": {kv.key: kv.value for kv in st.values},
                    }
                    for st in m.status
                ]
            )

        node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    if args.compressed:
        import io

        from PIL import Image as PILImage
        from sensor_msgs.msg import CompressedImage

        def on_compressed(m: Any) -> None:
            data = bytes(m.data)
            with PILImage.open(io.BytesIO(data)) as im:
                size = list(im.size)
            compressed.append(
                {
                    "stamp_ns": _ns(m.header.stamp),
                    "frame_id": m.header.frame_id,
                    "format": m.format,
                    "bytes": len(data),
                    "size": size,
                }
            )

        node.create_subscription(
            CompressedImage, args.compressed, on_compressed, qos_profile_sensor_data
        )
    if args.images:
        from sensor_msgs.msg import Image

        node.create_subscription(Image, args.images, on_image, qos_profile_sensor_data)
    print("READY", flush=True)
    deadline = time.monotonic() + args.duration
    while not done.is_set() and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    with open(args.out, "w", encoding="utf-8") as fh:
        json.dump(
            {
                "objects": objects,
                "detections": detections,
                "images": images,
                "infos": infos,
                "compressed": compressed,
                "diagnostics": diagnostics,
            },
            fh,
        )
    node.destroy_node()
    rclpy.shutdown()
    return 0


def publish(args: argparse.Namespace) -> int:
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("openral_test_query_peer")
    pub = node.create_publisher(String, args.topic, QoSProfile(depth=10))
    deadline = time.monotonic() + args.wait
    while pub.get_subscription_count() < 1:
        if time.monotonic() > deadline:
            print(f"no subscriber on {args.topic} after {args.wait} s", file=sys.stderr)
            return 3
        time.sleep(0.01)
    for text in args.text:
        pub.publish(String(data=text))
    ok = pub.wait_for_all_acked(Duration(seconds=5))
    node.destroy_node()
    rclpy.shutdown()
    return 0 if ok else 4


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    li = sub.add_parser("listen")
    li.add_argument("--out", required=True)
    li.add_argument("--objects")
    li.add_argument("--detections")
    li.add_argument("--camera-info")
    li.add_argument("--compressed")
    li.add_argument("--diagnostics", action="store_true")
    li.add_argument("--images")
    li.add_argument("--duration", type=float, default=30.0)
    li.add_argument("--count", type=int, default=0)
    pu = sub.add_parser("publish")
    pu.add_argument("--topic", required=True)
    pu.add_argument("--wait", type=float, default=10.0)
    pu.add_argument("text", nargs="+")
    args = p.parse_args()
    return listen(args) if args.cmd == "listen" else publish(args)


if __name__ == "__main__":
    sys.exit(main())

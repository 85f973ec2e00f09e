"""``RosBridge``: a real rclpy node that carries a camera bus's results onto ROS 2.

::

    detector runner ──sink──► RosBridge ──► /openral/perception/objects     (ObjectsMetadata)
                                        └─► /openral/perception/detections  (Detection2DArray)
    tee ─► branch RGB,  max_fps ─► /openral/camera/<sensor>/image_raw            (Image, rgb8)
    tee ─► branch JPEG, max_fps ─► /openral/camera/<sensor>/image_raw/compressed (CompressedImage)
                                 + /openral/camera/<sensor>/camera_info          (CameraInfo)
    /openral/perception/detector_query (String) ──► executor thread ──► on_query(text)

The image branches exist only while someone subscribes: each topic's thread watches its
publisher's matched subscriptions, attaches its branch (rate-limited in the bus, sized by
``image_size``) when the first one appears and detaches it when the last one leaves. No
subscriber, no branch, no copy.

Its parts: :mod:`openral.ros.config` (topics, QoS, :class:`RosBridgeConfig`, the stats type),
:mod:`openral.ros.node` (the rclpy node, and the one-off query publisher); this module runs them
(lifecycle, image topics, publishing, stats). :mod:`openral.ros` exports the names of all three.

The node lives in a private ``rclpy`` context (the process's default context stays the user's),
initialised without signal handlers so that Ctrl-C reaches the program, which then calls
:meth:`RosBridge.stop`: publishers are flushed (reliable data acknowledged) before the context
shuts down. The Fast DDS profile that lets images travel through shared memory is applied before
the context starts (:mod:`openral.ros.fastdds`). Topic names are relative, so a node namespace
prefixes them; with the default namespace they are the absolute names above.

Lock order: ``_pub_lock`` only; it is never held while waiting for a thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.executors import (
    Executor,
    ExternalShutdownException,
    MultiThreadedExecutor,
    SingleThreadedExecutor,
)
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String

from openral import rosmsg
from openral.bus import Branch, BranchSpec
from openral.calibration import load_calibration
from openral.errors import OpenralError
from openral.lifecycle import Started, join_thread
from openral.ondemand import BusSource, OnDemandBranch
from openral.ros import fastdds
from openral.ros.config import RosBridgeConfig, RosBridgeStats
from openral.ros.convert import (
    camera_info_msg,
    detections_to_ros,
    image_msg,
    objects_to_ros,
    ros_message,
)
from openral.ros.diagnostics import Diagnostics
from openral.ros.doors import SkillDoors
from openral.ros.node import OpenralNode
from openral.rosmsg import ros_name
from openral.schemas import ObjectsMetadata

if TYPE_CHECKING:
    from openral.bus import CameraBus, Frame
    from openral.skills import SkillRunner

__all__ = ["RosBridge", "start_ros"]

log = logging.getLogger("openral.ros")

DIAGNOSTICS_TOPIC = "/diagnostics"
"""Where ``diagnostic_msgs/DiagnosticArray`` goes (absolute: the ROS convention)."""

IMAGE_POLL_S = 0.1
"""How often an image topic's thread looks at its subscriptions (and waits for a frame)."""

SHM_RESTRICT_PERIOD_S = 2.0
"""How often the bridge makes newly mapped shared-memory segments of its user private."""

IMAGE_STAMPS_KEPT = 100_000
"""How many published images' stamps :meth:`RosBridge.record_image_stamps` records at most
(about 55 minutes at 30 Hz); then recording stops, with a warning."""


class RosBridge(Started):
    """Publishes a camera bus's detections and images on ROS 2; hands queries to a callback.

    The bridge is a sink: put it in a ``DetectorRunner``'s or ``SkillRunner``'s ``sinks``. It
    has no ``close()`` on purpose — a runner closes its sinks when a skill stops, and the bridge
    outlives skills; :meth:`stop` ends it.

    Args:
        bus: The camera bus whose observability leg is published (``None``: no images).
        config: Names, rates and QoS (:class:`RosBridgeConfig`).
        on_query: Receives the text of each message on the query topic (e.g.
            ``SkillRunner.set_query``); what it raises is logged, never fatal.
        sensor_id: The camera's id for the image topic (default: the bus's).
        runner: A skill runner to serve through the ``ExecuteSkill`` action and the
            ``ListSkills`` service (:class:`~openral.ros.doors.SkillDoors`); ``None``: neither.
        current_bus: The bus the image topics' branches attach to and ``/diagnostics`` reports
            (default: ``bus``): a function returning the camera's bus now makes them follow a
            camera the robot restarted.

    Example:
        >>> bridge = RosBridge(None, RosBridgeConfig(node_name="doc_example")).start()
        >>> bridge.topics["objects"]
        '/openral/perception/objects'
        >>> bridge.stop()
    """

    def __init__(
        self,
        bus: CameraBus | None,
        config: RosBridgeConfig | None = None,
        *,
        on_query: Callable[[str], object] | None = None,
        sensor_id: str | None = None,
        runner: SkillRunner | None = None,
        current_bus: BusSource | None = None,
    ):
        self.bus = bus
        self._current_bus = current_bus
        self.config = config or RosBridgeConfig()
        self.on_query = on_query
        self.runner = runner
        self.doors: SkillDoors | None = None
        self.sensor_id = sensor_id or (bus.sensor_id if bus is not None else "cam0")
        # Read now: a bad calibration file is an error at construction, not a silent image loop.
        self._calibration = (
            load_calibration(self.config.calibration) if self.config.calibration else None
        )
        self._counts = RosBridgeStats()
        self._image_stamps: list[int] = []
        self._pub_lock = threading.Lock()
        self._running = False
        self._stop = threading.Event()
        self._context: Context | None = None
        self._node: OpenralNode | None = None
        self._executor: Executor | None = None
        self._spin_thread: threading.Thread | None = None
        # One on-demand branch per image topic, by kind ("raw", "compressed").
        self._image_taps: dict[str, OnDemandBranch] = {}
        self._record_image_stamps = False
        # The image settings in effect (the node's parameters; they may change at run time).
        self._image_fps = float(self.config.image_fps or 0.0)
        self._jpeg_quality = int(self.config.jpeg_quality)

    # -- lifecycle --------------------------------------------------------------------------

    @property
    def images_enabled(self) -> bool:
        """Whether camera images are offered on ROS (each topic's branch exists only while it
        has subscribers)."""
        return self.bus is not None and bool(self.config.image_fps)

    @property
    def running(self) -> bool:
        """Between :meth:`start` and :meth:`stop`."""
        return self._running

    @property
    def node(self) -> OpenralNode:
        """The rclpy node (while running)."""
        if self._node is None:
            raise OpenralError("the ROS bridge is not running", code="ros_not_running")
        return self._node

    @property
    def topics(self) -> dict[str, str]:
        """Fully qualified names: ``objects``, ``query``, (with images) ``image``, (with a
        runner) ``execute`` (the action) and ``list`` (the service)."""
        n = self.node
        out = {"objects": n.objects_pub.topic_name, "query": n.query_sub.topic_name}
        if n.detections_pub is not None:
            out["detections"] = n.detections_pub.topic_name
        if n.image_pub is not None:
            out["image"] = n.image_pub.topic_name
        if n.compressed_pub is not None:
            out["compressed"] = n.compressed_pub.topic_name
        if n.camera_info_pub is not None:
            out["camera_info"] = n.camera_info_pub.topic_name
        if self.doors is not None:
            out.update(self.doors.names)
        return out

    def start(self, first_frame_timeout: float = 5.0) -> RosBridge:
        """Starts the node, its executor thread and (with images) the image thread.

        With images on, the first observability frame sizes the Fast DDS profile (it is
        published too); without one within ``first_frame_timeout`` s the shipped profile is used.
        """
        if self._running:
            return self
        first: Frame | None = None
        if self.images_enabled:
            assert self.bus is not None
            first = self.bus.observability.latest(timeout=first_frame_timeout)
        self._apply_profile(first)
        if self.config.clean_stale_shm:
            fastdds.clean_stale_segments()
        self._stop.clear()
        ctx = Context()
        args = ["openral", "--ros-args", *self.config.ros_args] if self.config.ros_args else None
        try:
            rclpy.init(
                args=args,
                context=ctx,
                domain_id=self.config.domain_id,
                signal_handler_options=SignalHandlerOptions.NO,
            )
        except Exception as e:  # rcl's parse error (RCLError) names the bad argument
            raise OpenralError(
                f"ROS arguments {list(self.config.ros_args)}: {e}", code="bad_ros_arguments"
            ) from e
        try:
            node = OpenralNode(
                self.config,
                sensor_id=self.sensor_id,
                on_query=self._handle_query,
                context=ctx,
                images=self.images_enabled,
            )
        except Exception:
            ctx.try_shutdown()
            raise
        executor: Executor
        if self.runner is not None:
            try:
                self.doors = self._make_doors(node)
            except Exception:
                node.destroy_node()
                ctx.try_shutdown()
                raise
            # A goal waits for its skill on one thread while cancels and new goals arrive.
            executor = MultiThreadedExecutor(num_threads=4, context=ctx)
        else:
            executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        self._image_fps = float(node.get_parameter("image_fps").value)
        self._jpeg_quality = int(node.get_parameter("jpeg_quality").value)
        node.add_on_set_parameters_callback(self._on_parameters)
        if self.config.diagnostics and self.bus is not None:
            diag = Diagnostics(self._current_bus or self.bus, self.runner, self.sensor_id)
            pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
            node.create_timer(1.0, lambda: pub.publish(diag.report()))
        if self.config.shm_private:
            fastdds.restrict_own_segments()  # made when the participant was created
        self._context, self._node, self._executor = ctx, node, executor
        self._spin_thread = threading.Thread(
            target=self._spin, name="openral-ros-spin", daemon=True
        )
        self._spin_thread.start()
        with self._pub_lock:
            self._running = True
        if self.images_enabled:
            source = self._current_bus or self.bus
            assert source is not None
            self._image_taps = {
                kind: self._image_tap(source, kind) for kind in ("raw", "compressed")
            }
            for tap in self._image_taps.values():
                tap.start()
        log.info("ROS 2 bridge up: %s", self.topics)
        return self

    def _make_doors(self, node: OpenralNode) -> SkillDoors:
        """The ``ExecuteSkill`` action and ``ListSkills`` service over the runner."""
        assert self.runner is not None
        c = self.config
        return SkillDoors(
            node, self.runner, action_name=c.execute_action, service_name=c.list_service
        )

    def _apply_profile(self, first: Frame | None) -> None:
        choice = self.config.fastdds_profile
        if choice is False:
            return
        if choice is True:
            size = None if first is None else first.stride * first.height
            fastdds.apply_fastdds_profile(size)
        else:
            fastdds.use_profile_file(Path(choice))

    def stop(self, timeout: float | None = None) -> None:
        """Stops publishing, waits (up to ``flush_timeout_s``) until subscribers acknowledged what
        was published, then shuts the node and its context down. Idempotent."""
        if not self._running and self._context is None:
            return
        if self.doors is not None:
            self.doors.close()  # goals end and their results go out while the executor spins
        self._stop.set()
        for tap in self._image_taps.values():
            tap.stop(5.0)
            self._counts.image_errors += tap.errors
            self._counts.lingering_threads += tap.lingering
        self._image_taps = {}
        # A Ctrl-C that lands between a publisher's acquire and its ``with`` block leaves the
        # lock taken for good; stopping must not hang on it (nothing publishes past this point).
        locked = self._pub_lock.acquire(timeout=2.0)
        self._running = False
        if locked:
            self._pub_lock.release()
        else:
            log.warning("ROS: a publisher was interrupted holding the bridge lock; stopping anyway")
        node, executor, ctx = self._node, self._executor, self._context
        flush = self.config.flush_timeout_s if timeout is None else timeout
        if node is not None:
            for pub in node.publishers_to_flush():
                try:
                    if not pub.wait_for_all_acked(Duration(nanoseconds=int(flush * 1e9))):
                        log.warning("ROS: %s not acknowledged within %.1f s", pub.topic_name, flush)
                except Exception as e:  # a publisher already gone must not stop the shutdown
                    log.warning("ROS: flushing %r failed: %r", pub, e)
        if self._spin_thread is not None:
            if not join_thread(self._spin_thread, 5.0, "ROS 2 bridge"):
                self._counts.lingering_threads += 1
            self._spin_thread = None
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if self.doors is not None:
            self.doors.destroy()
            self.doors = None
        if node is not None:
            node.destroy_node()
        if ctx is not None:
            ctx.try_shutdown()
        self._node = self._executor = self._context = None
        log.info("ROS 2 bridge down: %s", self.stats())

    # -- publishing -------------------------------------------------------------------------

    def __call__(self, meta: ObjectsMetadata) -> None:
        """The sink: publishes ``meta`` (see :meth:`publish_objects`)."""
        self.publish_objects(meta)

    def publish_objects(self, meta: ObjectsMetadata) -> bool:
        """Publishes one result; ``False`` (counted as dropped) when the bridge is not running."""
        msg = objects_to_ros(meta, self.config.frame_id)
        standard = detections_to_ros(meta, self.config.frame_id)
        with self._pub_lock:
            if not self._running or self._node is None:
                self._counts.objects_dropped += 1
                return False
            self._node.objects_pub.publish(msg)
            if self._node.detections_pub is not None:
                self._node.detections_pub.publish(standard)
            self._counts.objects_published += 1
            return True

    def publish_image(self, frame: Frame) -> bool:
        """Publishes one frame — ``sensor_msgs/Image`` for pixels, ``CompressedImage`` for a
        JPEG frame — with its CameraInfo (not rate-limited: the branch is)."""
        node = self._node
        if node is None:
            return False
        pub = node.compressed_pub if frame.format == "JPEG" else node.image_pub
        if pub is None:
            return False
        frame_id = self.config.frame_id or frame.sensor_id
        if frame.format == "JPEG":
            msg: Any = rosmsg.compressed_image(
                frame.array.tobytes(),
                stamp_ns=frame.capture_ns,
                frame_id=frame_id,
                make=ros_message,
            )
        else:
            msg = image_msg(
                frame.array, format=frame.format, stamp_ns=frame.capture_ns, frame_id=frame_id
            )
        info = camera_info_msg(
            self._calibration,
            width=frame.width,
            height=frame.height,
            stamp_ns=frame.capture_ns,
            frame_id=frame_id,
        )
        pub.publish(msg)
        # One CameraInfo per image: from the raw branch, or the compressed one when it is alone.
        if node.camera_info_pub is not None and (
            frame.format != "JPEG"
            or (raw := self._image_taps.get("raw")) is None
            or raw.branch is None
        ):
            node.camera_info_pub.publish(info)
        self._counts.images_published += 1
        if self._record_image_stamps:
            stamps = self._image_stamps
            if len(stamps) < IMAGE_STAMPS_KEPT:
                stamps.append(frame.capture_ns)
            else:
                log.warning("ROS: %d image stamps recorded; recording stops", len(stamps))
                self._record_image_stamps = False
        return True

    def image_branches(self) -> dict[str, str]:
        """The image branches attached now: kind (``raw``, ``compressed``) → branch name."""
        return {
            k: b.name for k, tap in dict(self._image_taps).items() if (b := tap.branch) is not None
        }

    def publish_detector_query(self, text: str) -> None:
        """Publishes ``text`` on the query topic from this node (its own callback hears it too)."""
        with self._pub_lock:
            if not self._running or self._node is None:
                raise OpenralError("the ROS bridge is not running", code="ros_not_running")
            self._node.query_pub.publish(String(data=text))

    def record_image_stamps(self, on: bool = True) -> None:
        """Starts (clearing) or stops recording the capture stamps of published images
        (:meth:`image_stamps`; for loss measurements). At most :data:`IMAGE_STAMPS_KEPT` are
        recorded: then recording stops by itself (with a warning)."""
        if on:
            self._image_stamps = []
        self._record_image_stamps = on

    def image_stamps(self) -> list[int]:
        """Capture stamps of the images published while recording."""
        return list(self._image_stamps)

    def stats(self) -> RosBridgeStats:
        """Counters and current matches (0 while not running)."""
        c = self._counts
        objects_subs = image_subs = 0
        # Under the lock the node cannot be destroyed while we ask it (stop() clears _running
        # under it first), so an error here is a real one and is raised. Not running: no lock
        # (stop() may have found it stuck).
        if self._running:
            with self._pub_lock:
                node = self._node if self._running else None
                if node is not None:
                    objects_subs = node.objects_pub.get_subscription_count()
                    if node.image_pub is not None:
                        image_subs = node.image_pub.get_subscription_count()
        return replace(
            c,
            image_errors=c.image_errors + sum(t.errors for t in dict(self._image_taps).values()),
            objects_subscribers=objects_subs,
            image_subscribers=image_subs,
        )

    # -- threads ----------------------------------------------------------------------------

    def _spin(self) -> None:
        executor = self._executor
        assert executor is not None
        next_restrict = time.monotonic() + SHM_RESTRICT_PERIOD_S
        while not self._stop.is_set():
            try:
                executor.spin_once(timeout_sec=0.1)
            except ExternalShutdownException:
                return
            except Exception as e:  # keep spinning: one bad callback must not end the node
                log.warning("ROS executor: %r", e)
            if self.config.shm_private and time.monotonic() >= next_restrict:
                # Segments appear as peers are discovered (theirs, mapped here to read them).
                fastdds.restrict_own_segments()
                next_restrict = time.monotonic() + SHM_RESTRICT_PERIOD_S

    def _handle_query(self, msg: String) -> None:
        text = str(msg.data)
        self._counts.queries_received += 1
        self._counts.last_query = text
        if self.on_query is None:
            return
        try:
            self.on_query(text)
        except Exception as e:  # the callback's failure stays with the callback
            self._counts.query_errors += 1
            log.warning("detector query %r: %s: %s", text, type(e).__name__, e)

    def _on_parameters(self, params: list[Any]) -> Any:
        """Applies ``image_fps`` and ``jpeg_quality`` at once (the image threads rebuild their
        branch); the node's descriptors have checked the ranges."""
        for p in params:
            if p.name == "image_fps":
                self._image_fps = float(p.value)
            elif p.name == "jpeg_quality":
                self._jpeg_quality = int(p.value)
        return SetParametersResult(successful=True)

    def _image_spec(self, kind: str) -> BranchSpec:
        size = self.config.image_size
        return BranchSpec(
            name=f"ros-{kind}-{ros_name(self.sensor_id)}",
            format="RGB" if kind == "raw" else "JPEG",
            width=size[0] if size else None,
            height=size[1] if size else None,
            max_fps=self._image_fps or None,
            queue_depth=1,
            jpeg_quality=self._jpeg_quality if kind == "compressed" else None,
        )

    def _image_tap(self, bus: BusSource, kind: str) -> OnDemandBranch:
        """One image topic's branch, attached exactly while the topic has subscribers (and
        ``image_fps`` is not 0)."""
        node = self._node
        assert node is not None
        pub = node.image_pub if kind == "raw" else node.compressed_pub
        assert pub is not None

        def on_detach(branch: Branch) -> None:
            self._counts.images_throttled += branch.stats().rate_limited

        return OnDemandBranch(
            bus,
            lambda: self._image_spec(kind),
            wanted=lambda: self._image_fps > 0 and pub.get_subscription_count() > 0,
            deliver=self.publish_image,
            on_detach=on_detach,
            poll_s=IMAGE_POLL_S,
        )


def start_ros(
    bus: CameraBus,
    runner: SkillRunner | None = None,
    *,
    sensor_id: str | None = None,
    image_fps: float | None = 10.0,
    config: RosBridgeConfig | None = None,
    current_bus: BusSource | None = None,
) -> RosBridge:
    """What ``openral run --ros`` does: a started bridge fed by ``runner``'s detectors.

    The bridge joins ``runner.sinks`` (call this before activating a skill: a running skill
    keeps the sinks it started with), queries go to ``runner.set_query``, and the runner is
    served through the ``ExecuteSkill`` action and ``ListSkills`` service. Stop it with
    :meth:`RosBridge.stop` after the runner stopped and before the bus does, so the last
    results are published and acknowledged.

    Args:
        bus: The started camera bus (its observability leg is published as images).
        runner: The skill runner whose results are published, or ``None``.
        sensor_id: The camera's id (default: the bus's).
        image_fps: Images per second at most (``None`` or ``0``: none).
        config: Everything else (``image_fps`` given here wins).
        current_bus: What the images and diagnostics follow (see :class:`RosBridge`; default:
            ``bus``).
    """
    cfg = replace(config or RosBridgeConfig(), image_fps=image_fps)
    on_query = runner.set_query if runner is not None else None
    bridge = RosBridge(
        bus, cfg, on_query=on_query, sensor_id=sensor_id, runner=runner, current_bus=current_bus
    )
    bridge.start()
    if runner is not None:
        if runner.status().state == "running":
            log.warning("ROS: a skill is already running; its results reach ROS from the next one")
        runner.sinks.append(bridge)
    return bridge

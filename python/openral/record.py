"""Recording a camera bus to MCAP, in ROS 2's message encodings.

An :class:`McapRecorder` attaches one branch to the bus (JPEG by default, rate-limited) and
writes what it sees, with the detector's results and the bus's events, to an MCAP file that
Foxglove opens and that ``ros2 bag`` reads with MCAP storage — without any ROS install (the
schemas are the message definitions openral ships, :func:`openral.rosmsg.definition`, and the
messages their CDR, :func:`openral.rosmsg.serialize`):

=========================================================  =====================================
topic                                                      type
=========================================================  =====================================
``/openral/camera/<sensor>/image_raw/compressed``          ``sensor_msgs/msg/CompressedImage``
``/openral/camera/<sensor>/image_raw`` (``images="raw"``)  ``sensor_msgs/msg/Image``
``/openral/camera/<sensor>/camera_info`` (one per image)   ``sensor_msgs/msg/CameraInfo``
``/openral/perception/objects``                            ``openral_msgs/msg/ObjectsMetadata``
``/openral/perception/detections``                         ``vision_msgs/msg/Detection2DArray``
``/openral/events``                                        ``rcl_interfaces/msg/Log``
=========================================================  =====================================

Writing happens on a thread of its own behind a queue with a byte budget, so a slow disk costs
recorded messages (counted in :meth:`McapRecorder.stats`), never the bus or the detector. The
chunk being filled is closed at least every ``flush_interval_s``: a recording whose process is
killed is readable up to its last closed chunk.

Needs the ``record`` extra (``pip install 'openral[record]'``).

Example:
    >>> import tempfile, time
    >>> from pathlib import Path
    >>> from openral.bus import CameraBus, Source
    >>> path = Path(tempfile.mkdtemp()) / "run.mcap"
    >>> with CameraBus(Source.test_pattern(320, 240, 30)) as bus:
    ...     with McapRecorder(bus, path, image_fps=10) as rec:
    ...         while rec.stats().messages.get(rec.image_topic, 0) < 3:
    ...             time.sleep(0.05)
    >>> sorted(rec.stats().messages)  # doctest: +NORMALIZE_WHITESPACE
    ['/openral/camera/cam0/camera_info', '/openral/camera/cam0/image_raw/compressed']
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Literal

from openral import __version__, rosmsg
from openral.bus import BranchSpec, BusEvent, CameraBus
from openral.calibration import CameraCalibration
from openral.errors import BusError, OpenralError, RecordingError
from openral.lifecycle import Closes
from openral.ondemand import BusSource, OnDemandBranch
from openral.schemas import ObjectsMetadata

if TYPE_CHECKING:
    from openral._native import Frame
    from openral.bus import Branch

__all__ = ["INSTALL_HINT", "McapRecorder", "RecordingStats", "recording_topics"]

log = logging.getLogger("openral.record")

INSTALL_HINT = "pip install 'openral[record]' (the mcap library)"

#: What the writer queue may hold before new messages are dropped (and counted).
DEFAULT_QUEUE_BYTES = 256 * 1024 * 1024
#: Seconds a camera's image branch may take to attach before :meth:`McapRecorder.add_camera`
#: gives up.
ATTACH_TIMEOUT_S = 10.0

_EVENT_LEVELS = {
    "error": "error",
    "branch_error": "error",
    "source_lost": "error",
    "warning": "warn",
    "reconnecting": "warn",
}


def recording_topics(sensor_id: str) -> dict[str, str]:
    """The topics a recording of camera ``sensor_id`` has, by kind (absolute names)."""
    s = rosmsg.ros_name(sensor_id)
    return {
        "compressed": "/" + rosmsg.COMPRESSED_TOPIC.format(sensor_id=s),
        "raw": "/" + rosmsg.IMAGE_TOPIC.format(sensor_id=s),
        "camera_info": "/" + rosmsg.CAMERA_INFO_TOPIC.format(sensor_id=s),
        "objects": "/" + rosmsg.OBJECTS_TOPIC,
        "detections": "/" + rosmsg.DETECTIONS_TOPIC,
        "events": "/" + rosmsg.EVENTS_TOPIC,
    }


@dataclass(frozen=True)
class RecordingStats:
    """What a recorder has done.

    Attributes:
        path: The MCAP file.
        messages: Messages written, by topic.
        dropped: Messages not written because the writer queue was full, by topic.
        image_frames_dropped: Frames the image branch's leaky queue dropped (the recorder's
            thread fell behind the camera).
        bytes_written: Size of the file so far (what has reached it).
        last_error: Why writing stopped (a full disk, ...), or why a message was not made.
    """

    path: Path
    messages: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    image_frames_dropped: int = 0
    bytes_written: int = 0
    last_error: str | None = None


class _Closed:
    """The writer queue's end marker."""


@dataclass
class _Camera:
    """One recorded camera: its sensor id, topics, frame id, calibration and image branch."""

    sensor_id: str
    topics: dict[str, str]
    image_topic: str
    frame_id: str
    calibration: CameraCalibration | None
    tap: OnDemandBranch | None = None
    dropped: int = 0  # frames the leaky queues of its detached branches dropped
    info_error_logged: bool = False

    def on_detach(self, branch: Branch) -> None:
        self.dropped += branch.stats().dropped


class McapRecorder(Closes):
    """Records a bus (images, CameraInfo), detector results and bus events to an MCAP file.

    Args:
        bus: The camera bus to record.
        path: The MCAP file to write (its folder is created; an existing file is replaced).
        images: ``jpeg`` (``sensor_msgs/CompressedImage`` from a ``jpegenc`` branch), ``raw``
            (``sensor_msgs/Image``, rgb8: the exact pixels, much larger) or ``none``.
        image_fps: At most this many images per second (``None``: every frame).
        jpeg_quality: Quality (1..100) of ``jpeg`` images; ``None``: the bus's default.
        calibration: The CameraInfo's calibration; ``None``: uncalibrated.
        frame_id: Header frame id of images; ``None``: the sensor id.
        flush_interval_s: The chunk being filled is written out at least this often.
        queue_bytes: What the writer queue may hold before messages are dropped.
        follow: A function returning the camera's bus now (``lambda: robot.bus("head")``):
            the image branch follows a camera the robot restarted (default: ``bus`` only).

    Detector results reach it as a sink (``recorder(meta)``), bus events through
    :meth:`event`; :meth:`add_camera` records another camera's images into the same file
    (its own topics, ``/openral/camera/<sensor>/...``; every camera's results share the objects
    topics, each message naming its sensor). It starts at once; :meth:`close` (or leaving the
    ``with`` block) detaches its branches and finishes the file.

    Raises:
        RecordingError: The ``record`` extra is missing, or the file cannot be created.
    """

    def __init__(
        self,
        bus: CameraBus,
        path: str | Path,
        *,
        images: Literal["jpeg", "raw", "none"] = "jpeg",
        image_fps: float | None = 10.0,
        jpeg_quality: int | None = None,
        calibration: CameraCalibration | None = None,
        frame_id: str | None = None,
        flush_interval_s: float = 1.0,
        queue_bytes: int = DEFAULT_QUEUE_BYTES,
        follow: Callable[[], CameraBus] | None = None,
    ):
        try:
            from mcap.writer import CompressionType, Writer
        except ImportError as e:
            raise RecordingError(
                f"recording needs the record extra ({e}): {INSTALL_HINT}", code="extra_missing"
            ) from e
        if images not in ("jpeg", "raw", "none"):
            raise RecordingError(f"images={images!r}: one of jpeg, raw, none", code="bad_argument")
        self.bus = bus
        self.path = Path(path)
        self.images = images
        self.topics = recording_topics(bus.sensor_id)
        self.image_topic = self.topics["compressed" if images == "jpeg" else "raw"]
        self._image_fps, self._jpeg_quality = image_fps, jpeg_quality
        self._cameras: list[_Camera] = []
        self._flush_interval_s = float(flush_interval_s)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh: IO[bytes] = self.path.open("wb")
        except OSError as e:
            raise RecordingError(
                f"{self.path}: cannot create the recording: {e}", code="cannot_write"
            ) from None
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library=f"openral {__version__}")
        self._writer.add_metadata(
            "openral",
            {
                "version": __version__,
                "sensor_id": bus.sensor_id,
                "source": bus.source_description,
                "images": images,
                "started_ns": str(time.time_ns()),
            },
        )
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue[tuple[str, str, Any, int, int] | _Closed] = (
            queue.SimpleQueue()
        )
        self._queue_bytes = int(queue_bytes)
        self._queued_bytes = 0
        self._written: Counter[str] = Counter()
        self._dropped: Counter[str] = Counter()
        self._last_error: str | None = None
        self._failed = False
        self._closed = False
        self._thread = threading.Thread(target=self._write_loop, name="openral-mcap", daemon=True)
        self._thread.start()
        try:
            self.add_camera(bus, calibration=calibration, frame_id=frame_id, follow=follow)
        except OpenralError:
            self._finish()
            raise

    def add_camera(
        self,
        bus: CameraBus,
        *,
        calibration: CameraCalibration | None = None,
        frame_id: str | None = None,
        follow: Callable[[], CameraBus] | None = None,
    ) -> dict[str, str]:
        """Records ``bus``'s images (and CameraInfo) too, on its own topics, with the same image
        settings; returns its topics (:func:`recording_topics`). With ``follow`` (a function
        returning the camera's bus now), its images go on from the new bus after the robot
        restarts the camera.

        Raises:
            RecordingError: A camera of that sensor id is recorded already (``bad_argument``).
            BusError: Its branch cannot be attached.
        """
        sensor = bus.sensor_id
        if any(c.sensor_id == sensor for c in self._cameras):
            raise RecordingError(f"camera {sensor} is recorded already", code="bad_argument")
        topics = recording_topics(sensor)
        cam = _Camera(
            sensor,
            topics,
            topics["compressed" if self.images == "jpeg" else "raw"],
            frame_id or sensor,
            calibration,
        )
        if self.images != "none":
            spec = BranchSpec(
                name=f"record-{id(self):x}",
                format="JPEG" if self.images == "jpeg" else "RGB",
                max_fps=self._image_fps,
                jpeg_quality=self._jpeg_quality,
                queue_depth=4,
                # Every frame, converted on the branch's thread: its queue, not the source's
                # pool, holds what the writer has not taken yet.
                convert="on_arrival",
            )
            source: BusSource = follow if follow is not None else bus
            cam.tap = OnDemandBranch(
                source,
                lambda: spec,
                wanted=lambda: True,  # always, on whichever bus the camera has now
                deliver=lambda frame: self._on_frame(cam, frame),
                on_detach=cam.on_detach,
            ).start()
            _wait_attached(cam.tap, sensor)
        self._cameras.append(cam)
        return dict(topics)

    # -- producers (any thread; never block) ---------------------------------------------------

    def _put(self, topic: str, type_name: str, msg: Any, nbytes: int) -> None:
        with self._lock:
            if self._closed:
                return  # a result that arrives after close() is not part of the recording
            if self._failed or self._queued_bytes + nbytes > self._queue_bytes:
                self._dropped[topic] += 1
                return
            self._queued_bytes += nbytes
        self._queue.put((topic, type_name, msg, time.time_ns(), nbytes))

    def _on_frame(self, cam: _Camera, frame: Frame) -> None:
        if self.images == "jpeg":
            data = bytes(frame)
            msg = rosmsg.compressed_image(data, stamp_ns=frame.capture_ns, frame_id=cam.frame_id)
        else:
            msg = rosmsg.image(
                frame.array, format=frame.format, stamp_ns=frame.capture_ns, frame_id=cam.frame_id
            )
            data = msg["data"]
        self._put(
            cam.image_topic,
            rosmsg.COMPRESSED_IMAGE if self.images == "jpeg" else rosmsg.IMAGE,
            msg,
            len(data),
        )
        try:
            info = rosmsg.camera_info(
                cam.calibration,
                width=frame.width,
                height=frame.height,
                stamp_ns=frame.capture_ns,
                frame_id=cam.frame_id,
            )
        except OpenralError as e:  # a calibration for another image size
            if not cam.info_error_logged:
                cam.info_error_logged = True
                self._last_error = f"CameraInfo of {cam.sensor_id} not recorded: {e}"
                log.warning("recording %s: %s", self.path, self._last_error)
            return
        self._put(cam.topics["camera_info"], rosmsg.CAMERA_INFO, info, 512)

    def __call__(self, meta: ObjectsMetadata) -> None:
        """Records one detector result (a runner sink): ObjectsMetadata and Detection2DArray."""
        n = 256 + 128 * len(meta.detections)
        self._put(self.topics["objects"], rosmsg.OBJECTS_METADATA, rosmsg.objects(meta), n)
        self._put(self.topics["detections"], rosmsg.DETECTION2D_ARRAY, rosmsg.detections(meta), n)

    def event(self, ev: BusEvent) -> None:
        """Records one bus event as ``rcl_interfaces/Log``."""
        text = f"{ev.kind}: {ev.message}" + (f" (branch {ev.branch})" if ev.branch else "")
        msg = rosmsg.log(
            stamp_ns=ev.at_ns,
            level=_EVENT_LEVELS.get(ev.kind, "info"),
            name=ev.origin or "openral",
            msg=text,
        )
        self._put(self.topics["events"], rosmsg.LOG, msg, 256 + len(text))

    # -- the writer thread ------------------------------------------------------------------

    def _channel(self, topic: str, type_name: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            schema = self._schemas.get(type_name)
            if schema is None:
                text = rosmsg.definition(type_name)
                schema = self._writer.register_schema(type_name, "ros2msg", text.encode())
                self._schemas[type_name] = schema
            ch = self._writer.register_channel(topic, "cdr", schema)
            self._channels[topic] = ch
        return ch

    def _write_loop(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=self._flush_interval_s / 2)
            except queue.Empty:
                item = None
            if isinstance(item, _Closed):
                return
            if item is not None:
                topic, type_name, msg, log_time, nbytes = item
                with self._lock:
                    self._queued_bytes -= nbytes
                if self._failed:
                    with self._lock:
                        self._dropped[topic] += 1
                    continue
                try:
                    ch = self._channel(topic, type_name)
                    data = rosmsg.serialize(type_name, msg)
                    self._writer.add_message(ch, log_time, data, log_time, self._written[topic])
                    with self._lock:
                        self._written[topic] += 1
                except Exception as e:  # a full disk, ...: stop writing, keep counting
                    self._fail(f"writing {topic} failed: {e!r}")
                    with self._lock:
                        self._dropped[topic] += 1
            if not self._failed and time.monotonic() - last_flush >= self._flush_interval_s:
                last_flush = time.monotonic()
                try:
                    self._writer.flush()  # type: ignore[no-untyped-call]
                except Exception as e:
                    self._fail(f"flushing the recording failed: {e!r}")

    def _fail(self, why: str) -> None:
        if not self._failed:
            self._failed = True
            self._last_error = why
            log.error("recording %s: %s (nothing more is written)", self.path, why)

    # -- lifetime ---------------------------------------------------------------------------

    @property
    def cameras(self) -> list[str]:
        """The sensor ids recorded (the first camera's and each :meth:`add_camera`'s)."""
        return [c.sensor_id for c in self._cameras]

    def stats(self) -> RecordingStats:
        """What has been written and dropped so far."""
        try:
            size = self.path.stat().st_size
        except OSError:
            size = 0
        dropped_frames = 0
        for cam in list(self._cameras):
            dropped_frames += cam.dropped
            branch = cam.tap.branch if cam.tap is not None else None
            if branch is not None:
                with contextlib.suppress(OpenralError):  # its bus stopped (a failed camera)
                    dropped_frames += branch.stats().dropped
        with self._lock:
            return RecordingStats(
                path=self.path,
                messages=dict(self._written),
                dropped={k: v for k, v in self._dropped.items() if v},
                image_frames_dropped=dropped_frames,
                bytes_written=size,
                last_error=self._last_error,
            )

    def _finish(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._queue.put(_Closed())
        self._thread.join()
        try:
            if not self._failed:
                self._writer.finish()  # type: ignore[no-untyped-call]
        except Exception as e:
            self._fail(f"finishing the recording failed: {e!r}")
        finally:
            try:
                self._fh.close()
            except OSError as e:  # what was buffered could not be written
                self._fail(f"closing the recording failed: {e!r}")

    def close(self) -> None:
        """Detaches the image branches, writes what is queued and finishes the file (its summary
        and index). Idempotent."""
        for cam in self._cameras:
            if cam.tap is not None:
                cam.tap.stop()  # detaches its branch (a bus stopped first has none to detach)
        self._finish()


def _wait_attached(tap: OnDemandBranch, sensor: str) -> None:
    """Waits for ``tap``'s first branch; stops it and raises if the bus refused it.

    Raises:
        BusError: The branch was refused, or did not attach within :data:`ATTACH_TIMEOUT_S`.
    """
    deadline = time.monotonic() + ATTACH_TIMEOUT_S
    while not tap.wait_attached(True, 0.02):
        if tap.errors or time.monotonic() > deadline:
            tap.stop()
            why = tap.last_error or f"not attached within {ATTACH_TIMEOUT_S:g} s"
            raise BusError(f"camera {sensor}: cannot record its images: {why}")

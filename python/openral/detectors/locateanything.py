"""The VLM_SIDECAR tier's detector: LocateAnything-3B in its own process, over ZMQ + msgpack.

    bus branch (letterboxed to input_size) ─ detect(frame) ─ JPEG ─ REQ ══ ipc:// or tcp ══ REP
                                                                                             │
    boxes in source pixels ◄─ unletterbox ◄─ parse_grounding_answer ◄─ grounding text ◄──────┘

The bus scales the frames (the runner's branch asks for :attr:`~LocateAnythingDetector.frame_size`
letterboxed), so full frames are not resized in Python; a frame passed directly is fitted inside
``input_size`` here. Answers are normalised to the image sent and mapped back to the source
frame's pixels (:func:`openral.bus.unletterbox`, GStreamer's own border placement).

Nothing happens until the first :meth:`LocateAnythingDetector.detect`. The connection and the
server process (checking the endpoint, starting, restarting, timeouts) are
:class:`openral.sidecar.client.SidecarClient`'s; this module owns the query, the image sent and
the answer's parsing. :meth:`~LocateAnythingDetector.status` reports both;
:meth:`~LocateAnythingDetector.close` stops a server the client started (so does interpreter
exit).

The model emits no scores: every detection has confidence 1.0. ``set_query`` replaces what it
looks for (the manifest's ``default_query`` at start); class id = position in the query.
"""

from __future__ import annotations

import importlib.util
import io
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from openral._native import CudaFrame, Frame
from openral.bus import unletterbox
from openral.detectors.base import Detector, DetectorTier
from openral.errors import DetectorError, SidecarError
from openral.schemas import DetectorManifest, ObjectsMetadata
from openral.sidecar import protocol, provision
from openral.sidecar.client import SidecarClient
from openral.sidecar.grounding import match_label, parse_grounding_answer, parse_query

__all__ = ["LocateAnythingDetector", "SidecarStatus"]

log = logging.getLogger("openral.detectors")

_SIDECAR_MODULES = ("zmq", "msgpack")


@dataclass(frozen=True)
class SidecarStatus:
    """How the client and its sidecar are doing.

    Attributes:
        endpoint: Where the server listens.
        connected: Whether a socket is open to it.
        pid: The server process this client started, if any (``None`` for an external one).
        running: Whether that process is alive.
        backend: What the server said it runs (from its ping), once known.
        model: The model it loaded (repo id or folder), once known.
        requests: Detect requests answered.
        timeouts: Requests that timed out.
        restarts: Times a dead server was started again.
        unmatched_labels: Boxes dropped because their label named no phrase of the query.
        last_error: The last error, if any.
        log_path: Where the started server's output goes.
        query: What it looks for now.
    """

    endpoint: str
    connected: bool
    pid: int | None
    running: bool
    backend: str | None
    model: str | None
    requests: int
    timeouts: int
    restarts: int
    unmatched_labels: int
    last_error: str | None
    log_path: str | None
    query: list[str]


def _checked_endpoint(manifest: DetectorManifest, endpoint: str | None, image_encoding: str) -> str:
    """The sidecar's endpoint (the argument, the manifest's, or the default), once the client's
    extra is installed, the endpoint valid and the image encoding known; a typed error if not."""
    missing = [m for m in _SIDECAR_MODULES if importlib.util.find_spec(m) is None]
    if missing:
        raise SidecarError(
            f"{manifest.name}: the sidecar client needs {', '.join(missing)}: "
            "pip install 'openral[sidecar]'",
            code="extra_missing",
        )
    sc = manifest.sidecar
    endpoint = (
        endpoint or (sc.endpoint if sc and sc.endpoint else None) or provision.default_endpoint()
    )
    try:
        protocol.check_endpoint(endpoint)
    except protocol.ProtocolError as e:
        raise SidecarError(f"{manifest.name}: {e}", code=e.code) from None
    if image_encoding not in protocol.ENCODINGS:
        raise SidecarError(
            f"image_encoding must be one of {protocol.ENCODINGS}", code="bad_argument"
        )
    return endpoint


class LocateAnythingDetector(Detector):
    """The ``vlm_sidecar`` detector: frames go to the sidecar, grounding text comes back.

    Args:
        manifest: An ``engine: vlm_sidecar`` detector manifest.
        weights: A local model folder instead of the manifest's ``weights_uri``.
        endpoint: ``ipc:///abs/path`` or ``tcp://127.0.0.1:PORT``; default the manifest's
            ``sidecar.endpoint``, else a per-user private ipc socket.
        backend: What a started server answers with: ``locateanything`` (the shipped server's
            only backend), or ``NAME[:ARG]`` for one that ``server_script`` adds.
        python: The interpreter that runs the server; default the sidecar venv's.
        server_script: The server program a started sidecar runs; default the shipped server
            (a program that embeds it may add backends: the tests' scripted one does).
        spawn: Start a server when none answers (else ``SidecarError`` code ``unreachable``).
        timeout_s: Per-request timeout; default the manifest's ``sidecar.timeout_s`` or 30 s.
        startup_timeout_s: How long a started server may take to load its model.
        max_message_bytes: Bound on every frame either way.
        image_encoding: ``jpeg`` (default) or ``rgb8`` (raw packed RGB).
        max_restarts: Consecutive restarts of a dying server before giving up.
        restart_backoff_s: First restart delay; doubles per consecutive restart.
        max_backoff_s: Cap on the restart delay.
        restart_after_timeouts: Consecutive timeouts after which a started server is killed
            (and then restarted).
        device: The server's torch device.
        log_dir: Where a started server's log goes (default: beside an ipc socket, else temp).
    """

    tier = DetectorTier.VLM_SIDECAR

    def __init__(
        self,
        manifest: DetectorManifest,
        weights: Path | str | None = None,
        *,
        endpoint: str | None = None,
        backend: str = "locateanything",
        python: Path | str | None = None,
        server_script: Path | str | None = None,
        spawn: bool = True,
        timeout_s: float | None = None,
        startup_timeout_s: float = 900.0,
        max_message_bytes: int | None = None,
        image_encoding: str = "jpeg",
        max_restarts: int = 5,
        restart_backoff_s: float = 0.5,
        max_backoff_s: float = 30.0,
        restart_after_timeouts: int = 3,
        device: str | None = None,
        log_dir: Path | None = None,
    ):
        super().__init__(manifest)
        self.endpoint: str = _checked_endpoint(manifest, endpoint, image_encoding)
        sc = manifest.sidecar
        self.image_encoding: protocol.Encoding = "rgb8" if image_encoding == "rgb8" else "jpeg"
        self.backend = backend
        if weights is not None:
            self.model_ref, self.revision = str(weights), None
        else:
            self.model_ref, self.revision = provision.model_args(manifest)
        self.quantization = sc.quantization if sc and sc.quantization else "nf4"
        # The manifest refuses remote code from an unpinned Hub ref; a local folder is ours.
        self.trust_remote_code = bool(sc and sc.trust_remote_code)
        self.device = device
        self.python = Path(python) if python is not None else provision.sidecar_python()
        self.server_script = Path(server_script) if server_script is not None else None
        self.spawn = spawn
        self.timeout_s = float(timeout_s or (sc.timeout_s if sc and sc.timeout_s else 30.0))
        self.startup_timeout_s = startup_timeout_s
        self.max_message_bytes = max_message_bytes or protocol.DEFAULT_MAX_MESSAGE_BYTES
        self.max_restarts = max_restarts
        self.restart_backoff_s = restart_backoff_s
        self.max_backoff_s = max_backoff_s
        self.restart_after_timeouts = restart_after_timeouts
        self.log_dir = log_dir
        self._client = SidecarClient(
            name=self.model_id,
            endpoint=self.endpoint,
            python=self.python,
            backend=self.backend,
            model_ref=self.model_ref,
            revision=self.revision,
            quantization=self.quantization,
            trust_remote_code=self.trust_remote_code,
            device=self.device,
            spawn=self.spawn,
            timeout_s=self.timeout_s,
            startup_timeout_s=self.startup_timeout_s,
            max_message_bytes=self.max_message_bytes,
            max_restarts=self.max_restarts,
            restart_backoff_s=self.restart_backoff_s,
            max_backoff_s=self.max_backoff_s,
            restart_after_timeouts=self.restart_after_timeouts,
            log_dir=self.log_dir,
            server_script=self.server_script,
        )
        default_query = manifest.detector.default_query or manifest.detector.resolved_labels
        self._query: list[str] = list(default_query)
        # _lock guards the query and the counters (never held while a request is out), so
        # status() and set_query() never wait for one.
        self._lock = threading.Lock()
        self._next_id = 0
        self._unmatched = 0
        self._closed = False

    # -- query ------------------------------------------------------------------------------

    @property
    def query(self) -> list[str]:
        """The phrases it looks for now."""
        with self._lock:
            return list(self._query)

    @property
    def labels(self) -> list[str]:
        """Class names by class id: the current query."""
        return self.query

    def set_query(self, text: str) -> None:
        """Replaces the query: comma-separated phrases (``"red mug, drawer handle"``).

        Raises:
            DetectorError: Code ``bad_query`` when no phrase is left.
        """
        phrases = parse_query(text)
        if not phrases:
            raise DetectorError(
                f"{self.manifest.name}: query {text!r} names nothing to look for", code="bad_query"
            )
        with self._lock:
            self._query = phrases
        log.info("%s: query is now %s", self.model_id, phrases)

    # -- detection --------------------------------------------------------------------------

    @property
    def frame_size(self) -> tuple[int, int]:
        """The manifest's ``input_size``: the bus letterboxes frames to it in the branch, so
        full frames are never resized here (boxes still come back in source pixels)."""
        w, h = self.manifest.detector.input_size
        return int(w), int(h)

    def detect(self, frame: Frame | CudaFrame) -> ObjectsMetadata:
        """Grounds the current query in an RGB host frame (boxes in source pixels).

        A frame the bus letterboxed to :attr:`frame_size` is sent as it is; any other is
        fitted inside ``input_size`` here first.

        Raises:
            SidecarError: ``timeout``, ``crashed``, ``start_failed``, ``sidecar_missing``,
                ``unreachable``, ``message_too_large``, ``malformed``, ``version_mismatch`` or
                the server's own error code (``model_error``, ...).
        """
        pixels = self.pixels(frame)
        source_size = self.source_size(frame)
        if self._closed:
            raise SidecarError(f"{self.model_id}: the detector is closed", code="closed")
        query = self.query
        h, w = int(pixels.shape[0]), int(pixels.shape[1])
        image, sw, sh = self._prepare_image(pixels)
        with self._lock:
            self._next_id += 1
            req_id = self._next_id
        req = protocol.DetectRequest(
            id=req_id, image=image, encoding=self.image_encoding, width=sw, height=sh, query=query
        )
        try:
            data = protocol.encode(req, self.max_message_bytes)
        except protocol.ProtocolError as e:
            raise self._client.fail(e.code, f"{self.model_id}: {e}") from None
        resp = self._client.request(data)
        if not isinstance(resp, protocol.DetectResponse) or resp.id != req_id:
            raise self._client.fail(
                "malformed", f"{self.model_id}: the reply does not answer request"
            )
        # Coordinates are normalised to the image sent, which has the frame's aspect: they map
        # onto the frame directly; a letterboxed frame's are then mapped back to the source.
        parsed = parse_grounding_answer(resp.text, w, h)
        if source_size is not None:
            parsed = [(label, *unletterbox(box, (w, h), source_size)) for label, *box in parsed]
        # The model emits no scores: every detection has confidence 1.0, none is invented.
        meta = self.metadata(
            [(label, 1.0, *box) for label, *box in parsed],
            frame,
            labels=query,
            frame_size=source_size,
        )
        self._client.answered()
        with self._lock:
            # Only boxes whose label named no phrase (not those clipped away or without area).
            self._unmatched += sum(match_label(label, query) is None for label, *_ in parsed)
        return meta

    def _prepare_image(self, frame: np.ndarray[Any, Any]) -> tuple[bytes, int, int]:
        """The frame fitted inside ``input_size`` (never enlarged), encoded."""
        from PIL import Image

        h, w = frame.shape[:2]
        tw, th = self.manifest.detector.input_size
        scale = min(1.0, tw / w, th / h)
        img = Image.fromarray(np.ascontiguousarray(frame), "RGB")
        if scale < 1.0:
            # reducing_gap=1: a box-filter reduce by the integer factor first, then a small
            # bilinear step (5x cheaper than bilinear all the way on 720p, within 1 level).
            size = (max(1, round(w * scale)), max(1, round(h * scale)))
            img = img.resize(size, Image.Resampling.BILINEAR, reducing_gap=1.0)
        if self.image_encoding == "rgb8":
            return img.tobytes(), img.width, img.height
        buf = io.BytesIO()
        img.save(buf, "JPEG", quality=90)
        return buf.getvalue(), img.width, img.height

    # -- state ------------------------------------------------------------------------------

    def status(self) -> SidecarStatus:
        """Connection, process, counters (restarts, timeouts) and the current query."""
        c = self._client
        ping, log_path = c.ping, c.server_log
        with self._lock:
            unmatched, query = self._unmatched, list(self._query)
        return SidecarStatus(
            endpoint=self.endpoint,
            connected=c.connected,
            pid=c.server_pid,
            running=c.server_running,
            backend=ping.backend if ping else None,
            model=ping.model if ping else None,
            requests=c.requests,
            timeouts=c.timeouts,
            restarts=c.restarts,
            unmatched_labels=unmatched,
            last_error=c.last_error,
            log_path=str(log_path) if log_path is not None else None,
            query=query,
        )

    def close(self) -> None:
        """Stops the server this client started and closes the connection."""
        self._closed = True
        self._client.close()

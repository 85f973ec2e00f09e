"""The VLM_SIDECAR tier's client: LocateAnything-3B in its own process, over ZMQ + msgpack.

    detect(frame) ─ fit to input_size, JPEG ─ REQ ══ ipc:// or tcp://127.0.0.1 ══ REP (server.py)
         ▲                                                                           │
         └── parse_grounding_answer(text) ◄── raw grounding text + timings ◄─────────┘

Nothing happens until the first :meth:`LocateAnythingDetector.detect`: then the client checks
an ``ipc://`` endpoint (the socket's folder is this user's alone, mode 0700, and the file at the
path is this user's socket), pings it and, when no server answers, starts one (the sidecar
venv's python running ``server.py``, told to exit if this process dies) and polls it until it
has loaded the model.
A request that takes longer than the timeout raises ``SidecarError`` (code ``timeout``) and the
REQ socket is reset, so the next frame starts clean. A server that dies is restarted with
exponential backoff and counted (:meth:`~LocateAnythingDetector.status`); a request it died on
is sent once more to the new server. :meth:`~LocateAnythingDetector.close` stops a server the
client started (so does interpreter exit).

The model emits no scores: every detection has confidence 1.0. ``set_query`` replaces what it
looks for (the manifest's ``default_query`` at start); class id = position in the query.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from openral.detectors.base import Detector, DetectorTier
from openral.errors import DetectorError, SidecarError
from openral.schemas import DetectorManifest, ObjectsMetadata
from openral.sidecar import protocol, provision
from openral.sidecar.grounding import build_objects_metadata, parse_grounding_answer, parse_query

__all__ = ["LocateAnythingDetector", "SidecarStatus"]

log = logging.getLogger("openral.detectors")

_SIDECAR_MODULES = ("zmq", "msgpack")
_POLL_S = 0.05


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


class _Crashed(Exception):
    """The owned server process died while a request was out."""


class _TimedOut(Exception):
    """No reply within the timeout (the socket has been reset)."""


class _Server:
    """A server process this client started, stopped by :meth:`stop` or by a finalizer."""

    def __init__(self, proc: subprocess.Popen[bytes], log_file: IO[bytes], log_path: Path):
        self.proc = proc
        self.log_file = log_file
        self.log_path = log_path

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, grace_s: float = 5.0) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        with contextlib.suppress(OSError):
            self.log_file.close()

    def log_tail(self, n: int = 20) -> str:
        try:
            lines = self.log_path.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


class LocateAnythingDetector(Detector):
    """The ``vlm_sidecar`` detector: frames go to the sidecar, grounding text comes back.

    Args:
        manifest: An ``engine: vlm_sidecar`` detector manifest.
        weights: A local model folder instead of the manifest's ``weights_uri``.
        endpoint: ``ipc:///abs/path`` or ``tcp://127.0.0.1:PORT``; default the manifest's
            ``sidecar.endpoint``, else a per-user private ipc socket.
        backend: The server's backend: ``locateanything`` or ``scripted:<file>``.
        python: The interpreter that runs the server; default the sidecar venv's (for a
            scripted backend, this one).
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
        missing = [m for m in _SIDECAR_MODULES if importlib.util.find_spec(m) is None]
        if missing:
            raise SidecarError(
                f"{manifest.name}: the sidecar client needs {', '.join(missing)}: "
                "pip install 'openral[sidecar]'",
                code="extra_missing",
            )
        sc = manifest.sidecar
        self.endpoint: str = (
            endpoint
            or (sc.endpoint if sc and sc.endpoint else None)
            or provision.default_endpoint()
        )
        try:
            protocol.check_endpoint(self.endpoint)
        except protocol.ProtocolError as e:
            raise SidecarError(f"{manifest.name}: {e}", code=e.code) from None
        if image_encoding not in protocol.ENCODINGS:
            raise SidecarError(
                f"image_encoding must be one of {protocol.ENCODINGS}", code="bad_argument"
            )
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
        if python is not None:
            self.python = Path(python)
        elif backend.startswith("scripted:"):
            self.python = Path(sys.executable)
        else:
            self.python = provision.sidecar_python()
        self.spawn = spawn
        self.timeout_s = float(timeout_s or (sc.timeout_s if sc and sc.timeout_s else 30.0))
        self.startup_timeout_s = startup_timeout_s
        self.max_message_bytes = max_message_bytes or protocol.DEFAULT_MAX_MESSAGE_BYTES
        self.max_restarts = max_restarts
        self.restart_backoff_s = restart_backoff_s
        self.max_backoff_s = max_backoff_s
        self.restart_after_timeouts = restart_after_timeouts
        self.log_dir = log_dir
        default_query = manifest.detector.default_query or manifest.detector.resolved_labels
        self._query: list[str] = list(default_query)
        # Lock order: _io, then _lock. _io serialises socket and process use; _lock guards the
        # query and the counters, so status() and set_query() never wait for a request.
        self._io = threading.Lock()
        self._lock = threading.Lock()
        self._ctx: Any = None
        self._sock: Any = None
        self._server: _Server | None = None
        self._finalizer: weakref.finalize[Any, Any] | None = None
        self._ctx_finalizer: weakref.finalize[Any, Any] | None = None
        self._ping_info: protocol.PingResponse | None = None
        self._next_id = 0
        self._requests = self._timeouts = self._restarts = self._unmatched = 0
        self._consecutive_restarts = self._consecutive_timeouts = 0
        self._last_error: str | None = None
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

    def detect(self, frame_rgb: np.ndarray[Any, Any], sensor_id: str = "cam0") -> ObjectsMetadata:
        """Grounds the current query in an HxWx3 uint8 RGB frame (boxes in its pixels).

        Raises:
            SidecarError: ``timeout``, ``crashed``, ``start_failed``, ``sidecar_missing``,
                ``unreachable``, ``message_too_large``, ``malformed``, ``version_mismatch`` or
                the server's own error code (``model_error``, ...).
        """
        if frame_rgb.dtype != np.uint8 or frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3:
            raise DetectorError(
                f"expected an HxWx3 uint8 RGB frame, got {frame_rgb.dtype} {frame_rgb.shape}",
                code="bad_frame",
            )
        if self._closed:
            raise SidecarError(f"{self.model_id}: the detector is closed", code="closed")
        stamp = time.time_ns()
        query = self.query
        h, w = int(frame_rgb.shape[0]), int(frame_rgb.shape[1])
        image, sw, sh = self._prepare_image(frame_rgb)
        with self._lock:
            self._next_id += 1
            req_id = self._next_id
        req = protocol.DetectRequest(
            id=req_id, image=image, encoding=self.image_encoding, width=sw, height=sh, query=query
        )
        try:
            data = protocol.encode(req, self.max_message_bytes)
        except protocol.ProtocolError as e:
            raise self._fail(e.code, f"{self.model_id}: {e}") from None
        resp = self._request(data)
        if not isinstance(resp, protocol.DetectResponse) or resp.id != req_id:
            raise self._fail("malformed", f"{self.model_id}: the reply does not answer request")
        # Coordinates are normalised to the image sent, so they map onto the frame directly.
        boxes = parse_grounding_answer(resp.text, w, h)
        meta = build_objects_metadata(
            boxes, query, stamp_ns=stamp, sensor_id=sensor_id, model_id=self.model_id
        )
        with self._lock:
            self._requests += 1
            self._unmatched += len(boxes) - len(meta.detections)
            self._consecutive_restarts = self._consecutive_timeouts = 0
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

    def _fail(self, code: str, message: str) -> SidecarError:
        with self._lock:
            self._last_error = f"{code}: {message}"
        return SidecarError(message, code=code)

    def _request(self, data: bytes) -> protocol.Response:
        with self._io:
            for attempt in range(2):
                self._ensure_server()
                try:
                    raw = self._roundtrip(data, self.timeout_s)
                except _TimedOut:
                    self._on_timeout()
                    raise self._fail(
                        "timeout",
                        f"{self.model_id}: no reply from the sidecar at {self.endpoint} within "
                        f"{self.timeout_s:g} s (the socket was reset)",
                    ) from None
                except _Crashed:
                    if attempt == 0 and self.spawn:
                        log.warning(
                            "%s: the sidecar died during a request; retrying", self.model_id
                        )
                        continue
                    raise self._fail(
                        "crashed", f"{self.model_id}: the sidecar died during the request"
                    ) from None
                break
        try:
            resp = protocol.decode_response(raw, self.max_message_bytes)
        except protocol.ProtocolError as e:
            raise self._fail(e.code, f"{self.model_id}: bad reply from the sidecar: {e}") from None
        if isinstance(resp, protocol.ErrorResponse):
            raise self._fail(resp.code, f"{self.model_id}: the sidecar failed: {resp.message}")
        return resp

    # -- connection and process -------------------------------------------------------------

    def _open_socket(self) -> None:
        import zmq

        if self._ctx is None:
            self._ctx = zmq.Context()
            # Closes the sockets and the context of a detector dropped without close().
            self._ctx_finalizer = weakref.finalize(self, self._ctx.destroy, 0)
        sock = self._ctx.socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, self.max_message_bytes)
        sock.connect(self.endpoint)
        self._sock = sock

    def _reset_socket(self) -> None:
        """Drops the REQ socket (a REQ that sent without receiving can send no more)."""
        if self._sock is not None:
            self._sock.close(0)
            self._sock = None

    def _roundtrip(self, data: bytes, timeout_s: float) -> bytes:
        import zmq

        if self._sock is None:
            self._open_socket()
        sock = self._sock
        sock.send(data)
        deadline = time.monotonic() + timeout_s
        while True:
            if sock.poll(int(_POLL_S * 1000), zmq.POLLIN):
                reply: bytes = sock.recv()
                return reply
            if self._server is not None and not self._server.alive():
                self._reset_socket()
                raise _Crashed()
            if time.monotonic() >= deadline:
                self._reset_socket()
                raise _TimedOut()

    def _on_timeout(self) -> None:
        with self._lock:
            self._timeouts += 1
            self._consecutive_timeouts += 1
            hung = self._consecutive_timeouts >= self.restart_after_timeouts
        if hung and self._server is not None:
            log.warning(
                "%s: %d timeouts in a row; killing the sidecar (pid %s) to restart it",
                self.model_id,
                self._consecutive_timeouts,
                self._server.proc.pid,
            )
            self._server.proc.kill()
            self._server.proc.wait(5.0)

    def _ping(self, timeout_s: float) -> protocol.PingResponse | None:
        try:
            raw = self._roundtrip(protocol.encode(protocol.PingRequest()), timeout_s)
        except _TimedOut:
            return None
        try:
            resp = protocol.decode_response(raw, self.max_message_bytes)
        except protocol.ProtocolError as e:
            raise self._fail(e.code, f"{self.model_id}: bad ping reply: {e}") from None
        if not isinstance(resp, protocol.PingResponse):
            raise self._fail("malformed", f"{self.model_id}: the ping reply is not a ping reply")
        self._ping_info = resp
        return resp

    def _ensure_server(self) -> None:
        """Makes sure a server answers at the endpoint: connect, start or restart one."""
        try:
            self._connect_or_start()
        except BaseException:
            self._reset_socket()
            raise

    def _connect_or_start(self) -> None:
        server = self._server
        if server is not None and not server.alive():
            self._restart(server)
            return
        if self._sock is not None:
            return
        socket_file = self._check_ipc()
        self._open_socket()
        if server is not None:
            return
        if socket_file and self._ping(0.5) is not None:
            log.info("%s: using the sidecar already at %s", self.model_id, self.endpoint)
            return
        if not self.spawn:
            raise self._fail("unreachable", f"{self.model_id}: no sidecar at {self.endpoint}")
        with self._lock:
            gave_up = self._consecutive_restarts >= self.max_restarts
        if gave_up:
            raise self._fail(
                "crashed",
                f"{self.model_id}: the sidecar died {self._consecutive_restarts} times in a row; "
                "not starting it again",
            )
        self._start()

    def _check_ipc(self) -> bool:
        """Checks an ``ipc://`` endpoint before connecting; whether its socket file exists.

        Whoever can write to the socket's folder can put their own server there, which would
        receive our frames and answer with boxes of its choosing: the folder must be ours alone
        (mode 0700), the file at the path a socket of ours. Checked on every (re)connect, not
        only when this client starts the server. A ``tcp://127.0.0.1`` endpoint cannot be
        checked like this (any local user may listen on a port): ipc is the default.

        Raises:
            SidecarError: ``bad_endpoint`` (the folder) or ``not_a_socket`` (the file).
        """
        if not self.endpoint.startswith("ipc://"):
            return True
        try:
            protocol.check_ipc_dir(self.endpoint)
            return protocol.check_ipc_socket(self.endpoint)
        except protocol.ProtocolError as e:
            raise self._fail(e.code, f"{self.model_id}: {e}") from None

    def _restart(self, dead: _Server) -> None:
        code = dead.proc.returncode
        dead.stop()
        self._server = None
        self._reset_socket()
        with self._lock:
            n = self._consecutive_restarts
            if n >= self.max_restarts:
                msg = (
                    f"{self.model_id}: the sidecar died (exit {code}) {n + 1} times in a row; "
                    f"giving up. Its log ({dead.log_path}):\n{dead.log_tail()}"
                )
                self._last_error = f"crashed: {msg}"
                raise SidecarError(msg, code="crashed")
            self._consecutive_restarts += 1
            self._restarts += 1
        delay = min(self.max_backoff_s, self.restart_backoff_s * 2**n)
        log.warning(
            "%s: the sidecar (pid %s) exited with %s; restarting it in %.1f s (restart #%d)",
            self.model_id,
            dead.proc.pid,
            code,
            delay,
            self._restarts,
        )
        time.sleep(delay)
        self._start()

    def _start(self) -> None:
        if not self.python.is_file():
            raise self._fail(
                "sidecar_missing",
                f"{self.model_id}: no sidecar python at {self.python}: run `openral sidecar "
                "provision` (creates the sidecar venv) or pass python=",
            )
        if self.endpoint.startswith("ipc://"):
            try:
                folder = protocol.prepare_ipc_dir(self.endpoint)
            except protocol.ProtocolError as e:
                raise self._fail(e.code, f"{self.model_id}: {e}") from None
        else:
            folder = Path(tempfile.gettempdir())
        log_dir = self.log_dir or folder
        log_dir.mkdir(parents=True, exist_ok=True)
        log_path = log_dir / f"sidecar-{os.getpid()}-{time.strftime('%Y%m%d-%H%M%S')}.log"
        cmd = provision.server_command(
            python=self.python,
            socket=self.endpoint,
            backend=self.backend,
            model=self.model_ref,
            revision=self.revision,
            quantization=self.quantization,
            device=self.device,
            max_message_bytes=self.max_message_bytes,
            parent_pid=os.getpid(),
            trust_remote_code=self.trust_remote_code,
        )
        log_file = log_path.open("ab")
        try:
            proc = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=subprocess.STDOUT,
                env=provision.server_env(),
                start_new_session=True,  # a Ctrl-C meant for us reaches it through close()
            )
        except OSError as e:
            log_file.close()
            raise self._fail("start_failed", f"{self.model_id}: cannot start {cmd!r}: {e}") from e
        server = _Server(proc, log_file, log_path)
        self._server = server
        if self._finalizer is not None:
            self._finalizer.detach()
        self._finalizer = weakref.finalize(self, server.stop)
        log.info("%s: started the sidecar (pid %d): %s", self.model_id, proc.pid, " ".join(cmd))
        self._wait_ready(server)

    def _wait_ready(self, server: _Server) -> None:
        """Polls the new server until it answers a ping (it loads the model first)."""
        self._reset_socket()
        self._open_socket()
        try:
            ping = self._ping(self.startup_timeout_s)
        except _Crashed:
            ping = None
        if ping is None:
            alive = server.alive()
            server.stop()
            self._server = None
            self._reset_socket()
            why = (
                f"exited with {server.proc.returncode}"
                if not alive
                else f"did not answer within {self.startup_timeout_s:g} s"
            )
            raise self._fail(
                "start_failed",
                f"{self.model_id}: the sidecar {why}. Its log ({server.log_path}):\n"
                f"{server.log_tail()}",
            )
        log.info(
            "%s: sidecar ready (pid %d, %s backend, %s)",
            self.model_id,
            ping.pid,
            ping.backend,
            ping.model,
        )

    # -- state ------------------------------------------------------------------------------

    def status(self) -> SidecarStatus:
        """Connection, process, counters (restarts, timeouts) and the current query."""
        server, ping = self._server, self._ping_info
        with self._lock:
            return SidecarStatus(
                endpoint=self.endpoint,
                connected=self._sock is not None,
                pid=server.proc.pid if server is not None else None,
                running=server.alive() if server is not None else False,
                backend=ping.backend if ping else None,
                model=ping.model if ping else None,
                requests=self._requests,
                timeouts=self._timeouts,
                restarts=self._restarts,
                unmatched_labels=self._unmatched,
                last_error=self._last_error,
                log_path=str(server.log_path) if server is not None else None,
                query=list(self._query),
            )

    def close(self) -> None:
        """Stops the server this client started and closes the connection."""
        self._closed = True
        with self._io:
            server, self._server = self._server, None
            if self._finalizer is not None:
                self._finalizer.detach()
                self._finalizer = None
            if server is not None:
                server.stop()
            self._reset_socket()
            if self._ctx_finalizer is not None:
                self._ctx_finalizer()  # destroys the context
                self._ctx_finalizer = None
            self._ctx = None

"""The VLM sidecar's wire protocol: msgpack maps over a ZMQ REQ/REP pair, versioned and bounded.

One request, one reply, each a single ZMQ frame holding one msgpack map (never pickle: a frame
is data, never code). Every map carries ``v`` (:data:`PROTOCOL_VERSION`); a peer speaking
another version gets a typed ``version_mismatch`` error. Every frame is bounded: both sockets
set ``zmq.MAXMSGSIZE`` (libzmq drops a peer that sends more), and :func:`decode_request` /
:func:`decode_response` check the size again before unpacking anything.

Requests::

    {"v": 1, "op": "ping"}
    {"v": 1, "op": "detect", "id": 7, "image": <bytes>, "encoding": "jpeg" | "rgb8",
     "width": 640, "height": 480, "query": ["mug", "drawer handle"]}

Replies::

    {"v": 1, "ok": true, "op": "ping", "backend": "...", "model": "...", "pid": 123, "ready": true}
    {"v": 1, "ok": true, "op": "detect", "id": 7, "text": "<ref>mug</ref><box>...</box>",
     "timings": {"decode_ms": 1.2, "infer_ms": 2345.0, "total_ms": 2346.9}}
    {"v": 1, "ok": false, "error": {"code": "bad_request", "message": "..."}}

This module needs only the standard library and ``msgpack`` (imported on first use, so the
main package imports it without the ``sidecar`` extra): the sidecar server imports it in its
own venv, where the rest of openral is not installed.
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "ENCODINGS",
    "PROTOCOL_VERSION",
    "DetectRequest",
    "DetectResponse",
    "Encoding",
    "ErrorResponse",
    "PingRequest",
    "PingResponse",
    "ProtocolError",
    "Request",
    "Response",
    "check_endpoint",
    "decode_request",
    "decode_response",
    "encode",
    "ipc_path",
    "prepare_ipc_dir",
]

#: Bumped on any incompatible change of the maps above.
PROTOCOL_VERSION = 1

#: Default bound on one frame, either way (a 1920x1080 RGB frame is 6.2 MB; JPEG far less).
DEFAULT_MAX_MESSAGE_BYTES = 16 * 1024 * 1024

#: How a detect request's image bytes are laid out.
ENCODINGS: tuple[str, ...] = ("jpeg", "rgb8")

#: The ``encoding`` of a detect request's image.
Encoding = Literal["jpeg", "rgb8"]


class ProtocolError(Exception):
    """A frame that is not a valid protocol message, or an error reply.

    Attributes:
        code: A stable snake_case code: ``message_too_large``, ``malformed``,
            ``version_mismatch``, ``bad_request``, ``unknown_op``, ``model_error``,
            ``response_too_large``, ...
    """

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class PingRequest:
    """Is the server up, and what does it run?"""

    op: Literal["ping"] = "ping"


@dataclass(frozen=True)
class DetectRequest:
    """Ground ``query`` in one image.

    Attributes:
        id: Chosen by the client, echoed in the reply (a stale reply is recognisable).
        image: The image: JPEG bytes, or ``height * width * 3`` bytes of packed RGB.
        encoding: ``jpeg`` or ``rgb8``.
        width: Image width in pixels.
        height: Image height in pixels.
        query: The phrases to look for.
    """

    id: int
    image: bytes
    encoding: Encoding
    width: int
    height: int
    query: list[str]
    op: Literal["detect"] = "detect"


@dataclass(frozen=True)
class PingResponse:
    """The server is up.

    Attributes:
        backend: What answers (``locateanything``, ``scripted``).
        model: The model it loaded (repo id or folder), or the script's file.
        pid: The server's process id.
        ready: Whether it has finished loading.
    """

    backend: str
    model: str
    pid: int
    ready: bool = True
    op: Literal["ping"] = "ping"


@dataclass(frozen=True)
class DetectResponse:
    """The model's raw grounding text for one request, and where the time went (ms)."""

    id: int
    text: str
    timings: dict[str, float] = field(default_factory=dict)
    op: Literal["detect"] = "detect"


@dataclass(frozen=True)
class ErrorResponse:
    """The request failed on the server; ``code`` is one of :class:`ProtocolError`'s codes."""

    code: str
    message: str


Request = PingRequest | DetectRequest
Response = PingResponse | DetectResponse | ErrorResponse


def _to_map(msg: Request | Response) -> dict[str, Any]:
    if isinstance(msg, ErrorResponse):
        return {
            "v": PROTOCOL_VERSION,
            "ok": False,
            "error": {"code": msg.code, "message": msg.message},
        }
    body = dict(msg.__dict__)
    if isinstance(msg, PingResponse | DetectResponse):
        body["ok"] = True
    body["v"] = PROTOCOL_VERSION
    return body


def encode(msg: Request | Response, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> bytes:
    """One message as a msgpack frame.

    Raises:
        ProtocolError: ``message_too_large`` when the frame would exceed ``max_bytes``.
    """
    import msgpack

    data: bytes = msgpack.packb(_to_map(msg), use_bin_type=True)
    if len(data) > max_bytes:
        raise ProtocolError(
            "message_too_large",
            f"{msg.__class__.__name__} is {len(data)} bytes; the limit is {max_bytes}",
        )
    return data


def _unpack(data: bytes, max_bytes: int) -> Mapping[str, Any]:
    if len(data) > max_bytes:
        raise ProtocolError(
            "message_too_large", f"a {len(data)}-byte frame exceeds the {max_bytes}-byte limit"
        )
    import msgpack

    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:  # msgpack raises several unrelated types on bad input
        raise ProtocolError("malformed", f"not a msgpack frame: {type(e).__name__}") from None
    if not isinstance(obj, dict):
        raise ProtocolError("malformed", f"expected a map, got {type(obj).__name__}")
    v = obj.get("v")
    if v != PROTOCOL_VERSION:
        raise ProtocolError(
            "version_mismatch", f"peer speaks protocol {v!r}; this side speaks {PROTOCOL_VERSION}"
        )
    return obj


def _get(obj: Mapping[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    value = obj.get(key)
    # bool is an int subclass: never accept it where a number is meant.
    if not isinstance(value, kind) or (isinstance(value, bool) and bool not in _kinds(kind)):
        raise ProtocolError("bad_request", f"field {key!r} is missing or not {_name(kind)}")
    return value


def _kinds(kind: type | tuple[type, ...]) -> tuple[type, ...]:
    return kind if isinstance(kind, tuple) else (kind,)


def _name(kind: type | tuple[type, ...]) -> str:
    return " or ".join(k.__name__ for k in _kinds(kind))


def decode_request(data: bytes, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> Request:
    """Parses and checks a request frame.

    Raises:
        ProtocolError: ``message_too_large``, ``malformed``, ``version_mismatch``,
            ``unknown_op`` or ``bad_request``.
    """
    obj = _unpack(data, max_bytes)
    op = obj.get("op")
    if op == "ping":
        return PingRequest()
    if op != "detect":
        raise ProtocolError("unknown_op", f"unknown op {op!r} (ping, detect)")
    encoding = _get(obj, "encoding", str)
    if encoding not in ENCODINGS:
        raise ProtocolError("bad_request", f"encoding {encoding!r} is not one of {ENCODINGS}")
    width, height = _get(obj, "width", int), _get(obj, "height", int)
    if not (0 < width <= 16384 and 0 < height <= 16384):
        raise ProtocolError("bad_request", f"image size {width}x{height} is out of range")
    image = _get(obj, "image", bytes)
    if encoding == "rgb8" and len(image) != width * height * 3:
        raise ProtocolError(
            "bad_request",
            f"rgb8 image of {width}x{height} needs {width * height * 3} bytes, got {len(image)}",
        )
    query = _get(obj, "query", list)
    if not query or not all(isinstance(q, str) and q for q in query):
        raise ProtocolError("bad_request", "query must be a non-empty list of non-empty strings")
    return DetectRequest(
        id=_get(obj, "id", int),
        image=image,
        encoding=encoding,
        width=width,
        height=height,
        query=list(query),
    )


def decode_response(data: bytes, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> Response:
    """Parses and checks a reply frame (an error reply comes back as :class:`ErrorResponse`).

    Raises:
        ProtocolError: ``message_too_large``, ``malformed`` or ``version_mismatch``; a reply
            missing fields is ``malformed``.
    """
    obj = _unpack(data, max_bytes)
    try:
        if obj.get("ok") is False:
            err = _get(obj, "error", dict)
            return ErrorResponse(
                code=str(_get(err, "code", str)), message=str(err.get("message", ""))
            )
        if obj.get("ok") is not True:
            raise ProtocolError("bad_request", "field 'ok' is missing")
        op = obj.get("op")
        if op == "ping":
            return PingResponse(
                backend=_get(obj, "backend", str),
                model=_get(obj, "model", str),
                pid=_get(obj, "pid", int),
                ready=_get(obj, "ready", bool),
            )
        if op == "detect":
            raw = obj.get("timings") or {}
            if not isinstance(raw, dict):
                raise ProtocolError("bad_request", "field 'timings' is not a map")
            timings = {
                str(k): float(t)
                for k, t in raw.items()
                if isinstance(t, int | float) and not isinstance(t, bool)
            }
            return DetectResponse(
                id=_get(obj, "id", int), text=_get(obj, "text", str), timings=timings
            )
        raise ProtocolError("bad_request", f"unknown op {op!r} in a reply")
    except ProtocolError as e:
        raise ProtocolError("malformed", f"bad reply: {e}") from None


# --------------------------------------------------------------------------------------------
# Endpoints: a private ipc:// socket or loopback TCP, nothing else
# --------------------------------------------------------------------------------------------

_TCP = re.compile(r"^tcp://127\.0\.0\.1:(\d{1,5})$")
# sun_path holds 108 bytes, the terminating NUL included.
_MAX_IPC_PATH = 107


def check_endpoint(endpoint: str) -> str:
    """``endpoint`` if the sidecar may use it: ``ipc:///abs/path`` or ``tcp://127.0.0.1:PORT``.

    The sidecar carries camera frames and loads a model that runs remote code, so it never
    listens beyond this host: any other host (``0.0.0.0``, ``*``, a LAN address, a name) is
    refused, and so is ``inproc://`` (no process boundary).

    Raises:
        ProtocolError: ``bad_endpoint``, saying why.
    """
    if endpoint.startswith("ipc://"):
        path = ipc_path(endpoint)
        if not path.is_absolute():
            raise ProtocolError("bad_endpoint", f"{endpoint}: an ipc:// path must be absolute")
        if len(os.fsencode(str(path))) > _MAX_IPC_PATH:
            raise ProtocolError(
                "bad_endpoint", f"{endpoint}: the socket path exceeds {_MAX_IPC_PATH} bytes"
            )
        return endpoint
    m = _TCP.match(endpoint)
    if m is not None and 0 < int(m.group(1)) < 65536:
        return endpoint
    raise ProtocolError(
        "bad_endpoint",
        f"{endpoint!r}: the sidecar binds only ipc:///abs/path (in a private folder) or "
        "tcp://127.0.0.1:PORT",
    )


def ipc_path(endpoint: str) -> Path:
    """The socket file of an ``ipc://`` endpoint."""
    return Path(endpoint[len("ipc://") :])


def prepare_ipc_dir(endpoint: str) -> Path:
    """Creates the folder of an ``ipc://`` socket with mode 0700, or checks an existing one.

    Only its owner may reach a socket in it. An existing folder must be owned by this user and
    closed to group and others.

    Raises:
        ProtocolError: ``bad_endpoint`` when the folder is someone else's or open to others.
    """
    folder = ipc_path(check_endpoint(endpoint)).parent
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = folder.stat()
    if st.st_uid != os.getuid() or stat.S_IMODE(st.st_mode) & 0o077:
        raise ProtocolError(
            "bad_endpoint",
            f"{folder} (the ipc socket's folder) must be owned by uid {os.getuid()} with mode "
            f"0700; it has uid {st.st_uid}, mode {stat.S_IMODE(st.st_mode):04o}",
        )
    return folder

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

Nothing from the peer is trusted. A request that is not exactly one frame, not one msgpack map of
this version, or whose fields have the wrong types gets an error reply (never an exception in the
server). An image is decoded only as its declared ``encoding`` (:func:`decode_image`): its
declared size is bounded (:data:`MAX_IMAGE_SIDE`, :data:`MAX_IMAGE_PIXELS`) when the request is
parsed, and a JPEG's own header must state that size before a single pixel is decoded, so a small
frame cannot inflate into gigabytes (a decompression bomb).

An ``ipc://`` socket lives in a folder only its owner can enter (:func:`check_ipc_dir`), and the
socket file itself must be a socket of this user (:func:`check_ipc_socket`): the client checks
both before it connects to a server it did not start, the server before it binds.

This module needs only the standard library and ``msgpack`` (imported on first use, so the
main package imports it without the ``sidecar`` extra): the sidecar server imports it in its
own venv, where the rest of openral is not installed.
"""

from __future__ import annotations

import errno
import io
import os
import re
import socket
import stat
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "ENCODINGS",
    "MAX_IMAGE_PIXELS",
    "MAX_IMAGE_SIDE",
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
    "check_ipc_dir",
    "check_ipc_socket",
    "decode_image",
    "decode_request",
    "decode_response",
    "encode",
    "file_type",
    "ipc_path",
    "ipc_socket_listening",
    "is_commit_hash",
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

#: Bound on a detect request's declared width and height, each.
MAX_IMAGE_SIDE = 8192

#: Bound on a detect request's declared pixel count (16.7 MP: 48 MiB once decoded to RGB). The
#: client sends frames fitted to the model's input size, far below this.
MAX_IMAGE_PIXELS = 4096 * 4096


class ProtocolError(Exception):
    """A frame that is not a valid protocol message, or an error reply.

    Attributes:
        code: A stable snake_case code: ``message_too_large``, ``malformed``,
            ``version_mismatch``, ``bad_request``, ``unknown_op``, ``image_too_large``,
            ``bad_image``, ``model_error``, ``response_too_large``, ``internal``,
            ``bad_endpoint``, ``not_a_socket``, ``endpoint_in_use``, ...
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
        backend: What answers (``locateanything``, or a backend the program embedding the server
            added, such as the tests' ``scripted``).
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
    # 1.0 and True compare equal to 1: only the integer itself is this version.
    if type(v) is not int or v != PROTOCOL_VERSION:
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
    if width <= 0 or height <= 0:
        raise ProtocolError("bad_request", f"image size {width}x{height} is out of range")
    if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE:
        raise ProtocolError(
            "image_too_large",
            f"image size {width}x{height} is out of range (each side 1..{MAX_IMAGE_SIDE})",
        )
    if width * height > MAX_IMAGE_PIXELS:
        raise ProtocolError(
            "image_too_large",
            f"image of {width}x{height} = {width * height} pixels exceeds {MAX_IMAGE_PIXELS}",
        )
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


def decode_image(req: DetectRequest, max_pixels: int = MAX_IMAGE_PIXELS) -> Any:
    """The request's image as an RGB ``PIL.Image``, decoded only as its declared encoding.

    ``rgb8`` bytes are wrapped as they are (:func:`decode_request` checked their length). A
    ``jpeg`` is opened by the JPEG plug-in alone (no other format is tried), and its header's size
    must equal the declared size, within ``max_pixels``, before anything is decoded: the header
    is all ``Image.open`` reads, so a decompression bomb is refused unread.

    Raises:
        ProtocolError: ``image_too_large`` for a size over the bounds, ``bad_image`` for bytes
            that are not a JPEG of the declared size (or fail to decode).
    """
    import warnings

    from PIL import Image

    if req.width * req.height > max_pixels:
        raise ProtocolError(
            "image_too_large",
            f"image of {req.width}x{req.height} exceeds {max_pixels} pixels",
        )
    if req.encoding == "rgb8":
        return Image.frombytes("RGB", (req.width, req.height), req.image)
    try:
        # Pillow warns (or raises) for huge headers on its own; ours is the tighter bound, so
        # its warning is only ever a second opinion: treat it as the refusal it would lead to.
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(req.image), formats=["JPEG"])
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        raise ProtocolError("image_too_large", f"the JPEG header is a bomb: {e}") from None
    except (OSError, ValueError) as e:
        raise ProtocolError("bad_image", f"not a JPEG image: {type(e).__name__}: {e}") from None
    w, h = img.size
    if w * h > max_pixels or w > MAX_IMAGE_SIDE or h > MAX_IMAGE_SIDE:
        raise ProtocolError(
            "image_too_large", f"the JPEG header says {w}x{h}: over {max_pixels} pixels"
        )
    if (w, h) != (req.width, req.height):
        raise ProtocolError(
            "bad_image",
            f"the JPEG header says {w}x{h}, the request declared {req.width}x{req.height}",
        )
    try:
        return img.convert("RGB")
    except (OSError, ValueError) as e:  # truncated or corrupt scan data
        raise ProtocolError("bad_image", f"the JPEG does not decode: {e}") from None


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
# Remote code: only from a pinned commit
# --------------------------------------------------------------------------------------------

# A Hub revision that cannot move: a full git commit id (branches and tags can be re-pointed).
# openral.schemas.manifest.HfRef.is_pinned applies the same rule on the client's side.
_COMMIT = re.compile(r"^[0-9a-f]{40}$")


def is_commit_hash(revision: str | None) -> bool:
    """Whether ``revision`` is a full 40-hex git commit id (a pinned Hub revision).

    Example:
        >>> is_commit_hash("c32291ca5e996f5a7a485845b4f57a233936bba0"), is_commit_hash("main")
        (True, False)
    """
    return revision is not None and _COMMIT.match(revision) is not None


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


def check_ipc_dir(endpoint: str) -> Path | None:
    """Checks the folder of an ``ipc://`` socket, if it exists; returns it (``None`` if absent).

    Only its owner may reach a socket in it: the folder must be a real folder (not a symlink)
    owned by this user and closed to group and others. A folder someone else made or opened
    could hold their socket, answering as our sidecar (and seeing our camera frames).

    Raises:
        ProtocolError: ``bad_endpoint`` when the folder is not ours alone.
    """
    folder = ipc_path(check_endpoint(endpoint)).parent
    st = _lstat(folder, "bad_endpoint", f"{folder} (the ipc socket's folder)")
    if st is None:
        return None
    if not stat.S_ISDIR(st.st_mode):
        raise ProtocolError(
            "bad_endpoint",
            f"{folder} (the ipc socket's folder) is not a folder ({file_type(st.st_mode)})",
        )
    if st.st_uid != os.getuid() or stat.S_IMODE(st.st_mode) & 0o077:
        raise ProtocolError(
            "bad_endpoint",
            f"{folder} (the ipc socket's folder) must be owned by uid {os.getuid()} with mode "
            f"0700; it has uid {st.st_uid}, mode {stat.S_IMODE(st.st_mode):04o}",
        )
    return folder


def prepare_ipc_dir(endpoint: str) -> Path:
    """Creates the folder of an ``ipc://`` socket with mode 0700, or checks an existing one.

    Raises:
        ProtocolError: ``bad_endpoint`` when the folder is someone else's or open to others
            (see :func:`check_ipc_dir`).
    """
    folder = ipc_path(check_endpoint(endpoint)).parent
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    checked = check_ipc_dir(endpoint)
    if checked is None:  # removed again between mkdir and the check
        raise ProtocolError("bad_endpoint", f"{folder} vanished while it was being prepared")
    return checked


def check_ipc_socket(endpoint: str) -> bool:
    """Whether the socket file of an ``ipc://`` endpoint exists; it must be this user's socket.

    The file is looked at, never followed (``lstat``): a symlink, regular file, FIFO or
    anything else at the path is refused, as is a socket of another user.

    Raises:
        ProtocolError: ``not_a_socket`` for anything but a socket of this user.
    """
    path = ipc_path(check_endpoint(endpoint))
    st = _lstat(path, "not_a_socket", str(path))
    if st is None:
        return False
    if not stat.S_ISSOCK(st.st_mode):
        raise ProtocolError(
            "not_a_socket",
            f"{path} (the sidecar's ipc socket path) is a {file_type(st.st_mode)}, not a "
            "socket; remove it or choose another socket path",
        )
    if st.st_uid != os.getuid():
        raise ProtocolError(
            "not_a_socket",
            f"{path} (the sidecar's ipc socket) belongs to uid {st.st_uid}, not {os.getuid()}",
        )
    return True


def ipc_socket_listening(endpoint: str, timeout_s: float = 0.5) -> bool:
    """Whether a process accepts connections on the (existing) ``ipc://`` socket file.

    A socket file nobody listens on is left by a server that crashed: connecting to it is
    refused at once.

    Raises:
        ProtocolError: ``not_a_socket`` when the path is not this user's socket.
    """
    if not check_ipc_socket(endpoint):
        return False
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(timeout_s)
    try:
        probe.connect(str(ipc_path(endpoint)))
    except OSError as e:
        # Anything but a refusal (a full backlog, a timeout) means someone is there.
        return e.errno not in (errno.ECONNREFUSED, errno.ENOENT)
    finally:
        probe.close()
    return True


def _lstat(path: Path, code: str, what: str) -> os.stat_result | None:
    """``path``'s own status, never followed; ``None`` when nothing is there.

    Raises:
        ProtocolError: ``code`` when it cannot be looked at (``what``: the path, in words).
    """
    try:
        return path.lstat()
    except FileNotFoundError:
        return None
    except OSError as e:
        raise ProtocolError(code, f"{what}: {e}") from None


def file_type(mode: int) -> str:
    """What a ``st_mode`` is, in words (``FIFO``, ``character device``, ...)."""
    for test, name in (
        (stat.S_ISLNK, "symlink"),
        (stat.S_ISREG, "regular file"),
        (stat.S_ISDIR, "folder"),
        (stat.S_ISFIFO, "FIFO"),
        (stat.S_ISCHR, "character device"),
        (stat.S_ISBLK, "block device"),
        (stat.S_ISSOCK, "socket"),
    ):
        if test(mode):
            return name
    return "special file"

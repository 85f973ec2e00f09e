"""The VLM sidecar server: one grounding model behind a ZMQ REP socket, in its own venv.

    client (openral, main venv)                 sidecar (pinned venv: torch, transformers 4.57)
    LocateAnythingDetector ── REQ ══ ipc:// or tcp://127.0.0.1 ══ REP ── Backend.detect()
         msgpack frames, bounded (protocol.py)                           LocateAnything-3B NF4

It loads the model once, then answers ``ping`` and ``detect`` (see :mod:`.protocol`) until
SIGTERM/SIGINT, or until its parent process is gone when started with ``--parent-pid``. It
binds only a private ``ipc://`` socket (folder mode 0700) or 127.0.0.1. Run as a file by the
sidecar venv's python (``openral sidecar serve`` does it), it needs only the standard library,
pyzmq and msgpack besides the model's own stack::

    python server.py --socket ipc:///run/user/1000/openral-sidecar/locateanything.sock \\
        --model nvidia/LocateAnything-3B --quantization nf4
    python server.py --socket tcp://127.0.0.1:5557 --backend scripted:answers.jsonl

``--backend scripted:<file>`` replaces the model with given answers (the tests' backend), read
from a JSON list, a JSON object ``{"answers": [...], "startup_delay_s": 0.5, "cycle": true}``
or JSON lines. Each answer is a grounding string or an object with ``answer`` and optionally
``delay_s`` (seconds before replying), ``repeat`` (the answer that many times), ``raw_reply``
(these bytes, UTF-8, sent instead of a protocol frame) or ``exit`` (the process exits with that
code without replying, as a crash would).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

if __package__:
    from openral.sidecar import protocol
else:
    # Run as a file by the sidecar venv's python, where openral is not installed: import the
    # sibling protocol.py alone (never the folder above, which may be the main venv's
    # site-packages), then take this folder off the path so its other files shadow nothing.
    import protocol  # type: ignore[import-not-found,no-redef]

    del sys.path[0]

__all__ = [
    "LOCATE_PROMPT",
    "Backend",
    "LocateAnythingBackend",
    "RawReply",
    "ScriptedBackend",
    "main",
    "make_backend",
    "serve",
]

log = logging.getLogger("openral.sidecar.server")

#: The instruction LocateAnything is trained on for multi-phrase detection; phrases are
#: separated by ``</c>``.
LOCATE_PROMPT = "Locate all the instances that matches the following description: {phrases}."


@dataclass(frozen=True)
class RawReply:
    """Bytes a scripted backend sends instead of a protocol frame (a malformed reply)."""

    data: bytes


class Backend(Protocol):
    """What answers detect requests."""

    name: str
    model: str

    def detect(self, req: protocol.DetectRequest) -> tuple[str, dict[str, float]] | RawReply:
        """The grounding text for ``req`` and timings (ms), or a raw reply."""
        ...


class _Stop:
    """Set by SIGTERM/SIGINT; long waits poll it."""

    requested = False


def _sleep(seconds: float) -> None:
    end = time.monotonic() + seconds
    while not _Stop.requested and time.monotonic() < end:
        time.sleep(min(0.02, max(0.0, end - time.monotonic())))


class ScriptedBackend:
    """Answers with the given grounding strings, in order (the tests' stand-in for a model)."""

    name = "scripted"

    def __init__(self, path: Path):
        self.model = str(path)
        text = path.read_text(encoding="utf-8")
        config: dict[str, Any] = {}
        try:
            doc = json.loads(text)
        except json.JSONDecodeError:
            doc = [json.loads(line) for line in text.splitlines() if line.strip()]
        if isinstance(doc, dict):
            config, doc = doc, doc.get("answers", [])
        if not isinstance(doc, list) or not doc:
            raise ValueError(f"{path}: no answers")
        self.answers: list[dict[str, Any]] = [
            a if isinstance(a, dict) else {"answer": str(a)} for a in doc
        ]
        self.cycle = bool(config.get("cycle", True))
        self.startup_delay_s = float(config.get("startup_delay_s", 0.0))
        self.calls = 0

    def load(self) -> None:
        """Simulates a model's load time."""
        _sleep(self.startup_delay_s)

    def detect(self, req: protocol.DetectRequest) -> tuple[str, dict[str, float]] | RawReply:
        """The next scripted answer (the last one again when the script is done, unless cycling)."""
        t0 = time.perf_counter()
        i = self.calls % len(self.answers) if self.cycle else min(self.calls, len(self.answers) - 1)
        self.calls += 1
        entry = self.answers[i]
        if "exit" in entry:
            os._exit(int(entry["exit"]))
        _sleep(float(entry.get("delay_s", 0.0)))
        if "raw_reply" in entry:
            return RawReply(str(entry["raw_reply"]).encode())
        answer = str(entry.get("answer", "")) * int(entry.get("repeat", 1))
        return answer, {"infer_ms": (time.perf_counter() - t0) * 1e3}


class LocateAnythingBackend:
    """NVIDIA LocateAnything-3B through transformers and the model's remote code.

    Weights load once, 4-bit NF4 (bitsandbytes) with bf16 compute by default; the vision tower,
    projector and LM head stay in bf16. The model's own ``generate`` runs its parallel box
    decoding (``generation_mode="hybrid"``), greedily, so the same frame gives the same boxes.

    Args:
        model: A Hub repo id (resolved through the HF cache; ``HF_HUB_OFFLINE=1`` keeps it off
            the network) or a local folder.
        quantization: ``nf4`` (default), ``int8``, ``bf16``, ``fp16`` or ``fp32``.
        revision: A Hub revision.
        device: A torch device; default ``cuda``.
        max_new_tokens: Bound on the answer's length.
        generation_mode: The remote code's decoding mode (``hybrid``, ``fast``, ``slow``).
    """

    name = "locateanything"

    # Module names in the remote code kept out of 4-bit quantization (vision tower, projector,
    # LM head): quantizing them costs box accuracy for little memory.
    SKIP_QUANTIZATION = ("vision_model", "mlp1", "lm_head")

    def __init__(
        self,
        model: str,
        quantization: str = "nf4",
        revision: str | None = None,
        device: str | None = None,
        max_new_tokens: int = 1024,
        generation_mode: str = "hybrid",
    ):
        self.model = model
        self.quantization = quantization
        self.revision = revision
        self.device = device or "cuda"
        self.max_new_tokens = max_new_tokens
        self.generation_mode = generation_mode
        self._net: Any = None

    def load(self) -> None:
        """Loads tokenizer, processor and model (once)."""
        import torch
        from transformers import AutoModel, AutoProcessor, AutoTokenizer, BitsAndBytesConfig

        self._torch = torch
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise RuntimeError("LocateAnything needs a CUDA GPU here (torch sees none)")
        dtype = {"fp16": torch.float16, "fp32": torch.float32}.get(
            self.quantization, torch.bfloat16
        )
        quant: Any = None
        if self.quantization == "nf4":
            quant = BitsAndBytesConfig(
                load_in_4bit=True,
                bnb_4bit_quant_type="nf4",
                bnb_4bit_compute_dtype=torch.bfloat16,
                bnb_4bit_use_double_quant=True,
                llm_int8_skip_modules=list(self.SKIP_QUANTIZATION),
            )
        elif self.quantization == "int8":
            quant = BitsAndBytesConfig(
                load_in_8bit=True, llm_int8_skip_modules=list(self.SKIP_QUANTIZATION)
            )
        common: dict[str, Any] = {"revision": self.revision, "trust_remote_code": True}
        self.tokenizer = AutoTokenizer.from_pretrained(self.model, **common)
        self.processor = AutoProcessor.from_pretrained(self.model, **common)
        self._net = AutoModel.from_pretrained(
            self.model,
            dtype=dtype,
            quantization_config=quant,
            device_map={"": self.device},
            attn_implementation="sdpa",
            low_cpu_mem_usage=True,
            **common,
        ).eval()
        self._dtype = dtype

    def detect(self, req: protocol.DetectRequest) -> tuple[str, dict[str, float]] | RawReply:
        """Runs the model on one request; returns its raw answer."""
        from PIL import Image

        torch = self._torch
        t0 = time.perf_counter()
        if req.encoding == "jpeg":
            image = Image.open(io.BytesIO(req.image)).convert("RGB")
        else:
            image = Image.frombytes("RGB", (req.width, req.height), req.image)
        t1 = time.perf_counter()
        prompt = LOCATE_PROMPT.format(phrases="</c>".join(req.query))
        messages = [
            {
                "role": "user",
                "content": [{"type": "image", "image": image}, {"type": "text", "text": prompt}],
            }
        ]
        text = self.processor.py_apply_chat_template(
            messages, tokenize=False, add_generation_prompt=True
        )
        images, videos = self.processor.process_vision_info(messages)
        inputs = self.processor(text=[text], images=images, videos=videos, return_tensors="pt").to(
            self.device
        )
        with torch.inference_mode():
            out = self._net.generate(
                pixel_values=inputs["pixel_values"].to(self._dtype),
                input_ids=inputs["input_ids"],
                attention_mask=inputs["attention_mask"],
                image_grid_hws=inputs.get("image_grid_hws"),
                tokenizer=self.tokenizer,
                max_new_tokens=self.max_new_tokens,
                use_cache=True,
                generation_mode=self.generation_mode,
                do_sample=False,
            )
        answer = out[0] if isinstance(out, tuple | list) else out
        t2 = time.perf_counter()
        return str(answer), {"decode_ms": (t1 - t0) * 1e3, "infer_ms": (t2 - t1) * 1e3}


def make_backend(
    spec: str, model: str, quantization: str, revision: str | None, device: str | None
) -> ScriptedBackend | LocateAnythingBackend:
    """``locateanything`` or ``scripted:<file>`` as a backend (not yet loaded)."""
    if spec.startswith("scripted:"):
        return ScriptedBackend(Path(spec[len("scripted:") :]))
    if spec == "locateanything":
        return LocateAnythingBackend(model, quantization, revision, device)
    raise ValueError(f"unknown backend {spec!r} (locateanything, scripted:<file>)")


def _handle(data: bytes, backend: Backend, max_bytes: int) -> bytes:
    resp: protocol.Response
    try:
        req = protocol.decode_request(data, max_bytes)
    except protocol.ProtocolError as e:
        resp = protocol.ErrorResponse(e.code, str(e))
    else:
        if isinstance(req, protocol.DetectRequest):
            t0 = time.perf_counter()
            try:
                result = backend.detect(req)
            except Exception as e:  # the model's failure is the client's error reply
                log.exception("detect failed")
                resp = protocol.ErrorResponse("model_error", f"{type(e).__name__}: {e}")
            else:
                if isinstance(result, RawReply):
                    return result.data
                text, timings = result
                timings = {**timings, "total_ms": (time.perf_counter() - t0) * 1e3}
                resp = protocol.DetectResponse(id=req.id, text=text, timings=timings)
        else:
            resp = protocol.PingResponse(backend=backend.name, model=backend.model, pid=os.getpid())
    try:
        return protocol.encode(resp, max_bytes)
    except protocol.ProtocolError as e:
        return protocol.encode(protocol.ErrorResponse("response_too_large", str(e)), max_bytes)


def _parent_gone(pid: int | None) -> bool:
    if pid is None:
        return False
    if os.getppid() != pid:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def serve(
    endpoint: str,
    backend: Backend,
    *,
    max_bytes: int = protocol.DEFAULT_MAX_MESSAGE_BYTES,
    parent_pid: int | None = None,
) -> int:
    """Binds ``endpoint`` and answers requests until told to stop; returns the exit code."""
    import zmq

    protocol.check_endpoint(endpoint)
    if endpoint.startswith("ipc://"):
        protocol.prepare_ipc_dir(endpoint)
        # A socket file left by a crashed server would make bind fail.
        with contextlib.suppress(FileNotFoundError):
            protocol.ipc_path(endpoint).unlink()
    ctx = zmq.Context()
    sock = ctx.socket(zmq.REP)
    sock.setsockopt(zmq.MAXMSGSIZE, max_bytes)
    sock.setsockopt(zmq.LINGER, 0)
    try:
        sock.bind(endpoint)
        if endpoint.startswith("ipc://"):
            os.chmod(protocol.ipc_path(endpoint), 0o600)
        log.info("%s backend (%s) listening on %s", backend.name, backend.model, endpoint)
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        while not _Stop.requested:
            if _parent_gone(parent_pid):
                log.info("parent %s is gone; exiting", parent_pid)
                break
            if not poller.poll(100):
                continue
            data = sock.recv()
            sock.send(_handle(data, backend, max_bytes))
    finally:
        sock.close(0)
        ctx.term()
        if endpoint.startswith("ipc://"):
            with contextlib.suppress(FileNotFoundError):
                protocol.ipc_path(endpoint).unlink()
    log.info("stopped")
    return 0


def _on_signal(signum: int, _frame: object) -> None:
    _Stop.requested = True


def main(argv: list[str] | None = None) -> int:
    """Command line entry point (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--socket", required=True, help="ipc:///abs/path or tcp://127.0.0.1:PORT")
    p.add_argument("--backend", default="locateanything", help="locateanything | scripted:<file>")
    p.add_argument("--model", default="nvidia/LocateAnything-3B", help="Hub repo id or folder")
    p.add_argument("--revision", default=None)
    p.add_argument("--quantization", default="nf4")
    p.add_argument("--device", default=None)
    p.add_argument("--max-message-bytes", type=int, default=protocol.DEFAULT_MAX_MESSAGE_BYTES)
    p.add_argument("--parent-pid", type=int, default=None, help="exit when this process is gone")
    args = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s sidecar[%(process)d] %(levelname)s %(message)s"
    )
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    try:
        protocol.check_endpoint(args.socket)
        backend = make_backend(
            args.backend, args.model, args.quantization, args.revision, args.device
        )
    except (protocol.ProtocolError, ValueError, OSError) as e:
        log.error("cannot start: %s", e)
        return 2
    try:
        backend.load()
    except Exception:  # whatever the model stack raises, the client reads it in the log
        log.exception("cannot load the %s backend (%s)", backend.name, backend.model)
        return 3
    if _Stop.requested:
        return 0
    return serve(args.socket, backend, max_bytes=args.max_message_bytes, parent_pid=args.parent_pid)


if __name__ == "__main__":
    sys.exit(main())

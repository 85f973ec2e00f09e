"""``DetectorRunner``: a detector attached to a camera bus as a tee branch, feeding sinks.

Every tier runs the same way: the bus's one consumer loop (:class:`openral.bus.Consumer`) pulls the
branch with the GIL released and calls ``detector.detect(frame)``; the frame carries its own
identity (sensor, sequence, capture time, source size), so the result is stamped with it. (The CPU
tier's model, preprocessing and decoding run in Rust with the GIL released as well; a separate Rust
runner for it bought nothing measurable: bench/RESULTS.md, issue 24.) A sink that raises is counted
and logged once (per sink, with the count when the runner stops), never fatal; a detector that
raises stops the runner (its branch is detached) and is reported in :meth:`DetectorRunner.stats`
and, from the detector's own thread, to ``on_exit`` (the skill runner learns of it at once, nobody
polls) — the bus keeps running. A detector thread that does not end within
:meth:`DetectorRunner.stop`'s wait (a detector stuck in a call) is logged and shown in
:attr:`RunnerStats.lingering`; its branch is detached all the same and what it computes later
reaches no sink. Sinks belong to whoever made them: the runner never closes one, so the same sinks
serve one activation after another.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Protocol

from openral.bus import (
    Branch,
    BranchSpec,
    BranchStats,
    CameraBus,
    Consumer,
    CudaFrame,
    Frame,
    Wait,
    percentile_ms,
)
from openral.detectors.base import Detector
from openral.errors import BranchNotAttached, SidecarError
from openral.lifecycle import Closes, Started
from openral.schemas import ObjectsMetadata

__all__ = ["CallbackSink", "DetectorRunner", "FrameSink", "JsonlSink", "RunnerStats", "Sink"]

log = logging.getLogger("openral.detectors")

#: Sidecar errors (timeouts, restarts) in a row a Python-engine runner tolerates before stopping.
MAX_TRANSIENT_ERRORS = 3
#: How long :meth:`DetectorRunner.stop` waits for the detector's thread.
STOP_TIMEOUT_S = 5.0


class Sink(Protocol):
    """Receives every ``ObjectsMetadata`` a runner produces."""

    def __call__(self, meta: ObjectsMetadata) -> object: ...


class FrameSink(Protocol):
    """Receives every result together with the frame it was computed on (no copy)."""

    def __call__(self, meta: ObjectsMetadata, frame: Frame) -> object: ...


class CallbackSink:
    """Calls a Python function with each result."""

    def __init__(self, fn: Callable[[ObjectsMetadata], object]):
        self.fn = fn

    def __call__(self, meta: ObjectsMetadata) -> object:
        return self.fn(meta)


class JsonlSink(Closes):
    """Appends each result as one JSON line to a file (flushed per line); a context manager."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[str] = self.path.open("a", encoding="utf-8")
        self._lock = threading.Lock()

    def __call__(self, meta: ObjectsMetadata) -> None:
        with self._lock:
            self._fh.write(meta.to_json_line() + "\n")
            self._fh.flush()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._fh.closed

    def close(self) -> None:
        """Closes the file (the sink's creator does, once no runner feeds it)."""
        with self._lock:
            self._fh.close()


@dataclass(frozen=True)
class RunnerStats:
    """What a runner has done.

    Attributes:
        frames_processed: Frames run through the detector.
        inference_ms_p50: Median detector time per frame, ms: the whole ``detect`` call.
        inference_ms_p99: 99th percentile of the same.
        total_ms_p50: Median frame → result time, ms, measured from the pulled frame to the
            result handed to every sink.
        total_ms_p99: 99th percentile of the same.
        dropped_frames: Frames the branch dropped because the detector was busy.
        rate_limited: Frames skipped to respect the branch's max_fps.
        sink_errors: Exceptions raised by sinks (logged, not fatal).
        running: Whether the runner is still working.
        last_error: Why it stopped, if a detector failed.
        results: Results handed to the sinks.
        fps: Results per second over the last few (0 before two).
        lingering: Whether its thread outlived :meth:`DetectorRunner.stop`'s wait and still
            runs (logged when it happened; what it computes reaches no sink).
    """

    frames_processed: int
    inference_ms_p50: float
    inference_ms_p99: float
    total_ms_p50: float
    total_ms_p99: float
    dropped_frames: int
    rate_limited: int
    sink_errors: int
    running: bool
    last_error: str | None
    results: int = 0
    fps: float = 0.0
    lingering: bool = False


class DetectorRunner(Started):
    """Attaches ``detector``'s branch to ``bus`` and runs it on every frame delivered.

    Args:
        bus: A started camera bus.
        detector: Any :class:`~openral.detectors.Detector`.
        sinks: Callables that receive each :class:`ObjectsMetadata` (e.g. :class:`JsonlSink`).
        max_fps: Frames per second fed to the detector; default: the engine-aware default
            (ONNX 5 Hz, zero-shot HF 2 Hz, VLM sidecar 0.5 Hz) or the manifest's ``max_fps``.
        branch_name: Name of the tee branch (default ``det-<skill>``).
        frame_sinks: Callables that receive ``(meta, frame)``: the result and the very frame it
            was computed on (e.g. an annotated preview).
        score_threshold: The confidence a detection needs; set on the detector when the runner
            starts (so it may be lower than the manifest's) and enforced on its results.
        classes: Report only detections with these labels.
        on_exit: Called with the runner, on the detector's thread, when it ends by itself (the
            detector failed, its branch failed or went away) after its branch was detached;
            not when :meth:`stop` ended it. It must return quickly (hand the news to another
            thread); what it raises is logged.
        wait: How the detector's thread waits for frames (:meth:`openral.bus.Branch.pull`):
            ``"sleep"``, ``"spin"`` (the lowest latency from the tee to its result, a core busy
            while it waits) or ``"near"`` (asleep until just before each frame is due, then
            spinning). Unless given: ``"near"`` where the detector takes the bus's CUDA frames
            (the GPU tier, where a thread's wake-up is most of what it waits: NanoDet on an
            NVDEC-fed 1080p60 camera, H100, tee→meta p50 1.81 ms asleep, 1.45 near, 1.10
            spinning, bench/RESULTS.md), ``"sleep"`` otherwise.
    """

    def __init__(
        self,
        bus: CameraBus,
        detector: Detector,
        sinks: Iterable[Sink] = (),
        *,
        max_fps: float | None = None,
        branch_name: str | None = None,
        frame_sinks: Iterable[FrameSink] = (),
        score_threshold: float | None = None,
        classes: Iterable[str] | None = None,
        on_exit: Callable[[DetectorRunner], object] | None = None,
        wait: Wait | None = None,
    ):
        self.bus = bus
        self._wait = wait
        self.detector = detector
        self.sinks = list(sinks)
        self.frame_sinks = list(frame_sinks)
        self.score_threshold = score_threshold
        self.classes = frozenset(classes) if classes is not None else None
        self.max_fps = max_fps if max_fps is not None else detector.default_max_fps
        self.branch_name = branch_name or f"det-{detector.manifest.name}"
        self.branch: Branch | None = None
        self._final_branch_stats: BranchStats | None = None
        self._consumer: Consumer | None = None
        self._on_exit = on_exit
        # Set when stop() gave up waiting for the thread: what it still computes is dropped.
        self._abandoned = False
        self._sink_errors = 0
        # id(sink) -> (sink, errors): each failing sink is logged once, with its count at stop().
        self._failing: dict[int, tuple[Callable[..., object], int]] = {}
        self._latest: tuple[ObjectsMetadata, int] | None = None
        self._first_result_ns: int | None = None
        self._result_times: deque[float] = deque(maxlen=16)
        self._results = 0
        self._infer_ms: deque[float] = deque(maxlen=Consumer.KEEP_TIMES)
        self._processed = 0
        self._lock = threading.Lock()

    def branch_spec(self) -> BranchSpec:
        """The branch this detector needs: RGB frames at ``max_fps``, full-size or scaled.

        Frames arrive at source size, so the Rust preprocessing does the one resize (with the
        same arithmetic the GPU kernel reproduces) and boxes come back in source pixels. A
        detector with a :attr:`~openral.detectors.Detector.frame_size` (the VLM sidecar) gets
        its frames letterboxed to that size in the branch instead of resized in Python; it maps
        its boxes back to the source frame.
        """
        if self._cuda_frames():
            return BranchSpec(
                name=self.branch_name,
                format=self.bus.device_format if self.bus.memory == "cuda" else "RGBA",
                max_fps=self.max_fps,
                queue_depth=1,
                memory="cuda",
            )
        size = self.detector.frame_size
        if size is not None:
            return BranchSpec(
                name=self.branch_name,
                format="RGB",
                width=size[0],
                height=size[1],
                resize="letterbox",
                max_fps=self.max_fps,
                queue_depth=1,
            )
        return BranchSpec(name=self.branch_name, format="RGB", max_fps=self.max_fps, queue_depth=1)

    def _cuda_frames(self) -> bool:
        """Whether the detector takes CUDA frames and the bus can give them (a CUDA bus, or a
        bus that shares a CUDA context, where the branch uploads once)."""
        wants = self.detector.memory == "cuda"
        return wants and (self.bus.memory == "cuda" or self.bus.cuda_device is not None)

    def start(self) -> DetectorRunner:
        """Attaches the branch and starts detecting."""
        if self.branch is not None:
            return self
        self.detector.set_classes(self.classes)
        if self.score_threshold is not None:
            self.detector.set_score_threshold(self.score_threshold)
        if self.detector.memory == "cuda" and not self._cuda_frames():
            log.warning(
                "detector %s runs on the GPU but the bus carries no CUDA context: frames are "
                "uploaded per frame (open the bus with memory='cuda' for zero copy)",
                self.detector.model_id,
            )
        self.branch = self.bus.attach(self.branch_spec())
        self._consumer = Consumer(
            self.branch,
            self._on_frame,
            stop_on_error=True,
            bus=self.bus,
            tolerate=(SidecarError,),
            budget=MAX_TRANSIENT_ERRORS,
            error_code="detector_error",
            on_end=self._ended,
            name=self.branch_name,
            wait=self.wait,
        )
        return self

    @property
    def wait(self) -> Wait:
        """How the detector's thread waits for frames (the ``wait`` given, else the tier's)."""
        if self._wait is not None:
            return self._wait
        return "near" if self._cuda_frames() else "sleep"

    def _on_frame(self, frame: Frame | CudaFrame) -> None:
        t0 = time.perf_counter()
        meta = self.detector.detect(frame)  # stamped with the frame's own identity
        infer_ms = (time.perf_counter() - t0) * 1e3
        # Frame sinks take host frames; a CUDA frame stays on the device.
        self._emit(meta, frame if isinstance(frame, Frame) else None)
        with self._lock:
            self._infer_ms.append(infer_ms)
            self._processed += 1

    def _emit(self, meta: ObjectsMetadata, frame: Frame | None) -> None:
        if self._abandoned:  # stop() has returned: this activation delivers nothing more
            return
        with self._lock:
            self._latest = (meta, time.monotonic_ns())
            if self._first_result_ns is None:
                self._first_result_ns = time.time_ns()
            self._results += 1
            self._result_times.append(time.monotonic())
        for sink in self.sinks:
            self._guard(sink, meta)
        if frame is not None:
            for fsink in self.frame_sinks:
                self._guard(fsink, meta, frame)

    def _guard(self, fn: Callable[..., object], *args: object) -> None:
        try:
            fn(*args)
        except Exception as e:  # a sink's bug stays in the sink
            with self._lock:
                self._sink_errors += 1
                _, n = self._failing.get(id(fn), (fn, 0))
                self._failing[id(fn)] = (fn, n + 1)
            if n == 0:
                log.warning("sink %r raised: %r (further errors of this sink are counted)", fn, e)

    @property
    def first_result_ns(self) -> int | None:
        """When the first result was handed to the sinks (Unix ns), if one was."""
        with self._lock:
            return self._first_result_ns

    def latest(self) -> tuple[ObjectsMetadata, int] | None:
        """The newest result and when it was handed to the sinks (``time.monotonic_ns()``)."""
        with self._lock:
            return self._latest

    def _ended(self, consumer: Consumer) -> None:
        """The loop ended by itself (its branch is detached): tells ``on_exit``."""
        if self._on_exit is None:
            return
        try:
            self._on_exit(self)
        except Exception as e:  # the owner's bug must not hide the failure being reported
            log.error("detector %s: on_exit raised: %r", self.detector.model_id, e)

    @property
    def running(self) -> bool:
        """Whether detection is going on."""
        return self._consumer is not None and self._consumer.running

    @property
    def last_error(self) -> str | None:
        """Why the detector stopped, if it failed."""
        end = self._consumer.ended if self._consumer is not None else None
        return end.error if end is not None else None

    @property
    def last_error_code(self) -> str | None:
        """The code of :attr:`last_error` (:data:`openral.errors.CODES`), if it failed."""
        end = self._consumer.ended if self._consumer is not None else None
        return end.code if end is not None else None

    @property
    def lingering(self) -> bool:
        """Whether the thread outlived :meth:`stop`'s wait and is still running."""
        return self._abandoned and self.running

    def stats(self) -> RunnerStats:
        """Frames processed, inference ms p50/p99, dropped frames, errors."""
        b = self.branch.stats() if self.branch is not None else self._final_branch_stats
        with self._lock:
            results, times = self._results, list(self._result_times)
            infer, len_processed = list(self._infer_ms), self._processed
        fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and self.running else 0.0
        c = self._consumer
        return RunnerStats(
            frames_processed=len_processed,
            inference_ms_p50=percentile_ms(infer, 0.5),
            inference_ms_p99=percentile_ms(infer, 0.99),
            total_ms_p50=c.frame_ms(0.5) if c is not None else 0.0,
            total_ms_p99=c.frame_ms(0.99) if c is not None else 0.0,
            dropped_frames=b.dropped if b else 0,
            rate_limited=b.rate_limited if b else 0,
            sink_errors=self._sink_errors,
            running=self.running,
            last_error=self.last_error,
            results=results,
            fps=fps,
            lingering=self.lingering,
        )

    def stop(self, timeout: float | None = None) -> None:
        """Stops detecting and detaches the branch (the sinks stay open: they are not the
        runner's).

        Waits up to ``timeout`` s (default :data:`STOP_TIMEOUT_S`) for the detector's thread;
        one still running then (a detector stuck in a call) is logged and reported in
        :attr:`lingering`, and the branch is detached under it: the bus gets its branch back and
        nothing the thread computes later reaches a sink."""
        c = self._consumer
        if c is not None:
            c.stop(STOP_TIMEOUT_S if timeout is None else timeout)
            self._abandoned = c.running
        if self.branch is not None:
            self._final_branch_stats = self.branch.stats()
            if self.branch.attached:
                with contextlib.suppress(BranchNotAttached):
                    self.bus.detach(self.branch)
        with self._lock:
            failing, self._failing = list(self._failing.values()), {}
        for fn, n in failing:
            log.warning("sink %r raised %d time(s) while %s ran", fn, n, self.branch_name)
        self.branch = None

"""The GPU tier as a robot runs it, on live CUDA buses: built and released again and again in one
process without an abort or a leak (in a second process, tests/gpu_cycles.py, so that an abort
in a native library fails the test instead of ending pytest), through the skill runner with idle
release at once, ONNX Runtime's runs handing back their host buffers, and the same detections as
the CPU tier on the same live frames (same sequence number).

Every test here skips with the reason where the GPU tier cannot run (no CUDA driver, no torch
with CUDA, no NVRTC, GStreamer's CUDA elements missing), and the ONNX Runtime cases where the
installed ONNX Runtime has no CUDA provider.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Any, Literal

import numpy as np
import pytest

from gpu_cycles import rss_mib
from helpers import REPO
from openral.bus import BranchSpec, CameraBus, Frame, Source
from openral.detectors import OnnxCpuDetector
from openral.detectors.gpu import gpu_tier_unavailable, ort_gpu_providers
from openral.errors import SpecError
from openral.skills import SkillRegistry
from photos import PHOTO_FILES, iou, photo

NANODET = REPO / "python" / "openral" / "rskills" / "nanodet-coco" / "nanodet-g-416-coco.onnx"
_GPU_WHY = gpu_tier_unavailable()
needs_gpu = pytest.mark.skipif(_GPU_WHY is not None, reason=f"GPU tier unavailable: {_GPU_WHY}")
ENGINES = [
    "torch",
    pytest.param(
        "onnxruntime",
        marks=pytest.mark.skipif(
            _GPU_WHY is None and "CUDAExecutionProvider" not in ort_gpu_providers(),
            reason="the installed ONNX Runtime has no CUDA provider (onnxruntime-gpu)",
        ),
    ),
]
#: Device memory in use after a release may exceed its level after the first release by this.
MEMORY_SLACK = 0.05
#: Build/run/release cycles per engine and skill activations (the issue's numbers; a shorter
#: run on a device whose time is short: OPENRAL_GPU_CYCLES, OPENRAL_GPU_SKILL_CYCLES).
CYCLES = int(os.environ.get("OPENRAL_GPU_CYCLES", "20"))
SKILL_CYCLES = int(os.environ.get("OPENRAL_GPU_SKILL_CYCLES", "50"))


def _cycles(*args: str, timeout: float) -> list[dict[str, Any]]:
    """Runs tests/gpu_cycles.py with ``args`` in a second process; its JSON rows (the first is
    the level before any detector was built). Fails with the process's last words unless it
    exits 0 after its last cycle."""
    proc = subprocess.run(
        [sys.executable, str(REPO / "tests" / "gpu_cycles.py"), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        check=False,
    )
    how = f"killed by signal {-proc.returncode}" if proc.returncode < 0 else "exit"
    assert proc.returncode == 0 and proc.stdout.rstrip().endswith("done"), (
        f"{how} {proc.returncode}; stdout tail:\n{proc.stdout[-2000:]}\n"
        f"stderr tail:\n{proc.stderr[-4000:]}"
    )
    rows = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    print("\n".join(json.dumps(r) for r in rows))
    return rows


def _memory_returns(cycles: list[dict[str, Any]]) -> None:
    """Device memory in use after every release is within :data:`MEMORY_SLACK` of its level
    after the first one (which holds what stays loaded for the process: CUDA's own libraries,
    cuDNN and cuBLAS handles), and host memory does not grow with the cycles."""
    first = cycles[0]
    for r in cycles[1:]:
        assert r["used_mib"] <= first["used_mib"] * (1 + MEMORY_SLACK), (r, first)
    grew = cycles[-1]["rss_mib"] - first["rss_mib"]
    assert grew < 256, f"resident memory grew {grew:.0f} MiB over {len(cycles)} cycles"


@needs_gpu
@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("engine", ENGINES)
def test_the_gpu_detector_is_built_run_and_released_twenty_times_in_one_process(engine: str):
    """20 times: build the detector on a running 1080p CUDA bus, detect 1000 frames, close it.
    The process exits 0 and device memory comes back after each release."""
    rows = _cycles(
        "detector", "--engine", engine, "--cycles", str(CYCLES), "--frames", "1000", timeout=850
    )
    cycles = rows[1:]
    assert [r["cycle"] for r in cycles] == list(range(CYCLES))
    assert all(r["frames"] == 1000 and r["engine"] == engine for r in cycles)
    # It detected (the photo's person), and while running it held device memory that its
    # release returned.
    assert all(r["boxes"] >= 1000 for r in cycles)
    assert all(r["used_running_mib"] > r["used_mib"] for r in cycles)
    _memory_returns(cycles)


@needs_gpu
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_fifty_activations_through_the_skill_runner_release_the_gpu_detector_each_time():
    """``idle_release_s=0``: each cancel releases the GPU detector and each activation builds
    it again on the running CUDA bus; 50 times, results every time, no policy gap."""
    rows = _cycles("skills", "--cycles", str(SKILL_CYCLES), "--results", "5", timeout=550)
    cycles = rows[1:]
    assert [r["cycle"] for r in cycles] == list(range(SKILL_CYCLES))
    for r in cycles:
        assert r["results"] >= 5 and r["state"] == "running", r
        assert r["tier"] == "GPU_ZERO_COPY", r
        assert (r["loaded_while_running"], r["loaded_after_cancel"]) == (1, 0), r
        assert r["gaps"] == 0, r
    _memory_returns(cycles)


def _record_in_global_mode(seconds: float) -> str | None:
    """Records memsets into a CUDA graph in CUDA's global capture mode for ``seconds``, through the
    driver API (as ONNX Runtime's CUDA graph records, with no torch state involved: a torch
    ``CUDAGraph`` whose ``capture_end`` raises leaves torch's generator registered for a capture
    that no longer exists, and every later ``torch.rand`` on the device then fails). Returns why
    the recording was invalidated, or None where it was not."""
    import ctypes

    import torch

    cu = ctypes.CDLL("libcuda.so.1")
    buf = torch.zeros(1 << 20, dtype=torch.int32, device="cuda")  # the primary context, current
    ptr, n = ctypes.c_uint64(buf.data_ptr()), ctypes.c_size_t(buf.numel())
    stream, graph = ctypes.c_void_p(), ctypes.c_void_p()
    assert cu.cuStreamCreate(ctypes.byref(stream), 1) == 0  # CU_STREAM_NON_BLOCKING
    try:
        assert cu.cuStreamBeginCapture_v2(stream, 0) == 0  # CU_STREAM_CAPTURE_MODE_GLOBAL
        failed = 0
        end = time.monotonic() + seconds  # ≈ 30 of the bus's frames while it records
        while time.monotonic() < end and not failed:
            failed = cu.cuMemsetD32Async(ptr, ctypes.c_uint(1), n, stream)
            time.sleep(0.005)
        ended = cu.cuStreamEndCapture(stream, ctypes.byref(graph))
        if graph.value:
            cu.cuGraphDestroy(graph)
        codes = [c for c in (failed, ended) if c]
        return f"CUDA error {codes[0]} while recording" if codes else None
    finally:
        cu.cuStreamSynchronize(stream)
        cu.cuStreamDestroy_v2(stream)


@needs_gpu
@pytest.mark.timeout(120)
def test_a_cuda_bus_recovers_when_another_thread_records_a_cuda_graph_in_global_mode():
    """While a thread records a CUDA graph in CUDA's global capture mode (ONNX Runtime's CUDA
    graph does), every other thread's unsafe CUDA call fails: the bus's upload and its policy
    leg's download among them. The bus must report that and rebuild its source, and its policy
    leg deliver again; before, it stopped for good on the first failed frame."""
    import torch

    source = Source.images([PHOTO_FILES["grace_hopper"]], fps=30, width=1920, height=1080)
    with CameraBus(source, memory="cuda", observability_fps=None) as bus:
        assert bus.policy.latest(timeout=10) is not None
        invalidated = _record_in_global_mode(1.0)
        torch.cuda.synchronize()
        received = bus.policy.stats().received
        events: list[tuple[str, str]] = []

        def settled() -> bool:
            events.extend((e.kind, e.message[:200]) for e in bus.events())
            kinds = [k for k, _ in events]
            back = (
                "source_lost" not in kinds or "reconnected" in kinds[kinds.index("source_lost") :]
            )
            return back and bus.policy.stats().received >= received + 30

        deadline = time.monotonic() + 30
        while not settled() and time.monotonic() < deadline:
            time.sleep(0.1)
        print(json.dumps({"invalidated": invalidated, "events": events}))
        assert bus.state == "playing", (bus.last_error, events)
        assert bus.policy.stats().received >= received + 30, ("no frames after the recording",
                                                               events)  # fmt: skip
        kinds = [k for k, _ in events]
        if "source_lost" in kinds:  # the bus noticed: it says so and says it is back
            assert "reconnected" in kinds[kinds.index("source_lost") :], events


@needs_gpu
@pytest.mark.skipif(
    _GPU_WHY is None and "CUDAExecutionProvider" not in ort_gpu_providers(),
    reason="the installed ONNX Runtime has no CUDA provider (onnxruntime-gpu)",
)
def test_onnx_runtime_runs_hand_back_the_host_buffers_they_borrow():
    """A session run node by node on the GPU tier's stream (no CUDA graph) ends each run with
    ONNX Runtime's clean-up, which returns the page-locked host buffers its CUDA kernels
    borrowed: the process's resident memory stays flat over 500 runs. (Skipping it, as the tier
    once did, grew it by about 1.2 MB a run and made the release abort.)"""
    import torch

    from openral.detectors.gpu import OrtIoBinding, ort_device_session

    stream = torch.cuda.Stream()
    made = ort_device_session(
        NANODET, ["CUDAExecutionProvider"], device=0, stream=stream.cuda_stream
    )
    eng = OrtIoBinding(made.session, "cuda", 0, fixed_inputs=True)
    assert not eng.graph
    x = torch.rand((1, 3, 416, 416), device="cuda:0")

    def runs(n: int) -> None:
        with torch.cuda.stream(stream):
            for _ in range(n):
                eng.feed(eng.input_names[0], x)
                eng.run()
        stream.synchronize()

    runs(20)
    before = rss_mib()
    runs(500)
    grew = rss_mib() - before
    eng.close()
    assert grew < 64, f"resident memory grew {grew:.0f} MiB over 500 runs"


def _matched(gpu: Any, cpu: Any) -> tuple[list[float], list[float], list[tuple[Any, ...]]]:
    """Pairs each GPU box with the CPU box of the same label it overlaps most: the IoUs, the
    confidence differences, and the boxes left without a partner."""
    ious: list[float] = []
    dconf: list[float] = []
    alone: list[tuple[Any, ...]] = []
    used: set[int] = set()
    for d in gpu.detections:
        cands = [
            (iou(d.bbox.xyxy, e.bbox.xyxy), j)
            for j, e in enumerate(cpu.detections)
            if j not in used and e.label == d.label
        ]
        best, j = max(cands, default=(0.0, -1))
        if best < 0.5:
            alone.append(("gpu", d.label, d.confidence))
            continue
        used.add(j)
        ious.append(best)
        dconf.append(abs(d.confidence - cpu.detections[j].confidence))
    alone += [("cpu", e.label, e.confidence) for j, e in enumerate(cpu.detections) if j not in used]
    return ious, dconf, alone


#: The torch engine in full fp32 (the default runs the bundled NanoDet in fp16 with
#: channels-last convolutions: its manifest's ``fp16``), held to the same bounds.
FP32 = "torch-fp32"


@needs_gpu
@pytest.mark.parametrize("device_format", ["NV12", "RGBA"])
@pytest.mark.parametrize("engine", [*ENGINES, FP32])
def test_the_gpu_tier_equals_the_cpu_tier_on_the_same_live_frames(engine: str, device_format: str):
    """300 live frames of real photos on a CUDA bus: each frame is detected by the GPU tier from
    its CUDA branch and by the CPU tier from a system-memory branch of the same bus (the same
    sequence number): every box has its partner with IoU >= 0.95. On an RGBA bus both tiers
    see the same pixels, and the confidences agree within 0.01. On an NV12 bus the two tiers
    see two conversions of the same NV12 frame to RGB (our kernel's, in the frame's colorimetry,
    and GStreamer's videoconvert in the CPU branch, which upsamples the chroma differently), so
    a confidence may move by up to 0.05 (0.024 measured on the H200, 2026-12-24). ``torch``
    is the default configuration (NanoDet in fp16, channels-last: RGBA worst IoU 0.9997,
    confidence 0.0003, H100 2026-12-25), ``torch-fp32`` the CPU tier's precision.

    (Comparing against the CPU tier on the photo file instead, as an earlier test did, compares
    two JPEG decoders: GStreamer's and the test's own differ enough to move a box near the
    threshold, IoU 0.88 on grace_hopper's tie.)"""
    from openral.detectors.gpu import GpuZeroCopyDetector

    manifest = SkillRegistry.default().get("nanodet-coco")
    fp32 = engine == FP32
    gpu = GpuZeroCopyDetector(
        manifest,
        engine="torch" if fp32 else engine,  # type: ignore[arg-type]
        fp16=False if fp32 else None,
    )
    cpu = OnnxCpuDetector(manifest)
    ious: list[float] = []
    dconf: list[float] = []
    alone: list[tuple[Any, ...]] = []
    pairs = 0
    for name in ("grace_hopper", "astronaut"):
        source = Source.images([PHOTO_FILES[name]], fps=30)
        with CameraBus(source, memory="cuda", device_format=device_format) as bus:
            cuda = bus.attach(
                BranchSpec(name="gpu", format=bus.device_format, memory="cuda", queue_depth=8)
            )
            host = bus.attach(BranchSpec(name="cpu", format="RGB", queue_depth=8))
            # A merge of two streams ordered by sequence number: the branch that is behind
            # is pulled until the two meet. The two hold different numbers of frames (the
            # CUDA branch exactly its queue_depth; the system one its queue's, one in
            # conversion and one in its appsink), so once both have filled (while ONNX
            # Runtime's first runs tune its convolutions, say) pulling them in step would keep
            # them that many frames apart for good (the ORT engine's runs of 2026-12-25: no
            # pair for 60 s on the first photo).
            h, f = None, None
            want, deadline = pairs + 150, time.monotonic() + 60
            while pairs < want and time.monotonic() < deadline:
                if h is None:
                    h = host.pull(timeout=2)
                if f is None:
                    f = cuda.pull_cuda(timeout=2)
                if h is None or f is None:
                    continue
                if h.seq != f.seq:  # let the older one go
                    h, f = (None, f) if h.seq < f.seq else (h, None)
                    continue
                a, b, c = _matched(gpu.detect(f), cpu.detect(Frame(h.array)))
                h, f = None, None
                ious += a
                dconf += b
                alone += [(name, *x) for x in c]
                pairs += 1
            assert bus.policy.stats().gaps == 0
    gpu.close()
    assert pairs == 300, f"{pairs} frame pairs"
    assert ious, "no detections to compare"
    print(
        f"{engine} on {device_format}: {pairs} frames, {len(ious)} box pairs, worst IoU "
        f"{min(ious):.4f}, "
        f"largest confidence difference {max(dconf):.4f}"
    )
    assert alone == [], alone
    assert min(ious) >= 0.95
    assert float(np.max(dconf)) < (0.01 if device_format == "RGBA" else 0.05)


@needs_gpu
@pytest.mark.parametrize("channels_last", [False, True])
def test_fp16_on_the_torch_engine_gives_the_fp32_detections(channels_last: bool):
    """The torch engine in half precision (autocast) against itself in fp32 on every photo:
    the same boxes (IoU >= 0.95); a box may come or go only within 0.02 of the threshold."""
    from openral.detectors.gpu import GpuZeroCopyDetector

    manifest = SkillRegistry.default().get("nanodet-coco")
    full = GpuZeroCopyDetector(manifest, engine="torch", fp16=False)
    half = GpuZeroCopyDetector(manifest, engine="torch", fp16=True, channels_last=channels_last)
    assert half.fp16 and "fp16" in half.engine_name
    thr = full.score_threshold
    ious: list[tuple[str, float, Any, Any]] = []
    for name in sorted(PHOTO_FILES):
        img = photo(name)
        h, f = half.detect(Frame(img)), full.detect(Frame(img))
        a, _, alone = _matched(h, f)
        boxes = [(d.label, round(d.confidence, 3), [round(v, 1) for v in d.bbox.xyxy])
                 for d in (*h.detections, *f.detections)]  # fmt: skip
        ious += [(name, x, boxes, alone) for x in a]
        assert all(abs(conf - thr) < 0.02 for _, _, conf in alone), (name, alone)
    full.close()
    half.close()
    assert ious, "no boxes matched"
    print(f"fp16{' channels-last' if channels_last else ''}: {len(ious)} box pairs, worst IoU "
          f"{min(r[1] for r in ious):.4f}")  # fmt: skip
    low = [r for r in ious if r[1] < 0.95]  # the photo, the IoU, fp16's then fp32's boxes
    assert not low, low


@needs_gpu
@pytest.mark.parametrize("device_format", ["NV12", "RGBA"])
def test_a_batch_of_frames_from_three_cameras_gives_each_frame_its_own_detections(
    device_format: str,
):
    """Three CUDA buses (three photos, two sizes) and one detector with ``max_batch=4``: 60
    times, the newest frame of each camera in one ``detect_batch`` (a batch of 3 on the graph
    of 4) gives every frame the detections ``detect`` gives it alone (the same boxes, IoU >=
    0.99, confidences within 1e-3), stamped with its own camera and capture time."""
    from openral.detectors.gpu import GpuZeroCopyDetector

    manifest = SkillRegistry.default().get("nanodet-coco")
    det = GpuZeroCopyDetector(manifest, max_batch=4)  # the default: fp16, channels-last
    assert det.max_batch == 4 and "batches [1, 2, 4]" in det.engine_name, det.engine_name
    small = {"width": 640, "height": 480}
    cams = [("grace_hopper", {}), ("astronaut", {}), ("grace_hopper", small)]
    buses = [
        CameraBus(
            Source.images([PHOTO_FILES[n]], fps=30, **size),
            memory="cuda", device_format=device_format, sensor_id=f"cam{i}",
        )
        for i, (n, size) in enumerate(cams)
    ]  # fmt: skip
    ious: list[float] = []
    dconf: list[float] = []
    rounds = 0
    try:
        branches = []
        for b in buses:
            b.start()
            branches.append(b.attach(BranchSpec(name="gpu", format=b.device_format, memory="cuda")))
        while rounds < 60:
            frames = [br.pull_cuda(timeout=5) for br in branches]
            assert all(f is not None for f in frames)
            batch = det.detect_batch(frames)
            for f, got in zip(frames, batch, strict=True):
                alone = det.detect(f)
                assert got.sensor_id == f.sensor_id and got.stamp_ns == f.capture_ns
                a, b, c = _matched(got, alone)
                assert c == [], (f.sensor_id, c)
                ious += a
                dconf += b
            rounds += 1
        for b in buses:
            assert b.policy.stats().gaps == 0
    finally:
        for b in buses:
            b.stop()
        det.close()
    assert ious, "no detections to compare"
    print(f"{device_format}: {rounds} batches of 3, {len(ious)} box pairs, worst IoU "
          f"{min(ious):.4f}, largest confidence difference {max(dconf):.5f}")  # fmt: skip
    assert min(ious) >= 0.99 and max(dconf) <= 1e-3


@needs_gpu
def test_three_cuda_cameras_running_one_skill_share_one_batched_gpu_engine():
    """A robot of three CUDA cameras (60 fps test patterns) and the router's default: the
    nanodet skill on each camera builds one GPU engine with ``max_batch`` 3, every camera gets
    results stamped with its own sensor, the policy legs lose no frame, and the engine is
    released with the last camera's skill."""
    from openral.detectors import CallbackSink, GpuZeroCopyDetector
    from openral.robot import Robot
    from openral.schemas import ObjectsMetadata
    from openral.schemas.robot import RobotConfig
    from openral.skills import SkillRouter

    seen: list[ObjectsMetadata] = []
    cams = ["head", "left", "right"]
    cfg = RobotConfig.from_options([f"{c}=test:1280x720@60" for c in cams], memory="cuda")
    with Robot(cfg) as robot:
        router = SkillRouter(robot, SkillRegistry.default(), [CallbackSink(seen.append)],
                             idle_release_s=0)  # fmt: skip
        with router:
            assert router.share is not None
            for c in cams:
                router.activate("nanodet-coco", camera=c, goal={"max_fps": 60})
            engine = router.share.engines["nanodet-coco"]
            assert isinstance(engine.detector, GpuZeroCopyDetector)
            assert engine.detector.max_batch == 3 and engine.users == 3
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and (
                {m.sensor_id for m in seen} != set(cams) or engine.stats()["frames"] < 300
            ):
                time.sleep(0.2)
            stats = engine.stats()
            print(f"shared GPU engine over 3 cameras: {stats}, {engine.detector.engine_name}")
            assert {m.sensor_id for m in seen} == set(cams)
            assert stats["frames"] >= 300 and stats["retried"] == 0
            router.cancel()
            assert engine.closed and router.share.engines == {}
        for c in cams:
            assert robot.bus(c).policy.stats().gaps == 0, c


def _h264_1080p() -> str | None:
    """A 1080p30 H.264 file for the many-bus test: ``OPENRAL_H264_1080P``, or the one
    tools/gpu/make_h264.sh puts in ``.gpu/``."""
    path = os.environ.get("OPENRAL_H264_1080P") or str(REPO / ".gpu" / "h264_1080p30.mp4")
    return path if os.path.isfile(path) else None


@needs_gpu
@pytest.mark.timeout(300)
@pytest.mark.parametrize("policy_memory", ["cuda", "system"])
def test_many_nvdec_buses_under_a_detector_that_cannot_keep_up_lose_no_policy_frame(
    policy_memory: Literal["cuda", "system"],
):
    """24 CUDA buses, each an NVDEC-decoded 1080p30 H.264 file, and one GPU detector serving
    all of them that cannot keep up (a batch of every camera's newest frame, then 200 ms
    elsewhere: a few results a second per camera): over 6 s every bus's policy leg gets every
    frame (0 sequence gaps, >= 24 fps of the file's 30), with the policy legs on the device and
    on the host."""
    from openral.detectors.gpu import GpuZeroCopyDetector

    h264 = _h264_1080p()
    if h264 is None:
        pytest.skip("no 1080p H.264 file (OPENRAL_H264_1080P; tools/gpu/make_h264.sh makes one)")
    n = 24
    det = GpuZeroCopyDetector(SkillRegistry.default().get("nanodet-coco"), max_batch=32)
    buses = [
        CameraBus(Source.file(h264, loop=True), memory="cuda", sensor_id=f"cam{i}",
                  policy_format="NV12", policy_memory=policy_memory)
        for i in range(n)
    ]  # fmt: skip
    results = 0
    try:
        for b in buses:
            b.start()
        branches = [
            b.attach(BranchSpec(name="det", format=b.device_format, memory="cuda", queue_depth=1))
            for b in buses
        ]
        time.sleep(2.0)  # every decoder running
        leg = buses[0].policy
        assert leg.memory == policy_memory
        if policy_memory == "cuda":  # the device frame as the tee carries it, host reads refused
            f = leg.latest_cuda(timeout=5)
            assert f is not None and (f.format, f.width, f.height) == ("NV12", 1920, 1080)
            with pytest.raises(SpecError, match="delivers CUDA memory: read it with latest_cuda"):
                leg.latest(timeout=0.1)
            del f
        before = [b.policy.stats() for b in buses]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 6.0:
            frames = [f for br in branches if (f := br.pull_cuda(timeout=0)) is not None]
            if frames:
                results += len(det.detect_batch(frames))
            del frames
            time.sleep(0.2)
        span = time.monotonic() - t0
        after = [b.policy.stats() for b in buses]
    finally:
        for b in buses:
            b.stop()
        det.close()
    gaps = [a.gaps - b.gaps for a, b in zip(after, before, strict=True)]
    fps = [(a.received - b.received) / span for a, b in zip(after, before, strict=True)]
    print(f"{n} NVDEC buses, policy in {policy_memory} memory: {results} results "
          f"({results / span / n:.1f}/s a camera), policy fps {min(fps):.1f}..{max(fps):.1f}, "
          f"gaps {sum(gaps)}")  # fmt: skip
    assert results > 0
    assert sum(gaps) == 0, gaps
    # The collapse this guards against ran the legs at 3-6 fps; a leg a few frames behind at the
    # window's two edges reads 28-29 (a 6 s window, H100 with onnxruntime-gpu: 28.3).
    assert min(fps) >= 24.0, fps

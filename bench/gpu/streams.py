"""Many streams on one GPU: N NVDEC-decoded 1080p30 H.264 files on N CUDA buses in one process,
one GPU-tier detector serving them all (issue 25, item 5).

Each bus is ``Source.file(h264, loop=True)`` on ``memory="cuda"`` with an NV12 policy leg (the
decoder's frames stay on the device: ~0.04 core a stream) and one CUDA branch (the decoder's
NV12, newest frame only). One thread serves every branch: each round it takes the newest frame
of every camera that has a new one and runs them through ``detect_batch`` — up to
``--max-batch`` frames in one inference (one CUDA graph per batch size), so the engine runs
once per round instead of once per frame.

For each N of the scaling curve, over ``--seconds`` after a warm-up: detections per second of
each stream, per-stream p99 capture → ObjectsMetadata (capture stamp to the message, host
clock), the policy legs' rate and sequence gaps, the process's CPU cores. A stream count is
*sustained* when every stream is detected at ≥ 95 % of 30 fps, every policy leg has 0 gaps and
every stream's p99 is ≤ 100 ms. The curve stops two counts after the first one not sustained.

Baseline, in the same run: the same detector one frame at a time (``max_batch=1``, the GPU
tier's default), its own curve; the ratio is batched ÷ one-at-a-time streams sustained.
Targets (issue 25, H100, without TensorRT): ≥ 100 NanoDet-g streams, ≥ 50 RT-DETR-R50 streams.

Each bus's policy leg stays on the device (``--policy-memory cuda``, the default since the
fourth GPU session: a GPU policy reads the decoder's frame; ``system`` downloads every frame
through GStreamer's ``cudadownload``, as the runs before did). ``--buses-only`` measures the
buses with no detector and no branch, once with each policy memory (CUDA first).

Run on the GPU machine: ``python -m bench.gpu.streams --h264 .gpu/h264_1080p30.mp4
[--model nanodet|rtdetr-r50] [--streams 1,2,4,...] [--max-batch 64] [--fp32] [--nchw]
[--policy-memory cuda|system] [--buses-only]`` (RT-DETR-R50: seeded random weights, built there
by :mod:`bench.gpu.rtdetr_r50`, same compute as the real one).
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Literal

from bench.common import Report, arg_parser, percentile, ratio

REPO = Path(__file__).resolve().parents[2]
H264 = REPO / ".gpu" / "h264_1080p30.mp4"
RATE = 30.0  # the files' frame rate
SUSTAINED_SHARE = 0.95
P99_LIMIT_MS = 100.0
START_TIMEOUT_S = 20.0  # for every bus's first frame, before the warm-up
TARGETS = {"nanodet": 100, "rtdetr-r50": 50}
TICK = os.sysconf("SC_CLK_TCK")


def _cpu_s() -> float:
    fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def _detector(model: str, max_batch: int, fp16: bool, channels_last: bool | None = None) -> Any:
    from openral.detectors.gpu import GpuZeroCopyDetector
    from openral.schemas import DetectorManifest
    from openral.skills import SkillRegistry

    name = "nanodet-coco" if model == "nanodet" else "rtdetr-coco-r18"
    manifest = SkillRegistry.default().get(name)
    assert isinstance(manifest, DetectorManifest)
    weights = None
    if model == "rtdetr-r50":  # the R18 skill's manifest (640, deploy format), R50 weights
        from bench.gpu.rtdetr_r50 import build

        weights = build(Path(os.environ.get("OPENRAL_RTDETR_R50", "/tmp/rtdetr_r50.onnx")))
    from openral.errors import DetectorError

    while True:  # the largest batch that fits the device, halving from max_batch
        try:
            return GpuZeroCopyDetector(manifest, weights=weights, max_batch=max_batch,
                                       fp16=fp16, engine="torch",
                                       channels_last=channels_last)  # fmt: skip
        except DetectorError as e:
            if e.code != "gpu_out_of_memory" or max_batch <= 1:
                raise
            print(f"{model}: {e}; trying max_batch {max_batch // 2}", flush=True)
            max_batch //= 2


PolicyMemory = Literal["cuda", "system"]


class _DecoderLoad:
    """The device's decoder (NVDEC) and compute utilisation, sampled once a second by
    ``nvidia-smi`` while the window runs (``None`` where there is no ``nvidia-smi``): whether
    a stream count the buses cannot hold is the decoders' limit."""

    def __init__(self) -> None:
        self.samples: list[tuple[float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        query = ["nvidia-smi", "--query-gpu=utilization.decoder,utilization.gpu",
                 "--format=csv,noheader,nounits", "-i", "0"]  # fmt: skip
        while not self._stop.wait(1.0):
            try:
                out = subprocess.run(query, capture_output=True, text=True, timeout=5).stdout
                dec, gpu = (float(v) for v in out.strip().split(","))
            except (OSError, ValueError, subprocess.SubprocessError):
                return
            self.samples.append((dec, gpu))

    def start(self) -> _DecoderLoad:
        self._thread.start()
        return self

    def stop(self) -> dict[str, float] | None:
        self._stop.set()
        self._thread.join(timeout=6)
        if not self.samples:
            return None
        dec, gpu = [d for d, _ in self.samples], [g for _, g in self.samples]
        return {"decoder_mean": round(statistics.fmean(dec), 1), "decoder_max": max(dec),
                "gpu_mean": round(statistics.fmean(gpu), 1), "samples": len(dec)}  # fmt: skip


def _started(buses: list[Any], t0: float, timeout: float) -> dict[str, Any]:
    """Waits up to ``timeout`` s for every bus's first policy frame: how long each took after
    the first ``start()``, and for the buses that delivered nothing, what they say (state, last
    error, decoders, events) — where many buses break down at start-up, not in the stream."""
    first: list[float | None] = [None] * len(buses)
    end = t0 + timeout
    while time.monotonic() < end and any(f is None for f in first):
        for i, b in enumerate(buses):
            if first[i] is None and b.policy.stats().received > 0:
                first[i] = time.monotonic() - t0
        time.sleep(0.02)
    times = sorted(f for f in first if f is not None)
    silent = [i for i, f in enumerate(first) if f is None]
    return {
        "buses": len(buses),
        "delivered": len(times),
        "first_frame_s": None if not times else {
            "min": round(times[0], 2), "median": round(statistics.median(times), 2),
            "max": round(times[-1], 2)},
        "silent": [{"bus": buses[i].sensor_id, "state": buses[i].state,
                    "error": buses[i].last_error, "decoders": buses[i].feed().decoders,
                    "events": [f"{e.kind}: {e.message[:160]}" for e in buses[i].events()][:4]}
                   for i in silent[:8]],
    }  # fmt: skip


def _run(
    n: int,
    h264: Path,
    det: Any,
    seconds: float,
    policy_memory: PolicyMemory,
    start_timeout: float = START_TIMEOUT_S,
) -> dict[str, Any]:
    """N buses on the file, one detector serving them for ``seconds`` (``None``: the buses
    alone, no branch) after every bus delivered its first frame (or ``start_timeout`` s
    passed): per-stream figures."""
    from openral.bus import BranchSpec, CameraBus, Source

    buses = [CameraBus(Source.file(h264, loop=True), memory="cuda", sensor_id=f"c{i}",
                       policy_format="NV12", policy_memory=policy_memory)
             for i in range(n)]  # fmt: skip
    t_start = time.monotonic()
    with ThreadPoolExecutor(max_workers=min(n, 16)) as pool:
        list(pool.map(lambda b: b.start(), buses))
    try:
        started = _started(buses, t_start, start_timeout)
        branches = (
            []
            if det is None
            else [
                b.attach(
                    BranchSpec(name="det", format=b.device_format, memory="cuda", queue_depth=1)
                )
                for b in buses
            ]
        )
        lat: list[list[float]] = [[] for _ in range(n)]
        batches: list[int] = []
        warm_until = time.monotonic() + 2.0
        before: list[Any] = []
        c0 = w0 = 0.0
        load: _DecoderLoad | None = None
        end = warm_until + seconds
        measuring = False
        while True:
            now = time.monotonic()
            if not measuring and now >= warm_until:
                measuring, before, c0, w0 = True, [b.policy.stats() for b in buses], _cpu_s(), now
                load = _DecoderLoad().start()
                lat = [[] for _ in range(n)]
                batches = []
            if now >= end:
                break
            frames, who = [], []
            for i, br in enumerate(branches):
                f = br.pull_cuda(timeout=0)
                if f is not None:
                    frames.append(f)
                    who.append(i)
            if not frames:
                time.sleep(0.0005 if branches else 0.05)
                continue
            metas = det.detect_batch(frames)
            done = time.time_ns()
            for i, f in zip(who, frames, strict=True):
                lat[i].append((done - f.capture_ns) / 1e6)
            batches.append(len(frames))
            del frames, metas
        c1, w1 = _cpu_s(), time.monotonic()
        utilisation = load.stop() if load is not None else None
        after = [b.policy.stats() for b in buses]
        decoders = sorted({tuple(b.feed().decoders) for b in buses})
        fds = len(os.listdir("/proc/self/fd"))  # with every bus running
    finally:
        with ThreadPoolExecutor(max_workers=min(n, 16)) as pool:
            list(pool.map(lambda b: b.stop(), buses))
    span = w1 - w0
    fps = [(a.received - b.received) / span for a, b in zip(after, before, strict=True)]
    gaps = sum(a.gaps - b.gaps for a, b in zip(after, before, strict=True))
    if det is None:  # the buses alone: every policy leg at the files' rate, no gap
        rates, p99 = fps, [0.0] * n
        lat = [[0.0] for _ in range(n)]
    else:
        rates = [len(v) / span for v in lat]
        p99 = [percentile(v, 0.99) if v else float("inf") for v in lat]
    sustained = min(rates) >= SUSTAINED_SHARE * RATE and gaps == 0 and max(p99) <= P99_LIMIT_MS
    return {
        "policy_memory": policy_memory,
        "streams": n,
        "start": started,
        "sustained": sustained,
        "detections_per_s": round(sum(rates), 1),
        "stream_rate_min": round(min(rates), 2),
        "stream_rate_median": round(statistics.median(rates), 2),
        # None (printed "-") where nothing was detected: the buses alone.
        "p50_ms": None if det is None else round(percentile([x for v in lat for x in v], 0.5), 2),
        "p99_ms_worst_stream": None if det is None else round(max(p99), 2),
        "batch_mean": round(statistics.fmean(batches), 2) if batches else None,
        "policy_fps_min": round(min(fps), 2),
        "policy_gaps": gaps,
        "cores": round((c1 - c0) / span, 2),
        # Every policy leg's frames together: what the decoders delivered.
        "policy_frames_per_s": round(sum(fps), 1),
        "device_utilisation_pct": utilisation,
        "decoders": [list(d) for d in decoders],
        # File descriptors open with the buses running, against the soft limit (the first bus
        # raises it to the hard one; a decoder that cannot open falls back to the CPU).
        "open_files": fds,
        "open_files_limit": resource.getrlimit(resource.RLIMIT_NOFILE)[0],
    }


def _curve(
    label: str,
    counts: list[int],
    h264: Path,
    det: Any,
    seconds: float,
    deadline: float,
    policy_memory: PolicyMemory,
    start_timeout: float = START_TIMEOUT_S,
) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    failed = 0
    for n in counts:
        if time.monotonic() + seconds + 4 + n * 0.05 + min(start_timeout, 10) > deadline:
            print(f"{label}: {n} streams skipped, out of time", flush=True)
            rows.append({"streams": n, "skipped": "out of time"})
            break
        try:
            r = _run(n, h264, det, seconds, policy_memory, start_timeout)
        except Exception as e:  # one count failing must not hide the others
            r = {"streams": n, "sustained": False, "error": f"{type(e).__name__}: {e}"}
        r["detector"] = label
        rows.append(r)
        print(f"{label}: {r}", flush=True)
        failed += not r.get("sustained", False)
        if failed >= 2:  # two counts past the first unsustained one
            break
    return rows


COLUMNS = ["detector", "streams", "sustained", "detections/s", "stream rate min/median",
           "p50 ms", "p99 ms (worst stream)", "batch mean", "policy fps min", "policy gaps",
           "cores"]  # fmt: skip


def _rows(results: list[dict[str, Any]]) -> list[list[Any]]:
    rows: list[list[Any]] = []
    for r in results:
        if "skipped" in r or "error" in r:
            rows.append([r.get("detector", "-"), r["streams"], r.get("skipped") or r["error"],
                         *(["-"] * (len(COLUMNS) - 3))])  # fmt: skip
            continue
        rows.append([r["detector"], r["streams"], "yes" if r["sustained"] else "no",
                     r["detections_per_s"], f"{r['stream_rate_min']}/{r['stream_rate_median']}",
                     r["p50_ms"], r["p99_ms_worst_stream"], r["batch_mean"], r["policy_fps_min"],
                     r["policy_gaps"], r["cores"]])  # fmt: skip
    return rows


def _buses_only(rep: Report, args: Any, counts: list[int], deadline: float, device: str) -> int:
    """The curve of N buses with no branch and no detector, once with the policy legs in
    system memory (each frame downloaded by GStreamer's ``cudadownload``) and once in CUDA
    memory (nothing downloaded): where many NVDEC buses break down, and why."""
    curves: dict[str, list[dict[str, Any]]] = {}
    pms: tuple[PolicyMemory, ...] = ("cuda", "system")  # the target's curve first
    for pm in pms:
        curves[pm] = _curve(f"buses, policy {pm}", counts, args.h264, None, args.seconds,
                            deadline, pm, args.start_timeout)  # fmt: skip
    rep.table(f"N NVDEC 1080p30 buses alone, no detector ({device}); 'detections/s' = policy "
              "frames/s", COLUMNS, _rows(curves["cuda"] + curves["system"]))  # fmt: skip

    def best(rs: list[dict[str, Any]]) -> int:
        return max([r["streams"] for r in rs if r.get("sustained")], default=0)

    rep.baseline("the same buses, policy legs in system memory (cudadownload)")
    cuda, system = best(curves["cuda"]), best(curves["system"])
    rep.target("buses sustained, policy legs in CUDA memory", cuda, 100, ">=")
    rep.target("CUDA ÷ system policy legs, buses sustained", ratio(cuda, system), 1.0, ">=", "x")
    return rep.finish({"device": device, "buses_only": curves})


def main() -> int:
    ap = arg_parser(__doc__)
    ap.add_argument("--h264", type=Path, default=H264)
    ap.add_argument("--model", choices=sorted(TARGETS), default="nanodet")
    ap.add_argument("--streams", default="1,2,4,8,16,32,48,64,100,128")
    ap.add_argument("--baseline-streams", default="1,2,4,8,16,32")
    ap.add_argument("--max-batch", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--fp32", action="store_true", help="full precision (default: fp16)")
    ap.add_argument(
        "--nchw",
        action="store_true",
        help="convolutions in NCHW (default: the detector's, channels-last wherever fp16 runs)",
    )
    ap.add_argument(
        "--policy-memory",
        choices=["cuda", "system"],
        default="cuda",
        help="what each bus's policy leg delivers: cuda (the decoder's frame, nothing "
        "downloaded: a GPU policy) or system (downloaded by cudadownload)",
    )
    ap.add_argument(
        "--buses-only",
        action="store_true",
        help="no detector: the curve of N buses alone, once with each policy memory",
    )
    ap.add_argument("--budget", type=float, default=400.0, help="seconds for the whole run")
    ap.add_argument(
        "--start-timeout",
        type=float,
        default=START_TIMEOUT_S,
        help="seconds to wait for every bus's first frame before the warm-up",
    )
    args = ap.parse_args()
    deadline = time.monotonic() + args.budget
    rep = Report.of(f"gpu_streams_{'buses' if args.buses_only else args.model}", args)
    import torch

    if not args.h264.is_file():
        print(f"no H.264 file at {args.h264}: make it with tools/gpu/make_h264.sh")
        return 2
    fp16 = not args.fp32
    counts = [int(c) for c in args.streams.split(",")]
    device = torch.cuda.get_device_name()
    if args.buses_only:
        return _buses_only(rep, args, counts, deadline, device)
    cl = False if args.nchw else None
    det = _detector(args.model, args.max_batch, fp16, cl)
    max_batch = det.max_batch  # the largest that fit
    pm = args.policy_memory
    batched = _curve(det.engine_name, counts, args.h264, det, args.seconds, deadline, pm,
                     args.start_timeout)  # fmt: skip
    det.close()
    one = _detector(args.model, 1, fp16, cl)
    base_counts = [int(c) for c in args.baseline_streams.split(",")]
    base = rep.baseline("one frame at a time (max_batch 1)")
    single = _curve(one.engine_name, base_counts, args.h264, one, args.seconds, deadline, pm,
                    args.start_timeout)  # fmt: skip
    one.close()
    rows = _rows(batched + single)
    cols = COLUMNS
    rep.table(
        f"{args.model}: N NVDEC 1080p30 streams on N CUDA buses, one detector, policy legs "
        f"in {pm} memory ({device})",
        cols,
        rows,
    )

    def best(rs: list[dict[str, Any]]) -> int | None:
        ok = [r["streams"] for r in rs if r.get("sustained")]
        return max(ok) if ok else (0 if rs else None)

    most, most_one = best(batched), best(single) if base else None
    rep.target(f"{args.model} streams sustained (batched)", most, TARGETS[args.model], ">=")
    rep.target("batched ÷ one at a time, streams sustained", ratio(most, most_one), 1.0, ">=", "x")
    data = {"device": device, "model": args.model, "fp16": fp16, "max_batch": max_batch,
            "channels_last": det.channels_last, "policy_memory": pm, "batched": batched,
            "one_at_a_time": single}  # fmt: skip
    return rep.finish(data)


if __name__ == "__main__":
    raise SystemExit(main())

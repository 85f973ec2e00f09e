"""Live view and recording cost: the policy leg and the source thread of a 1080p30 bus with a
recording on, against the same bus with nothing attached, measured in the same run.

Phases of ``--seconds`` each on one bus (the bundled photos scaled to 1920x1080, played at
30 fps — real picture content, so the JPEGs have realistic sizes): quiet, recording (every
frame as JPEG to MCAP, with CameraInfo, on this machine's disk), quiet again. Printed and written
to ``bench/out/live.json``: policy-leg gaps and p99 inter-arrival, source-thread CPU per frame,
process CPU, and what the recorder wrote and dropped; ratios are recording ÷ the first quiet
phase. Targets (issue 15): ratio ≤ 1.05, 0 gaps, 0 dropped messages. The dashboard's viewers
are not measured yet (the dashboard is not built). Not a test: ``python -m bench.live
[--seconds S] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import table, write_json


def _phase(bus: Any, seconds: float) -> dict[str, Any]:
    bus.policy.reset_stats()
    bus.source_cpu_per_frame_us(reset=True)
    cpu0, t0 = time.process_time(), time.monotonic()
    time.sleep(seconds)
    st = bus.policy.stats()
    wall = time.monotonic() - t0
    return {
        "policy_received": st.received,
        "policy_gaps": st.gaps,
        "policy_fps": st.fps,
        "policy_p99_ms": st.p99_interarrival_ms,
        "policy_max_ms": st.max_interarrival_ms,
        "source_cpu_us_per_frame": bus.source_cpu_per_frame_us(),
        "process_cpu_pct": 100.0 * (time.process_time() - cpu0) / wall,
    }


def main() -> int:
    from openral.bus import CameraBus, Source, default_photos_dir
    from openral.record import McapRecorder

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each phase")
    ap.add_argument("--out", type=Path, default=None, help="where the recording goes (temp dir)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="openral-live-"))
    source = Source.images(default_photos_dir(), fps=30, width=1920, height=1080)
    with CameraBus(source, sensor_id="cam0") as bus:
        bus.policy.latest(timeout=5)
        time.sleep(1.0)
        quiet = _phase(bus, args.seconds)
        t0 = time.monotonic()
        rec = McapRecorder(bus, out / "live.mcap", image_fps=None)
        time.sleep(1.0)  # the branch's first frames
        recording = _phase(bus, args.seconds)
        rec.close()
        rec_wall = time.monotonic() - t0  # the recorder's whole life
        quiet2 = _phase(bus, args.seconds)
    rs = rec.stats()
    images = rs.messages.get(rec.image_topic, 0)
    ratio_p99 = recording["policy_p99_ms"] / quiet["policy_p99_ms"]
    ratio_cpu = recording["source_cpu_us_per_frame"] / quiet["source_cpu_us_per_frame"]
    rows = [
        [k, quiet[k], recording[k], quiet2[k]]
        for k in (
            "policy_received",
            "policy_gaps",
            "policy_fps",
            "policy_p99_ms",
            "policy_max_ms",
            "source_cpu_us_per_frame",
            "process_cpu_pct",
        )
    ]
    table(
        "1080p30 bus: quiet / recording JPEG to MCAP / quiet",
        ["", "quiet", "recording", "quiet again"],
        rows,
    )
    table(
        "recording",
        ["", "value", "target"],
        [
            ["policy p99 inter-arrival recording ÷ quiet", ratio_p99, "≤ 1.05"],
            ["source CPU per frame recording ÷ quiet", ratio_cpu, "≤ 1.05"],
            ["images written", images, f"{30 * rec_wall:.0f} at 30 fps"],
            ["images/s", images / rec_wall, "30"],
            ["messages dropped (writer queue)", sum(rs.dropped.values()), "0"],
            ["frames dropped (branch queue)", rs.image_frames_dropped, "0"],
            ["MB/s written", rs.bytes_written / rec_wall / 1e6, ""],
            ["last error", rs.last_error or "none", "none"],
        ],
    )
    path = write_json(
        "live",
        {
            "seconds": args.seconds,
            "source": "bundled photos scaled to 1920x1080 @30 fps",
            "quiet": quiet,
            "recording": recording,
            "quiet_again": quiet2,
            "ratio_policy_p99": ratio_p99,
            "ratio_source_cpu": ratio_cpu,
            "recorder": {
                "images": images,
                "images_per_s": images / rec_wall,
                "messages": rs.messages,
                "dropped": rs.dropped,
                "image_frames_dropped": rs.image_frames_dropped,
                "bytes": rs.bytes_written,
                "last_error": rs.last_error,
            },
        },
    )
    print(f"written {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

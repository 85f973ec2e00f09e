"""The benchmarks' shared reporting (``bench/common.py``): the percentile is teebus's rule, a
target reads met / NOT MET / not measured, and a baseline that cannot run is said in the tables'
titles and fails the run unless ``--no-baseline``; then a real bench (cpu_detector, tiny sizes)
run with its OpenCV baseline made missing. No timing is asserted: a bench reports numbers, it
never fails on one."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bench.common import EXIT_BASELINE_NOT_RUN, Direction, Report, Target, percentile, ratio
from helpers import REPO, run_examples

# Every bench program (bench/gpu/torch_eager.py is the kernel's baseline, a script of its own).
BENCHES = sorted(
    ".".join(p.relative_to(REPO).with_suffix("").parts)
    for p in [*(REPO / "bench").glob("*.py"), *(REPO / "bench" / "gpu").glob("*.py")]
    if p.stem not in ("__init__", "common", "torch_eager", "rtdetr_r50")  # the last: a model maker
)


def test_percentile_is_teebus_rounded_rank():
    # openral_base's own cases (crates/base/src/lib.rs), q in 0..1.
    assert math.isnan(percentile([], 0.5))
    assert percentile([7.0], 0.99) == 7.0
    v = [float(i) for i in range(1, 101)]
    assert percentile(v, 0.5) == 51.0  # rank 49.5 rounds up
    assert percentile(v, 0.99) == 99.0
    assert percentile(v, 1.0) == 100.0
    assert percentile(v, 2.0) == 100.0
    # Rank 2.5: half away from zero gives the 4th sample; Python's round (half to even) the 3rd.
    assert percentile([6.0, 5.0, 4.0, 3.0, 2.0, 1.0], 0.5) == 4.0
    assert percentile([1.0, 2.0, 3.0, 4.0], 0.5) == 3.0  # rank 1.5


@given(
    st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=300),
    st.floats(min_value=0.0, max_value=1.0),
)
def test_percentile_rounds_the_rank_half_away_from_zero(values: list[float], q: float):
    # Rust's f64::round on the same double rank, computed exactly in decimal.
    rank = (len(values) - 1) * q
    i = int(Decimal(rank).quantize(Decimal(1), rounding=ROUND_HALF_UP))
    assert percentile(values, q) == sorted(values)[i]


def test_docstring_examples_run():
    run_examples("bench.common")


@pytest.mark.parametrize(
    ("measured", "direction", "threshold", "verdict"),
    [
        (0.9, "<", 1.0, "met"),
        (1.0, "<", 1.0, "NOT MET"),
        (1.0, "<=", 1.0, "met"),
        (1.2, "<=", 1.0, "NOT MET"),
        (1.3, ">=", 1.3, "met"),
        (1.2, ">=", 1.3, "NOT MET"),
        (1.0, ">", 1.0, "NOT MET"),
        (0, "<=", 0, "met"),  # 0 policy gaps
        (1, "<=", 0, "NOT MET"),
        (None, "<=", 1.0, "not measured"),
        (float("nan"), ">=", 1.0, "not measured"),
    ],
)
def test_target_verdicts(
    measured: float | None, direction: Direction, threshold: float, verdict: str
):
    t = Target("figure", measured, threshold, direction)
    assert t.verdict == verdict
    assert t.line().endswith(f"→ {verdict}")
    assert t.as_json()["verdict"] == verdict


def test_a_target_line_names_the_number_and_the_threshold():
    line = Target("throughput ours ÷ baseline", 1.2, 1.3, ">=", "x").line()
    assert line == "throughput ours ÷ baseline: 1.2x (target ≥ 1.3x) → NOT MET"
    assert Target("p99", None, 1.0, "<", " ms").line() == "p99: - (target < 1 ms) → not measured"
    with pytest.raises(ValueError, match="direction"):
        Target("p99", 1.0, 1.0, "=<")  # type: ignore[arg-type]


def test_ratio_of_an_empty_window_is_not_measured():
    assert ratio(37.5, 30.0) == 1.25
    assert ratio(0.0, 30.0) is None  # teebus's p99 of a window without two buffers
    assert ratio(30.0, 0.0) is None
    assert ratio(float("nan"), 30.0) is None


def _report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, no_baseline: bool
) -> tuple[Report, int]:
    monkeypatch.setenv("OPENRAL_BENCH_OUT", str(tmp_path))
    rep = Report("mechanism", no_baseline=no_baseline)
    assert rep.baseline("in process")
    assert not rep.baseline("the Python way", "opencv-python-headless not installed")
    rep.table("throughput", ["metric", "value"], [["ours", 1.0], ["baseline", None]])
    rep.table("in-process only", ["metric", "value"], [["ours", 1.0]], of=["in process"])
    rep.target("throughput ours ÷ baseline", None, 1.3, ">=", "x")
    rep.target("overhead", 12.5, 10.0, "<=", " %")
    return rep, rep.finish({"ours": 1.0})


def test_a_missing_baseline_leads_the_titles_and_fails_the_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
):
    _, status = _report(tmp_path, monkeypatch, no_baseline=False)
    out, err = capsys.readouterr()
    why = "BASELINE NOT RUN: the Python way: opencv-python-headless not installed"
    assert f"{why} — throughput\n" in out
    assert "\nin-process only\n" in out  # a table of baselines that ran says nothing
    assert f"{why} — mechanism: targets\n" in out
    assert "throughput ours ÷ baseline: - (target ≥ 1.3x) → not measured" in out
    assert "overhead: 12.5 % (target ≤ 10 %) → NOT MET" in out
    assert status == EXIT_BASELINE_NOT_RUN != 0
    assert "--no-baseline" in err
    data = json.loads((tmp_path / "mechanism.json").read_text())
    assert data["ours"] == 1.0 and "machine" in data
    assert data["baselines"] == [
        {"name": "in process", "ran": True, "missing": None},
        {"name": "the Python way", "ran": False, "missing": "opencv-python-headless not installed"},
    ]
    assert [(t["label"], t["measured"], t["verdict"]) for t in data["targets"]] == [
        ("throughput ours ÷ baseline", None, "not measured"),
        ("overhead", 12.5, "NOT MET"),
    ]


def test_no_baseline_accepts_it_and_still_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
):
    _, status = _report(tmp_path, monkeypatch, no_baseline=True)
    out, _ = capsys.readouterr()
    assert status == 0
    assert "BASELINE NOT RUN: the Python way" in out


def test_with_every_baseline_run_the_titles_are_plain_and_it_exits_0(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
):
    monkeypatch.setenv("OPENRAL_BENCH_OUT", str(tmp_path))
    rep = Report("plain")
    rep.baseline("in process")
    rep.table("doors", ["door"], [["mcp"]])
    rep.target("door p99 over in-process", 4.0, 5.0, "<=", " ms")
    assert rep.finish({}) == 0
    out, _ = capsys.readouterr()
    assert "BASELINE NOT RUN" not in out
    assert "door p99 over in-process: 4 ms (target ≤ 5 ms) → met" in out


@pytest.mark.slow
@pytest.mark.parametrize("bench", BENCHES)
def test_every_bench_takes_no_baseline(bench: str):
    out = subprocess.run(
        [sys.executable, "-m", bench, "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert "--no-baseline" in out.stdout


def _cpu_detector_without_opencv(tmp_path: Path, *flags: str) -> subprocess.CompletedProcess[str]:
    """bench.cpu_detector at tiny sizes in a process where ``import cv2`` fails (as without
    the bench extra)."""
    code = (
        "import runpy, sys; sys.modules['cv2'] = None\n"
        "runpy.run_module('bench.cpu_detector', run_name='__main__', alter_sys=True)\n"
    )
    return subprocess.run(
        [sys.executable, "-c", code, "--frames", "3", "--window", "0.2", *flags],
        cwd=REPO,
        env={**os.environ, "OPENRAL_BENCH_OUT": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=240,
    )


@pytest.mark.slow
def test_a_bench_without_its_baseline_says_so_and_fails_unless_told(tmp_path: Path):
    run = _cpu_detector_without_opencv(tmp_path)
    assert run.returncode == EXIT_BASELINE_NOT_RUN, run.stderr
    title = (
        "BASELINE NOT RUN: onnxruntime Python API + OpenCV + numpy: opencv-python-headless not "
        "installed (make bench installs it) — CPU detector"
    )
    assert title in run.stdout
    assert "throughput ours ÷ baseline (p50): - (target ≥ 1.3x) → not measured" in run.stdout
    data = json.loads((tmp_path / "cpu_detector.json").read_text())
    assert data["baselines"][0]["ran"] is False
    verdicts = {t["label"]: t["verdict"] for t in data["targets"]}
    assert verdicts["throughput ours ÷ baseline (p50)"] == "not measured"
    # Ours ran: its own targets have a verdict from a number.
    assert verdicts["our overhead beyond session.run (p50)"] in ("met", "NOT MET")

    told = _cpu_detector_without_opencv(tmp_path, "--no-baseline")
    assert told.returncode == 0, told.stderr
    assert title in told.stdout

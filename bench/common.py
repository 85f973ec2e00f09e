"""Helpers shared by the benchmarks: percentiles, tables, JSON output, machine description, and
each run's verdicts (its baselines and its targets, :class:`Report`).

A bench declares what it compares against and what it aims for, then finishes through its
report::

    args = arg_parser(__doc__).parse_args()      # every bench takes --no-baseline
    rep = Report.of("cpu_detector", args)
    if rep.baseline("Python + OpenCV", missing=None if cv2 else "opencv-python-headless absent"):
        ...                                      # run it
    rep.table("CPU detector", ["metric", "value"], rows)  # led by BASELINE NOT RUN: <why>
    rep.target("overhead beyond session.run", res["overhead_pct"], 10.0, "<=", unit=" %")
    return rep.finish(res)                       # verdicts printed, JSON written, exit status

A baseline that could not run is said in the title of every table compared against it (all, by
default) and makes the exit status :data:`EXIT_BASELINE_NOT_RUN` unless ``--no-baseline`` was
given; a target that is not met never does (a benchmark reports a wall-clock number, it does not
fail on one).
"""

from __future__ import annotations

import argparse
import json
import math
import operator
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Collection
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from rich.console import Console
from rich.measure import Measurement
from rich.table import Table

from openral import _native
from openral.detectors import OnnxCpuDetector, build_manifest_detector
from openral.skills import SkillRegistry

# Read when each file is written (not at import), so a caller may move it: OPENRAL_BENCH_OUT.
DEFAULT_OUT = Path(__file__).parent / "out"

# The exit status of a bench whose baseline did not run (without --no-baseline); 1 and 2 are
# Python's own (an exception, argparse's usage error).
EXIT_BASELINE_NOT_RUN = 3

NOT_RUN = "BASELINE NOT RUN"


def percentile(values: list[float], q: float) -> float:
    """The ``q``-th quantile (0..1) of ``values``: openral's one percentile (teebus's rule, the
    sample at the rank ``q * (n - 1)`` rounded half away from zero, through the binding), so a
    bench's p99 and a bus's ``LegStats`` p99 are the same statistic; NaN for no values.

    >>> percentile([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 0.5)  # rank 2.5 → 3
    4.0
    >>> percentile([float(i) for i in range(1, 101)], 0.99)
    99.0
    """
    got = _native.percentile(values, q)
    return float("nan") if got is None else got


def summary(values: list[float]) -> dict[str, float]:
    """n / p50 / p99 / mean / max of a sample (percentiles by :func:`percentile`)."""
    return {
        "n": len(values),
        "p50": percentile(values, 0.50),
        "p99": percentile(values, 0.99),
        "mean": statistics.fmean(values) if values else float("nan"),
        "max": max(values) if values else float("nan"),
    }


def ratio(num: float | None, den: float | None) -> float | None:
    """``num ÷ den`` of two figures of a run (a p99, a CPU time per frame), or None (not
    measured) where either is None, 0 or NaN: teebus reports 0 for a window without two
    buffers.

    >>> ratio(37.6, 33.6) is not None, ratio(0.0, 33.6)
    (True, None)
    """
    if num is None or den is None or not (num > 0 and den > 0):  # NaN compares false
        return None
    return num / den


def shown(value: float | None, spec: str = ".3f") -> str:
    """A figure as printed, ``-`` where it was not measured (None or NaN).

    >>> shown(1.23456), shown(None), shown(2.0, ".1f")
    ('1.235', '-', '2.0')
    """
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, spec)


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    return {
        "host": platform.node(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "when": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def write_json(name: str, data: dict[str, Any]) -> Path:
    """Writes ``<name>.json`` into ``OPENRAL_BENCH_OUT`` (default ``bench/out/``); its path."""
    out = Path(os.environ.get("OPENRAL_BENCH_OUT", DEFAULT_OUT))
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    path.write_text(json.dumps({"machine": machine(), **data}, indent=2, default=str))
    return path


def table(title: str, columns: list[str], rows: list[list[Any]]) -> None:
    """Prints ``title`` on a line of its own (whole, however narrow the table) and a rich table
    under it: floats to three decimals, ``-`` for a figure not measured; into a file or pipe (a
    log) at the table's full width, not cut to 80 columns."""
    console = Console()
    t = Table()
    for c in columns:
        t.add_column(c, justify="left" if c == columns[0] else "right")
    for r in rows:
        t.add_row(*[shown(v) if v is None or isinstance(v, float) else str(v) for v in r])
    if not console.is_terminal:
        wide = Measurement.get(console, console.options.update(max_width=10_000), t).maximum
        console = Console(width=max(console.width, wide))
    print(title, flush=True)
    console.print(t)


def cpu_nanodet() -> OnnxCpuDetector:
    """The bundled NanoDet skill's detector on the CPU tier, the one the CPU benches measure."""
    det = build_manifest_detector(SkillRegistry.default().get("nanodet-coco"))
    assert isinstance(det, OnnxCpuDetector)
    return det


def arg_parser(description: str | None = None) -> argparse.ArgumentParser:
    """An argument parser with the flags every bench takes (``--no-baseline``)."""
    ap = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--no-baseline",
        action="store_true",
        help="exit 0 even where a baseline could not run (its tables still say so)",
    )
    return ap


Direction = Literal["<", "<=", ">", ">="]
_HOLDS: dict[str, Callable[[float, float], bool]] = {
    "<": operator.lt,
    "<=": operator.le,
    ">": operator.gt,
    ">=": operator.ge,
}
_SHOWN = {"<": "<", "<=": "≤", ">": ">", ">=": "≥"}


@dataclass(frozen=True)
class Baseline:
    """What a bench compares against, measured in the same run; ``missing`` says why it did not
    run (None: it ran)."""

    name: str
    missing: str | None = None


@dataclass(frozen=True)
class Target:
    """A figure the bench aims for: ``measured`` against ``threshold`` in ``direction``
    (``measured <= threshold`` for ``"<="``); ``measured`` None (or NaN) is not measured."""

    label: str
    measured: float | None
    threshold: float
    direction: Direction
    unit: str = ""

    def __post_init__(self) -> None:
        if self.direction not in _HOLDS:
            raise ValueError(f"direction {self.direction!r}: one of {', '.join(_HOLDS)}")

    @property
    def verdict(self) -> Literal["met", "NOT MET", "not measured"]:
        """``met``, ``NOT MET`` or ``not measured``."""
        if self.measured is None or math.isnan(self.measured):
            return "not measured"
        return "met" if _HOLDS[self.direction](self.measured, self.threshold) else "NOT MET"

    def line(self) -> str:
        """One line: label, the number, the threshold, the verdict."""
        got = "-" if self.verdict == "not measured" else f"{shown(self.measured, '.4g')}{self.unit}"
        want = f"{_SHOWN[self.direction]} {self.threshold:g}{self.unit}"
        return f"{self.label}: {got} (target {want}) → {self.verdict}"

    def as_json(self) -> dict[str, Any]:
        """The target with its verdict, for the bench's JSON."""
        return {**asdict(self), "verdict": self.verdict}


@dataclass
class Report:
    """One bench run's baselines and targets; :meth:`finish` prints them, writes the JSON and
    returns the exit status.

    Args:
        name: The JSON file's name (``bench/out/<name>.json``).
        no_baseline: ``--no-baseline`` was given: a missing baseline is said, not fatal.
    """

    name: str
    no_baseline: bool = False
    baselines: list[Baseline] = field(default_factory=list)
    targets: list[Target] = field(default_factory=list)

    @classmethod
    def of(cls, name: str, args: argparse.Namespace) -> Report:
        """The report of a bench whose arguments came from :func:`arg_parser`."""
        return cls(name, no_baseline=bool(args.no_baseline))

    def baseline(self, name: str, missing: str | None = None) -> bool:
        """Declares a baseline (``missing``: why it cannot run); whether it is to be run."""
        self.baselines.append(Baseline(name, missing))
        return missing is None

    def target(
        self,
        label: str,
        measured: float | None,
        threshold: float,
        direction: Direction,
        unit: str = "",
    ) -> Target:
        """Declares a target with what was measured for it (None: not measured)."""
        t = Target(label, measured, threshold, direction, unit)
        self.targets.append(t)
        return t

    @property
    def missing(self) -> list[Baseline]:
        """The baselines that did not run."""
        return [b for b in self.baselines if b.missing is not None]

    def title(self, title: str, of: Collection[str] | None = None) -> str:
        """``title``, led by ``BASELINE NOT RUN: <why>`` while a baseline (of those named in
        ``of``, default all) is missing."""
        missing = [b for b in self.missing if of is None or b.name in of]
        if not missing:
            return title
        why = "; ".join(f"{b.name}: {b.missing}" for b in missing)
        return f"{NOT_RUN}: {why} — {title}"

    def table(
        self,
        title: str,
        columns: list[str],
        rows: list[list[Any]],
        of: Collection[str] | None = None,
    ) -> None:
        """:func:`table` with :meth:`title`: ``of`` names the baselines the table compares
        against (default all declared)."""
        table(self.title(title, of), columns, rows)

    def finish(self, data: dict[str, Any]) -> int:
        """Prints the targets' verdicts, writes ``data`` with ``baselines`` and ``targets`` as
        JSON, and returns the exit status: :data:`EXIT_BASELINE_NOT_RUN` while a baseline is
        missing and ``--no-baseline`` was not given, else 0."""
        if self.targets:
            print(self.title(f"{self.name}: targets"))
            for t in self.targets:
                print(f"  {t.line()}")
        path = write_json(
            self.name,
            {
                **data,
                "baselines": [
                    {"name": b.name, "ran": b.missing is None, "missing": b.missing}
                    for b in self.baselines
                ],
                "targets": [t.as_json() for t in self.targets],
            },
        )
        print(f"JSON: {path}")
        if not self.missing:
            return 0
        why = "; ".join(f"{b.name}: {b.missing}" for b in self.missing)
        if self.no_baseline:
            print(f"{NOT_RUN} ({why}); --no-baseline given: exit status 0", file=sys.stderr)
            return 0
        print(
            f"{NOT_RUN} ({why}): exit status {EXIT_BASELINE_NOT_RUN} (--no-baseline accepts it)",
            file=sys.stderr,
        )
        return EXIT_BASELINE_NOT_RUN

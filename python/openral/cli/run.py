"""``openral run``: the main job — a camera bus on a source, shown live in the console."""

from __future__ import annotations

import time
from typing import Annotated

import typer
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table

from openral.bus import CameraBus, Source

__all__ = ["run"]


def _legs_table(bus: CameraBus, elapsed: float) -> Table:
    t = Table(title=f"{bus.source.describe()}  ·  {elapsed:5.1f} s  ·  state {bus.state}")
    for col in ("leg", "received", "gaps", "fps", "p99 inter-arrival ms", "max ms"):
        t.add_column(col, justify="right" if col != "leg" else "left")
    for leg in (bus.policy, bus.observability):
        s = leg.stats()
        t.add_row(leg.name, str(s.received), str(s.gaps), f"{s.fps:.1f}",
                  f"{s.p99_interarrival_ms:.2f}", f"{s.max_interarrival_ms:.2f}")
    return t


def run(
    source: Annotated[str, typer.Option(help="default, test[:WxH@FPS], v4l2:DEV, images:DIR[@FPS], "
                                        "a URI or a file")] = "default",
    duration: Annotated[float, typer.Option(help="Seconds to run (0: until Ctrl-C)")] = 0.0,
    sensor_id: Annotated[str, typer.Option(help="Camera identifier")] = "cam0",
) -> None:
    """Run the camera bus on a source and show live per-leg stats."""
    console = Console()
    src = Source.parse(source)
    bus = CameraBus(src, sensor_id=sensor_id)
    t0 = time.monotonic()
    with bus, Live(console=console, refresh_per_second=4) as live:
        try:
            while duration <= 0 or time.monotonic() - t0 < duration:
                for e in bus.events():
                    console.print(f"[yellow]{e.kind}[/yellow] {e.message}")
                live.update(Group(_legs_table(bus, time.monotonic() - t0)))
                time.sleep(0.25)
        except KeyboardInterrupt:
            pass
    console.print(f"done: {bus.policy.stats()}")

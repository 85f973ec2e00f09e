"""``openral doctor --config robot.yaml``: the robot file checked, then each camera started.

Each camera gets a bus of its own for a moment: whether it starts, the size and rate its frames
come at, and its calibration. A problem in the file is printed with its key and line and ends
the command with ``invalid_robot_file``; a camera that does not start ends it with that
camera's own code, after every camera was tried.
"""

from __future__ import annotations

import time
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from openral.bus import CameraBus
from openral.cli.report import CliError
from openral.errors import OpenralError, RobotConfigError
from openral.schemas.robot import CameraConfig, load_robot

__all__ = ["check_robot"]

#: How long each camera is watched, s, and how long its start may take.
WATCH_S = 1.0
START_TIMEOUT_S = 5.0


def _check_camera(cam: CameraConfig) -> tuple[list[str], OpenralError | None]:
    """The table row of one camera, and its error if it fails."""
    try:
        calib = cam.load_calibration()
        with CameraBus(
            cam.source_spec(), cam.sensor_id, memory=cam.memory, start_timeout=START_TIMEOUT_S
        ) as bus:
            bus.policy.reset_stats()
            time.sleep(WATCH_S)
            frame = bus.policy.latest(timeout=1.0)
            stats = bus.policy.stats()
            size = "?" if frame is None else f"{frame.width}x{frame.height}"
            calibrated = "none" if calib is None else f"{calib.width}x{calib.height}"
            row = [bus.source_description, "[green]starts[/green]", size, f"{stats.fps:.1f}"]
            return [*row, calibrated], None
    except OpenralError as e:
        return [cam.source, f"[red]{escape(str(e))}[/red]", "-", "-", "-"], e


def check_robot(console: Console, path: Path) -> None:
    """Prints the robot file's cameras as each one runs.

    Raises:
        CliError: The file is invalid (``invalid_robot_file``), or a camera does not start
            (the first failing camera's code).
    """
    try:
        robot = load_robot(path)
    except RobotConfigError as e:
        for p in e.errors:
            console.print(f"[red]{escape(str(p))}[/red]")
        raise CliError(f"{e.path}: {len(e.errors)} problem(s)", code=e.code) from None
    t = Table(
        "camera", "source", "starts", "size", "fps", "calibration",
        title=f"robot {robot.name} ({path}) · default camera {robot.default}",
    )  # fmt: skip
    first: tuple[str, OpenralError] | None = None
    for cam in robot.cameras:
        row, err = _check_camera(cam)
        t.add_row(cam.sensor_id, *row)
        if err is not None and first is None:
            first = (cam.sensor_id, err)
    console.print(t)
    if first is not None:
        name, err = first
        raise CliError(f"camera {name} does not start: {err}", code=err.code)

"""What ``openral run`` and ``openral mcp`` share: the camera and skill options, opened."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from openral.bus import CameraBus, Source
from openral.errors import OpenralError, ToolCallError
from openral.schemas import load_manifest
from openral.skills import SkillRegistry
from openral.skills.runner import DEFAULT_IDLE_RELEASE_S

__all__ = [
    "DEFAULT_IDLE_RELEASE_S",
    "AllowNoncommercialOpt",
    "CliError",
    "ConfOpt",
    "IdleReleaseOpt",
    "MaxFpsOpt",
    "MemoryOpt",
    "QueryOpt",
    "SensorIdOpt",
    "SkillOpt",
    "SourceOpt",
    "cli_goal",
    "explain",
    "fail",
    "open_bus",
    "resolve_skill",
]

# The options `openral run` and `openral mcp` share, defined once.
SourceOpt = Annotated[
    str,
    typer.Option(help="default, test[:WxH@FPS], v4l2:DEV, images:DIR[@FPS], a URI or a file"),
]
SensorIdOpt = Annotated[str, typer.Option(help="Camera identifier")]
MemoryOpt = Annotated[
    str, typer.Option(help="What the camera tee carries: system, or cuda (GPU zero-copy tier)")
]
SkillOpt = Annotated[
    str | None,
    typer.Option(
        "--skill",
        "--detector",
        help="A detector skill (name, or a path to a skill folder / rskill.yaml)",
    ),
]
QueryOpt = Annotated[
    str | None, typer.Option(help="What an open-vocabulary skill looks for at first")
]
ConfOpt = Annotated[float | None, typer.Option(help="Score threshold (0..1) for the skill")]
MaxFpsOpt = Annotated[float | None, typer.Option(help="Frames per second fed to the skill")]
AllowNoncommercialOpt = Annotated[
    bool,
    typer.Option("--allow-noncommercial", help="Allow skills whose weights forbid commercial use"),
]
IdleReleaseOpt = Annotated[
    float,
    typer.Option(help="Seconds a stopped skill's detector is kept loaded (0: release at once)"),
]

# Goal keys as the command line names them.
_FLAGS = {
    "goal_params_json.query": "--query",
    "goal_params_json.score_threshold": "--conf",
    "goal_params_json.max_fps": "--max-fps",
}


class CliError(Exception):
    """A command-line mistake or failure: printed in red, exit code ``code``."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


def resolve_skill(registry: SkillRegistry, skill: str) -> tuple[SkillRegistry, str]:
    """``skill`` as a registered name, or a skill folder / rskill.yaml added to the registry."""
    if not Path(skill).exists():
        return registry, skill
    m = load_manifest(Path(skill))
    return SkillRegistry.from_dirs([*registry.dirs, m.skill_dir.parent]), m.name


def cli_goal(query: str | None, conf: float | None, max_fps: float | None) -> dict[str, Any]:
    """The first activation's goal from ``--query``, ``--conf`` and ``--max-fps``."""
    goal: dict[str, Any] = {}
    if query is not None:
        goal["query"] = query
    if conf is not None:
        goal["score_threshold"] = conf
    if max_fps is not None:
        goal["max_fps"] = max_fps
    return goal


def explain(e: OpenralError) -> str:
    """An error's message with goal keys named as the command-line flags that set them."""
    text = str(e)
    if isinstance(e, ToolCallError) or isinstance(e.__cause__, ToolCallError):
        for key, flag in _FLAGS.items():
            text = text.replace(key, flag)
    return text


def open_bus(source: str, sensor_id: str, memory: str, hold_replay: bool = False) -> CameraBus:
    """A started camera bus from the ``--source``, ``--sensor-id`` and ``--memory`` options.
    ``hold_replay``: a recording waits before its first frame for
    :meth:`CameraBus.resume_replay` (once the detector is attached).

    Raises:
        CliError: A bad option, or the camera does not start (exit code 1).
    """
    if memory not in ("system", "cuda"):
        raise CliError(f"--memory {memory}: one of: system, cuda")
    try:
        src = Source.parse(source)
        if hold_replay and src.kind == "mcap":
            src = dataclasses.replace(src, params={**src.params, "start_paused": True})
        bus = CameraBus(
            src,
            sensor_id=sensor_id,
            memory="cuda" if memory == "cuda" else "system",
        )
        bus.start()
    except OpenralError as e:
        raise CliError(f"cannot start the camera: {e}", code=1) from None
    return bus


def fail(console: Console, e: CliError) -> int:
    """Prints ``e`` and returns its exit code."""
    console.print(f"[red]{escape(str(e))}[/red]")
    return e.code

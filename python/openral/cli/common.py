"""What ``openral run`` and ``openral mcp`` share: the camera, skill and HTTP door options."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Any

import typer

from openral.bus import CameraBus, Source
from openral.cli.report import CliError, explain
from openral.errors import OpenralError, RobotConfigError
from openral.schemas import load_manifest
from openral.schemas.robot import RobotConfig, load_robot
from openral.skills import SkillRegistry
from openral.skills.runner import DEFAULT_IDLE_RELEASE_S

__all__ = [
    "DEFAULT_IDLE_RELEASE_S",
    "AllowNoncommercialOpt",
    "CliError",
    "ConfOpt",
    "ConfigOpt",
    "DoorOptions",
    "IdleReleaseOpt",
    "MaxFpsOpt",
    "MemoryOpt",
    "QueryOpt",
    "SensorIdOpt",
    "SkillOpt",
    "SourceOpt",
    "TokenOpt",
    "ToolBurstOpt",
    "ToolRateOpt",
    "cli_goal",
    "door_options",
    "explain",
    "open_bus",
    "resolve_skill",
    "robot_from_options",
]

# The options `openral run` and `openral mcp` share, defined once.
SourceOpt = Annotated[
    str,
    typer.Option(help="default, test[:WxH@FPS], v4l2:DEV, images:DIR[@FPS], a URI or a file"),
]
ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="A robot file (YAML) listing the cameras; see robots/"),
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
# The HTTP doors' options (openral.httpdoor holds their defaults: it needs starlette, an extra).
TokenOpt = Annotated[
    str | None,
    typer.Option(
        help="The token every request to the HTTP door must carry (default: $OPENRAL_TOKEN; "
        "made and printed when the address is not loopback)",
    ),
]
ToolRateOpt = Annotated[
    float | None,
    typer.Option(help="Tool calls a second one client may make over HTTP (default 10)"),
]
ToolBurstOpt = Annotated[
    int | None,
    typer.Option(help="Tool calls one client may make at once over HTTP (default 20)"),
]


@dataclasses.dataclass(frozen=True)
class DoorOptions:
    """An HTTP door's options, checked (:func:`door_options`).

    Attributes:
        host: The address to listen on.
        port: The port (0: any free one).
        token: The token requests must carry; ``None`` on loopback without one.
        token_made: Whether the token was made here (so it must be printed).
        tool_rate: Tool calls a second per client.
        tool_burst: Tool calls at once per client.
    """

    host: str
    port: int
    token: str | None
    token_made: bool
    tool_rate: float
    tool_burst: int

    def token_line(self) -> str | None:
        """What to print about the token at start (``None``: nothing)."""
        if not self.token_made:
            return None
        return (
            f"token (made for this run; send Authorization: Bearer TOKEN, or open the page with "
            f"?token=TOKEN): {self.token}"
        )


def door_options(
    address: str,
    option: str,
    token: str | None,
    tool_rate: float | None,
    tool_burst: int | None,
) -> DoorOptions:
    """The options of the HTTP door ``option`` (``--serve``, ``--http``) at ``address``.

    Raises:
        CliError: A bad address (``bad_address``), a weak token (``weak_token``), a rate or
            burst out of range (``bad_option``).
    """
    from openral.httpdoor import (
        DEFAULT_TOOL_BURST,
        DEFAULT_TOOL_RATE,
        ToolRateLimit,
        parse_address,
        resolve_token,
    )

    try:
        host, port = parse_address(address, option)
        secret, made = resolve_token(host, token)
    except OpenralError as e:
        raise CliError(explain(e), code=e.code) from None
    rate = DEFAULT_TOOL_RATE if tool_rate is None else tool_rate
    burst = DEFAULT_TOOL_BURST if tool_burst is None else tool_burst
    try:
        ToolRateLimit(rate, burst)
    except OpenralError as e:
        raise CliError(f"--tool-rate {rate:g} --tool-burst {burst}: {e}") from None
    return DoorOptions(host, port, secret, made, rate, burst)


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


def open_bus(source: str, sensor_id: str, memory: str, hold_replay: bool = False) -> CameraBus:
    """A started camera bus from the ``--source``, ``--sensor-id`` and ``--memory`` options.
    ``hold_replay``: a recording waits before its first frame for
    :meth:`CameraBus.resume_replay` (once the detector is attached).

    Raises:
        CliError: A bad option, or the camera does not start (with the code of why).
    """
    if memory not in ("system", "cuda"):
        raise CliError(f"--memory {memory}: one of: system, cuda")
    try:
        src = Source.parse(source)
        if hold_replay and src.kind == "mcap":
            src = src.with_start_paused(True)
        bus = CameraBus(
            src,
            sensor_id=sensor_id,
            memory="cuda" if memory == "cuda" else "system",
        )
        bus.start()
    except OpenralError as e:
        raise CliError(f"cannot start the camera: {e}", code=e.code) from None
    return bus


def robot_from_options(
    config: Path | None, sources: list[str], sensor_id: str, memory: str
) -> RobotConfig:
    """The robot ``openral run`` (and ``openral mcp --config``) runs: the robot file, the
    ``--source`` options, or the embedded default camera.

    Raises:
        CliError: Both given, a bad ``--memory``, or a robot file or source that is refused.
    """
    if memory not in ("system", "cuda"):
        raise CliError(f"--memory {memory}: one of: system, cuda")
    if config is not None and sources:
        raise CliError("--config and --source: give one (the robot file lists its sources)")
    try:
        if config is not None:
            return load_robot(config)
        return RobotConfig.from_options(sources or ["default"], sensor_id, memory)
    except RobotConfigError as e:
        raise CliError(f"{e}", code=e.code) from None
    except OpenralError as e:  # a --source that does not parse
        raise CliError(f"cannot start the camera: {e}", code=e.code) from None

"""``openral mcp``: the MCP server door — a robot's cameras and their skill runners, driven by an
LLM agent.

It takes the camera options of ``openral run`` (one camera: ``--source``, ``--sensor-id``,
``--memory``; several: ``--config`` with a robot file, a skill runner per camera behind every
tool, each call naming its ``camera`` or running on the default one) and serves the palette's
tools plus ``GetDetections`` / ``GetSkillStatus`` over stdio (for an agent that starts it as a
subprocess) or, with ``--http [HOST:]PORT``, streamable HTTP (on 127.0.0.1 unless a host is
named; any other address needs a token: ``--token``, ``$OPENRAL_TOKEN``, or one made and printed
at start). Logs go to stderr; stdout carries only the protocol. An error ends it with one line on
stderr and the code's exit status (:mod:`openral.cli.report`).
"""

from __future__ import annotations

import functools
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from openral.cli.common import (
    DEFAULT_IDLE_RELEASE_S,
    AllowNoncommercialOpt,
    CliError,
    ConfigOpt,
    ConfOpt,
    DoorOptions,
    IdleReleaseOpt,
    MaxFpsOpt,
    MemoryOpt,
    QueryOpt,
    SensorIdOpt,
    SkillOpt,
    SourceOpt,
    TokenOpt,
    ToolBurstOpt,
    ToolRateOpt,
    cli_goal,
    door_options,
    open_bus,
    resolve_skill,
    robot_from_options,
)
from openral.cli.report import explain
from openral.detectors import JsonlSink
from openral.errors import OpenralError
from openral.robot import Robot
from openral.schemas.robot import RobotConfig
from openral.skills import SkillRegistry, SkillRouter, SkillRunner

if TYPE_CHECKING:
    from openral.skills.doors import PlannerTools

__all__ = ["mcp"]


def mcp(
    source: SourceOpt = "default",
    config: ConfigOpt = None,
    skill: SkillOpt = None,
    query: QueryOpt = None,
    conf: ConfOpt = None,
    max_fps: MaxFpsOpt = None,
    sensor_id: SensorIdOpt = "cam0",
    memory: MemoryOpt = "system",
    allow_noncommercial: AllowNoncommercialOpt = False,
    idle_release_s: IdleReleaseOpt = DEFAULT_IDLE_RELEASE_S,
    jsonl: Annotated[
        Path | None, typer.Option(help="Also append every result to this JSON-lines file")
    ] = None,
    http: Annotated[
        str | None,
        typer.Option(
            metavar="[HOST:]PORT",
            help="Serve streamable HTTP on this address (not stdio); HOST defaults to 127.0.0.1",
        ),
    ] = None,
    token: TokenOpt = None,
    tool_rate: ToolRateOpt = None,
    tool_burst: ToolBurstOpt = None,
    log_level: Annotated[str, typer.Option(help="Log level on stderr")] = "WARNING",
) -> None:
    """Serve the skill runners of the cameras to an LLM agent over the Model Context Protocol.

    One camera (--source) or a robot file's cameras (--config FILE).
    """
    try:
        from openral.mcp import serve_http, serve_stdio
    except ImportError as e:
        raise CliError(
            f"openral mcp needs the mcp extra: pip install 'openral[mcp]' ({e})",
            code="extra_missing",
        ) from None
    door = door_options(http, "--http", token, tool_rate, tool_burst) if http is not None else None
    if log_level.upper() not in logging.getLevelNamesMapping():
        raise CliError(f"--log-level {log_level}: one of DEBUG, INFO, WARNING, ERROR")
    logging.basicConfig(level=log_level.upper(), stream=sys.stderr)
    robot = None
    if config is not None:
        given = [source] if source != "default" else []
        robot = robot_from_options(config, given, sensor_id, memory)
    registry = SkillRegistry.default()
    if skill is not None:
        registry, skill = resolve_skill(registry, skill)
    try:
        sink = JsonlSink(jsonl) if jsonl is not None else None
    except OSError as e:
        raise CliError(f"--jsonl {jsonl}: {e}", code="cannot_write") from None
    setup = _Setup(
        registry,
        sink,
        skill,
        {"query": query, "conf": conf, "max_fps": max_fps},
        {"allow_noncommercial": allow_noncommercial, "idle_release_s": idle_release_s},
        (source, sensor_id, memory),
        robot,
    )
    if door is None:
        serve_stdio(setup)
        return
    serve_http(
        setup,
        door.port,
        host=door.host,
        token=door.token,
        tool_rate=door.tool_rate,
        tool_burst=door.tool_burst,
        on_listening=functools.partial(_listening, door),
    )


def _listening(door: DoorOptions, url: str) -> None:
    print(f"MCP over streamable HTTP at {url}", file=sys.stderr, flush=True)
    if door.token_line() is not None:
        print(door.token_line(), file=sys.stderr, flush=True)


@dataclass
class _Setup:
    """Builds the tools inside the transport (:data:`openral.mcp.server.Setup`): one camera's
    bus and runner, or the robot file's cameras and a router; the CLI's skill activated on the
    default camera."""

    registry: SkillRegistry
    sink: JsonlSink | None
    skill: str | None
    goal: dict[str, Any]  # --query, --conf, --max-fps
    options: dict[str, Any]  # the runners' allow_noncommercial and idle_release_s
    camera: tuple[str, str, str]  # --source, --sensor-id, --memory
    robot: RobotConfig | None

    def __call__(self) -> tuple[PlannerTools, Callable[[], None]]:
        from openral.skills.doors import PlannerTools

        closers: list[Callable[[], object]] = [self.sink.close] if self.sink is not None else []

        def teardown() -> None:
            for close in reversed(closers):
                close()

        try:
            runner = self._runners(closers)
            if self.skill is not None:
                try:
                    runner.activate(self.skill, goal=cli_goal(**self.goal))
                except OpenralError as e:
                    why = f"cannot activate {self.skill}: {explain(e)}"
                    raise CliError(why, code=e.code) from None
        except BaseException:
            teardown()
            raise
        return PlannerTools(runner, noncommercial_hint="--allow-noncommercial"), teardown

    def _runners(self, closers: list[Callable[[], object]]) -> SkillRunner | SkillRouter:
        """The skill runner of the one camera, or the router over the robot's cameras; what
        it started goes on ``closers``."""
        sinks = [self.sink] if self.sink is not None else []
        if self.robot is None:
            bus = open_bus(*self.camera)
            closers.append(bus.stop)
            runner = SkillRunner(bus, self.registry, sinks, **self.options)
            closers.append(runner.close)
            return runner
        robot = Robot(self.robot)
        try:
            robot.start()
        except OpenralError as e:
            raise CliError(f"cannot start the camera: {e}", code=e.code) from None
        closers.append(robot.stop)
        router = SkillRouter(robot, self.registry, sinks, **self.options)
        closers.append(router.close)
        return router

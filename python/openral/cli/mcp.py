"""``openral mcp``: the MCP server door — a camera bus and a skill runner an LLM agent drives.

It takes the camera options of ``openral run`` and serves the palette's tools plus
``GetDetections`` / ``GetSkillStatus`` over stdio (for an agent that starts it as a subprocess)
or, with ``--http [HOST:]PORT``, streamable HTTP (on 127.0.0.1 unless a host is named; any other
address needs a token: ``--token``, ``$OPENRAL_TOKEN``, or one made and printed at start). Logs
go to stderr; stdout carries only the protocol. An error ends it with one line on stderr and the
code's exit status (:mod:`openral.cli.report`).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from openral.cli.common import (
    DEFAULT_IDLE_RELEASE_S,
    AllowNoncommercialOpt,
    CliError,
    ConfOpt,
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
)
from openral.cli.report import explain
from openral.detectors import JsonlSink
from openral.errors import OpenralError
from openral.skills import SkillRegistry, SkillRunner

if TYPE_CHECKING:
    from openral.skills.doors import PlannerTools

__all__ = ["mcp"]


def mcp(
    source: SourceOpt = "default",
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
    """Serve the skill runner to an LLM agent over the Model Context Protocol."""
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
    registry = SkillRegistry.default()
    if skill is not None:
        registry, skill = resolve_skill(registry, skill)

    try:
        sink = JsonlSink(jsonl) if jsonl is not None else None
    except OSError as e:
        raise CliError(f"--jsonl {jsonl}: {e}", code="cannot_write") from None

    setup_tools = partial(
        _open_tools,
        source=source,
        sensor_id=sensor_id,
        memory=memory,
        registry=registry,
        sink=sink,
        skill=skill,
        goal=(query, conf, max_fps),
        allow_noncommercial=allow_noncommercial,
        idle_release_s=idle_release_s,
    )

    def listening(url: str) -> None:
        print(f"MCP over streamable HTTP at {url}", file=sys.stderr, flush=True)
        if door is not None and door.token_line() is not None:
            print(door.token_line(), file=sys.stderr, flush=True)

    if door is None:
        serve_stdio(setup_tools)
    else:
        serve_http(
            setup_tools,
            door.port,
            host=door.host,
            token=door.token,
            tool_rate=door.tool_rate,
            tool_burst=door.tool_burst,
            on_listening=listening,
        )


def _open_tools(
    *,
    source: str,
    sensor_id: str,
    memory: str,
    registry: SkillRegistry,
    sink: JsonlSink | None,
    skill: str | None,
    goal: tuple[str | None, float | None, float | None],
    allow_noncommercial: bool,
    idle_release_s: float,
) -> tuple[PlannerTools, Callable[[], None]]:
    """The server's tools over a new bus and runner (``skill`` active with the ``--query``,
    ``--conf``, ``--max-fps`` goal), and their teardown; what was opened is closed again if a
    step fails."""
    from openral.skills.doors import PlannerTools

    try:
        bus = open_bus(source, sensor_id, memory)
    except OpenralError:
        if sink is not None:
            sink.close()
        raise
    try:
        runner = SkillRunner(
            bus,
            registry,
            [sink] if sink is not None else [],
            allow_noncommercial=allow_noncommercial,
            idle_release_s=idle_release_s,
        )
        if skill is not None:
            try:
                runner.activate(skill, goal=cli_goal(*goal))
            except OpenralError as e:
                runner.close()
                raise CliError(f"cannot activate {skill}: {explain(e)}", code=e.code) from None
    except OpenralError:
        bus.stop()
        if sink is not None:
            sink.close()
        raise

    def teardown() -> None:
        runner.close()
        bus.stop()
        if sink is not None:
            sink.close()

    return PlannerTools(runner, noncommercial_hint="--allow-noncommercial"), teardown

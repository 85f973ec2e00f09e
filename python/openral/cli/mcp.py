"""``openral mcp``: the MCP server door — a camera bus and a skill runner an LLM agent drives.

It takes the camera options of ``openral run`` and serves the palette's tools plus
``GetDetections`` / ``GetSkillStatus`` over stdio (for an agent that starts it as a subprocess)
or, with ``--http PORT``, streamable HTTP on 127.0.0.1. Logs go to stderr; stdout carries only
the protocol.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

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
    cli_goal,
    explain,
    fail,
    open_bus,
    resolve_skill,
)
from openral.detectors import JsonlSink
from openral.errors import OpenralError
from openral.skills import SkillRegistry, SkillRunner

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
        int | None,
        typer.Option(metavar="PORT", help="Serve streamable HTTP on 127.0.0.1:PORT (not stdio)"),
    ] = None,
    log_level: Annotated[str, typer.Option(help="Log level on stderr")] = "WARNING",
) -> None:
    """Serve the skill runner to an LLM agent over the Model Context Protocol."""
    err = Console(stderr=True)
    try:
        from openral.mcp import serve_http, serve_stdio
        from openral.skills.doors import PlannerTools
    except ImportError as e:
        err.print(f"[red]openral mcp needs the mcp extra:[/red] pip install 'openral[mcp]' ({e})")
        raise typer.Exit(2) from None
    if http is not None and not 0 < http < 65536:
        err.print(f"[red]--http {http}: a TCP port, 1..65535[/red]")
        raise typer.Exit(2)
    logging.basicConfig(level=log_level.upper(), stream=sys.stderr)
    registry = SkillRegistry.default()
    if skill is not None:
        registry, skill = resolve_skill(registry, skill)

    sink = JsonlSink(jsonl) if jsonl is not None else None

    def setup_tools() -> tuple[PlannerTools, Callable[[], None]]:
        bus = open_bus(source, sensor_id, memory)
        try:
            runner = SkillRunner(
                bus,
                registry,
                [sink] if sink is not None else [],
                allow_noncommercial=allow_noncommercial,
                idle_release_s=idle_release_s,
            )
            if skill is not None:
                runner.activate(skill, goal=cli_goal(query, conf, max_fps))
        except OpenralError:
            bus.stop()
            raise

        def teardown() -> None:
            runner.close()
            bus.stop()
            if sink is not None:
                sink.close()

        return PlannerTools(runner, noncommercial_hint="--allow-noncommercial"), teardown

    try:
        if http is None:
            serve_stdio(setup_tools)
        else:
            serve_http(setup_tools, http)
    except CliError as e:
        raise typer.Exit(fail(err, e)) from None
    except OpenralError as e:
        err.print(f"[red]openral mcp:[/red] {escape(explain(e))}")
        raise typer.Exit(1) from None

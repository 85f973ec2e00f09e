"""The MCP server over :class:`~openral.skills.doors.PlannerTools` (the official ``mcp`` SDK).

::

    MCP client ──stdio / streamable HTTP──► Server (low-level, mcp 2.x)
        tools/list       → the palette's tools + GetDetections, GetSkillStatus (same schemas)
        tools/call       → worker thread → PlannerTools.call → structured JSON (isError on failure)
        resources/read   → openral://skills, openral://status,
                           openral://cameras/<sensor_id> (each camera of a robot: its skill,
                           its bus, its last activations)

Tool handlers run the blocking runner calls on a worker thread, so the event loop keeps serving
(a second call, a cancel) while a detector loads. A bad call is a tool result with ``isError``
and the error object every door answers with (``code``, ``message``, ``fix``, ...), never a
protocol error or a crash. Over HTTP the door is guarded like the dashboard
(:mod:`openral.httpdoor`: a token off loopback, same-origin writes, bodies bounded before they are
read) and each client address gets at most its rate of tool calls (over it: code
``rate_limited`` with ``retry_after_s``). The low-level server is used because the
palette's JSON schemas are given, not derived from Python signatures; the SDK does not check
arguments against them, :meth:`~openral.skills.ToolPalette.parse_call` does.

While the stdio transport runs, the SDK points file descriptor 1 at stderr, so nothing the bus,
GStreamer or a detector prints can corrupt the protocol stream; :func:`serve_stdio` therefore
builds the bus inside it.
"""

from __future__ import annotations

import functools
import json
import logging
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import anyio
import anyio.to_thread
import mcp_types as types
from mcp.server import Server
from mcp.server.stdio import stdio_server
from mcp.shared.exceptions import MCPError

import openral
from openral.errors import OpenralError
from openral.httpdoor import (
    DEFAULT_TOOL_BURST,
    DEFAULT_TOOL_RATE,
    DoorGuard,
    ToolRateLimit,
    check_token,
    listen,
)
from openral.lifecycle import join_thread
from openral.skills.doors import PlannerTools, error_answer

__all__ = ["CAMERA_RESOURCE", "RESOURCES", "build_server", "serve_http", "serve_stdio"]

log = logging.getLogger("openral.mcp")

RESOURCES: dict[str, tuple[str, str]] = {
    "openral://skills": ("skills", "Every registered skill: offered or why not, tier, goal keys."),
    "openral://status": ("status", "The skill runner's and the camera's state, as GetSkillStatus."),
}
"""URI → (name, description) of the resources every server has."""

#: The URI of one camera's resource (a server over a robot's cameras has one per camera).
CAMERA_RESOURCE = "openral://cameras/{camera}"


def _json_result(data: dict[str, Any], ok: bool) -> types.CallToolResult:
    return types.CallToolResult(
        content=[types.TextContent(text=json.dumps(data))],
        structured_content=data,
        is_error=not ok,
    )


def _resources(tools: PlannerTools) -> dict[str, tuple[str, str]]:
    """URI → (name, description) of the resources of ``tools``: :data:`RESOURCES`, and one per
    camera of a robot."""
    out = dict(RESOURCES)
    if tools.router.lists_cameras:  # a robot's cameras, not one runner's
        for cam in tools.router.cameras:
            out[CAMERA_RESOURCE.format(camera=cam)] = (
                f"camera {cam}",
                f"Camera {cam}: its skill, its bus and its last activations.",
            )
    return out


def _reader(tools: PlannerTools, uri: str) -> Callable[[], dict[str, Any]]:
    """What reads the resource ``uri`` (one of :func:`_resources`)."""
    if uri == "openral://skills":
        return tools.skills
    if uri == "openral://status":
        return tools.status
    cam = uri.removeprefix(CAMERA_RESOURCE.format(camera=""))
    return functools.partial(tools.camera_status, cam)


def build_server(
    tools: PlannerTools, *, name: str = "openral", rate: ToolRateLimit | None = None
) -> Server[Any]:
    """The MCP server for ``tools`` (not yet serving: see :func:`serve_stdio`).

    Args:
        tools: The planner's tools.
        name: The server's name.
        rate: A :class:`~openral.httpdoor.ToolRateLimit` for calls that come over HTTP (a stdio
            client is the one process that started us: not limited).
    """

    def tool_list() -> list[types.Tool]:
        return [
            types.Tool(name=s.name, description=s.description, input_schema=s.parameters)
            for s in tools.specs()
        ]

    async def list_tools(ctx: Any, params: Any) -> types.ListToolsResult:
        return types.ListToolsResult(tools=await anyio.to_thread.run_sync(tool_list))

    async def call_tool(ctx: Any, params: types.CallToolRequestParams) -> types.CallToolResult:
        request = getattr(ctx, "request", None)
        client = getattr(request, "client", None)
        if rate is not None and client is not None:
            limited = rate.check(client.host)
            if limited is not None:
                error = {**error_answer(limited[0]), "retry_after_s": limited[1]}
                return _json_result({"ok": False, "tool": params.name, "error": error}, ok=False)
        try:
            r = await anyio.to_thread.run_sync(tools.call, params.name, params.arguments or {})
        except Exception as e:  # a bug of ours stays a tool error; the server lives on
            log.exception("tool %s", params.name)
            data = {"ok": False, "tool": params.name, "error": error_answer(e)}
            return _json_result(data, ok=False)
        return _json_result(r.data, r.ok)

    def input_schema(tool: str) -> dict[str, Any] | None:
        return next((s.parameters for s in tools.specs() if s.name == tool), None)

    async def list_resources(ctx: Any, params: Any) -> types.ListResourcesResult:
        return types.ListResourcesResult(
            resources=[
                types.Resource(uri=uri, name=n, description=d, mime_type="application/json")
                for uri, (n, d) in _resources(tools).items()
            ]
        )

    async def read_resource(
        ctx: Any, params: types.ReadResourceRequestParams
    ) -> types.ReadResourceResult:
        uri = str(params.uri)
        known = _resources(tools)
        if uri not in known:
            raise MCPError(
                code=types.INVALID_PARAMS,
                message=f"unknown resource {uri}; this server has {', '.join(known)}",
                data={"uri": uri},
            )
        text = json.dumps(await anyio.to_thread.run_sync(_reader(tools, uri)))
        return types.ReadResourceResult(
            contents=[types.TextResourceContents(uri=uri, mime_type="application/json", text=text)]
        )

    return Server(
        name,
        version=openral.__version__,
        instructions=(
            "openral perception: activate a detector skill with ExecuteSkill, ask what it sees "
            "with GetDetections, stop it with CancelSkill. Tool results are JSON with ok, "
            "status, and on failure error.message and error.fix."
        ),
        on_list_tools=list_tools,
        on_call_tool=call_tool,
        on_list_resources=list_resources,
        on_read_resource=read_resource,
        get_tool_input_schema=input_schema,
    )


Setup = Callable[[], tuple[PlannerTools, Callable[[], None]]]
"""Builds the tools (opens the bus, the runner) and returns them with their teardown."""


def serve_stdio(setup: Setup) -> None:
    """Serves over stdin/stdout until the client closes stdin; ``setup`` runs inside the
    transport (so stdout is already protected) and its teardown runs at the end.

    Raises:
        OpenralError: ``setup`` failed (the camera does not start, ...): raised as it is, not
            inside the transport's exception group.
    """

    async def main() -> None:
        async with stdio_server() as (read, write):
            tools, teardown = await anyio.to_thread.run_sync(setup)
            try:
                server = build_server(tools)
                await server.run(read, write, server.create_initialization_options())
            finally:
                await anyio.to_thread.run_sync(teardown)

    try:
        anyio.run(main)
    except BaseExceptionGroup as group:  # the transport's task group wraps what setup raised
        ours = group.subgroup(OpenralError)
        if ours is None:
            raise
        first: BaseException = ours
        while isinstance(first, BaseExceptionGroup):
            first = first.exceptions[0]
        raise first from None


def serve_http(
    setup: Setup,
    port: int,
    *,
    host: str = "127.0.0.1",
    token: str | None = None,
    tool_rate: float = DEFAULT_TOOL_RATE,
    tool_burst: int = DEFAULT_TOOL_BURST,
    on_listening: Callable[[str], None] | None = None,
) -> None:
    """Serves streamable HTTP at ``http://host:port/mcp`` until SIGINT or SIGTERM, then tears
    down (uvicorn runs on its own thread, so the signals stay ours and the teardown runs).

    Args:
        setup: Builds the tools (see :data:`Setup`).
        port: The port (0: any free one).
        host: The address (loopback unless named).
        token: What every request must carry (:mod:`openral.httpdoor`); required off loopback.
        tool_rate: Tool calls a second one client address may make, on average.
        tool_burst: Tool calls it may make at once.
        on_listening: Called with the URL once it listens.

    Raises:
        OpenralError: No (or a weak) token off loopback (``token_required``, ``weak_token``), or
            the address cannot be listened on (``address_in_use``, ``address_unavailable``).
    """
    import uvicorn

    check_token(host, token)
    rate = ToolRateLimit(tool_rate, tool_burst)
    sock = listen(host, port, "MCP over HTTP")
    try:
        tools, teardown = setup()
    except BaseException:
        sock.close()
        raise
    try:
        app = DoorGuard(build_server(tools, rate=rate).streamable_http_app(host=host), token=token)
        server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
        thread = threading.Thread(
            target=server.run, kwargs={"sockets": [sock]}, name="openral-mcp-http", daemon=True
        )
        stop = threading.Event()
        previous = {s: signal.signal(s, lambda *_: stop.set()) for s in _STOP_SIGNALS}
        try:
            thread.start()
            while thread.is_alive() and not server.started:
                time.sleep(0.05)
            if not server.started:
                raise OpenralError(
                    f"MCP over HTTP on {host}:{port} did not start (see the log)", code="internal"
                )
            bound = sock.getsockname()[1]
            url = f"http://{f'[{host}]' if ':' in host else host}:{bound}/mcp"
            log.info("MCP over streamable HTTP at %s", url)
            if on_listening is not None:
                on_listening(url)
            while thread.is_alive() and not stop.wait(0.2):
                pass
        finally:
            server.should_exit = True
            join_thread(thread, 10, f"MCP over HTTP on {host}:{port}")
            for s, handler in previous.items():
                signal.signal(s, handler)
    finally:
        teardown()


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

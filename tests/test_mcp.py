"""The MCP door: ``openral mcp`` in a second process, driven by the official ``mcp`` SDK client.

The server plays the bundled photos as a live camera; the client lists the tools, activates the
real NanoDet, asks what it sees, cancels, and sends malformed calls that must come back as tool
errors while the server keeps running. Streamable HTTP is checked the same way on loopback.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from typing import Any

import pytest

from helpers import REPO

mcp = pytest.importorskip("mcp", reason="no mcp extra (pip install 'openral[mcp]')")
anyio = pytest.importorskip("anyio")

from mcp import ClientSession, StdioServerParameters, stdio_client  # noqa: E402
from mcp.client.streamable_http import streamable_http_client  # noqa: E402

from openral.skills import SkillRegistry, build_tool_palette  # noqa: E402

SERVER = [sys.executable, "-m", "openral", "mcp", "--source", "default"]


def _stdio(*args: str) -> StdioServerParameters:
    return StdioServerParameters(command=SERVER[0], args=[*SERVER[1:], *args], cwd=str(REPO))


def _run(params: StdioServerParameters, body: Callable[[ClientSession], Awaitable[None]]) -> None:
    async def main() -> None:
        async with stdio_client(params) as (r, w), ClientSession(r, w) as session:
            await session.initialize()
            await body(session)

    anyio.run(main)


async def _call(session: ClientSession, tool: str, args: dict[str, Any]) -> tuple[bool, dict]:
    r = await session.call_tool(tool, args)
    data = r.structured_content
    assert isinstance(data, dict), r
    assert json.loads(r.content[0].text) == data  # the same JSON as text, for plain clients
    return not r.is_error, data


def test_tools_detect_cancel_and_bad_calls_over_stdio() -> None:
    palette = build_tool_palette(SkillRegistry.default())

    async def body(s: ClientSession) -> None:
        tools = {t.name: t for t in (await s.list_tools()).tools}
        assert list(tools) == [*palette.tool_names, "GetDetections", "GetSkillStatus"]
        for spec in palette.tools:  # the palette's own schemas, unchanged
            assert tools[spec.name].input_schema == spec.parameters
            assert tools[spec.name].description == spec.description

        ok, data = await _call(s, "GetSkillStatus", {})
        assert ok and data["status"]["state"] == "idle"
        assert data["status"]["camera"]["state"] == "playing"

        ok, data = await _call(s, "ExecuteSkill", {"skill": "nanodet-coco", "deadline_s": 120})
        assert ok and data["status"]["state"] == "running", data
        assert data["status"]["branch"] == "det-nanodet-coco"

        # "What do you see?" until the astronaut photo comes round: a person, with a real box.
        person = None
        deadline = time.monotonic() + 30
        while person is None and time.monotonic() < deadline:
            ok, seen = await _call(s, "GetDetections", {"label": "person", "min_confidence": 0.4})
            if ok and seen["detections"]:
                person = seen
            else:
                await anyio.sleep(0.2)
        assert person is not None, "no person seen within 30 s"
        d = person["detections"][0]
        assert d["label"] == "person" and d["confidence"] >= 0.4
        assert d["bbox"]["width"] > 100 and d["bbox"]["height"] > 100
        assert person["age_ms"] >= 0 and person["model_id"].startswith("nanodet-coco@")

        ok, data = await _call(s, "CancelSkill", {"reason": "seen enough"})
        assert ok and data["status"]["state"] == "stopped"
        assert data["status"]["stop_reason"] == "seen enough"
        assert data["status"]["camera"]["branches"] == []
        ok, data = await _call(s, "GetDetections", {})
        assert not ok and "no skill is active" in data["error"]["message"]
        assert "ExecuteSkill" in data["error"]["fix"]

        bad: list[tuple[str, dict[str, Any], str]] = [
            ("Teleport", {}, "unknown tool"),
            ("ExecuteSkill", {}, "skill"),
            ("ExecuteSkill", {"skill": 5}, "skill"),
            ("ExecuteSkill", {"skill": "yolo-world"}, "'yolo-world' is not in the palette"),
            ("ExecuteSkill", {"skill": "locateanything-3b-nf4"}, "--allow-noncommercial"),
            ("ExecuteSkill", {"skill": "nanodet-coco", "deadline_s": -1}, "deadline_s"),
            ("ExecuteSkill", {"skill": "nanodet-coco", "deadline_s": 0}, "deadline_s"),
            ("ExecuteSkill", {"skill": "nanodet-coco", "deadline_s": 1e300}, "deadline_s"),
            ("ExecuteSkill", {"skill": "nanodet-coco", "deadline_s": "soon"}, "deadline_s"),
            (
                "ExecuteSkill",
                {"skill": "nanodet-coco", "goal_params_json": '{"fps": 3}'},
                "goal_params_json.fps",
            ),
            ("ExecuteSkill", {"skill": "nanodet-coco", "goal_params_json": "{"}, "JSON"),
            ("ExecuteSkill", {"skill": "nanodet-coco", "extra": 1}, "unknown field 'extra'"),
            ("SetDetectorQuery", {"query": "red mug"}, "unknown tool"),
            ("GetDetections", {"min_confidence": 2}, "min_confidence"),
            ("GetDetections", {"label": ""}, "label"),
        ]
        for tool, args, expect in bad:
            ok, data = await _call(s, tool, args)
            assert not ok, (tool, args, data)
            err = data["error"]
            assert expect in err["message"] or any(expect in p for p in err["problems"]), err
            assert err["fix"], err
            assert data["status"]["state"] == "stopped"  # nothing changed
        # ...and the server lives on: a good call still works.
        ok, data = await _call(s, "ExecuteSkill", {"skill": "nanodet-coco"})
        assert ok and data["status"]["state"] == "running"

        resources = {str(r.uri) for r in (await s.list_resources()).resources}
        assert resources == {"openral://skills", "openral://status"}
        skills = json.loads((await s.read_resource("openral://skills")).contents[0].text)
        by_name = {m["name"]: m for m in skills["skills"]}
        assert by_name["nanodet-coco"]["offered"] and by_name["nanodet-coco"]["tier"] == "CPU_ONNX"
        assert not by_name["locateanything-3b-nf4"]["offered"]
        assert "commercial" in by_name["locateanything-3b-nf4"]["excluded_because"]
        assert skills["active"] == "nanodet-coco"
        status = json.loads((await s.read_resource("openral://status")).contents[0].text)
        assert status["state"] == "running" and status["camera"]["policy_gaps"] == 0
        with pytest.raises(mcp.MCPError, match="unknown resource"):
            await s.read_resource("openral://nothing")

    _run(_stdio(), body)


def test_a_bad_source_ends_the_server_with_the_reason(tmp_path: Any) -> None:
    proc = subprocess.run(
        [*SERVER[:4], "--source", str(tmp_path / "missing.mp4")],
        input="",
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert proc.returncode != 0
    assert "missing.mp4" in proc.stderr
    assert proc.stdout == ""  # nothing but protocol on stdout


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_streamable_http_on_loopback() -> None:
    """`openral mcp --http` with a skill activated at start and non-commercial skills allowed."""
    port = _free_port()
    proc = subprocess.Popen(
        [*SERVER, "--http", str(port), "--skill", "nanodet-coco", "--allow-noncommercial"],
        cwd=REPO,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
                assert time.monotonic() < deadline, "the HTTP server did not come up"
                time.sleep(0.2)

        async def main() -> None:
            url = f"http://127.0.0.1:{port}/mcp"
            async with streamable_http_client(url) as (r, w), ClientSession(r, w) as s:
                await s.initialize()
                # With non-commercial skills allowed, the open-vocabulary one brings its tool.
                names = [t.name for t in (await s.list_tools()).tools]
                assert "SetDetectorQuery" in names and "ExecuteSkill" in names
                ok, data = await _call(s, "SetDetectorQuery", {"query": "red mug"})
                assert not ok and "open-vocabulary" in data["error"]["message"]
                ok, data = await _call(s, "GetSkillStatus", {})
                assert ok and data["status"]["state"] == "running"
                assert data["status"]["skill"] == "nanodet-coco"  # --skill activated it
                ok, data = await _call(s, "CancelSkill", {"skill": "nanodet-twin"})
                assert not ok and "nanodet-twin" in data["error"]["message"]
                ok, data = await _call(s, "CancelSkill", {})
                assert ok and data["status"]["state"] == "stopped"

        anyio.run(main)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err  # SIGTERM is a normal stop: the bus is torn down

"""The MCP door: ``openral mcp`` in a second process, driven by the official ``mcp`` SDK client.

The server plays the bundled photos as a live camera; the client lists the tools, activates the
real NanoDet, asks what it sees, cancels, and sends malformed calls that must come back as tool
errors while the server keeps running. Streamable HTTP is checked the same way on loopback.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Awaitable, Callable
from typing import Any

import pytest

from helpers import REPO, free_port

mcp = pytest.importorskip("mcp", reason="no mcp extra (pip install 'openral[mcp]')")
anyio = pytest.importorskip("anyio")

from mcp import ClientSession, StdioServerParameters, stdio_client  # noqa: E402
from mcp.client.streamable_http import streamable_http_client  # noqa: E402

from openral.errors import fix_for  # noqa: E402
from openral.skills import SkillRegistry, build_tool_palette  # noqa: E402

ALLOW = "--allow-noncommercial"  # how openral mcp lifts the licence guard, in its fixes

SERVER = [sys.executable, "-m", "openral", "mcp", "--source", "default"]


def _stdio(*args: str) -> StdioServerParameters:
    # The SDK passes only a few variables by default: the server must import this same package.
    return StdioServerParameters(
        command=SERVER[0], args=[*SERVER[1:], *args], cwd=str(REPO), env=dict(os.environ)
    )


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
        act = data["activation"]  # the activation's own stream: started
        assert (act["skill"], act["state"], act["last_event"]["kind"]) == (
            "nanodet-coco",
            "running",
            "started",
        )
        assert act["id"] == data["status"]["activation"]
        # A first result, waited for on the activation's events (no polling by the client).
        ok, first = await _call(s, "GetDetections", {"wait_s": 30})
        assert ok and first["skill"] == "nanodet-coco", first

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
        ended = data["ended"]  # the activation's ended event
        assert (ended["kind"], ended["reason"], ended["error_code"]) == (
            "ended",
            "seen enough",
            None,
        )
        assert ended["activation"] == act["id"] and ended["frames"] >= 1
        assert data["did"] == "stopped nanodet-coco"
        assert data["status"]["stop_reason"] == "seen enough"
        assert data["status"]["camera"]["branches"] == []
        ok, data = await _call(s, "CancelSkill", {})
        assert ok and data["did"] == "nothing was active" and "ended" not in data
        ok, data = await _call(s, "GetDetections", {"wait_s": 5})  # nothing to wait for
        assert not ok and "no skill is active" in data["error"]["message"]
        assert data["error"]["code"] == "no_active_skill" and "ExecuteSkill" in data["error"]["fix"]

        # Each bad call: what its message or problems name, and the code a planner branches on.
        bad: list[tuple[str, dict[str, Any], str, str]] = [
            ("Teleport", {}, "unknown tool", "unknown_tool"),
            ("ExecuteSkill", {}, "skill", "invalid_arguments"),
            ("ExecuteSkill", {"skill": 5}, "skill", "invalid_arguments"),
            (
                "ExecuteSkill",
                {"skill": "yolo-world"},
                "'yolo-world' is not in the palette",
                "unknown_skill",
            ),
            (
                "ExecuteSkill",
                {"skill": "locateanything-3b-nf4"},
                "--allow-noncommercial",
                "licence_refused",
            ),
            ("ExecuteSkill", {"skill": "nanodet-coco", "deadline_s": -1}, "deadline_s",
             "invalid_arguments"),
            ("ExecuteSkill", {"skill": "nanodet-coco", "deadline_s": 0}, "deadline_s",
             "invalid_arguments"),
            ("ExecuteSkill", {"skill": "nanodet-coco", "deadline_s": 1e300}, "deadline_s",
             "invalid_arguments"),
            ("ExecuteSkill", {"skill": "nanodet-coco", "deadline_s": "soon"}, "deadline_s",
             "invalid_arguments"),
            (
                "ExecuteSkill",
                {"skill": "nanodet-coco", "goal_params_json": '{"fps": 3}'},
                "goal_params_json.fps",
                "invalid_goal",
            ),
            ("ExecuteSkill", {"skill": "nanodet-coco", "goal_params_json": "{"}, "JSON",
             "invalid_json"),
            (
                "ExecuteSkill",
                {"skill": "nanodet-coco", "goal_params_json": "[" * 17 + "]" * 17},
                "deeper",
                "json_too_deep",
            ),
            ("ExecuteSkill", {"skill": "nanodet-coco", "extra": 1}, "unknown field 'extra'",
             "invalid_arguments"),
            ("SetDetectorQuery", {"query": "red mug"}, "unknown tool", "unknown_tool"),
            ("GetDetections", {"min_confidence": 2}, "min_confidence", "invalid_arguments"),
            ("GetDetections", {"label": ""}, "label", "invalid_arguments"),
            ("GetDetections", {"wait_s": 31}, "wait_s", "invalid_arguments"),
        ]  # fmt: skip
        for tool, args, expect, code in bad:
            ok, data = await _call(s, tool, args)
            assert not ok, (tool, args, data)
            err = data["error"]
            assert expect in err["message"] or any(expect in p for p in err["problems"]), err
            assert err["code"] == code and err["fix"] == fix_for(code, allow=ALLOW), err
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


def test_a_robot_file_serves_every_camera_over_stdio(tmp_path: Any) -> None:
    """`openral mcp --config` with two cameras in a second process: the tools' camera argument
    lists both, a skill runs on the camera a call names and its detections carry that camera's
    sensor_id and frame_id, each camera is a resource, and a camera the robot lacks is refused."""
    robot = tmp_path / "robot.yaml"
    robot.write_text(
        'schema_version: "0.1"\nname: two\ndefault_camera: head\ncameras:\n'
        "  - {sensor_id: head, source: 'test:320x240@10'}\n"
        "  - {sensor_id: wrist, source: default, frame_id: wrist_optical}\n"
    )
    params = StdioServerParameters(
        command=SERVER[0],
        args=[*SERVER[1:4], "--config", str(robot)],
        cwd=str(REPO),
        env=dict(os.environ),
    )

    async def body(s: ClientSession) -> None:
        tools = {t.name: t for t in (await s.list_tools()).tools}
        for name in ("ExecuteSkill", "CancelSkill", "GetDetections"):
            camera = tools[name].input_schema["properties"]["camera"]
            assert camera["enum"] == ["head", "wrist"], (name, camera)
        resources = {str(r.uri) for r in (await s.list_resources()).resources}
        assert resources == {
            "openral://skills",
            "openral://status",
            "openral://cameras/head",
            "openral://cameras/wrist",
        }

        ok, data = await _call(s, "ExecuteSkill", {"skill": "nanodet-coco", "camera": "wrist"})
        assert ok and data["activation"]["camera"] == "wrist", data
        cams = data["status"]["cameras"]
        assert (cams["wrist"]["state"], cams["head"]["state"]) == ("running", "idle")
        ok, seen = await _call(s, "GetDetections", {"camera": "wrist", "wait_s": 30})
        assert ok and (seen["camera"], seen["sensor_id"]) == ("wrist", "wrist"), seen
        assert seen["frame_id"] == "wrist_optical"
        ok, none = await _call(s, "GetDetections", {})  # the default camera: head, idle
        assert not ok and none["error"]["code"] == "no_active_skill"
        assert "camera head" in none["error"]["message"]

        wrist = json.loads((await s.read_resource("openral://cameras/wrist")).contents[0].text)
        assert wrist["state"] == "running" and wrist["camera"]["sensor_id"] == "wrist"
        assert "det-nanodet-coco" in wrist["camera"]["branches"]
        head = json.loads((await s.read_resource("openral://cameras/head")).contents[0].text)
        assert head["state"] == "idle" and head["camera"]["sensor_id"] == "head"

        ok, bad = await _call(s, "ExecuteSkill", {"skill": "nanodet-coco", "camera": "tail"})
        assert not ok and bad["error"]["code"] == "unknown_camera"
        with pytest.raises(mcp.MCPError, match="unknown resource"):
            await s.read_resource("openral://cameras/tail")
        ok, data = await _call(s, "CancelSkill", {"camera": "wrist"})
        assert ok and data["ended"]["camera"] == "wrist"
        assert data["status"]["cameras"]["wrist"]["state"] == "stopped"

    _run(params, body)


def test_config_and_a_source_are_refused_together(tmp_path: Any) -> None:
    proc = subprocess.run(
        [*SERVER[:4], "--source", "test", "--config", str(REPO / "robots" / "two-cameras.yaml")],
        input="",
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert proc.returncode != 0 and "--config and --source" in proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_a_bad_source_ends_the_server_with_the_reason(tmp_path: Any) -> None:
    proc = subprocess.run(
        [*SERVER[:4], "--source", str(tmp_path / "missing.mp4")],
        input="",
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert proc.returncode == 66  # source_not_found's status (docs/errors.md)
    assert "missing.mp4" in proc.stderr and "[source_not_found]" in proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert proc.stdout == ""  # nothing but protocol on stdout


def test_streamable_http_on_loopback() -> None:
    """`openral mcp --http` with a skill activated at start and non-commercial skills allowed."""
    port = free_port()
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
                assert data["error"]["code"] == "query_unsupported"
                ok, data = await _call(s, "GetSkillStatus", {})
                assert ok and data["status"]["state"] == "running"
                assert data["status"]["skill"] == "nanodet-coco"  # --skill activated it
                ok, data = await _call(s, "CancelSkill", {"skill": "nanodet-twin"})
                assert not ok and "nanodet-twin" in data["error"]["message"]
                assert data["error"]["code"] == "unknown_skill"  # not a skill of this registry
                ok, data = await _call(s, "CancelSkill", {})
                assert ok and data["status"]["state"] == "stopped"

        anyio.run(main)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err  # SIGTERM is a normal stop: the bus is torn down


def test_streamable_http_off_loopback_is_guarded() -> None:
    """`openral mcp --http 0.0.0.0:0`: no token given, so one is made and printed; every request
    must carry it, bodies and JSON are bounded before the SDK reads them, a page of another
    origin is refused, and each client has its rate of tool calls (a burst of 4, then one in
    1000 s: a rate no test reaches by chance)."""
    import httpx2

    from helpers import raw_http
    from openral.httpdoor import MAX_BODY_BYTES

    env = {k: v for k, v in os.environ.items() if k != "OPENRAL_TOKEN"}
    proc = subprocess.Popen(
        [*SERVER[:4], "--source", "test:320x240@10", "--http", "0.0.0.0:0",
         "--tool-rate", "0.001", "--tool-burst", "4"],
        cwd=REPO, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    assert proc.stderr is not None
    try:
        url = token = None
        lines = []
        for line in proc.stderr:
            lines.append(line)
            if m := re.search(r"MCP over streamable HTTP at http://0\.0\.0\.0:(\d+)/mcp", line):
                url = f"http://127.0.0.1:{m.group(1)}/mcp"
            if m := re.search(r"^token \(made for this run.*: (\S+)$", line):
                token = m.group(1)
            if url and token:
                break
        assert url and token and len(token) >= 16, lines
        port = int(url.split(":")[2].split("/")[0])
        init = json.dumps(
            {"jsonrpc": "2.0", "id": 1, "method": "initialize",
             "params": {"protocolVersion": "2025-06-18", "capabilities": {},
                        "clientInfo": {"name": "t", "version": "0"}}}
        ).encode()  # fmt: skip

        def post(body: bytes, **headers: str) -> tuple[int, dict[str, Any]]:
            h = {
                "Content-Type": "application/json",
                "Accept": "application/json, text/event-stream",
            }
            req = urllib.request.Request(url, data=body, method="POST", headers={**h, **headers})
            try:
                with urllib.request.urlopen(req, timeout=30) as r:
                    return r.status, {}
            except urllib.error.HTTPError as e:
                return e.code, json.loads(e.read())

        bearer = f"Bearer {token}"
        code, out = post(init)
        assert code == 401 and out["error"]["code"] == "unauthorized", out
        code, out = post(init, Authorization="Bearer " + "y" * 32)
        assert code == 401 and out["error"]["code"] == "unauthorized", out
        code, out = post(init, Authorization=bearer, Origin="http://evil.example")
        assert code == 403 and out["error"]["code"] == "cross_origin", out
        code, out = post(b"[" * 100_000, Authorization=bearer)
        assert code == 400 and out["error"]["code"] == "json_too_deep", out
        status, _, body = raw_http(
            port,
            f"POST /mcp HTTP/1.1\nHost: 127.0.0.1\nAuthorization: {bearer}\n"
            f"Content-Type: application/json\nContent-Length: {4 * MAX_BODY_BYTES}",
        )
        assert status == 413 and json.loads(body)["error"]["code"] == "body_too_large", body

        async def main() -> None:
            client = httpx2.AsyncClient(
                headers={"Authorization": bearer}, timeout=httpx2.Timeout(30, read=300)
            )
            async with (
                client,
                streamable_http_client(url, http_client=client) as (r, w),
                ClientSession(r, w) as s,
            ):
                await s.initialize()
                await s.list_tools()  # not a tool call: not counted
                calls = [
                    ("ExecuteSkill", {"skill": "no-such-skill"}, "unknown_skill"),
                    ("ExecuteSkill", {"skill": "locateanything-3b-nf4"}, "licence_refused"),
                    ("ExecuteSkill", {"skill": "nanodet-coco", "goal_params_json": '{"fps": 2}'},
                     "invalid_goal"),
                    ("GetDetections", {}, "no_active_skill"),
                    ("GetSkillStatus", {}, "rate_limited"),  # the fifth
                ]  # fmt: skip
                for tool, args, code in calls:
                    ok, data = await _call(s, tool, args)
                    assert not ok and data["error"]["code"] == code, (tool, data)
                    assert data["error"]["fix"] == fix_for(code, allow=ALLOW)
                assert data["error"]["retry_after_s"] >= 1

        anyio.run(main)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "Traceback" not in err

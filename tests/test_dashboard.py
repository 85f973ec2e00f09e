"""The live dashboard of ``openral run --serve``: a real run on the embedded photos, its page
loaded by headless Chromium (Debian's), its routes called over HTTP, its metrics parsed by the
Prometheus client's own parser."""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from browser import Chromium, chromium_path
from helpers import REPO, raw_http, wait_for

pytest.importorskip("uvicorn", reason="the serve extra is not installed")
pytest.importorskip("prometheus_client", reason="the serve extra is not installed")
from prometheus_client.parser import text_string_to_metric_families

STATIC = REPO / "python" / "openral" / "dashboard" / "static"


class Served:
    """An ``openral run --serve`` in another process, called over HTTP (with its token, if it has
    one, unless a call says otherwise)."""

    def __init__(self, proc: subprocess.Popen[str], url: str, token: str | None = None):
        self.proc, self.url, self.token = proc, url, token
        self.port = int(url.rsplit(":", 1)[1].strip("/"))

    def _headers(self, headers: dict[str, str] | None, auth: bool) -> dict[str, str]:
        out = dict(headers or {})
        if auth and self.token is not None:
            out.setdefault("Authorization", f"Bearer {self.token}")
        return out

    def get(
        self, path: str, headers: dict[str, str] | None = None, auth: bool = True
    ) -> tuple[int, bytes]:
        req = urllib.request.Request(
            self.url + path.lstrip("/"), headers=self._headers(headers, auth)
        )
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as e:
            with e:  # its connection closes with it
                return e.code, e.read()

    def status(self) -> dict[str, Any]:
        code, body = self.get("/api/status")
        assert code == 200, body
        out: dict[str, Any] = json.loads(body)
        return out

    def post(
        self,
        path: str,
        body: bytes,
        content_type: str,
        headers: dict[str, str] | None = None,
        auth: bool = True,
    ) -> tuple[int, dict[str, Any]]:
        req = urllib.request.Request(
            self.url + path.lstrip("/"),
            data=body,
            method="POST",
            headers=self._headers({"Content-Type": content_type, **(headers or {})}, auth),
        )
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read())

    def branches(self) -> set[str]:
        return {b["name"] for b in self.status()["branches"]}


def _serve(out: Path, address: str, *extra: str) -> Iterator[tuple[Served, list[str]]]:
    """``openral run --serve address`` until the test module is done: the server and the lines
    it printed up to its address. $OPENRAL_TOKEN is not passed on."""
    env = {k: v for k, v in os.environ.items() if k != "OPENRAL_TOKEN"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "openral", "run", "--serve", address, "--no-preview",
         "--out", str(out), *extra],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip
    assert proc.stdout is not None
    url = token = None
    seen = []
    deadline = time.monotonic() + 120
    for line in proc.stdout:
        seen.append(line)
        m = re.search(r"dashboard: http://[^:]+:(\d+)/(\?token=(\S+))?", line)
        if m:
            url, token = f"http://127.0.0.1:{m.group(1)}/", m.group(3)
            if token is not None:  # the token's own line comes next
                seen.append(proc.stdout.readline())
            break
        if time.monotonic() > deadline:
            break
    if url is None:
        proc.kill()
        proc.wait(10)
        pytest.fail("no dashboard address printed:\n" + "".join(seen))
    # The console table keeps printing: drain it so the pipe never fills.
    drain = threading.Thread(target=lambda: [None for _ in proc.stdout or []], daemon=True)
    drain.start()
    try:
        yield Served(proc, url, token), seen
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            assert proc.wait(30) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
            drain.join(5)
            proc.stdout.close()


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """On loopback: no token."""
    for s, _ in _serve(tmp_path_factory.mktemp("run"), "127.0.0.1:0"):
        yield s


@pytest.fixture(scope="module")
def guarded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Served, list[str]]]:
    """On every address of the host, so with a token (made and printed: none was given)."""
    yield from _serve(tmp_path_factory.mktemp("run"), "0.0.0.0:0")


def test_the_page_needs_nothing_from_elsewhere():
    for f in STATIC.iterdir():
        text = f.read_text()
        assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", text), f
        assert "https://" not in text and "http://" not in text, f


def test_no_viewer_no_jpeg_branch(served: Served):
    wait_for(lambda: "det-nanodet-coco" in served.branches(), timeout=60, what="the detector")
    st = served.status()
    assert st["viewers"] == 0
    assert not any(b.startswith("dashboard-") for b in served.branches())


@pytest.mark.skipif(chromium_path() is None, reason="no chromium (apt install chromium)")
def test_a_browser_sees_the_camera_the_boxes_and_cancels_the_detector(
    served: Served, tmp_path: Path
):
    wait_for(lambda: "det-nanodet-coco" in served.branches(), timeout=60, what="the detector")
    browser = Chromium(tmp_path / "profile")
    try:
        tab = browser.new_tab(served.url)
        # The people in the embedded photos are found and listed.
        tab.wait_js(
            "document.querySelector('#objects tbody').textContent.includes('person')",
            timeout=60,
            what="a person among the objects",
        )
        tab.wait_js("!!window.document.getElementById('frameinfo').textContent.match(/^picture/)",
                    timeout=30, what="a picture")  # fmt: skip
        # While the page watches, the video has its JPEG branch.
        assert "dashboard-cam0" in served.branches()
        assert served.status()["viewers"] == 1
        # The screenshot shows the camera picture, not a blank canvas.
        box = tab.js(
            "(() => { const r = document.getElementById('video').getBoundingClientRect();"
            " return [r.x, r.y, r.width, r.height].map(Math.round); })()"
        )
        shot = Image.open(io.BytesIO(tab.screenshot())).convert("RGB")
        x, y, w, h = box
        assert w > 100 and h > 100, box
        canvas = np.asarray(shot.crop((x, y, x + w, y + h)), dtype=np.float32)
        assert canvas.std() > 20 and canvas.mean() > 10, (canvas.mean(), canvas.std())
        # Boxes are drawn on it: the result of the picture's own capture time (X-Capture-Ns
        # against the result's stamp_ns), the picture held back until that result came.
        tab.wait_js(
            "document.getElementById('frameinfo').textContent.includes('(this picture)')",
            timeout=30,
            what="a picture with its own result",
        )
        # A second viewer shares the branch.
        second = browser.new_tab(served.url)
        wait_for(lambda: served.status()["viewers"] == 2, timeout=20, what="two viewers")
        assert sorted(b for b in served.branches() if b.startswith("dashboard-")) == [
            "dashboard-cam0"
        ]
        browser.close_tab(second)
        # Cancel: the same CancelSkill as a planner's; the detector's branch goes.
        tab.wait_js("document.getElementById('skills').options.length > 0", 20, "the skills")
        tab.js("document.getElementById('cancel').click()")
        wait_for(
            lambda: "det-nanodet-coco" not in served.branches(),
            timeout=20,
            what="the detector branch detached",
        )
        tab.wait_js(
            "document.getElementById('message').textContent.includes('stopped nanodet-coco')",
            20,
            "the cancel's answer",
        )
        assert served.status()["skill"]["state"] == "stopped"
        # Execute brings it back.
        tab.js(
            "document.getElementById('skills').value = 'nanodet-coco';"
            "document.getElementById('goal').value = '{\"score_threshold\": 0.6}';"
            "document.getElementById('execute').click()"
        )
        wait_for(lambda: "det-nanodet-coco" in served.branches(), timeout=60, what="re-activation")
        assert served.status()["skill"]["goal"]["score_threshold"] == 0.6
        browser.close_tab(tab)
    finally:
        browser.close()
    # The last viewer gone, the JPEG branch goes too.
    wait_for(
        lambda: (
            served.status()["viewers"] == 0
            and not any(b.startswith("dashboard-") for b in served.branches())
        ),
        timeout=20,
        what="the video branch detached",
    )


def _metrics(served: Served) -> dict[str, dict[tuple[tuple[str, str], ...], float]]:
    code, body = served.get("/metrics")
    assert code == 200
    out: dict[str, dict[tuple[tuple[str, str], ...], float]] = {}
    for fam in text_string_to_metric_families(body.decode()):
        for sample in fam.samples:
            out.setdefault(sample.name, {})[tuple(sorted(sample.labels.items()))] = sample.value
    return out


def test_metrics_parse_and_count_frames_that_grow(served: Served):
    wait_for(lambda: "det-nanodet-coco" in served.branches(), timeout=60, what="the detector")
    first = _metrics(served)
    time.sleep(2.5)
    second = _metrics(served)
    key = (("leg", "policy"), ("sensor", "cam0"))
    assert second["openral_leg_frames_total"][key] > first["openral_leg_frames_total"][key]
    src = (("sensor", "cam0"),)
    assert second["openral_source_frames_total"][src] > first["openral_source_frames_total"][src]
    assert second["openral_leg_gaps_total"][key] == 0
    branch = (("branch", "det-nanodet-coco"), ("sensor", "cam0"))
    assert second["openral_branch_received_total"][branch] > 0
    assert second["openral_detection_latency_seconds_count"][src] > 0
    running = (("skill", "nanodet-coco"), ("state", "running"))
    assert second["openral_skill_state"][running] == 1.0
    assert ("quantile", "0.99") in {kv for k in second["openral_detector_inference_seconds"]
                                    for kv in k}  # fmt: skip


def test_bad_calls_get_clear_answers(served: Served):
    code, out = served.post("/api/tools/ExecuteSkill", b'{"skill": "nanodet-coco"}', "text/plain")
    assert code == 415 and out["error"]["code"] == "unsupported_media_type", out
    assert "application/json" in out["error"]["message"] and out["error"]["fix"]
    code, out = served.post("/api/tools/ExecuteSkill", b"{not json", "application/json")
    assert code == 400 and out["error"]["code"] == "invalid_json", out
    code, out = served.post("/api/tools/FlyAway", b"{}", "application/json")
    assert code == 422 and out["error"]["code"] == "unknown_tool", out
    code, out = served.post(
        "/api/tools/ExecuteSkill", b'{"skill": "no-such-skill"}', "application/json"
    )
    assert code == 422 and out["error"]["code"] == "unknown_skill", out
    assert out["error"]["type"] == "ToolCallError" and "ExecuteSkill" in out["error"]["fix"]
    code, out = served.post(
        "/api/tools/ExecuteSkill", b'{"skill": "locateanything-3b-nf4"}', "application/json"
    )
    assert code == 422 and out["error"]["code"] == "licence_refused", out
    code, out = served.post(
        "/api/tools/ExecuteSkill",
        b'{"skill": "nanodet-coco", "goal_params_json": "{\\"fps\\": 2}"}',
        "application/json",
    )
    assert code == 422 and out["error"]["code"] == "invalid_goal", out
    assert served.status()["skill"]["state"] == "running"  # nothing changed
    # A page that renamed itself to this address (DNS rebinding) is refused.
    code, _ = served.get("/api/status", headers={"Host": "evil.example"})
    assert code == 400


def test_serve_refuses_a_bad_address(tmp_path: Path):
    r = subprocess.run(
        [sys.executable, "-m", "openral", "run", "--serve", "localhost:99999", "--out",
         str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2 and "outside 0..65535" in r.stderr and "[bad_address]" in r.stderr
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        r = subprocess.run(
            [sys.executable, "-m", "openral", "run", "--serve", str(port), "--no-preview",
             "--out", str(tmp_path)],
            cwd=REPO, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    assert r.returncode == 71 and f"cannot serve the dashboard on 127.0.0.1:{port}" in r.stderr
    assert "[address_in_use]" in r.stderr and "Traceback" not in r.stderr


# -- the door's guard: token, body and JSON bounds, origin, rate ------------------------------


def test_a_door_off_loopback_needs_its_token(guarded: tuple[Served, list[str]]):
    door, printed = guarded
    assert door.token is not None and len(door.token) >= 16
    assert any("token (made for this run" in x and door.token in x for x in printed), printed
    code, body = door.get("/api/status", auth=False)
    out = json.loads(body)
    assert code == 401 and out["error"]["code"] == "unauthorized", out
    assert "Bearer" in out["error"]["message"] and out["error"]["fix"]
    code, _ = door.get("/api/status", headers={"Authorization": "Bearer " + "x" * 32})
    assert code == 401
    code, _ = door.get("/api/status")  # Authorization: Bearer TOKEN
    assert code == 200
    code, _ = door.get(f"/api/status?token={door.token}", auth=False)  # how the page asks
    assert code == 200
    # A tool call takes the token from its header only (a URL leaks into logs and history).
    code, out = door.post(
        f"/api/tools/GetSkillStatus?token={door.token}", b"{}", "application/json", auth=False
    )
    assert code == 401 and out["error"]["code"] == "unauthorized"
    code, out = door.post("/api/tools/GetSkillStatus", b"{}", "application/json")
    assert code == 200 and out["ok"], out
    # The page needs it, and carries it for its own requests; /metrics and the script do not.
    code, _ = door.get("/", auth=False)
    assert code == 401
    code, page = door.get(f"/?token={door.token}", auth=False)
    assert code == 200 and f'<meta name="openral-token" content="{door.token}">' in page.decode()
    assert door.get("/metrics", auth=False)[0] == 200
    assert door.get("/static/app.js", auth=False)[0] == 200


def _refused(status: int, body: bytes, code: str) -> dict[str, Any]:
    out: dict[str, Any] = json.loads(body)
    assert out["ok"] is False and out["error"]["code"] == code, (status, out)
    assert out["error"]["fix"] and out["error"]["message"], out
    return out


def test_bodies_are_refused_over_their_limit_before_they_are_read(
    guarded: tuple[Served, list[str]],
):
    from openral.httpdoor import MAX_BODY_BYTES

    door, _ = guarded
    auth = f"Authorization: Bearer {door.token}"
    path = "/api/tools/ExecuteSkill"
    # A length over the limit and no body at all: the answer comes without waiting for it.
    status, _, body = raw_http(
        door.port,
        f"POST {path} HTTP/1.1\nHost: 127.0.0.1\n{auth}\nContent-Type: application/json\n"
        f"Content-Length: {10 * MAX_BODY_BYTES}",
    )
    assert status == 413, body
    assert str(MAX_BODY_BYTES) in _refused(status, body, "body_too_large")["error"]["message"]
    # Chunked, with no length given: refused once the chunks received pass the limit, although
    # the body never ends.
    chunk = b"[" * 65536
    chunks = b"".join(b"%x\r\n%s\r\n" % (len(chunk), chunk) for _ in range(17))
    status, _, body = raw_http(
        door.port,
        f"POST {path} HTTP/1.1\nHost: 127.0.0.1\n{auth}\nContent-Type: application/json\n"
        "Transfer-Encoding: chunked",
        chunks,
    )
    assert status == 413 and 17 * len(chunk) > MAX_BODY_BYTES
    _refused(status, body, "body_too_large")
    assert door.status()["state"] == "playing"  # and the door goes on


def test_json_is_bounded_and_refused_with_a_typed_400_never_a_500(
    guarded: tuple[Served, list[str]],
):
    door, _ = guarded
    path = "/api/tools/ExecuteSkill"
    for body, code in (
        (b"[" * 100_000, "json_too_deep"),  # refused by the guard before any parser
        (b'{"skill": ' + b"[" * 20 + b"]" * 20 + b"}", "json_too_deep"),  # by the tool call's
        (b'{"skill": "' + b"x" * 70_000 + b'"}', "json_too_large"),
        (b'{"skill": "\xff"}', "invalid_json"),
        (b"{not json", "invalid_json"),
    ):
        status, out = door.post(path, body, "application/json")
        assert status == 400 and out["error"]["code"] == code, (body[:30], status, out)
    assert door.status()["state"] == "playing"


def test_a_request_from_another_origin_is_refused(served: Served):
    wait_for(lambda: "det-nanodet-coco" in served.branches(), timeout=60, what="the detector")
    own = served.url.rstrip("/")
    code, out = served.post(
        "/api/tools/CancelSkill", b"{}", "application/json", {"Origin": "http://evil.example"}
    )
    assert code == 403 and out["error"]["code"] == "cross_origin", out
    code, out = served.post("/api/tools/GetSkillStatus", b"{}", "application/json", {"Origin": own})
    assert code == 200 and out["ok"]  # the door's own page
    assert served.status()["skill"]["state"] == "running"


class _EvilSite:
    """A page of another origin (another port of this host), served by http.server."""

    PAGE = b"<!doctype html><title>elsewhere</title><p>nothing to see</p>"

    def __init__(self) -> None:
        import http.server

        page = self.PAGE

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                self.send_response(200)
                self.send_header("Content-Type", "text/html")
                self.send_header("Content-Length", str(len(page)))
                self.end_headers()
                self.wfile.write(page)

            def log_message(self, *args: object) -> None:
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(10)


@pytest.mark.skipif(chromium_path() is None, reason="no chromium (apt install chromium)")
def test_a_page_of_another_origin_cannot_drive_the_door(served: Served, tmp_path: Path):
    """What a page anywhere on the web could try in a browser on the robot's own machine,
    where the loopback door needs no token."""
    wait_for(lambda: "det-nanodet-coco" in served.branches(), timeout=60, what="the detector")
    evil = _EvilSite()
    browser = Chromium(tmp_path / "profile")
    door = served.url.rstrip("/")
    try:
        tab = browser.new_tab(evil.url)
        tab.wait_js("document.title === 'elsewhere'", 30, "the other site's page")
        attempt = (
            "fetch(%r, %s).then(r => 'answered ' + r.type + ' ' + r.status, "
            "e => 'refused ' + e.name)"
        )
        # A JSON call needs the browser to ask first (CORS preflight); the door never allows it.
        json_call = '{method: "POST", headers: {"Content-Type": "application/json"}, body: "{}"}'
        assert tab.js(attempt % (door + "/api/tools/CancelSkill", json_call)) == "refused TypeError"
        # Sent blind (no-cors: the page may not read the answer): it leaves, the guard refuses it
        # (its Origin is not the door's) and the page learns nothing.
        blind = '{method: "POST", mode: "no-cors", body: "{}"}'
        assert tab.js(attempt % (door + "/api/tools/CancelSkill", blind)) == "answered opaque 0"
        # Reading the status or the results is not allowed to it either.
        assert tab.js(attempt % (door + "/api/status", "{}")) == "refused TypeError"
        browser.close_tab(tab)
    finally:
        browser.close()
        evil.close()
    st = served.status()
    assert st["skill"]["state"] == "running" and "det-nanodet-coco" in served.branches(), st


@pytest.mark.skipif(chromium_path() is None, reason="no chromium (apt install chromium)")
def test_the_page_of_a_guarded_door_works_with_its_token(
    guarded: tuple[Served, list[str]], tmp_path: Path
):
    door, _ = guarded
    wait_for(lambda: "det-nanodet-coco" in door.branches(), timeout=60, what="the detector")
    browser = Chromium(tmp_path / "profile")
    try:
        tab = browser.new_tab(f"{door.url}?token={door.token}")
        # Its event stream (the token in the query) and video (in a header) come through...
        tab.wait_js("document.getElementById('conn').textContent === 'live'", 30, "events")
        tab.wait_js("!!document.getElementById('frameinfo').textContent.match(/^picture/)",
                    30, "a picture")  # fmt: skip
        # ...and its buttons' tool calls too.
        tab.wait_js("document.getElementById('skills').options.length > 0", 20, "the skills")
        tab.js("document.getElementById('cancel').click()")
        tab.wait_js(
            "document.getElementById('message').textContent.includes('stopped nanodet-coco')",
            20,
            "the cancel's answer",
        )
        browser.close_tab(tab)
    finally:
        browser.close()
    assert door.status()["skill"]["state"] == "stopped"


def test_tool_calls_are_rate_limited_per_client():
    """A dashboard in this process with a rate no test could reach by chance (one call in 1000 s
    after a burst of 3), called from two client addresses."""
    from openral.bus import CameraBus, Source
    from openral.dashboard import Dashboard
    from openral.skills import SkillRegistry, SkillRunner

    with (
        CameraBus(Source.test_pattern(160, 120, 30)) as bus,
        SkillRunner(bus, SkillRegistry.default()) as runner,
    ):
        dash = Dashboard(bus, port=0, tool_rate=0.001, tool_burst=3).start(runner)
        try:

            def call(client: str) -> tuple[int, dict[str, str], bytes]:
                return raw_http(
                    dash.port,
                    "POST /api/tools/GetSkillStatus HTTP/1.1\nHost: 127.0.0.1\n"
                    "Content-Type: application/json\nContent-Length: 2\nConnection: close",
                    b"{}",
                    source=client,
                )

            assert [call("127.0.0.2")[0] for _ in range(3)] == [200, 200, 200]
            status, headers, body = call("127.0.0.2")
            assert status == 429
            out = _refused(status, body, "rate_limited")
            assert int(headers["retry-after"]) >= 1 and "127.0.0.2" in out["error"]["message"]
            assert call("127.0.0.3")[0] == 200  # another client has its own allowance
            # Reading the status is no tool call: not limited.
            assert urllib.request.urlopen(dash.url + "api/status", timeout=30).status == 200
        finally:
            dash.stop()


def test_a_door_off_loopback_refuses_to_start_without_a_strong_token():
    pytest.importorskip("mcp", reason="no mcp extra (pip install 'openral[mcp]')")
    from openral.bus import CameraBus, Source
    from openral.dashboard import Dashboard
    from openral.errors import OpenralError
    from openral.mcp import serve_http

    with CameraBus(Source.test_pattern(160, 120, 30)) as bus:
        for token, code in ((None, "token_required"), ("short", "weak_token")):
            with pytest.raises(OpenralError) as info:
                Dashboard(bus, host="0.0.0.0", port=0, token=token).start()
            assert info.value.code == code
        called: list[int] = []

        def setup() -> Any:
            called.append(1)
            raise AssertionError("setup ran")

        with pytest.raises(OpenralError) as info:
            serve_http(setup, 0, host="0.0.0.0")
        assert info.value.code == "token_required" and not called  # refused before anything


def test_status_lists_every_camera_and_a_call_picks_its_camera(tmp_path: Path):
    """``openral run --serve`` with two cameras: /api/status lists both, each with its skill;
    ExecuteSkill naming the second camera runs there while the first camera's skill runs on."""
    sources = ["--source", "head=test:320x240@15", "--source", "wrist=test:320x240@15"]
    for served, _ in _serve(tmp_path, "127.0.0.1:0", *sources, "--max-fps", "5"):
        wait_for(
            lambda s=served: s.status()["skill"]["state"] == "running", 60, "the skill on head"
        )
        cams = {c["sensor_id"]: c for c in served.status()["cameras"]}
        assert set(cams) == {"head", "wrist"}
        assert cams["head"]["skill_state"] == "running" and cams["wrist"]["skill"] is None
        args = b'{"skill": "nanodet-coco", "camera": "wrist"}'
        code, out = served.post("/api/tools/ExecuteSkill", args, "application/json")
        assert code == 200 and out["activation"]["camera"] == "wrist", out
        cams = {c["sensor_id"]: c for c in served.status()["cameras"]}
        assert cams["wrist"]["skill_state"] == "running"
        assert cams["head"]["skill_state"] == "running"
        assert cams["head"]["activation"] == 1  # not switched by wrist's activation
        code, out = served.post(
            "/api/tools/ExecuteSkill", b'{"skill": "nanodet-coco", "camera": "tail"}',
            "application/json",
        )  # fmt: skip
        assert code == 422 and out["error"]["code"] == "unknown_camera", out


@pytest.mark.skipif(chromium_path() is None, reason="no chromium (apt install chromium)")
def test_the_page_shows_each_camera_with_its_own_boxes_and_buttons(tmp_path: Path):
    """``openral run --serve`` with two cameras, a skill on each: the page has a camera
    selector; the camera chosen is the one whose video branch exists, whose results are drawn
    (sensor_id) and whose skill the buttons cancel; an unknown camera's video is a typed 404."""
    sources = ["--source", "head=test:320x240@15", "--source", "wrist=default"]
    for served, _ in _serve(tmp_path / "run", "127.0.0.1:0", *sources, "--max-fps", "5"):
        args = b'{"skill": "nanodet-coco", "camera": "wrist"}'
        code, out = served.post("/api/tools/ExecuteSkill", args, "application/json")
        assert code == 200, out
        assert served.status()["video_cameras"] == ["head", "wrist"]
        code, body = served.get("/video.mjpg?camera=tail")
        assert code == 404 and json.loads(body)["error"]["code"] == "unknown_camera", body
        browser = Chromium(tmp_path / "profile")
        try:
            tab = browser.new_tab(served.url)
            tab.wait_js(
                "[...document.getElementById('cameras').options].map((o) => o.value).join()"
                " === 'head,wrist' && !document.getElementById('cameras').hidden",
                30,
                "the camera selector",
            )
            drawn = "document.getElementById('objects').dataset.camera"
            tab.wait_js(f"{drawn} === 'head'", 30, "head's results on head's video")
            assert "dashboard-head" in served.branches()
            tab.js(
                "const s = document.getElementById('cameras'); s.value = 'wrist';"
                "s.dispatchEvent(new Event('change'))"
            )
            tab.wait_js(
                "document.querySelector('#objects tbody').textContent.includes('person')",
                60,
                "a person in the wrist camera's photos",
            )
            assert tab.js(drawn) == "wrist"

            def videos(served: Served = served) -> set[str]:  # every bus's video branches
                cams = served.status()["cameras"]
                return {b["name"] for c in cams for b in c["branches"] if "dash" in b["name"]}

            wait_for(lambda: videos() == {"dashboard-wrist"}, 20, "the video moved to wrist")
            tab.wait_js(  # the tables are the chosen camera's too
                "document.querySelector('#branches tbody').textContent.includes('dashboard-wrist')",
                20,
                "wrist's branches in the table",
            )
            tab.wait_js(
                "document.getElementById('frameinfo').textContent.includes('(this picture)')",
                30,
                "a wrist picture with its own result",
            )
            tab.wait_js("document.getElementById('skills').options.length > 0", 20, "skills")
            tab.js("document.getElementById('cancel').click()")
            tab.wait_js(
                "document.getElementById('message').textContent.includes('stopped nanodet-coco')",
                20,
                "the cancel's answer",
            )
            cams = {c["sensor_id"]: c for c in served.status()["cameras"]}
            assert cams["wrist"]["skill_state"] == "stopped"
            assert cams["head"]["skill_state"] == "running"  # the button cancelled wrist only
            browser.close_tab(tab)
        finally:
            browser.close()

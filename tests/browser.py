"""Headless Chromium (Debian's ``chromium``) driven over the DevTools protocol, for page tests.

A real browser: it runs the page's JavaScript, decodes the video, draws the canvas. Only the few
protocol calls the tests need (navigate, evaluate, screenshot, open/close tabs), over
``websocket-client``.
"""

from __future__ import annotations

import base64
import itertools
import json
import re
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import Any

import websocket


def chromium_path() -> str | None:
    """The browser, if this machine has it."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


class Tab:
    """One page of the browser."""

    def __init__(self, ws_url: str, target_id: str):
        self.target_id = target_id
        self._ws = websocket.create_connection(ws_url, timeout=30, suppress_origin=True)
        self._ids = itertools.count(1)

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """Sends one command and returns its result (events in between are skipped)."""
        n = next(self._ids)
        self._ws.send(json.dumps({"id": n, "method": method, "params": params}))
        while True:
            msg = json.loads(self._ws.recv())
            if msg.get("id") == n:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                result: dict[str, Any] = msg.get("result", {})
                return result

    def goto(self, url: str) -> None:
        self.call("Page.enable")
        self.call("Page.navigate", url=url)

    def js(self, expression: str) -> Any:
        """The value of a JavaScript expression (promises awaited)."""
        r = self.call(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True
        )
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_js(self, expression: str, timeout: float, what: str) -> Any:
        """Polls ``expression`` until it is truthy; its value."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                v = self.js(expression)
            except RuntimeError as e:  # the page is not there yet
                v = e
            else:
                if v:
                    return v
            if time.monotonic() > deadline:
                raise AssertionError(f"the page never showed {what} ({expression} = {v!r})")
            time.sleep(0.2)

    def screenshot(self) -> bytes:
        """A PNG of the page."""
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        self._ws.close()


class Chromium:
    """A headless Chromium with a private profile; close() ends it."""

    def __init__(self, profile: Path, width: int = 1400, height: int = 1000):
        exe = chromium_path()
        assert exe is not None, "no chromium"
        self.proc = subprocess.Popen(
            [
                exe,
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--no-first-run",
                "--disable-extensions",
                f"--window-size={width},{height}",
                "--remote-debugging-port=0",
                "--remote-allow-origins=*",
                f"--user-data-dir={profile}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stderr is not None
        deadline = time.monotonic() + 60
        port = None
        for line in self.proc.stderr:
            m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
            if m:
                port = int(m.group(1))
                break
            if time.monotonic() > deadline:
                break
        if port is None:
            self.close()
            raise RuntimeError("chromium did not open its DevTools port")
        self.http = f"http://127.0.0.1:{port}"
        # stderr is not read past here: chromium's warnings must not fill the pipe.
        self.proc.stderr.close()

    def _json(self, path: str, method: str = "GET") -> Any:
        req = urllib.request.Request(self.http + path, method=method)
        with urllib.request.urlopen(req, timeout=30) as r:
            return json.loads(r.read())

    def new_tab(self, url: str) -> Tab:
        """Opens ``url`` in a new tab."""
        t = self._json("/json/new?about:blank", method="PUT")
        tab = Tab(t["webSocketDebuggerUrl"], t["id"])
        tab.goto(url)
        return tab

    def close_tab(self, tab: Tab) -> None:
        tab.close()
        with urllib.request.urlopen(self.http + f"/json/close/{tab.target_id}", timeout=30):
            pass  # "Target is closing"

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)

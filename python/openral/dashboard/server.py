"""The dashboard's server: starlette routes on uvicorn, on a thread of the process with the bus.

See :mod:`openral.dashboard` for what it serves.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import threading
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable, Iterator
from importlib import resources
from typing import Any

import uvicorn
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector
from sse_starlette import EventSourceResponse
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import Request
from starlette.responses import JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from openral.bus import BranchSpec, CameraBus, Frame
from openral.errors import OpenralError, RequestRefused
from openral.httpdoor import (
    DEFAULT_ADDRESS,
    DEFAULT_TOOL_BURST,
    DEFAULT_TOOL_RATE,
    DoorGuard,
    ToolRateLimit,
    check_token,
    is_loopback,
    listen,
    parse_address,
    refusal,
)
from openral.lifecycle import Started, join_thread
from openral.ondemand import BusSource, OnDemandBranch
from openral.schemas import ObjectsMetadata
from openral.skills.activation import ActivationEvent, EventKind
from openral.skills.doors import PlannerTools
from openral.skills.goal import bounded_json
from openral.skills.router import SkillRouter
from openral.skills.runner import SkillRunner, SkillState

__all__ = ["DEFAULT_ADDRESS", "Dashboard", "parse_address"]  # the last two from openral.httpdoor

log = logging.getLogger("openral.dashboard")

#: The multipart boundary of ``/video.mjpg``.
BOUNDARY = "openralframe"
#: Results a slow ``/events`` client may fall behind before it loses the oldest.
EVENTS_DEPTH = 64
#: Seconds between two ``status`` events (an activation that starts or ends sends one at once).
STATUS_PERIOD_S = 1.0
#: Seconds the skills list of ``status`` is reused.
SKILLS_TTL_S = 10.0
#: Capture → result latency buckets (seconds) of ``openral_detection_latency_seconds``.
LATENCY_BUCKETS = (0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class _Fanout:
    """Hands items from any thread to every subscriber's queue on the server's event loop; a
    full queue loses its oldest item (a slow subscriber skips, nobody waits)."""

    def __init__(self, depth: int):
        self.depth = depth
        self._subs: set[asyncio.Queue[Any]] = set()
        self._loop: asyncio.AbstractEventLoop | None = None

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def __len__(self) -> int:
        return len(self._subs)

    def subscribe(self) -> asyncio.Queue[Any]:
        q: asyncio.Queue[Any] = asyncio.Queue(self.depth)
        self._subs.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue[Any]) -> None:
        self._subs.discard(q)

    def publish(self, item: Any) -> None:
        loop = self._loop
        if loop is None or not self._subs:
            return
        with contextlib.suppress(RuntimeError):  # the loop has closed: the server is gone
            loop.call_soon_threadsafe(self._put, item)

    def _put(self, item: Any) -> None:
        for q in self._subs:
            if q.full():
                q.get_nowait()
            q.put_nowait(item)


class _Collector(Collector):
    """The bus's, branches' and skill's numbers, read when ``/metrics`` is scraped."""

    def __init__(self, dash: Dashboard):
        self.dash = dash

    def collect(self) -> Iterator[Metric]:
        dash, bus = self.dash, self.dash.bus
        sensor = bus.sensor_id
        src = CounterMetricFamily(
            "openral_source_frames", "Frames the camera source produced.", labels=["sensor"]
        )
        src.add_metric([sensor], bus.source_frames)
        yield src
        frames = CounterMetricFamily(
            "openral_leg_frames", "Frames a permanent leg received.", labels=["sensor", "leg"]
        )
        gaps = CounterMetricFamily(
            "openral_leg_gaps", "Frames a permanent leg missed.", labels=["sensor", "leg"]
        )
        fps = GaugeMetricFamily("openral_leg_fps", "A leg's frame rate.", labels=["sensor", "leg"])
        p99 = GaugeMetricFamily(
            "openral_leg_interarrival_p99_seconds",
            "99th percentile of a leg's frame inter-arrival time.",
            labels=["sensor", "leg"],
        )
        for leg in (bus.policy, bus.observability):
            ls = leg.stats()
            frames.add_metric([sensor, leg.name], ls.received)
            gaps.add_metric([sensor, leg.name], ls.gaps)
            fps.add_metric([sensor, leg.name], ls.fps)
            p99.add_metric([sensor, leg.name], ls.p99_interarrival_ms / 1e3)
        yield from (frames, gaps, fps, p99)
        per_branch = {
            k: CounterMetricFamily(f"openral_branch_{k}", what, labels=["sensor", "branch"])
            for k, what in (
                ("received", "Frames that reached a branch's queue."),
                ("dropped", "Frames a branch dropped, the oldest first (its consumer was behind)."),
                ("rate_limited", "Frames a branch skipped to keep its max_fps."),
                ("delivered", "Frames a branch's consumer took."),
            )
        }
        for b in bus.branches():
            bs = b.stats()
            for k, fam in per_branch.items():
                fam.add_metric([sensor, b.name], getattr(bs, k))
        yield from per_branch.values()
        viewers = GaugeMetricFamily(
            "openral_dashboard_viewers", "Browsers watching the live video.", labels=["sensor"]
        )
        for cam, fan in dash._videos.items():
            viewers.add_metric([cam], len(fan))
        yield viewers
        results = CounterMetricFamily(
            "openral_detector_results", "Results the dashboard received.", labels=["sensor"]
        )
        for cam, n in sorted(dash.results_by_camera.items()):
            results.add_metric([cam], n)
        yield results
        if dash.runner is None:
            return
        st = dash.runner.status()  # a router's: its default camera's
        state = GaugeMetricFamily(
            "openral_skill_state", "1 for the skill runner's state.", labels=["skill", "state"]
        )
        for one in SkillState:
            state.add_metric([st.skill or "", one.value], 1.0 if st.state is one else 0.0)
        yield state
        if st.runner is not None:
            inf = GaugeMetricFamily(
                "openral_detector_inference_seconds",
                "Model time per frame of the active detector.",
                labels=["skill", "quantile"],
            )
            inf.add_metric([st.skill or "", "0.5"], st.runner.inference_ms_p50 / 1e3)
            inf.add_metric([st.skill or "", "0.99"], st.runner.inference_ms_p99 / 1e3)
            yield inf


class Dashboard(Started):
    """The live dashboard of a camera bus and its skill runner, or of a robot's cameras and
    their :class:`SkillRouter`.

    Also the result sink that feeds it: pass it among a :class:`SkillRunner`'s sinks (a
    router's: every camera's), then :meth:`start` it with that runner or router. With a router,
    the page has a camera selector: each camera's video (``/video.mjpg?camera=<id>``, a branch of
    that camera's bus while someone watches it, following a camera the robot restarted) with its
    own results drawn on it, and the buttons act on that camera.

    Args:
        bus: The camera bus.
        host: Address to listen on (loopback unless named; ``0.0.0.0`` for every interface).
        port: Port (0: any free one, see :attr:`url`).
        video_fps: The live video's rate.
        video_size: Its picture (the camera's letterboxed into it; ``None``: the camera's size).
        jpeg_quality: Its JPEG quality (``None``: the bus's default).
        token: The token every request but ``/metrics`` must carry (see
            :mod:`openral.httpdoor`); required on any address but loopback.
        tool_rate: Tool calls a second one client address may make, on average.
        tool_burst: Tool calls it may make at once.
    """

    def __init__(
        self,
        bus: CameraBus,
        *,
        host: str = DEFAULT_ADDRESS[0],
        port: int = DEFAULT_ADDRESS[1],
        video_fps: float = 15.0,
        video_size: tuple[int, int] | None = (960, 540),
        jpeg_quality: int | None = None,
        token: str | None = None,
        tool_rate: float = DEFAULT_TOOL_RATE,
        tool_burst: int = DEFAULT_TOOL_BURST,
    ):
        self.bus = bus
        self.host, self.port = host, port
        self.token = token
        self._rate = ToolRateLimit(tool_rate, tool_burst)
        self.runner: SkillRunner | SkillRouter | None = None
        self.tools: PlannerTools | None = None
        self.video_fps, self.video_size, self.jpeg_quality = video_fps, video_size, jpeg_quality
        self.results = 0
        #: Results received, by their camera (``sensor_id``).
        self.results_by_camera: Counter[str] = Counter({bus.sensor_id: 0})
        self._skills_cache: tuple[float, list[dict[str, Any]]] | None = None
        # Per camera: its viewers (each gets the newest picture only) and its video branch.
        self._videos: dict[str, _Fanout] = {}
        self._taps: dict[str, OnDemandBranch] = {}
        self._objects = _Fanout(EVENTS_DEPTH)
        self._closing = threading.Event()
        self._unwatch: Callable[[], None] | None = None
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None
        self._lingering = 0  # server threads that outlived stop()'s wait
        self._registry = CollectorRegistry()
        self._latency = Histogram(
            "openral_detection_latency_seconds",
            "Capture → result time of the active detector's results.",
            ["sensor"],
            buckets=LATENCY_BUCKETS,
            registry=self._registry,
        )
        self._registry.register(_Collector(self))
        self._add_video(bus.sensor_id, bus)

    def _add_video(self, camera: str, bus: BusSource) -> None:
        """The live video of ``camera`` (replacing one it had: the tap must not be running)."""
        fan = self._videos.setdefault(camera, _Fanout(1))
        self._taps[camera] = OnDemandBranch(
            bus,
            functools.partial(self._video_spec, camera),
            wanted=lambda: len(fan) > 0,
            deliver=functools.partial(self._on_picture, fan),
        )

    # -- the sink ---------------------------------------------------------------------------

    def __call__(self, meta: ObjectsMetadata) -> None:
        """Takes one result (a runner's sink)."""
        self.results += 1
        self.results_by_camera[meta.sensor_id] += 1
        age = (time.time_ns() - meta.stamp_ns) / 1e9
        if 0 <= age < 3600:  # a replay's recorded stamps are not now
            self._latency.labels(meta.sensor_id).observe(age)
        if len(self._objects):  # serialized only when someone listens
            self._objects.publish(("objects", meta.to_json_line()))

    # -- lifecycle --------------------------------------------------------------------------

    @property
    def url(self) -> str:
        """Where the page is (with the port actually bound)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    @property
    def page_url(self) -> str:
        """:attr:`url` with the token, as a person opens it."""
        return self.url + (f"?token={self.token}" if self.token else "")

    @property
    def viewers(self) -> int:
        """Browsers watching a live video now (any camera's)."""
        return sum(len(fan) for fan in self._videos.values())

    @property
    def cameras(self) -> list[str]:
        """The cameras whose video it serves (the first: this dashboard's bus's)."""
        return list(self._taps)

    @property
    def lingering_threads(self) -> int:
        """Its threads (the server's, the live video's) that did not end within
        :meth:`stop`'s wait (each was logged)."""
        return self._lingering + sum(t.lingering for t in self._taps.values())

    @property
    def video_branch(self) -> str | None:
        """The live video's branch of this dashboard's bus while someone watches it."""
        b = self._taps[self.bus.sensor_id].branch
        return b.name if b is not None else None

    def start(self, runner: SkillRunner | SkillRouter | None = None) -> Dashboard:
        """Binds the address and serves on a thread; with ``runner`` (or the one set before), the
        buttons and the skill status act on it. A :class:`SkillRouter` adds every camera's
        skill to ``/api/status`` (``cameras``), takes tool calls naming a ``camera`` and serves
        every camera's video (this dashboard's bus is the one the page shows first).

        Raises:
            OpenralError: No token on an address other than loopback (``token_required``), a
                short one (``weak_token``), or the address cannot be bound (``address_in_use``,
                ``address_unavailable``: not an address of this host).
        """
        if self._thread is not None:
            return self
        check_token(self.host, self.token)
        if runner is not None:
            self.runner = runner
        self.tools = PlannerTools(self.runner) if self.runner is not None else None
        if self.runner is not None and self._unwatch is None:
            self._unwatch = self.runner.watch(self._on_activation)
        router = self.runner
        if isinstance(router, SkillRouter) and router.lists_cameras:
            for cam in router.cameras:  # each follows its camera's bus (a restart: the new one)
                self._add_video(cam, functools.partial(router.bus, cam))
        sock = listen(self.host, self.port, "the dashboard")
        self.port = sock.getsockname()[1]
        config = uvicorn.Config(
            self._app(),
            log_level="warning",
            access_log=False,
            lifespan="off",
            timeout_graceful_shutdown=2,
        )
        self._server = server = uvicorn.Server(config)
        self._closing.clear()
        for tap in self._taps.values():
            tap.start()
        self._thread = threading.Thread(
            target=server.run, kwargs={"sockets": [sock]}, name="openral-dashboard", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + 10
        while not server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise OpenralError(f"the dashboard did not start on {self.url}", code="internal")
            time.sleep(0.01)
        log.info("dashboard at %s", self.url)
        return self

    def stop(self) -> None:
        """Ends every stream, stops the server and detaches the video branch. Idempotent."""
        self._closing.set()
        if self._unwatch is not None:
            self._unwatch()
            self._unwatch = None
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            if not join_thread(self._thread, 10, f"dashboard at {self.url}"):
                self._lingering += 1
            self._thread = None
        self._server = None
        for tap in self._taps.values():
            tap.stop()

    # -- what the routes serve ----------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """``/api/status``: the camera, its legs and branches, the skill, the skills offered;
        with a router, every camera's too (``cameras``: each one's skill, legs and branches)."""
        bus = self.bus
        out: dict[str, Any] = {
            "sensor_id": bus.sensor_id,
            "source": bus.source_description,
            "state": bus.state,
            "source_frames": bus.source_frames,
            **_legs_and_branches(bus),
            "viewers": self.viewers,
            "video_cameras": self.cameras,
            "results": self.results,
            "lingering_threads": self.lingering_threads,
        }
        if self.tools is not None:
            out["skill"] = self.tools.status()
            out["skills"] = self._skills()
            out["cameras"] = [
                {
                    "sensor_id": cam,
                    "state": st["camera"]["state"],
                    "source": st["camera"].get("source"),
                    "skill": st["skill"],
                    "skill_state": st["state"],
                    "activation": st["activation"],
                    "error_code": st["error_code"],
                    **self._camera_legs(cam),
                }
                for cam, st in out["skill"]["cameras"].items()
            ]
        return out

    def _camera_legs(self, camera: str) -> dict[str, Any]:
        """``camera``'s legs and branches, from its bus now (none while it has no bus)."""
        try:
            bus = self.tools.router.bus(camera) if self.tools is not None else self.bus
            return _legs_and_branches(bus)
        except OpenralError:  # no running bus now (the robot restarts it), or it just stopped
            return {"legs": [], "branches": []}

    def _skills(self) -> list[dict[str, Any]]:
        """The registry's skills, for the page's list (asked again every ``SKILLS_TTL_S``: the
        tier checks behind it are not free)."""
        now = time.monotonic()
        cached = self._skills_cache
        if cached is not None and now - cached[0] < SKILLS_TTL_S:
            return cached[1]
        assert self.tools is not None
        keys = ("name", "kind", "offered", "description", "excluded_because")
        skills = [{k: s[k] for k in keys if k in s} for s in self.tools.skills()["skills"]]
        self._skills_cache = (now, skills)
        return skills

    def _video_spec(self, camera: str) -> BranchSpec:
        return BranchSpec(
            name=f"dashboard-{camera}",
            format="JPEG",
            width=self.video_size[0] if self.video_size else None,
            height=self.video_size[1] if self.video_size else None,
            resize="letterbox",
            max_fps=self.video_fps,
            queue_depth=1,
            jpeg_quality=self.jpeg_quality,
        )

    def _on_activation(self, event: ActivationEvent) -> None:
        """A watcher of the runner: an activation started or ended reaches ``/events`` at once
        (``activation``, then a fresh ``status``); its progress travels as ``objects``."""
        if event.kind is not EventKind.PROGRESS and len(self._objects):
            self._objects.publish(("activation", json.dumps(event.to_dict())))

    def _on_picture(self, fan: _Fanout, frame: Frame) -> None:
        fan.publish(
            (
                frame.array.tobytes(),
                f"X-Capture-Ns: {frame.capture_ns}\r\nX-Seq: {frame.seq}\r\n"
                f"X-Source-Size: {frame.source_width}x{frame.source_height}\r\n",
            )
        )

    def _app(self) -> Starlette:
        static = resources.files("openral.dashboard") / "static"
        middleware = [Middleware(DoorGuard, token=self.token, open_paths=("/metrics", "/static/"))]
        if is_loopback(self.host):
            # A page elsewhere that renames itself to 127.0.0.1 (DNS rebinding) gets nothing.
            middleware.append(
                Middleware(
                    TrustedHostMiddleware,
                    allowed_hosts=["127.0.0.1", "localhost", "[::1]", "::1"],
                )
            )
        app = Starlette(
            routes=[
                Route("/", self._index),
                Route("/video.mjpg", self._mjpeg),
                Route("/events", self._events),
                Route("/api/status", self._status),
                Route("/api/tools/{name}", self._tool, methods=["POST"]),
                Route("/metrics", self._metrics),
                Mount("/static", StaticFiles(directory=str(static)), name="static"),
            ],
            middleware=middleware,
        )
        return app

    async def _index(self, request: Request) -> Response:
        page = (resources.files("openral.dashboard") / "static" / "index.html").read_text()
        if self.token is not None:  # the guard let this request in: it had the token
            meta = f'<meta name="openral-token" content="{self.token}">'
            page = page.replace("</head>", f"{meta}\n</head>", 1)
        self._bind_loop()
        return Response(page, media_type="text/html", headers={"Cache-Control": "no-store"})

    def _bind_loop(self) -> None:
        loop = asyncio.get_running_loop()
        for fan in self._videos.values():
            fan.bind(loop)
        self._objects.bind(loop)

    async def _mjpeg(self, request: Request) -> Response:
        """``/video.mjpg[?camera=<id>]``: a camera's live video (default: this dashboard's
        bus's); 404 with code ``unknown_camera`` for a camera it does not serve."""
        camera = request.query_params.get("camera") or self.bus.sensor_id
        fan, tap = self._videos.get(camera), self._taps.get(camera)
        if fan is None or tap is None:
            e = RequestRefused(
                f"no camera {camera!r} here; cameras: {', '.join(self._taps)}",
                code="unknown_camera",
            )
            return refusal(404, e)
        self._bind_loop()
        q = fan.subscribe()
        tap.wake()  # the first viewer: attach now, not at the next poll

        async def parts() -> AsyncIterator[bytes]:
            try:
                while not self._closing.is_set():
                    try:
                        jpeg, stamps = await asyncio.wait_for(q.get(), 0.5)
                    except TimeoutError:
                        continue
                    head = (
                        f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                        f"Content-Length: {len(jpeg)}\r\n{stamps}\r\n"
                    )
                    yield head.encode() + jpeg + b"\r\n"
            finally:
                fan.unsubscribe(q)

        return StreamingResponse(
            parts(),
            media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}",
            headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
        )

    async def _events(self, request: Request) -> Response:
        self._bind_loop()
        q = self._objects.subscribe()
        loop = asyncio.get_running_loop()

        async def events() -> AsyncIterator[dict[str, str]]:
            try:
                yield {"event": "status", "data": json.dumps(await run_in_threadpool(self.status))}
                next_status = loop.time() + STATUS_PERIOD_S
                while not self._closing.is_set():
                    try:
                        kind, line = await asyncio.wait_for(
                            q.get(), max(0.0, next_status - loop.time())
                        )
                        yield {"event": kind, "data": line}
                        if kind == "activation":  # the skill's state changed: say so now
                            next_status = loop.time()
                    except TimeoutError:
                        status = await run_in_threadpool(self.status)
                        yield {"event": "status", "data": json.dumps(status)}
                        next_status = loop.time() + STATUS_PERIOD_S
            finally:
                self._objects.unsubscribe(q)

        return EventSourceResponse(events(), ping=15)

    def _status(self, request: Request) -> Response:
        return JSONResponse(self.status())

    async def _tool(self, request: Request) -> Response:
        """``POST /api/tools/<name>``: one tool call, its arguments the JSON body (the guard
        bounded its size: 413); 400 for JSON too deep or not JSON, 415 for another media type,
        429 over the client's rate, 422 for a call the tool refused, 503 without a runner."""
        name = request.path_params["name"]
        tools = self.tools
        if tools is None:
            e = RequestRefused("no skill runner behind this bus", code="no_runner")
            return refusal(503, e)
        # JSON only: a form on another site cannot send it without asking first (CORS).
        if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
            e = RequestRefused(
                "send the arguments as application/json", code="unsupported_media_type"
            )
            return refusal(415, e)
        limited = self._rate.check(request.client.host if request.client else "unknown")
        if limited is not None:
            return refusal(429, limited[0], {"Retry-After": str(limited[1])})
        body = (await request.body()).decode("utf-8", errors="replace")
        try:
            args = bounded_json(body, "the body") if body.strip() else None
        except RequestRefused as e:
            return refusal(400, e)
        result = await run_in_threadpool(tools.call, name, args)
        return JSONResponse(result.data, 200 if result.ok else 422)

    def _metrics(self, request: Request) -> Response:
        return Response(generate_latest(self._registry), media_type=CONTENT_TYPE_LATEST)


def _legs_and_branches(bus: CameraBus) -> dict[str, list[dict[str, Any]]]:
    """A bus's permanent legs and its branches, with their counters."""
    legs = []
    for leg in (bus.policy, bus.observability):
        s = leg.stats()
        legs.append(
            {
                "name": leg.name,
                "received": s.received,
                "gaps": s.gaps,
                "fps": round(s.fps, 2),
                "p99_ms": round(s.p99_interarrival_ms, 2),
                "max_ms": round(s.max_interarrival_ms, 2),
            }
        )
    branches = []
    for b in bus.branches():
        st = b.stats()
        branches.append(
            {
                "name": b.name,
                "received": st.received,
                "dropped": st.dropped,
                "rate_limited": st.rate_limited,
                "delivered": st.delivered,
            }
        )
    return {"legs": legs, "branches": branches}

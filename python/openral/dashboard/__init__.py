"""The live dashboard of ``openral run --serve``: the camera, the boxes, the legs, the buttons.

::

    tee ─► branch JPEG, max_fps (only while a browser watches) ─► /video.mjpg  (multipart JPEG,
                                                                   X-Capture-Ns per part)
    detector runner ──sink──► /events   (server-sent events: objects, status once a second)
    SkillRunner.watch ──────► /events   (activation: started / ended at once, then status)
    PlannerTools (ExecuteSkill, CancelSkill, ...) ◄── POST /api/tools/<name>
    /api/status (JSON), /metrics (Prometheus text), /  (the page; no asset from elsewhere)

The page draws the boxes over the video itself, pairing each picture with the result of the same
capture time (or the latest one before it). A robot of several cameras (a
:class:`~openral.skills.SkillRouter`) gets a camera selector: each camera's video is
``/video.mjpg?camera=<id>`` (a branch of that camera's bus while someone watches it, on its new
bus after a restart), the boxes drawn on it are its results (their ``sensor_id``), and the
buttons act on it. Several browsers may watch at once: each gets the
newest picture and skips what it could not take in time; a slow viewer never holds the bus, the
detector or another viewer. Served by uvicorn (starlette) on its own thread, on 127.0.0.1 unless
another address is named.
"""

from openral.dashboard.server import DEFAULT_ADDRESS, Dashboard, parse_address

__all__ = ["DEFAULT_ADDRESS", "Dashboard", "parse_address"]

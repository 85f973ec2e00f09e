"""``/diagnostics`` for the bus: what a robot's monitoring (rqt_robot_monitor, Foxglove) shows.

Once a second the bridge publishes a ``diagnostic_msgs/DiagnosticArray`` with one status per
thing that can go wrong:

- ``openral: camera <sensor>`` — the source and its state; ERROR when the source failed (or,
  for a camera the robot restarts, while it has no running bus: the bridge reports its new bus);
- ``openral: leg policy`` / ``leg observability`` — received, gaps, fps, p99 inter-arrival;
  WARN when gaps appeared since the last report;
- ``openral: branch <name>`` — received, delivered, dropped, rate-limited, lag; WARN when
  frames keep arriving and its consumer takes none (a stalled consumer);
- ``openral: skill`` — the active skill, its state, frames, drops, p50/p99 latency, results
  per second (and the sidecar's state for a VLM skill); ERROR when it failed, WARN when it runs
  but has processed nothing over the last few seconds (a stalled detector).

:class:`Diagnostics` keeps the previous counters to judge what changed between two reports.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

from openral.bus import CameraBus
from openral.errors import OpenralError
from openral.ros.convert import stamp_to_ros

if TYPE_CHECKING:
    from openral.ondemand import BusSource
    from openral.skills import SkillRunner

__all__ = ["STALL_S", "Diagnostics"]

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR

STALL_S = 3.0
"""A consumer or detector that takes nothing for this long while frames arrive is stalled."""


def _kv(values: dict[str, Any]) -> list[Any]:
    return [KeyValue(key=k, value=f"{v:.3f}" if isinstance(v, float) else str(v))
            for k, v in values.items()]  # fmt: skip


def _status(level: bytes, name: str, message: str, hardware_id: str, values: dict[str, Any]) -> Any:
    return DiagnosticStatus(
        level=level, name=name, message=message, hardware_id=hardware_id, values=_kv(values)
    )


@dataclass
class _Seen:
    """A counter's last value and when it last moved."""

    value: int = 0
    moved_at: float = field(default_factory=time.monotonic)

    def update(self, value: int, now: float) -> bool:
        """Records ``value``; whether it moved since the last update."""
        moved = value != self.value
        if moved:
            self.value, self.moved_at = value, now
        return moved


class Diagnostics:
    """Builds the bus's DiagnosticArray, one report after another.

    Args:
        bus: The camera bus, or a function returning the camera's bus now (a camera the robot
            restarted is reported from its new bus; while it has none, the camera is ERROR).
        runner: The skill runner whose skill is reported, if any.
        sensor_id: The camera's id (the statuses' ``hardware_id``).
    """

    def __init__(self, bus: BusSource, runner: SkillRunner | None, sensor_id: str):
        self._source = bus
        self.runner = runner
        self.sensor_id = sensor_id
        self._gaps: dict[str, int] = {}
        self._delivered: dict[str, _Seen] = {}
        self._received: dict[str, _Seen] = {}
        self._frames = _Seen()

    def report(self) -> Any:
        """The ``DiagnosticArray`` for now."""
        now = time.monotonic()
        source = self._source
        try:
            bus = source if isinstance(source, CameraBus) else source()
        except OpenralError as e:  # no running bus now: the robot is restarting the camera
            name, sid = f"openral: camera {self.sensor_id}", self.sensor_id
            statuses = [_status(ERROR, name, f"not running: {e}", sid, {"state": "failed"})]
        else:
            statuses = [self._camera(bus), *self._legs(bus), *self._branches(bus, now)]
        if self.runner is not None:
            statuses.append(self._skill(now))
        return DiagnosticArray(header=Header(stamp=stamp_to_ros(time.time_ns())), status=statuses)

    def _camera(self, bus: CameraBus) -> Any:
        state = bus.state
        level = ERROR if state == "error" else OK
        message = (bus.last_error or state) if level == ERROR else state
        values = {"source": bus.source_description, "state": state, "frames": bus.source_frames}
        return _status(level, f"openral: camera {self.sensor_id}", message, self.sensor_id, values)

    def _legs(self, bus: CameraBus) -> list[Any]:
        out = []
        for leg in (bus.policy, bus.observability):
            s = leg.stats()
            new_gaps = s.gaps - self._gaps.get(leg.name, 0)
            self._gaps[leg.name] = s.gaps
            if new_gaps > 0:
                level, message = WARN, f"{new_gaps} gap(s) since the last report"
            else:
                level, message = OK, f"{s.fps:.1f} fps"
            values = {
                "received": s.received,
                "gaps": s.gaps,
                "fps": s.fps,
                "p99_interarrival_ms": s.p99_interarrival_ms,
            }
            out.append(_status(level, f"openral: leg {leg.name}", message, self.sensor_id, values))
        return out

    def _branches(self, bus: CameraBus, now: float) -> list[Any]:
        out = []
        names = set()
        for b in bus.branches():
            names.add(b.name)
            s = b.stats()
            delivered = self._delivered.setdefault(b.name, _Seen(s.delivered, now))
            received = self._received.setdefault(b.name, _Seen(s.received, now))
            delivered.update(s.delivered, now)
            received.update(s.received, now)
            stalled = received.moved_at - delivered.moved_at > STALL_S
            level, message = (
                (WARN, f"stalled: its consumer took nothing for {now - delivered.moved_at:.0f} s")
                if stalled
                else (OK, "consumed")
            )
            values = {
                "received": s.received,
                "delivered": s.delivered,
                "dropped": s.dropped,
                "rate_limited": s.rate_limited,
                "last_lag_us": s.last_lag_us,
            }
            out.append(_status(level, f"openral: branch {b.name}", message, self.sensor_id, values))
        for gone in set(self._delivered) - names:  # detached: forget it
            self._delivered.pop(gone, None)
            self._received.pop(gone, None)
        return out

    def _skill(self, now: float) -> Any:
        assert self.runner is not None
        st = self.runner.status()
        r = st.runner
        values: dict[str, Any] = {"skill": st.skill or "", "state": st.state.value}
        if r is not None:
            values.update(
                frames=r.frames_processed,
                dropped=r.dropped_frames,
                inference_ms_p50=r.inference_ms_p50,
                inference_ms_p99=r.inference_ms_p99,
                results_fps=r.fps,
            )
        if st.last_error:
            values["last_error"] = st.last_error
        sidecar = self.runner.sidecar_status()
        if sidecar is not None:
            values.update({f"sidecar_{k}": v for k, v in sidecar.items()})
        running = st.state.value == "running"
        if not running:
            self._frames = _Seen(r.frames_processed if r else 0, now)
        moved = self._frames.update(r.frames_processed if r else 0, now)
        if st.state.value == "failed":
            level, message = ERROR, st.last_error or "failed"
        elif running and not moved and now - self._frames.moved_at > STALL_S:
            level, message = (
                WARN,
                f"stalled: no frame processed for {now - self._frames.moved_at:.0f} s",
            )
        else:
            level, message = OK, st.state.value
        return _status(level, "openral: skill", message, self.sensor_id, values)

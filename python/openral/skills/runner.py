"""``SkillRunner``: what the reasoner's tool calls do. Activate = attach, cancel = detach.

``ExecuteSkill`` on a detector skill builds its detector (on the tier the capability probe picks),
attaches its tee branch and starts it; ``CancelSkill``, the call's deadline or :meth:`deactivate`
detaches it. One skill is active at a time (activating another first stops the current one; the
bus's TeeManager already holds many branches). A detector that fails is stopped and reported in
:meth:`SkillRunner.status`; the bus is never touched.
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from openral.bus import CameraBus
from openral.detectors import (
    Detector,
    DetectorRunner,
    RunnerStats,
    build_manifest_detector,
)
from openral.detectors.runner import FrameSink, Sink
from openral.errors import DetectorError, SkillError
from openral.schemas import AnyManifest, DetectorManifest
from openral.skills.palette import AnyToolCall, CancelSkill, ExecuteSkill, SetDetectorQuery
from openral.skills.registry import SkillRegistry

__all__ = ["SkillRunner", "SkillState", "SkillStatus"]

log = logging.getLogger("openral.skills")


class SkillState(enum.StrEnum):
    """Where the runner's skill is."""

    IDLE = "idle"
    RUNNING = "running"
    STOPPED = "stopped"
    FAILED = "failed"


@dataclass(frozen=True)
class SkillStatus:
    """The runner's state as the reasoner (or a person) can query it.

    Attributes:
        skill: The active (or last) skill's name.
        state: ``idle``, ``running``, ``stopped`` or ``failed``.
        branch: Its tee branch while running.
        started_ns: When it was activated (Unix ns).
        deadline_ns: When it will be deactivated, if a deadline was given (Unix ns).
        stop_reason: Why it stopped (cancel, deadline, switch, failure).
        last_error: The error that stopped it, if it failed.
        runner: The detector runner's stats.
    """

    skill: str | None
    state: SkillState
    branch: str | None = None
    started_ns: int | None = None
    deadline_ns: int | None = None
    stop_reason: str | None = None
    last_error: str | None = None
    runner: RunnerStats | None = None


class SkillRunner:
    """Runs the skills the reasoner activates, on one camera bus.

    Args:
        bus: A started camera bus.
        registry: Where skills are looked up by name.
        sinks: Receive every ``ObjectsMetadata`` of the active detector.
        frame_sinks: Receive ``(meta, frame)`` (annotated previews).
        allow_noncommercial: Permit skills whose weights forbid commercial use.
        detector_factory: Builds a detector from a manifest (the tier-picking default).
        max_fps: Override of the detector's engine-aware rate.
    """

    def __init__(
        self,
        bus: CameraBus,
        registry: SkillRegistry,
        sinks: Iterable[Sink] = (),
        *,
        frame_sinks: Iterable[FrameSink] = (),
        allow_noncommercial: bool = False,
        detector_factory: Callable[[AnyManifest], Detector] = build_manifest_detector,
        max_fps: float | None = None,
    ):
        self.bus = bus
        self.registry = registry
        self.sinks = list(sinks)
        self.frame_sinks = list(frame_sinks)
        self.allow_noncommercial = allow_noncommercial
        self.max_fps = max_fps
        self._factory = detector_factory
        self._detectors: dict[str, Detector] = {}
        self._lock = threading.RLock()
        self._runner: DetectorRunner | None = None
        self._skill: str | None = None
        self._state = SkillState.IDLE
        self._started_ns: int | None = None
        self._deadline_ns: int | None = None
        self._stop_reason: str | None = None
        self._error: str | None = None
        self._timer: threading.Timer | None = None
        self._generation = 0

    # -- the reasoner's verbs ---------------------------------------------------------------

    def handle(self, call: AnyToolCall) -> SkillStatus:
        """Carries out one parsed tool call (see :meth:`ToolPalette.parse_call`)."""
        if isinstance(call, ExecuteSkill):
            return self.activate(call.skill, deadline_s=call.deadline_s, goal=call.goal_params)
        if isinstance(call, CancelSkill):
            with self._lock:
                if call.skill is not None and call.skill != self._skill:
                    raise SkillError(
                        f"cannot cancel '{call.skill}': the active skill is {self._skill or 'none'}"
                    )
            return self.deactivate(call.reason or "cancelled")
        if isinstance(call, SetDetectorQuery):
            return self.set_query(call.query)
        raise SkillError(f"unknown tool call {call!r}")

    def activate(
        self, name: str, *, deadline_s: float | None = None, goal: dict[str, Any] | None = None
    ) -> SkillStatus:
        """Activates a skill: its branch appears on the bus and results flow to the sinks."""
        manifest = self.registry.get(name)
        if not isinstance(manifest, DetectorManifest):
            raise SkillError(f"skill '{name}' is a {manifest.kind}; this runner runs detectors")
        if manifest.role != "s1":
            raise SkillError(f"skill '{name}' has no role s1: it is not offered to the reasoner")
        if not manifest.license.commercial_use and not self.allow_noncommercial:
            raise SkillError(
                f"skill '{name}': weights licence {manifest.license.weights_license} forbids "
                "commercial use (allow_noncommercial=True to run it anyway)"
            )
        with self._lock:
            if self._runner is not None:
                self._stop_locked(f"switched to {name}")
            try:
                detector = self._detector(manifest)
                runner = DetectorRunner(
                    self.bus,
                    detector,
                    self.sinks,
                    frame_sinks=self.frame_sinks,
                    max_fps=self.max_fps,
                )
                runner.start()
            except DetectorError as e:
                self._skill, self._state, self._error = name, SkillState.FAILED, str(e)
                raise SkillError(f"cannot activate '{name}': {e}") from e
            self._generation += 1
            self._runner, self._skill, self._state = runner, name, SkillState.RUNNING
            self._started_ns, self._error, self._stop_reason = time.time_ns(), None, None
            self._deadline_ns = None
            if deadline_s is not None:
                self._deadline_ns = self._started_ns + int(deadline_s * 1e9)
                self._timer = threading.Timer(deadline_s, self._expire, args=(self._generation,))
                self._timer.daemon = True
                self._timer.start()
            log.info("activated %s (goal %s)", name, goal or {})
            return self.status()

    def deactivate(self, reason: str = "deactivated") -> SkillStatus:
        """Stops the active skill and detaches its branch (no-op when idle)."""
        with self._lock:
            if self._runner is not None:
                self._stop_locked(reason)
            return self.status()

    def set_query(self, query: str) -> SkillStatus:
        """Retargets the active open-vocabulary detector."""
        with self._lock:
            det = self._runner.detector if self._runner is not None else None
            setter = getattr(det, "set_query", None)
            if det is None or not callable(setter):
                raise SkillError(
                    f"SetDetectorQuery needs an active open-vocabulary (vlm_sidecar) skill; "
                    f"active: {self._skill or 'none'}"
                )
            setter(query)
            return self.status()

    # -- state ------------------------------------------------------------------------------

    def status(self) -> SkillStatus:
        """What is running, since when, and how it is doing."""
        with self._lock:
            r = self._runner
            if r is not None and self._state is SkillState.RUNNING and not r.running:
                # The detector failed (or its branch went away): stop it, report why.
                self._state = SkillState.FAILED if r.last_error else SkillState.STOPPED
                self._error = r.last_error
                self._stop_reason = "detector failed" if r.last_error else "runner ended"
                self._stop_locked(self._stop_reason, keep_state=True)
                r = None
            return SkillStatus(
                skill=self._skill,
                state=self._state,
                branch=r.branch_name if r is not None else None,
                started_ns=self._started_ns,
                deadline_ns=self._deadline_ns,
                stop_reason=self._stop_reason,
                last_error=self._error,
                runner=self._last_stats if r is None else r.stats(),
            )

    @property
    def last_error(self) -> str | None:
        """The error that stopped the last skill, if any."""
        return self.status().last_error

    _last_stats: RunnerStats | None = None

    def _detector(self, manifest: DetectorManifest) -> Detector:
        det = self._detectors.get(manifest.name)
        if det is None or det.manifest != manifest:
            det = self._factory(manifest)
            self._detectors[manifest.name] = det
        return det

    def _stop_locked(self, reason: str, keep_state: bool = False) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        runner, self._runner = self._runner, None
        if runner is not None:
            runner.stop()
            self._last_stats = runner.stats()
        if not keep_state:
            self._state, self._stop_reason = SkillState.STOPPED, reason
        log.info("stopped %s: %s", self._skill, reason)

    def _expire(self, generation: int) -> None:
        with self._lock:
            if generation == self._generation and self._runner is not None:
                self._stop_locked("deadline")

    def close(self) -> None:
        """Deactivates and releases every detector built."""
        self.deactivate("closed")
        for d in self._detectors.values():
            d.close()
        self._detectors.clear()

    def __enter__(self) -> SkillRunner:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

"""What the skill runner reports: its status, the detectors it holds, its record of activations.

These are values (read by every door and the dashboard); :mod:`openral.skills.runner` makes them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from openral.detectors import RunnerStats
from openral.skills.activation import SkillState
from openral.skills.goal import SkillGoal

__all__ = ["DEFAULT_IDLE_RELEASE_S", "HISTORY", "Activation", "LoadedDetector", "SkillStatus"]

DEFAULT_IDLE_RELEASE_S = 60.0
"""How long a stopped skill's detector is kept for a quick re-activation before it is released."""


@dataclass(frozen=True)
class LoadedDetector:
    """A detector the runner holds.

    Attributes:
        skill: Its skill.
        tier: Where it runs (``CPU_ONNX``, ...).
        active: Whether the active skill uses it.
        release_at_ns: When it will be released if still unused (Unix ns); ``None`` while active.
        cameras: How many cameras' skills share its engine now (1: its own).
    """

    skill: str
    tier: str
    active: bool
    release_at_ns: int | None = None
    cameras: int = 1


@dataclass(frozen=True)
class SkillStatus:
    """The runner's state as the reasoner (or a person) can query it.

    Attributes:
        skill: The active (or last) skill's name.
        state: ``idle``, ``running``, ``stopped`` or ``failed``.
        branch: Its tee branch while running.
        started_ns: When it was activated (Unix ns).
        deadline_ns: When it will be deactivated, if a deadline was given (Unix ns).
        stop_reason: Why it stopped: ``switch``, ``deadline``, ``detector failed``,
            ``runner ended`` (its branch went away without an error), ``camera lost`` (its
            camera's stream ended or the bus failed: code ``camera_lost``), ``activation failed``,
            ``closed``, or the reason a cancel gave (``cancelled``).
        last_error: The error that stopped it, if it failed.
        error_code: That error's code (:data:`openral.errors.CODES`), if it failed.
        runner: The detector runner's stats.
        activation: Counts activations (1 for the first): a door tells its own activation from
            a later one by it.
        goal: The goal parameters the activation runs with.
        loaded: The detectors held, active or idle.
        idle_release_s: How long an idle detector is kept.
        lingering_threads: Detector threads that did not end within their stop's wait and still
            run (each was logged; what they compute reaches no sink).
        camera: The camera (sensor id) this runner's skills run on.
    """

    skill: str | None
    state: SkillState
    branch: str | None = None
    started_ns: int | None = None
    deadline_ns: int | None = None
    stop_reason: str | None = None
    last_error: str | None = None
    error_code: str | None = None
    runner: RunnerStats | None = None
    activation: int = 0
    goal: SkillGoal = field(default_factory=SkillGoal)
    loaded: tuple[LoadedDetector, ...] = ()
    idle_release_s: float = DEFAULT_IDLE_RELEASE_S
    lingering_threads: int = 0
    camera: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: what the ROS and MCP doors return."""
        d = dataclasses.asdict(self)
        d["state"] = self.state.value
        d["goal"] = self.goal.to_dict()
        return d


@dataclass
class Activation:
    """One activation, from request to stop (times in Unix ns; ``None`` where not reached).

    Attributes:
        activation: Its number (:attr:`SkillStatus.activation`).
        skill: The skill.
        requested_ns: When :meth:`SkillRunner.activate` was called.
        started_ns: When its branch was attached and running.
        first_result_ns: When its first result reached the sinks.
        stop_requested_ns: When stopping began (cancel, deadline, switch, failure).
        stopped_ns: When it had stopped: branch detached, last result delivered.
        stop_reason: Why it stopped.
        error: The error, if it failed.
        error_code: Its code, if it failed.
        frames: Frames its detector processed (counted when it stopped).
        camera: The camera it ran on.
    """

    activation: int
    skill: str
    requested_ns: int
    started_ns: int | None = None
    first_result_ns: int | None = None
    stop_requested_ns: int | None = None
    stopped_ns: int | None = None
    stop_reason: str | None = None
    error: str | None = None
    error_code: str | None = None
    frames: int = 0
    camera: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (every field is a plain value): a copy of its fields, without
        :func:`dataclasses.asdict`'s deep copy (40x slower; every door answer carries ten)."""
        return dict(vars(self))


#: Activations :meth:`SkillRunner.history` remembers.
HISTORY = 50

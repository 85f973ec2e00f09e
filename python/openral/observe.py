"""Observations for policies: one frame per camera, matched by capture time.

A policy that reads several cameras asks for one *set*: a frame of each camera, all captured
within ``max_skew_ms`` of each other, none older than ``max_age_ms``, each with its age, the set
with its skew. What happens when a camera has no such frame is the caller's explicit choice,
and is never a hang:

- ``on_missing="omit"``: answer at once, the camera left out and named in ``missing`` with why;
- ``on_missing="wait"``: wait up to ``timeout`` s for every camera, then answer as ``omit``;
- ``on_missing="fail"``: wait up to ``timeout`` s, then raise
  :class:`~openral.errors.ObservationIncomplete` naming the cameras.

The matching lives in Rust (``teebus::Observer``): each camera's observation branch keeps its
last few frames in a ring (the buffers themselves, nothing copied), so a reader that comes
late or reads below the capture rate still gets frames of one moment. The frames are
read-only numpy views (``Frame.array``) or, on a CUDA camera, ``CudaFrame`` device frames.

Example:
    >>> from openral.bus import BranchSpec, CameraBus, Source
    >>> buses = [CameraBus(Source.test_pattern(64, 48, 30), sensor_id=n).start() for n in "ab"]
    >>> obs = Observer(["a", "b"])
    >>> for b in buses:
    ...     obs.tap(b.sensor_id, b.attach(observation_spec(b)))
    >>> o = obs.observe(max_skew_ms=40, max_age_ms=500, timeout=2.0, on_missing="wait")
    >>> sorted(o.frames), o.complete, o.frames["a"].array.flags.writeable
    (['a', 'b'], True, False)
    >>> for b in buses:
    ...     b.stop()
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

from openral import _native
from openral._native import Observation
from openral.bus import Branch, BranchSpec, CameraBus
from openral.errors import ObservationIncomplete, SpecError

__all__ = [
    "DEFAULT_RING_DEPTH",
    "OBSERVE_BRANCH",
    "Observation",
    "Observer",
    "OnMissing",
    "observation_spec",
]

#: Frames each camera's ring keeps (teebus's default).
DEFAULT_RING_DEPTH: int = _native.DEFAULT_RING_DEPTH
#: The name of a camera's observation branch.
OBSERVE_BRANCH = "observe"

OnMissing = Literal["omit", "wait", "fail"]


def observation_spec(
    bus: CameraBus,
    width: int | None = None,
    height: int | None = None,
    fps: float | None = None,
) -> BranchSpec:
    """The observation branch of ``bus``: the policy leg's format (RGB unless the bus says
    otherwise), scaled to ``width`` x ``height`` if given, at most ``fps`` a second; on a CUDA
    bus, its device frames as the tee carries them."""
    if bus.memory == "cuda":
        return BranchSpec(name=OBSERVE_BRANCH, format=bus.device_format, memory="cuda", max_fps=fps)
    # Converted as they arrive: the ring keeps several, and holds the converter's frames, not
    # the source's own (a camera with a small fixed pool of buffers needs its back).
    return BranchSpec(
        name=OBSERVE_BRANCH,
        format="RGB",
        width=width,
        height=height,
        max_fps=fps,
        convert="on_arrival",
    )


class Observer:
    """The recent frames of a set of cameras, and observations across them.

    Args:
        cameras: The cameras' names, in order (an observation lists them in this order).
        depth: Frames each camera's ring keeps.
    """

    def __init__(self, cameras: Sequence[str], depth: int = DEFAULT_RING_DEPTH):
        self._native = _native.NativeObserver(list(cameras), depth)

    @property
    def cameras(self) -> list[str]:
        """The cameras, in order."""
        return self._native.cameras

    def tap(self, camera: str, branch: Branch) -> None:
        """Makes ``branch`` (attached with :func:`observation_spec`) the camera's observation
        branch: its frames fill the camera's ring from now on, replacing an earlier branch's."""
        self._native.tap(camera, branch._native)

    def untap(self, camera: str) -> None:
        """Lets go of the camera's ring (its bus is going away)."""
        self._native.untap(camera)

    def observe(
        self,
        cameras: Sequence[str] | None = None,
        *,
        max_skew_ms: float,
        max_age_ms: float,
        timeout: float = 0.0,
        on_missing: OnMissing = "omit",
    ) -> Observation:
        """One frame per camera of ``cameras`` (default: all), matched by capture time.

        Args:
            cameras: Which cameras (default: every one, in order).
            max_skew_ms: The most the frames' capture times may differ.
            max_age_ms: The oldest a frame may be.
            timeout: Seconds ``wait`` and ``fail`` wait for every camera.
            on_missing: ``omit``, ``wait`` or ``fail`` (see the module's docstring).

        Raises:
            ObservationIncomplete: ``on_missing="fail"`` and a camera still missing.
            SpecError: An unknown camera, a negative or NaN time, an unknown ``on_missing``.
        """
        if on_missing not in ("omit", "wait", "fail"):
            raise SpecError(f"on_missing {on_missing!r}: one of omit, wait, fail")
        obs = self._native.observe(
            list(cameras or []),
            max_skew_ms / 1000.0,
            max_age_ms / 1000.0,
            timeout,
            on_missing != "omit",
        )
        if on_missing == "fail" and not obs.complete:
            raise ObservationIncomplete(obs.missing)
        return obs

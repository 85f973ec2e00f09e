"""A robot file: the robot's cameras, checked by pydantic; every problem named with its key
and line.

Example (``robots/two-cameras.yaml`` in the repository)::

    schema_version: "0.1"
    name: two-cameras
    default_camera: head
    cameras:
      - sensor_id: head
        source: test:640x480@30         # the command line's --source syntax
        frame_id: head_camera_optical
      - sensor_id: wrist
        source: v4l2:/dev/video2
        width: 320                      # observations scaled in their branch
        height: 240
        fps: 30
        calibration: wrist.yaml         # camera_calibration YAML, beside this file

A camera's ``source`` is what ``openral run --source`` takes (``Source.parse``, the one parser, in
Rust); ``memory`` is what its tee carries; ``width``/``height`` the size of its observations
(system memory only: a CUDA camera's observations are its device frames); ``fps`` at most this
many observations a second; ``calibration`` a ROS ``camera_calibration`` file (relative to the
robot file); ``frame_id`` the camera's coordinate frame (its ``sensor_id`` unless given);
``policy_format`` the pixel format of its policy and observability legs (``RGB`` unless given:
a policy that reads ``NV12`` spares an NVDEC-fed CUDA camera the host conversion, about 0.45 of
a core per 1080p30 stream); ``policy_memory`` what its policy leg delivers (``system`` unless
given; ``cuda``, for a CUDA camera only, hands a GPU policy the device frame with nothing
downloaded); ``wait`` how the camera's detectors wait for frames (:meth:`openral.bus.Branch.pull`):
``sleep``; ``spin``, on a core instead of asleep, the lowest latency from the tee to a result at
the price of a whole core while they wait; ``near``, asleep until just before each frame is due,
then spinning, about the spin's latency at steady frame rates for a tenth of a core (NanoDet on an
NVDEC-fed 1080p60 camera, H100, tee→meta p50: 1.81 / 1.10 / 1.45 ms, bench/RESULTS.md). Unless
given, each detector's tier decides (``near`` on the GPU tier, ``sleep`` elsewhere).

Example:
    >>> robot = RobotConfig.single("test:64x48@30")
    >>> robot.default, [c.sensor_id for c in robot.cameras]
    ('cam0', ['cam0'])
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from openral import _native
from openral.bus import Wait
from openral.calibration import CameraCalibration, load_calibration
from openral.errors import ManifestProblem, OpenralError, RobotConfigError
from openral.schemas.loader import load_yaml_file, problems_from_validation

__all__ = [
    "MAX_CAMERAS",
    "MAX_ROBOT_FILE_BYTES",
    "SENSOR_ID_PATTERN",
    "CameraConfig",
    "RobotConfig",
    "load_robot",
    "parse_camera_option",
]

#: Bound on a robot file (one with six cameras is under 2 KiB).
MAX_ROBOT_FILE_BYTES = 256 * 1024
#: The most cameras one robot file may list.
MAX_CAMERAS = 32
_BUS = _native.BusOptions()
SENSOR_ID_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
"""What a camera's ``sensor_id`` may be (also what a tool call's ``camera`` argument may be)."""
_SENSOR_ID = SENSOR_ID_PATTERN


class CameraConfig(BaseModel):
    """One camera of a robot (see the module's docstring for each key)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sensor_id: Annotated[str, Field(pattern=_SENSOR_ID)]
    source: Annotated[str, Field(min_length=1)]
    memory: Literal["system", "cuda"] = _BUS.memory
    width: Annotated[int, Field(ge=1, le=16384)] | None = None
    height: Annotated[int, Field(ge=1, le=16384)] | None = None
    fps: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    calibration: Path | None = None
    frame_id: Annotated[str, Field(min_length=1)] | None = None
    policy_format: Annotated[str, Field(min_length=1)] = _BUS.policy_format
    policy_memory: Literal["system", "cuda"] = _BUS.policy_memory
    wait: Wait | None = None

    @field_validator("policy_format")
    @classmethod
    def _a_format(cls, v: str) -> str:
        try:
            return str(_native.BusOptions(policy_format=v).policy_format)
        except OpenralError as e:
            raise ValueError(str(e)) from None

    @field_validator("source")
    @classmethod
    def _parses(cls, v: str) -> str:
        try:
            _native.Source.parse(v)
        except OpenralError as e:
            raise ValueError(str(e)) from None
        return v

    @field_validator("calibration")
    @classmethod
    def _readable(cls, v: Path | None, info: Any) -> Path | None:
        if v is None:
            return None
        base = (info.context or {}).get("base")
        path = v if v.is_absolute() or base is None else Path(base) / v
        try:
            load_calibration(path)
        except OpenralError as e:
            raise ValueError(str(e)) from None
        return path

    @model_validator(mode="after")
    def _size(self) -> CameraConfig:
        if (self.width is None) != (self.height is None):
            raise ValueError("give both width and height, or neither")
        if self.memory == "cuda" and self.width is not None:
            raise ValueError(
                "width and height are for system-memory cameras: a CUDA camera's observations "
                "are its device frames at the source's size"
            )
        if self.policy_memory == "cuda" and self.memory != "cuda":
            raise ValueError("policy_memory cuda needs memory cuda (a CUDA camera)")
        return self

    @property
    def frame(self) -> str:
        """The camera's coordinate frame: ``frame_id``, else its ``sensor_id``."""
        return self.frame_id or self.sensor_id

    def source_spec(self) -> _native.Source:
        """The camera's source (``Source.parse`` of ``source``)."""
        return _native.Source.parse(self.source)

    def load_calibration(self) -> CameraCalibration | None:
        """Its calibration, if it names one."""
        return None if self.calibration is None else load_calibration(self.calibration)


class RobotConfig(BaseModel):
    """A robot: its cameras and which one is the default (the first unless named)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    schema_version: Literal["0.1"] = "0.1"
    name: Annotated[str, Field(min_length=1, max_length=128)] = "robot"
    default_camera: str | None = None
    cameras: Annotated[list[CameraConfig], Field(min_length=1, max_length=MAX_CAMERAS)]

    @model_validator(mode="after")
    def _names(self) -> RobotConfig:
        ids = [c.sensor_id for c in self.cameras]
        twice = sorted({i for i in ids if ids.count(i) > 1})
        if twice:
            raise ValueError(f"sensor_id repeated: {', '.join(twice)} (each camera needs its own)")
        if self.default_camera is not None and self.default_camera not in ids:
            raise ValueError(
                f"default_camera {self.default_camera!r} is not a camera here (one of: "
                f"{', '.join(ids)})"
            )
        return self

    @property
    def default(self) -> str:
        """The default camera's sensor id."""
        return self.default_camera or self.cameras[0].sensor_id

    def camera(self, sensor_id: str) -> CameraConfig:
        """The camera named ``sensor_id`` (KeyError if none)."""
        for c in self.cameras:
            if c.sensor_id == sensor_id:
                return c
        raise KeyError(sensor_id)

    @classmethod
    def single(
        cls, source: str = "default", sensor_id: str = _BUS.sensor_id, memory: str = "system"
    ) -> RobotConfig:
        """A robot of one camera (what ``openral run`` runs without ``--config``)."""
        return parse_robot(
            {"cameras": [{"sensor_id": sensor_id, "source": source, "memory": memory}]},
            source="--source",
        )

    @classmethod
    def from_options(
        cls, sources: list[str], sensor_id: str = _BUS.sensor_id, memory: str = "system"
    ) -> RobotConfig:
        """The robot of repeated ``--source [NAME=]SOURCE`` options (the first is the default).

        Raises:
            SourceError, SpecError: A source that does not parse (its own error and code).
            RobotConfigError: Two unnamed sources, or a repeated name.
        """
        cams = []
        for i, text in enumerate(sources):
            name, src = parse_camera_option(text)
            _native.Source.parse(src)  # its own error, as a single --source gives
            if name is None and len(sources) > 1:
                raise RobotConfigError(
                    "--source",
                    [
                        ManifestProblem(
                            f"cameras[{i}]",
                            "missing",
                            f"name each camera when there are several: --source NAME={text}",
                        )
                    ],
                )
            cams.append({"sensor_id": name or sensor_id, "source": src, "memory": memory})
        return parse_robot({"cameras": cams}, source="--source")


def parse_camera_option(text: str) -> tuple[str | None, str]:
    """``NAME=SOURCE`` as ``(NAME, SOURCE)``; a text without a name before ``=`` (``test``, a
    URI whose query has one) as ``(None, text)``.

    Example:
        >>> parse_camera_option("head=rtsp://cam/1?a=b"), parse_camera_option("rtsp://cam/1?a=b")
        (('head', 'rtsp://cam/1?a=b'), (None, 'rtsp://cam/1?a=b'))
    """
    import re

    name, sep, rest = text.partition("=")
    if sep and rest and re.match(_SENSOR_ID, name):
        return name, rest
    return None, text


def parse_robot(
    data: object, *, source: str, base: str | os.PathLike[str] | None = None
) -> RobotConfig:
    """Validates already-parsed data as a robot file; ``base`` is where relative paths
    (calibration files) resolve.

    Raises:
        RobotConfigError: Listing every problem with its key path.
    """
    if not isinstance(data, dict):
        kind = "nothing" if data is None else type(data).__name__
        code = "empty_file" if data is None else "not_a_mapping"
        raise RobotConfigError(
            source,
            [ManifestProblem("", code, f"the robot file must be a YAML mapping, got {kind}")],
        )
    try:
        return RobotConfig.model_validate(data, context={"base": base})
    except ValidationError as exc:
        raise RobotConfigError(source, problems_from_validation(exc)) from None


def load_robot(path: str | os.PathLike[str]) -> RobotConfig:
    r"""Loads and checks a robot file.

    Raises:
        RobotConfigError: The file is missing, unreadable, not YAML or not a mapping, or fails
            validation; ``errors`` lists each problem with its key path and line.

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> f = Path(tempfile.mkdtemp()) / "robot.yaml"
        >>> _ = f.write_text("cameras:\n  - sensor_id: head\n    source: tset\n")
        >>> try:
        ...     load_robot(f)
        ... except RobotConfigError as e:
        ...     print(e.errors[0].loc, e.errors[0].line, e.errors[0].code)
        cameras[0].source 3 bad_value
    """
    file = Path(path).absolute()
    return load_yaml_file(
        file,
        MAX_ROBOT_FILE_BYTES,
        "the robot file",
        RobotConfigError,
        lambda data: parse_robot(data, source=str(file), base=file.parent),
    )

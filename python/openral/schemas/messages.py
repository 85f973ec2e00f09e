"""Result messages that leave the perception pipeline: 2-D detections and their envelope.

These mirror the ROS 2 interface package ``openral_msgs`` (``ObjectDetection2D``,
``ObjectsMetadata``, published on ``/openral/perception/objects``); without ROS they travel as
Python objects or JSON lines.

Example:
    >>> det = ObjectDetection2D(
    ...     label="cup", class_id=41, confidence=0.53,
    ...     bbox=BBox.from_xyxy(10.0, 20.0, 110.0, 70.0),
    ... )
    >>> msg = ObjectsMetadata(stamp_ns=1, frame_id="cam0_optical", sensor_id="cam0",
    ...                       model_id="nanodet-coco", detections=[det])
    >>> ObjectsMetadata.from_json_line(msg.to_json_line()) == msg
    True
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["BBox", "ObjectDetection2D", "ObjectsMetadata"]

Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegativeFinite = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class BBox(_Message):
    """An axis-aligned box in pixels of the source frame; origin top-left, y pointing down.

    Attributes:
        x: Left edge.
        y: Top edge.
        width: Width (≥ 0).
        height: Height (≥ 0).
    """

    x: Finite
    y: Finite
    width: NonNegativeFinite
    height: NonNegativeFinite

    @classmethod
    def from_xyxy(cls, x1: float, y1: float, x2: float, y2: float) -> BBox:
        """Build from corner coordinates (``x2 >= x1``, ``y2 >= y1``)."""
        return cls(x=x1, y=y1, width=x2 - x1, height=y2 - y1)

    @property
    def xyxy(self) -> tuple[float, float, float, float]:
        """``(x1, y1, x2, y2)``."""
        return (self.x, self.y, self.x + self.width, self.y + self.height)

    @property
    def area(self) -> float:
        """Width times height."""
        return self.width * self.height


class ObjectDetection2D(_Message):
    """One detected object.

    Attributes:
        label: Class name.
        class_id: Index of the label in the detector's label list (or current query).
        confidence: Score in 0..1 (1.0 from models that emit no scores).
        bbox: Where it is, in source-frame pixels.
    """

    label: Annotated[str, Field(min_length=1)]
    class_id: Annotated[int, Field(ge=0)]
    confidence: Annotated[float, Field(ge=0.0, le=1.0)]
    bbox: BBox


class ObjectsMetadata(_Message):
    """All detections of one frame from one detector.

    Attributes:
        stamp_ns: Capture time of the frame, nanoseconds (the ROS header stamp).
        frame_id: Coordinate frame of the camera (the ROS header frame_id).
        sensor_id: Which camera/source the frame came from.
        model_id: Which detector produced it (the skill name).
        detections: The detections, possibly none.
    """

    stamp_ns: Annotated[int, Field(ge=0)]
    frame_id: str
    sensor_id: str
    model_id: str
    detections: list[ObjectDetection2D] = Field(default_factory=list)

    def to_json_line(self) -> str:
        """Compact single-line JSON, without the trailing newline."""
        return self.model_dump_json()

    @classmethod
    def from_json_line(cls, line: str) -> ObjectsMetadata:
        """Parse what :meth:`to_json_line` wrote."""
        return cls.model_validate_json(line)

"""The VLM grounding answer parser and its ObjectsMetadata (pure, no model)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from openral.detectors import metadata_from_boxes
from openral.sidecar.grounding import (
    match_label,
    parse_grounding_answer,
    parse_query,
)

# ----------------------------------------------------------------------------------------------
# Grounding text (pure)
# ----------------------------------------------------------------------------------------------

GOOD = [
    ("<ref>mug</ref><box><100><200><300><400></box>", [("mug", 100, 200, 300, 400)]),
    (  # several boxes per ref, then another ref
        "<ref>mug</ref><box><0><0><500><500></box><box><500><500><1000><1000></box>"
        "<ref>jar</ref><box><10><20><30><40></box>",
        [("mug", 0, 0, 500, 500), ("mug", 500, 500, 1000, 1000), ("jar", 10, 20, 30, 40)],
    ),
    (  # junk around and between, a repeated ref
        "Sure! Here: <ref>mug</ref> <box><1><2><3><4></box>\n<|im_end|>"
        "<ref>mug</ref><box><5><6><7><8></box> done.",
        [("mug", 1, 2, 3, 4), ("mug", 5, 6, 7, 8)],
    ),
    (  # inverted and out of range: reordered, clipped
        "<ref>pan</ref><box><900><800><-50><1200></box>",
        [("pan", 0, 800, 900, 1000)],
    ),
    (  # eight numbers in one box: two boxes
        "<ref>cup</ref><box><0><0><10><10><20><20><30><30></box>",
        [("cup", 0, 0, 10, 10), ("cup", 20, 20, 30, 30)],
    ),
    ("<box><1><2><3><4></box>", [("", 1, 2, 3, 4)]),  # no ref
    ("<ref>  light\n switch </ref><box><1><2><3><4></box>", [("light switch", 1, 2, 3, 4)]),
    ("<ref>a<c>b</ref><box>< 1 >< 2 ><3.5><4></box>", [("a b", 1, 2, 3.5, 4)]),
]

BAD = [
    "",
    "no boxes here",
    "<ref>mug</ref>",
    "<ref>mug</ref><box>None</box>",
    "<ref>mug</ref><box><1><2><3></box>",  # three numbers
    "<ref>mug</ref><box><1><2><3><4>",  # unclosed
    "<ref>mug</ref><box><5><5><5><9></box>",  # zero width
    "<ref>mug</ref><box><1200><10><1500><20></box>",  # all off the image
    "<ref>mug</ref><box><a><b><c><d></box>",
    "<box><1><2><3><4><5></box>",
    "\x00\xff<<<>>><box></box></box><ref></ref>",
]


@pytest.mark.parametrize(("text", "want"), GOOD)
def test_grounding_parses_good_answers(text: str, want: list[tuple[Any, ...]]):
    w, h = 640, 480
    got = parse_grounding_answer(text, w, h)
    scaled = [
        (lab, x1 * w / 1e3, y1 * h / 1e3, x2 * w / 1e3, y2 * h / 1e3)
        for lab, x1, y1, x2, y2 in want
    ]
    assert [g[0] for g in got] == [s[0] for s in scaled]
    for g, s in zip(got, scaled, strict=True):
        assert g[1:] == pytest.approx(s[1:])


@pytest.mark.parametrize("text", BAD)
def test_grounding_tolerates_bad_answers(text: str):
    assert parse_grounding_answer(text, 640, 480) == []


def test_grounding_is_bounded_and_total():
    text = "<ref>x</ref>" + "<box><1><1><9><9></box>" * 5000
    assert len(parse_grounding_answer(text, 100, 100)) == 1000
    assert parse_grounding_answer("<box><1><1><9><9></box>", 0, 100) == []
    rng = np.random.default_rng(7)
    alphabet = [*"<>/refbox0123456789 -.", "<ref>", "</ref>", "<box>", "</box>"]
    for _ in range(300):
        junk = "".join(rng.choice(alphabet, size=int(rng.integers(0, 60))))
        for _lab, x1, y1, x2, y2 in parse_grounding_answer(junk, 50, 40):
            assert 0 <= x1 < x2 <= 50 and 0 <= y1 < y2 <= 40
            assert all(math.isfinite(v) for v in (x1, y1, x2, y2))


def test_grounding_metadata_has_unit_confidence_and_query_ids():
    query = ["mug", "drawer handle", "light switch"]
    boxes = [
        ("Mugs", 1.0, 2.0, 3.0, 4.0),
        ("light switch", 5.0, 6.0, 7.0, 8.0),
        ("the drawer handles", 0.0, 0.0, 1.0, 1.0),
        ("cat", 0.0, 0.0, 1.0, 1.0),  # not asked for: dropped
        ("", 0.0, 0.0, 1.0, 1.0),  # no ref, several phrases: dropped
    ]
    rows = [(label, 1.0, *xyxy) for label, *xyxy in boxes]  # what the sidecar detector builds
    meta = metadata_from_boxes(rows, query, stamp_ns=1, sensor_id="cam0", model_id="la@1")
    assert [(d.label, d.class_id, d.confidence) for d in meta.detections] == [
        ("mug", 0, 1.0),
        ("light switch", 2, 1.0),
        ("drawer handle", 1, 1.0),
    ]
    assert match_label("", ["mug"]) == 0 and match_label("glasses", ["glass"]) == 0
    assert parse_query("mug,, drawer  handle ,mug ,") == ["mug", "drawer handle"]
    assert parse_query(" , ") == []

"""Grounding text → detections: the pure half of the VLM sidecar tier (no model, no sockets).

LocateAnything (like other grounding VLMs) answers in text::

    <ref>mug</ref><box><120><340><260><610></box><box><700><300><820><560></box><ref>jar</ref>...

each box being ``x1, y1, x2, y2`` normalised to 0..1000 of the image it was shown. The parser
here tolerates what a generative model does wrong (junk between tags, repeated refs, several
boxes per ref or per ``<box>``, coordinates out of range or inverted, unclosed tags) and never
raises on model output, in time linear in the answer's length (at most 1 MiB is read). The
model emits no scores: every detection carries confidence 1.0.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence

__all__ = [
    "COORD_SCALE",
    "GroundedBox",
    "match_label",
    "parse_grounding_answer",
    "parse_query",
]

#: Box coordinates in grounding text are integers in 0..COORD_SCALE.
COORD_SCALE = 1000.0

#: One parsed box: ``(label, x1, y1, x2, y2)`` in pixels of the frame; ``label`` is ``""`` when
#: no ``<ref>`` preceded the box.
GroundedBox = tuple[str, float, float, float, float]

# Bounds on what one answer may produce, whatever the model emits.
_MAX_TEXT = 1 << 20
_MAX_BOXES = 1000

_MAX_LABEL = 200
_NUMBER = re.compile(r"<\s*(-?\d+(?:\.\d+)?)\s*>")
# No '<' inside a tag: each '<' is scanned up to the next one at most (linear, unlike <[^>]*>).
_TAG = re.compile(r"<[^<>]*>")
_SPACE = re.compile(r"\s+")
_ARTICLE = re.compile(r"^(a|an|the)\s+")


def _clean_label(raw: str) -> str:
    return _SPACE.sub(" ", _TAG.sub(" ", raw[: 4 * _MAX_LABEL])).strip()[:_MAX_LABEL]


def _tokens(text: str) -> Iterator[tuple[str, str]]:
    """``("ref", label text)`` and ``("box", numbers text)`` in order, as the non-greedy
    ``<ref>(.*?)</ref>|<box>(.*?)</box>`` would find them, in linear time: a regex engine
    retries an unclosed tag from every later position (quadratic on ``<ref><ref><ref>...``),
    while this scan stops looking for a closing tag of a kind once none is left."""
    i, n = 0, len(text)
    closed = {"ref": True, "box": True}  # whether a closing tag of that kind may still come
    while i < n:
        starts = [(text.find(f"<{kind}>", i), kind) for kind in ("ref", "box") if closed[kind]]
        starts = [(at, kind) for at, kind in starts if at >= 0]
        if not starts:
            return
        at, kind = min(starts)
        end = text.find(f"</{kind}>", at + 5)
        if end < 0:
            closed[kind] = False  # no later tag of this kind can close either
            i = at + 1
            continue
        yield kind, text[at + 5 : end]
        i = end + 6


def _to_pixels(
    coords: Sequence[float], width: int, height: int
) -> tuple[float, float, float, float] | None:
    x1, y1, x2, y2 = (min(max(c, 0.0), COORD_SCALE) for c in coords)
    x1, x2 = sorted((x1, x2))
    y1, y2 = sorted((y1, y2))
    if x2 - x1 <= 0.0 or y2 - y1 <= 0.0:
        return None
    sx, sy = width / COORD_SCALE, height / COORD_SCALE
    return (x1 * sx, y1 * sy, x2 * sx, y2 * sy)


def parse_grounding_answer(text: str, width: int, height: int) -> list[GroundedBox]:
    """Every well-formed box in a grounding answer, in pixels of a ``width`` x ``height`` frame.

    A box belongs to the last ``<ref>`` before it. A ``<box>`` holding 8, 12, ... numbers is read
    as that many boxes; one whose count is not a multiple of four (``<box>None</box>``) is
    skipped. Coordinates are clipped to 0..1000 and reordered when inverted; boxes with no area
    left are dropped. Anything else in the text is ignored.

    Example:
        >>> parse_grounding_answer(
        ...     "junk<ref>mug</ref><box><500><0><0><500></box><box><1><1><1><9></box>", 200, 100)
        [('mug', 0.0, 0.0, 100.0, 50.0)]
    """
    if width <= 0 or height <= 0:
        return []
    out: list[GroundedBox] = []
    label = ""
    for kind, inner in _tokens(text[:_MAX_TEXT]):
        if kind == "ref":
            label = _clean_label(inner)
            continue
        numbers = [float(n) for n in _NUMBER.findall(inner)]
        if not numbers or len(numbers) % 4:
            continue
        for i in range(0, len(numbers), 4):
            box = _to_pixels(numbers[i : i + 4], width, height)
            if box is not None:
                out.append((label, *box))
                if len(out) >= _MAX_BOXES:
                    return out
    return out


def _forms(label: str) -> set[str]:
    """The label without case, extra spaces or a leading article, with and without a plural."""
    s = _ARTICLE.sub("", _SPACE.sub(" ", label.casefold()).strip())
    forms = {s}
    for suffix in ("es", "s"):
        if len(s) > len(suffix) + 1 and s.endswith(suffix):
            forms.add(s[: -len(suffix)])
    return forms


def match_label(label: str, query: Sequence[str]) -> int | None:
    """The index in ``query`` that a model's ``<ref>`` label names, or ``None``.

    Exact match first, then ignoring case, spacing, a leading article and a plural ``s``/``es``;
    an empty label goes to a one-phrase query.

    Example:
        >>> match_label("Mugs", ["mug", "light switch"]), match_label("cat", ["mug"])
        (0, None)
    """
    if label in query:
        return list(query).index(label)
    if not label:
        return 0 if len(query) == 1 else None
    want = _forms(label)
    for i, phrase in enumerate(query):
        if want & _forms(phrase):
            return i
    return None


def parse_query(text: str) -> list[str]:
    """A ``SetDetectorQuery`` string as phrases: split on commas, trimmed, blanks and repeats
    dropped, order kept.

    Example:
        >>> parse_query(" red mug, drawer handle ,, red mug,")
        ['red mug', 'drawer handle']
    """
    phrases: list[str] = []
    for part in text.split(","):
        p = _SPACE.sub(" ", part).strip()
        if p and p not in phrases:
            phrases.append(p)
    return phrases

"""Hostile input at the binding boundary: every entry point of ``openral._native``, generated.

The entry points are found by introspection (module functions, class constructors and methods,
with their text signatures), never listed by hand; hypothesis generates their arguments from a
pool of hostile values (NaN, infinities, huge and negative ints, odd strings, arrays of any
shape, dtype and stride). Every call must return or raise an ``Exception`` — never PyO3's
``PanicException`` (a ``BaseException``) and never an ``OpenralError`` with code ``internal``,
which is what the boundary's guard turns a panic into: either would be a bug to fix at its
source. Waits stay short: a parameter named ``timeout`` gets small values (plus NaN and
negatives), since a long wait is a legitimate request, not a fault.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import re
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import openral
from helpers import native_hook
from openral import _native
from openral.detectors import load_onnxruntime
from openral.errors import CODES

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis is not installed (dev extra)")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
NANODET = REPO / "python" / "openral" / "rskills" / "nanodet-coco" / "nanodet-g-416-coco.onnx"

_ints = st.one_of(
    st.sampled_from([0, 1, -1, 2, 3, 4, 416, 2**31, 2**32 - 1, 2**32, 2**63, 2**64 - 1, 2**64]),
    st.integers(-(2**70), 2**70),
)
_floats = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-300, 1e308, 0.5, 1.0]),
    st.floats(allow_nan=True, allow_infinity=True),
)
_texts = st.one_of(
    st.sampled_from(["", "RGB", "BGRx", "NV12", "stretch", "letterbox", "nanodet_onnx", "\0"]),
    st.text(max_size=40),
    st.just("x" * 2_000),
)


@st.composite
def _arrays(draw: Any) -> np.ndarray:
    dtype = draw(st.sampled_from([np.uint8, np.float32, np.int64, np.bool_, np.float64]))
    shape = tuple(draw(st.lists(st.integers(0, 7), min_size=0, max_size=4)))
    a = np.zeros(shape, dtype)
    if a.ndim >= 2 and draw(st.booleans()):
        a = a[:, ::2]  # a strided view
    return a


_values = st.one_of(
    st.none(),
    st.booleans(),
    _ints,
    _floats,
    _texts,
    st.binary(max_size=64),
    st.lists(st.one_of(_ints, _floats), max_size=5),
    st.dictionaries(_texts, st.one_of(_ints, _floats, _texts), max_size=4),
    _arrays(),
)
_timeouts = st.sampled_from([0.0, 0.001, 0.01, -1.0, math.nan, -math.inf])


def _params(fn: Any) -> list[tuple[str, bool]]:
    """``(name, keyword-only)`` of each parameter in ``fn``'s text signature."""
    sig = getattr(fn, "__text_signature__", None) or "()"
    names = []
    keyword_only = False
    for part in sig.strip("()").split(","):
        name = part.strip().split("=")[0].strip()
        if name.startswith("*") and not name.startswith("**"):
            keyword_only = True  # after `*` or `*args`
        elif name and not name.startswith(("$", "*", "/")):
            names.append((name, keyword_only))
    return names


def _call(fn: Callable[..., Any], args: list[Any], kwargs: dict[str, Any] | None = None) -> None:
    try:
        fn(*args, **(kwargs or {}))
    except openral.OpenralError as e:
        assert getattr(e, "code", None) != "internal", f"{fn!r}{tuple(args)!r}{kwargs!r}: {e}"
    except Exception:
        pass  # a typed refusal: TypeError/ValueError from argument conversion, or ours
    except BaseException as e:  # PanicException is one
        pytest.fail(f"{fn!r} with {args!r} {kwargs!r} raised {type(e).__name__}: {e}")


def _preprocess(width: int, height: int, resize: str) -> Any:
    return _native.Preprocess(
        width=width, height=height, color_order="BGR", scale=1.0, mean=[103.53, 116.28, 123.675],
        std=[57.375, 57.12, 58.395], resize=resize, pad_value=0,
    )  # fmt: skip


# A preprocessing parameter gets a real one as often as a hostile value: the bodies behind the
# argument conversion must see hostile frames and sizes too.
_configs = st.one_of(
    st.sampled_from([_preprocess(416, 416, "stretch"), _preprocess(1, 4096, "letterbox")]),
    _values,
)


def _strategy(name: str) -> st.SearchStrategy[Any]:
    if "timeout" in name:
        return _timeouts
    return _configs if name == "config" else _values


def _arguments(fn: Any) -> st.SearchStrategy[tuple[list[Any], dict[str, Any]]]:
    params = _params(fn)
    positional = [_strategy(n) for n, kw in params if not kw]
    keywords = {n: _strategy(n) for n, kw in params if kw}
    # Sometimes one positional argument too few or too many: the arity check must hold too (with
    # short values only where a wait could be asked for). Keyword-only ones are always all given.
    anything = _timeouts if any("timeout" in n for n, _ in params) else _values
    return st.tuples(
        st.one_of(
            st.tuples(*positional).map(list), st.lists(anything, max_size=len(positional) + 1)
        ),
        st.fixed_dictionaries(keywords),
    )


# -- the instances whose methods are called ----------------------------------------------------


def _instances() -> Iterator[tuple[str, Any]]:
    load_onnxruntime()
    source = _native.Source.appsrc(64, 48, 30.0, "RGB")
    yield "Source", source
    options = _native.BusOptions(
        sensor_id="cam0",
        policy_format="RGB",
        observability_fps=5.0,
        reconnect=False,
        start_timeout=5.0,
        memory="system",
        device_format="RGBA",
    )
    yield "BusOptions", options
    bus = _native.NativeBus(source, options, None)
    bus.start()
    yield "NativeBus", bus
    spec = _native.BranchSpec("hostile", "RGB")
    yield "BranchSpec", spec
    branch = bus.attach(spec)
    yield "NativeBranch", branch
    bus.push(np.zeros((48, 64, 3), np.uint8))
    frame = branch.pull(5.0)
    assert frame is not None
    yield "Frame", frame
    yield "NativeLeg", bus.policy
    yield "LegStats", bus.policy.stats()
    yield "BranchStats", branch.stats()
    config = _native.Preprocess(
        width=416, height=416, color_order="BGR", scale=1.0, mean=[103.53, 116.28, 123.675],
        std=[57.375, 57.12, 58.395], resize="stretch", pad_value=0,
    )  # fmt: skip
    yield "Preprocess", config
    det = _native.OnnxDetector(str(NANODET), "nanodet_onnx", config, 80, 0.35, 0.6)
    yield "OnnxDetector", det
    yield "NativeVideoWriter", _native.NativeVideoWriter("hostile.mp4", 64, 48, "RGB", 1000)
    yield "NativeRateSchedule", _native.NativeRateSchedule(10.0, 3)
    observer = _native.NativeObserver(["cam0"], 4)
    yield "NativeObserver", observer
    yield "Observation", observer.observe(["cam0"], 0.1, 1.0, 0.0, False)


@pytest.fixture(scope="module")
def instances(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    # Constructors that write files (the video writer) get hostile paths: keep them in a
    # scratch folder, not the repository.
    cwd = Path.cwd()
    os.chdir(tmp_path_factory.mktemp("hostile"))
    try:
        made = dict(_instances())
        yield made
        made["NativeBus"].stop()
        made["NativeVideoWriter"].finish()
    finally:
        os.chdir(cwd)


def _entry_points() -> list[tuple[str, str]]:
    out = [
        ("", name)
        for name in dir(_native)
        if callable(getattr(_native, name))
        and not isinstance(getattr(_native, name), type)
        and not name.startswith("_")
    ]
    for cname in dir(_native):
        cls = getattr(_native, cname)
        if isinstance(cls, type):
            out.append((cname, "__new__"))
            for m in dir(cls):
                attr = inspect.getattr_static(cls, m)
                if not m.startswith("_") and callable(getattr(cls, m)):
                    out.append((cname, m))
                elif inspect.isdatadescriptor(attr) and not m.startswith("_"):
                    out.append((cname, f"get:{m}"))
    return out


ENTRY_POINTS = _entry_points()


def test_entry_points_are_found() -> None:
    names = {f"{c}.{m}" if c else m for c, m in ENTRY_POINTS}
    for expected in ("NativeBus.push", "NativeBranch.pull", "OnnxDetector.detect", "preprocess"):
        assert expected in names
    assert len(ENTRY_POINTS) > 60
    # Keyword-only parameters are passed by keyword, and a config parameter gets real ones.
    names = ["width", "height", "color_order", "scale", "mean", "std", "resize", "pad_value"]
    assert _params(_native.Preprocess) == [(n, True) for n in names]
    assert ("config", False) in _params(_native.preprocess)


@pytest.mark.parametrize(("cls", "method"), ENTRY_POINTS, ids=lambda v: v or "module")
def test_no_entry_point_panics_on_hostile_arguments(
    cls: str, method: str, instances: dict[str, Any]
) -> None:
    nice = _native.background_nice()
    try:
        if (cls, method) == ("", "lower_thread_priority"):
            # It lowers the calling thread for good: not the thread the other tests run on.
            t = threading.Thread(target=_hostile_calls, args=(cls, method, instances))
            t.start()
            t.join()
        else:
            _hostile_calls(cls, method, instances)
    finally:
        _native.background_nice(nice)  # a process-wide setting a hostile call may have changed


def _hostile_calls(cls: str, method: str, instances: dict[str, Any]) -> None:
    if cls == "":
        fn: Any = getattr(_native, method)
        target = fn
    elif method == "__new__":
        fn = getattr(_native, cls)
        target = fn
    else:
        inst = instances.get(cls)
        if inst is None:
            pytest.skip(f"no {cls} instance here (it needs a GPU)")
        if method.startswith("get:"):
            name = method.removeprefix("get:")
            _call(lambda: getattr(inst, name), [])
            return
        fn = getattr(inst, method)
        target = getattr(getattr(_native, cls), method)

    @settings(
        max_examples=40,
        deadline=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(call=_arguments(target))
    def run(call: tuple[list[Any], dict[str, Any]]) -> None:
        _call(fn, *call)

    run()


def test_a_panic_becomes_an_internal_openral_error() -> None:
    panic = native_hook("_panic")
    with pytest.raises(openral.OpenralError, match="internal error.*boom") as info:
        panic("boom")
    assert info.value.code == "internal"


# -- the panics found, each fixed where the value enters ---------------------------------------


def test_a_capture_time_out_of_range_is_a_frame_error() -> None:
    from openral.bus import CameraBus, Source

    with CameraBus(Source.appsrc(64, 48, 30, "RGB")) as bus:
        frame = np.zeros((48, 64, 3), np.uint8)
        for bad in (2**64 - 1, -1, 2**64):  # "no time" in GStreamer; negative; too big
            with pytest.raises(openral.FrameError, match="capture_ns"):
                bus.push(frame, capture_ns=bad)
        bus.push(frame, capture_ns=2**64 - 2)  # the last valid one


@pytest.mark.parametrize("bad", [math.nan, -1.0, -math.inf])
def test_bad_timeouts_are_spec_errors_everywhere(bad: float) -> None:
    from openral.bus import BranchSpec, CameraBus, Source

    with CameraBus(Source.test_pattern(64, 48, 30)) as bus:
        branch = bus.attach(BranchSpec(name="t", format="RGB"))
        calls: list[Callable[[], object]] = [
            lambda: bus.policy.latest(timeout=bad),
            lambda: bus.observability.latest(timeout=bad),
            lambda: branch.pull(timeout=bad),
            lambda: bus.settle(timeout=bad),
        ]
        for call in calls:
            with pytest.raises(openral.SpecError, match="timeout"):
                call()
        assert bus.policy.latest(timeout=math.inf) is not None  # infinity: wait (capped)


# -- the public API: every outcome is a result or an OpenralError ------------------------------

_json = st.recursive(
    st.none() | st.booleans() | _ints | _floats | _texts,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(_texts, inner, max_size=4),
    max_leaves=12,
)
_tool_names = st.sampled_from(
    ["ExecuteSkill", "CancelSkill", "SetDetectorQuery", "GetDetections", "GetSkillStatus", ""]
) | st.text(max_size=20)
_skills = st.sampled_from(["nanodet-coco", "locateanything-3b-nf4", "omdet-turbo-indoor"])


@st.composite
def _tool_arguments(draw: Any) -> Any:
    """Arbitrary JSON, or an object shaped like a real call with hostile values in it."""
    if draw(st.booleans()):
        return draw(_json)
    args: dict[str, Any] = {}
    for key, values in (
        ("skill", _skills | _texts),
        ("deadline_s", _floats | _ints | _texts),
        ("goal_params_json", _json.map(lambda v: json.dumps(v, allow_nan=True)) | _texts),
        ("reason", _texts),
        ("query", _texts),
        ("min_confidence", _floats),
        ("label", _texts),
    ):
        if draw(st.booleans()):
            args[key] = draw(values)
    return json.dumps(args, allow_nan=True) if draw(st.booleans()) else args


@settings(max_examples=400, deadline=None, derandomize=True)
@given(name=_tool_names, arguments=_tool_arguments())
def test_any_tool_call_parses_or_is_a_tool_call_error(name: str, arguments: Any) -> None:
    from openral.skills import SkillRegistry, ToolCallError, build_tool_palette

    palette = build_tool_palette(SkillRegistry.default(), allow_noncommercial=True)
    try:
        call = palette.parse_call(name, arguments)
    except ToolCallError as e:
        assert e.problems and str(e)
    else:
        assert call.tool == name


@pytest.fixture(scope="module")
def planner_tools() -> Iterator[Any]:
    from openral.bus import CameraBus, Source
    from openral.skills import SkillRegistry, SkillRunner
    from openral.skills.doors import PlannerTools

    with (
        CameraBus(Source.test_pattern(160, 120, 30)) as bus,
        SkillRunner(bus, SkillRegistry.default(), idle_release_s=30) as runner,
    ):
        yield PlannerTools(runner)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(name=_tool_names, arguments=_tool_arguments())
def test_every_door_call_answers_json(planner_tools: Any, name: str, arguments: Any) -> None:
    """What the MCP server and ROS doors run: never an exception, always a JSON object."""
    r = planner_tools.call(name, arguments)
    data = json.loads(json.dumps(r.data))
    assert data["ok"] is r.ok and data["tool"] == name
    if not r.ok:
        assert data["error"]["message"] and data["error"]["fix"]
        # A code from the table, never a bug's: hostile input is the caller's to fix.
        assert data["error"]["code"] in CODES and data["error"]["code"] != "internal", data


_formats = st.sampled_from(["RGB", "BGR", "RGBA", "BGRx", "GRAY8", "NV12", "I420", "JPEG"]) | _texts


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    name=st.sampled_from(["b", "det-x", "a.b_c"]) | _texts,
    fmt=_formats,
    width=st.none() | _ints,
    height=st.none() | _ints,
    max_fps=st.none() | _floats,
    depth=_ints,
    resize=st.sampled_from(["stretch", "letterbox"]) | _texts,
    memory=st.sampled_from(["system"]) | _texts,
)
def test_any_branch_spec_attaches_or_is_a_spec_error(
    hostile_bus: Any,
    name: str,
    fmt: str,
    width: Any,
    height: Any,
    max_fps: Any,
    depth: Any,
    resize: Any,
    memory: Any,
) -> None:
    from openral.bus import BranchSpec

    try:
        # The spec refuses what is no format, resize or memory; the bus the rest.
        b = hostile_bus.attach(BranchSpec(name, fmt, width, height, max_fps, depth, resize, memory))
    except openral.OpenralError as e:
        assert getattr(e, "code", None) != "internal", e
    else:
        hostile_bus.detach(b)
    assert hostile_bus.state == "playing"


@pytest.fixture(scope="module")
def hostile_bus() -> Iterator[Any]:
    from openral.bus import CameraBus, Source

    with CameraBus(Source.test_pattern(64, 48, 30)) as bus:
        yield bus


@settings(max_examples=150, deadline=None, derandomize=True)
@given(frame=_arrays(), capture_ns=st.none() | _ints)
def test_any_pushed_frame_is_taken_or_is_a_frame_error(frame: np.ndarray, capture_ns: Any) -> None:
    from openral.bus import CameraBus, Source

    with CameraBus(Source.appsrc(4, 3, 30, "RGB")) as bus:
        try:
            bus.push(frame, capture_ns=capture_ns)
        except openral.OpenralError as e:
            assert getattr(e, "code", None) != "internal", e
        bus.push(np.zeros((3, 4, 3), np.uint8))  # still usable


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    text=st.text(alphabet=st.sampled_from(list("<>/refbox0123456789 ,.-\n")), max_size=400)
    | st.text(max_size=200)
)
def test_any_grounding_answer_parses_without_raising(text: str) -> None:
    from openral.sidecar.grounding import _tokens, parse_grounding_answer

    boxes = parse_grounding_answer(text, 640, 480)
    for _label, x1, y1, x2, y2 in boxes:
        assert 0 <= x1 < x2 <= 640 and 0 <= y1 < y2 <= 480
    # The linear scanner finds exactly what the regex it replaces finds.
    regex = re.compile(r"<ref>(?P<ref>.*?)</ref>|<box>(?P<box>.*?)</box>", re.DOTALL)
    want = [
        ("ref", m.group("ref")) if m.group("ref") is not None else ("box", m.group("box"))
        for m in regex.finditer(text)
    ]
    assert list(_tokens(text)) == want


@pytest.mark.parametrize("unit", ["<ref>", "<box><1>", "<ref><", "<<<<", "<box><ref>"])
def test_the_grounding_parser_is_linear_on_pathological_answers(unit: str) -> None:
    """A megabyte of unclosed tags: the old regex took hours (quadratic); the whole cap now
    parses well within the test's timeout."""
    from openral.sidecar.grounding import parse_grounding_answer

    text = unit * ((1 << 20) // len(unit))
    assert parse_grounding_answer(text, 640, 480) == []


_BUNDLED = sorted((REPO / "python" / "openral" / "rskills").glob("*/rskill.yaml"))
_hostile_yaml_values = st.sampled_from(
    ["", "~", "null", "[]", "{}", "-1", "1e999", ".nan", "'x'", "[1, [2, [3]]]", "*alias", "&a x"]
) | _texts.map(json.dumps)


@st.composite
def _mutated_manifest(draw: Any) -> str:
    """A bundled rskill.yaml with a few lines deleted, duplicated, re-indented or given a
    hostile value."""
    lines = draw(st.sampled_from(_BUNDLED)).read_text().splitlines()
    for _ in range(draw(st.integers(1, 4))):
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["delete", "duplicate", "indent", "value", "insert"]))
        if op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "indent":
            lines[i] = " " * draw(st.integers(0, 6)) + lines[i].lstrip()
        elif op == "value" and ":" in lines[i]:
            key = lines[i].split(":", 1)[0]
            lines[i] = f"{key}: {draw(_hostile_yaml_values)}"
        else:
            lines.insert(i, draw(_texts))
    return "\n".join(lines) + "\n"


@settings(max_examples=300, deadline=None, derandomize=True)
@given(text=_mutated_manifest())
def test_a_mutated_manifest_loads_or_is_a_manifest_error(text: str) -> None:
    import tempfile

    from openral.schemas import load_manifest

    with tempfile.TemporaryDirectory() as tmp:
        skill = Path(tmp) / "mutant"
        skill.mkdir()
        (skill / "rskill.yaml").write_text(text)
        (skill / "coco80.names").write_text("person\ncup\n")
        try:
            load_manifest(skill)
        except openral.ManifestError as e:
            assert e.errors and str(skill) in str(e)
            for problem in e.errors:
                assert problem.code and problem.message


@pytest.mark.parametrize("pattern", ["nonsense", "ball\0x", "", "smpte;rm"])
def test_an_unknown_test_pattern_is_a_spec_error_naming_the_known_ones(pattern: str) -> None:
    from openral.bus import CameraBus, Source

    with pytest.raises(openral.SpecError, match="test pattern .* is unknown.*smpte"):
        CameraBus(Source.test_pattern(64, 48, 30, pattern=pattern)).start()  # it panicked


def test_a_huge_model_input_is_a_detector_error() -> None:
    """Refused when the preprocessing is made (numpy's allocation of its output once panicked)."""
    with pytest.raises(openral.DetectorError, match="too large"):
        _preprocess(10**6, 10**6, "stretch")
    with pytest.raises(openral.DetectorError, match="too large"):
        _preprocess(4097, 16, "stretch")


_coords = st.floats(allow_nan=True, allow_infinity=True, width=32) | st.sampled_from(
    [0.0, -0.0, 1e30, -1e30, 640.0, 480.0]
)
_box = st.tuples(
    st.integers(-3, 90) | st.sampled_from(["cup", "Cups", "plate", ""]),
    _coords,
    _coords,
    _coords,
    _coords,
    _coords,
)


@settings(max_examples=300, deadline=None)
@given(boxes=st.lists(_box, max_size=12), clip=st.booleans(), min_size=st.sampled_from([0, 2]))
def test_the_one_detection_builder_keeps_only_sound_boxes(
    boxes: list[tuple[Any, ...]], clip: bool, min_size: float
):
    """Whatever rows a decoder hands the builder (NaN, infinities, inverted or empty corners,
    unknown classes and labels): every detection it keeps has finite corners in order, inside the
    frame when one is given, at least ``min_size`` wide and high, a confidence in 0..1, and the
    list is best first; a sound box well inside the frame is never dropped."""
    from openral.detectors import metadata_from_boxes

    labels = ["cup", "jar"]
    sound = (0, 0.5, 10.0, 20.0, 30.0, 60.0)
    size = (640, 480) if clip else None
    meta = metadata_from_boxes(
        [*boxes, sound], labels, stamp_ns=1, sensor_id="cam0", model_id="m@1",
        frame_size=size, min_size=min_size,
    )  # fmt: skip
    confs = [d.confidence for d in meta.detections]
    assert confs == sorted(confs, reverse=True) and len(confs) <= len(boxes) + 1
    for d in meta.detections:
        x1, y1, x2, y2 = d.bbox.xyxy
        assert all(math.isfinite(v) for v in (x1, y1, x2, y2)), d
        w, h = d.bbox.width, d.bbox.height
        assert w > 0.0 and h > 0.0 and w >= min_size and h >= min_size, d
        assert 0.0 <= d.confidence <= 1.0 and math.copysign(1, d.confidence) == 1, d
        if clip:
            assert x1 >= 0.0 and y1 >= 0.0 and x2 <= 640.0 and y2 <= 480.0, d
    assert any(
        (d.label, d.bbox.xyxy, d.confidence) == ("cup", (10.0, 20.0, 30.0, 60.0), 0.5)
        for d in meta.detections
    )

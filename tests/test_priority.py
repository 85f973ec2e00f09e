"""Background threads: on a real bus, a tee branch's streaming thread (placed through
GStreamer's stream-status message), ONNX Runtime's intra-op threads and a consumer's loop run
``background_nice()`` steps nicer than the process, while the source's and the permanent legs'
threads keep the process's priority; with the setting at 0 nothing is lowered. Niceness is
read from the kernel (``getpriority`` per thread id), no timing is asserted."""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from helpers import wait_for
from openral import _native
from openral.bus import BranchSpec, CameraBus, Consumer, Frame, Source
from openral.detectors import OnnxCpuDetector
from openral.errors import DetectorError, SpecError
from openral.skills import SkillRegistry

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="per-thread niceness is Linux's")


def nice_of(tid: int) -> int:
    return os.getpriority(os.PRIO_PROCESS, tid)


def threads(read: Callable[[int], int] = nice_of) -> dict[int, int]:
    """This process's threads: id → ``read(id)``, niceness by default (threads that end
    meanwhile are left out)."""
    out = {}
    for name in os.listdir("/proc/self/task"):
        try:
            out[int(name)] = read(int(name))
        except (ProcessLookupError, OSError):
            continue
    return out


def no_idle_workers(base: int) -> None:
    """Ends the branch workers earlier tests left idle (teebus keeps them a while for the next
    branch), so each thread below is this test's."""

    def nicer() -> int:
        return sum(1 for n in threads().values() if n != base)

    before = nicer()
    released = _native._release_branch_workers()
    wait_for(lambda: nicer() <= before - released, timeout=5, what="idle branch workers gone")


@pytest.fixture
def base() -> Iterator[int]:
    """The process's niceness; restores openral's setting after the test."""
    before, idle = _native.background_nice(), _native.background_idle()
    yield nice_of(threading.get_native_id())
    _native.background_nice(before)
    _native.background_idle(idle)


def expected(base: int) -> int:
    return min(19, base + _native.background_nice())


def test_default_is_rust_and_bad_settings_are_typed(base: int):
    assert _native.background_nice() == 10  # openral_base::priority::BACKGROUND_NICE
    with pytest.raises(SpecError) as e:
        _native.background_nice(40)
    assert e.value.code == "invalid_spec"
    with pytest.raises(SpecError):
        _native.background_nice(-1)
    assert _native.background_nice() == 10


def test_a_branch_thread_is_nicer_than_the_camera_threads(base: int):
    with CameraBus(Source.test_pattern(160, 120, 30)) as bus:
        wait_for(lambda: bus.policy.stats().received > 2, what="policy frames")
        no_idle_workers(base)
        camera = threads()
        # A branch with a rate limit has a queue, whose thread converts (one without converts
        # on its consumer's thread, when it pulls: it starts none).
        lazy = bus.attach(BranchSpec(name="lazy", format="RGB", width=64, height=64))
        wait_for(lambda: lazy.stats().received > 0, what="frames")
        assert lazy.pull(timeout=5) is not None
        assert not {t for t in threads() if t not in camera}, "a branch without a queue"
        bus.detach(lazy)
        spec = BranchSpec(name="det", format="RGB", width=64, height=64, max_fps=30)
        branch = bus.attach(spec)
        wait_for(lambda: branch.stats().delivered + branch.stats().received > 0, what="frames")
        new = {t: n for t, n in threads().items() if t not in camera}
        assert new, "the branch started a streaming thread"
        assert set(new.values()) == {expected(base)}
        # The source's and the legs' threads (and the test's) keep the process's priority.
        still = {t: n for t, n in threads().items() if t in camera}
        assert set(still.values()) == {base}
        bus.detach(branch)


def test_off_leaves_branch_threads_alone(base: int):
    no_idle_workers(base)
    _native.background_nice(0)
    assert _native.lower_thread_priority() is None
    with CameraBus(Source.test_pattern(160, 120, 30)) as bus:
        wait_for(lambda: bus.policy.stats().received > 2, what="policy frames")
        branch = bus.attach(BranchSpec(name="det", format="RGB", width=64, height=64))
        wait_for(lambda: branch.stats().received > 0, what="frames")
        # Every thread of the process, the branch's included (a new one, or one GStreamer's
        # own pool reuses when the setting is off), keeps the process's priority.
        assert set(threads().values()) == {base}
        bus.detach(branch)


def test_a_consumer_loop_runs_nicer(base: int):
    seen: list[int] = []
    with CameraBus(Source.test_pattern(160, 120, 30)) as bus:
        branch = bus.attach(BranchSpec(name="det", format="RGB", width=64, height=64))
        consumer = Consumer(branch, lambda f: seen.append(nice_of(threading.get_native_id())))
        wait_for(lambda: len(seen) > 2, what="consumed frames")
        consumer.stop()
        bus.detach(branch)
    assert set(seen) == {expected(base)}
    assert nice_of(threading.get_native_id()) == base


def test_onnx_runtime_pool_threads_run_nicer(base: int):
    manifest = SkillRegistry.default().get("nanodet-coco")
    # The first load starts ONNX Runtime's own idle helper thread, once a process: not ours.
    OnnxCpuDetector(manifest, intra_threads=1)
    before = set(threads())
    det = OnnxCpuDetector(manifest, intra_threads=2)  # the caller and one pool thread
    det.detect(Frame(np.zeros((120, 160, 3), np.uint8)))
    pool = {t: n for t, n in threads().items() if t not in before}
    assert pool, "ONNX Runtime made its intra-op thread"
    assert set(pool.values()) == {expected(base)}
    assert nice_of(threading.get_native_id()) == base
    del det


@pytest.mark.parametrize(
    ("name", "value"),
    [("OPENRAL_BACKGROUND_NICE", v) for v in ("ten", "-1", "40", "")]
    + [("OPENRAL_BACKGROUND_IDLE", v) for v in ("yes", "2", "")],
)
def test_an_invalid_priority_setting_in_the_environment_is_refused_by_a_bus_and_a_detector(
    name: str, value: str, monkeypatch: pytest.MonkeyPatch
):
    monkeypatch.setenv(name, value)
    with pytest.raises(SpecError, match=name) as e:
        CameraBus(Source.test_pattern(160, 120, 30))
    assert e.value.code == "invalid_spec"
    with pytest.raises(DetectorError, match=name) as d:
        OnnxCpuDetector(SkillRegistry.default().get("nanodet-coco"), intra_threads=1)
    assert d.value.code == "bad_config"


@pytest.mark.parametrize("value", ["fast", "-5", "10000001"])
def test_an_invalid_spin_in_the_environment_is_refused_by_a_detector(
    value: str, monkeypatch: pytest.MonkeyPatch
):
    monkeypatch.setenv("OPENRAL_ORT_SPIN_US", value)
    with pytest.raises(DetectorError, match="OPENRAL_ORT_SPIN_US") as d:
        OnnxCpuDetector(SkillRegistry.default().get("nanodet-coco"), intra_threads=1)
    assert d.value.code == "bad_config"


def comm(tid: int) -> str:
    """A thread's name (what ``pthread_setname_np`` gave it), "" once it ended."""
    try:
        return Path(f"/proc/self/task/{tid}/comm").read_text().strip()
    except OSError:
        return ""


def worker(name: str) -> str | None:
    """Which native background thread a thread's name says it is, if one."""
    if name == "openral-ort":
        return "onnx runtime"
    if name == "openral-branch" or (name.startswith("queue") and name.endswith(":src")):
        return "branch"
    return None


def policies() -> dict[int, int]:
    """This process's threads: id → scheduling policy."""
    return threads(os.sched_getscheduler)


def test_idle_puts_branch_and_onnx_runtime_threads_on_sched_idle(base: int):
    """With ``background_idle(True)`` the native background threads (a branch's worker, ONNX
    Runtime's pool) take SCHED_IDLE; a consumer's loop, which takes the GIL, stays on niceness
    alone; the camera's threads keep their policy."""
    manifest = SkillRegistry.default().get("nanodet-coco")
    OnnxCpuDetector(manifest, intra_threads=1)  # ONNX Runtime's own helper, once a process
    _native.background_idle(False)
    seen: list[tuple[int, int, int]] = []
    with CameraBus(Source.test_pattern(160, 120, 30)) as bus:
        wait_for(lambda: bus.policy.stats().received > 2, what="policy frames")
        # A branch before the change leaves an idle worker made under the old setting.
        spec = BranchSpec(name="det", format="RGB", width=64, height=64, max_fps=30)
        first = bus.attach(spec)  # rate-limited: a queue, whose thread converts
        wait_for(lambda: first.stats().received > 0, what="frames")
        bus.detach(first)
        camera = policies()
        assert _native.background_idle(True) is True
        det = OnnxCpuDetector(manifest, intra_threads=2)
        branch = bus.attach(spec)

        def look(_frame: Frame) -> None:
            tid = threading.get_native_id()
            seen.append((tid, os.sched_getscheduler(tid), nice_of(tid)))

        consumer = Consumer(branch, look)
        wait_for(lambda: len(seen) > 2, what="consumed frames")
        det.detect(Frame(np.zeros((120, 160, 3), np.uint8)))
        new = {t: (p, comm(t)) for t, p in policies().items() if t not in camera}
        consumer.stop()
        bus.detach(branch)
        # The branch's worker (a new one: the idle one was made before the change, and is not
        # reused; GStreamer names it after its queue's pad) and ONNX Runtime's pool thread.
        native = [(worker(name), p) for p, name in new.values() if worker(name)]
        assert {w for w, _ in native} == {"branch", "onnx runtime"}, new
        assert all(p == os.SCHED_IDLE for _, p in native), new
        assert {(p, n) for _, p, n in seen} == {(os.SCHED_OTHER, expected(base))}, "the loop"
        still = {t: p for t, p in policies().items() if t in camera}
        assert os.SCHED_IDLE not in still.values(), "the camera's threads keep their policy"
        del det
    assert os.sched_getscheduler(threading.get_native_id()) == os.SCHED_OTHER

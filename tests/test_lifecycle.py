"""openral.lifecycle: the Scheduler's calls in order, cancelled ones never, a failing one logged
and the thread going on, nothing after close."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from helpers import wait_for
from openral.lifecycle import Scheduler


def test_scheduler_calls_in_time_order_skips_cancelled_and_survives_a_failure(
    caplog: pytest.LogCaptureFixture,
) -> None:
    s = Scheduler("test-scheduler")
    got: list[str] = []
    done = threading.Event()

    def boom() -> None:
        raise ValueError("scheduled failure")

    try:
        with caplog.at_level(logging.WARNING, logger="openral"):
            s.schedule(0.15, lambda: (got.append("last"), done.set()))
            s.schedule(0.05, got.append, "second")
            s.schedule(0.01, got.append, "first")
            s.schedule(0.02, boom)
            s.schedule(0.03, got.append, "never").cancel()
            assert done.wait(2.0)
        assert got == ["first", "second", "last"]
        assert any("scheduled failure" in r.getMessage() for r in caplog.records)
        # The thread that ran them is one thread: a call knows it is the one running.
        seen: list[object] = []
        call = s.schedule(0.0, lambda: seen.append(s.running))
        # Once the call returned, nothing is running (waited for: the thread resets it after).
        wait_for(lambda: bool(seen) and s.running is None, timeout=2, what="the call made")
        assert seen == [call]
    finally:
        s.close()
    late = s.schedule(0.0, got.append, "after close")
    time.sleep(0.05)
    assert late.cancelled and "after close" not in got
    s.close()  # idempotent

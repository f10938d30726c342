"""drivers.cia402.realtime.CycleTimer: the bus loop's absolute grid and its missed-cycle rule (no timing asserted)."""
from __future__ import annotations

import time

import pytest

from drivers.cia402.realtime import CycleTimer


@pytest.mark.parametrize("absolute", [True, False])
def test_a_stall_counts_every_due_time_passed_by_a_period_and_keeps_the_grid(absolute):
    period = 0.01
    timer = CycleTimer(period, spin_s=0.001, absolute_sleep=absolute)
    start = timer.deadline
    timer.wait()
    missed_before = timer.missed
    time.sleep(5.5 * period)  # the loop is held up for 5.5 periods
    late = timer.wait()
    # the due time one period after the last was passed by >= 4.5 periods: at least 4 SYNCs missed
    assert late >= 4.5 * period
    assert timer.missed - missed_before >= 4
    assert timer.missed - missed_before == int(late // period)
    slots = (timer.deadline - start) / period
    assert slots == pytest.approx(round(slots), abs=1e-6)  # still on the grid: start + k * period
    assert timer.due <= timer.deadline


def test_waits_never_return_before_their_due_time():
    timer = CycleTimer(0.002, spin_s=0.0004)
    for _ in range(20):
        assert timer.wait() >= 0.0
        assert time.monotonic() >= timer.due

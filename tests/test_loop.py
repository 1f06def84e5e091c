"""Tick scheduling with an injected clock, and the real timerfd sources briefly."""

from __future__ import annotations

import asyncio
import time

import pytest

from movexd.loop import (
    AsyncioTickSource,
    DeadlineScheduler,
    ThreadTickSource,
    TimerFd,
    apply_realtime,
)

T = 2_000_000  # 500 Hz


def test_on_time_ticks_follow_absolute_deadlines_without_drift():
    s = DeadlineScheduler(T, start_ns=1_000)
    for k in range(1000):
        # every wake 0..1.9 ms late: deadlines stay on the grid, no accumulation
        tick = s.wake(1_000 + k * T + (k * 7919) % 1_900_000)
        assert tick is not None and tick.index == k and tick.deadline_ns == 1_000 + k * T
        assert tick.missed == 0 and not tick.overrun
    assert s.next_deadline_ns == 1_000 + 1000 * T
    assert s.overruns == 0 and s.missed == 0


def test_early_wake_is_not_a_tick():
    s = DeadlineScheduler(T, start_ns=10 * T)
    assert s.wake(10 * T - 1) is None
    assert s.wake(10 * T).index == 0
    assert s.wake(10 * T + 5) is None  # same deadline again: nothing new is due


def test_late_wake_skips_to_the_present_without_a_burst():
    s = DeadlineScheduler(T, start_ns=0)
    s.wake(0)
    tick = s.wake(10 * T + 300_000)  # a 20 ms stall
    assert tick.index == 10 and tick.missed == 9 and tick.overrun
    assert tick.lateness_ns == 300_000
    # immediately after, nothing is due: the stale deadlines are not replayed
    assert s.wake(10 * T + 400_000) is None
    assert s.wake(11 * T).index == 11
    assert s.ticks == 3 and s.overruns == 1 and s.missed == 9


def test_n_consecutive_overruns_fault_once():
    faults = []
    s = DeadlineScheduler(T, start_ns=0, overrun_fault_count=3, on_fault=faults.append)
    now = 0
    s.wake(now)
    for _ in range(2):  # two overruns, then a clean tick resets the run
        now += 2 * T
        assert s.wake(now).overrun
    now += T
    assert not s.wake(now).overrun
    assert faults == [] and s.consecutive_overruns == 0
    for _ in range(5):
        now += 3 * T
        s.wake(now)
    assert faults == [3]  # called once, at the third consecutive overrun
    assert s.faulted and s.max_consecutive_overruns == 5 and s.overruns == 7
    s.reset_fault()
    for _ in range(3):
        now += 3 * T
        s.wake(now)
    assert faults == [3, 3]


def test_bad_arguments():
    with pytest.raises(ValueError, match="period_ns"):
        DeadlineScheduler(0, 0)
    with pytest.raises(ValueError, match="overrun_fault_count"):
        DeadlineScheduler(T, 0, overrun_fault_count=0)


def test_timerfd_counts_expirations():
    tfd = TimerFd(nonblocking=True)
    try:
        start = time.monotonic_ns() + 1_000_000
        tfd.arm(start, 1_000_000)
        assert tfd.read() == 0
        time.sleep(0.0105)
        assert 8 <= tfd.read() <= 12  # the kernel counted what we slept through
    finally:
        tfd.close()


def _check_ticks(ticks, start):
    assert len(ticks) >= 10
    idx = [t.index for t in ticks]
    assert idx == sorted(set(idx))
    for t in ticks:
        assert t.deadline_ns == start + t.index * T and t.lateness_ns >= 0


def test_asyncio_source_ticks_on_the_grid():
    ticks = []

    async def main():
        src = AsyncioTickSource(T, ticks.append)
        sched = src.start()
        await asyncio.sleep(0.1)
        src.stop()
        return sched.start_ns

    start = asyncio.run(main())
    _check_ticks(ticks, start)


def test_thread_source_ticks_on_the_grid_and_stops():
    ticks = []
    src = ThreadTickSource(T, ticks.append)
    sched = src.start()
    time.sleep(0.1)
    src.stop()
    n = len(ticks)
    time.sleep(0.01)
    assert len(ticks) == n
    _check_ticks(ticks, sched.start_ns)


def test_apply_realtime_without_requests_grants_nothing():
    g = apply_realtime(fifo_priority=None, cpu=None, mlockall=False)
    assert g.sched_fifo_priority is None and g.cpu is None and not g.mlockall
    assert g.notes == []

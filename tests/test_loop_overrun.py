"""Overruns, catch-up and the overrun fault: the boundaries with an injected clock, and the
real thread source with a tick that starves itself (behaviour only, no timing figures)."""

from __future__ import annotations

import threading
import time

from movexd.loop import DeadlineScheduler, ThreadTickSource

T = 2_000_000  # 500 Hz


def test_late_within_a_period_is_not_an_overrun_and_a_whole_missed_deadline_is():
    s = DeadlineScheduler(T, start_ns=0)
    s.wake(0)
    t = s.wake(2 * T - 1)  # deadline 1 served almost a period late: nothing skipped
    assert t.index == 1 and t.missed == 0 and not t.overrun and t.lateness_ns == T - 1
    t = s.wake(3 * T)  # deadline 2 was never served: skipped, counted
    assert t.index == 3 and t.missed == 1 and t.overrun
    assert (s.overruns, s.missed, s.ticks) == (1, 1, 3)


def test_a_clean_tick_breaks_the_run_so_scattered_overruns_never_fault():
    faults = []
    s = DeadlineScheduler(T, start_ns=0, overrun_fault_count=3, on_fault=faults.append)
    now = 0
    s.wake(now)
    for _ in range(50):  # overrun, overrun, clean, ... forever: never three in a row
        for _ in range(2):
            now = (now // T + 3) * T
            assert s.wake(now).overrun
        now = (now // T + 1) * T
        assert not s.wake(now).overrun
    assert faults == [] and s.overruns == 100 and s.max_consecutive_overruns == 2


def test_each_wake_serves_one_tick_whatever_the_stall():
    s = DeadlineScheduler(T, start_ns=0)
    served = [s.wake(0)]
    for stall in (1, 5, 50, 5000):  # periods slept through
        now = served[-1].deadline_ns + stall * T + 123
        served.append(s.wake(now))
        assert s.wake(now) is None  # the same instant again: nothing more is due
    idx = [t.index for t in served]
    assert idx == [0, 1, 6, 56, 5056] and s.ticks == len(served)
    assert [t.missed for t in served] == [0, 0, 4, 49, 4999]


def _run_source(stall_ticks: set[int], stall_s: float, n_ticks: int, fault_count: int):
    ticks, faults = [], []
    done = threading.Event()

    def on_tick(tick):
        ticks.append(tick)
        if len(ticks) in stall_ticks:
            time.sleep(stall_s)
        if len(ticks) >= n_ticks:
            done.set()

    src = ThreadTickSource(T, on_tick, overrun_fault_count=fault_count, on_fault=faults.append)
    src.start()
    try:
        assert done.wait(10.0), f"only {len(ticks)} ticks"
    finally:
        src.stop()
    return ticks, faults


def test_thread_source_skips_what_a_stalled_tick_missed_instead_of_bursting():
    ticks, _ = _run_source({10}, 0.02, 30, fault_count=1000)
    after = ticks[10]  # the first tick after the 20 ms stall of tick 10
    assert after.overrun and after.missed >= 8  # ~10 deadlines passed during the stall
    idx = [t.index for t in ticks]
    assert idx == sorted(set(idx))  # no deadline served twice, none replayed
    for t in ticks:
        assert t.deadline_ns == ticks[0].deadline_ns + (t.index - ticks[0].index) * T


def test_thread_source_faults_once_after_n_consecutive_starved_ticks():
    n = 4
    # ticks 5..5+n+2 each sleep 5 ms (> 2 periods): each of the following wakes skips one
    ticks, faults = _run_source(set(range(5, 5 + n + 3)), 0.005, 25, fault_count=n)
    assert faults == [n]  # called once, when the run reached n
    assert all(t.overrun for t in ticks[6:6 + n])  # the wakes after the starved ticks

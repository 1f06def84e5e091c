"""Requests posted to the cycle: one the requester gave up on is neither applied nor fatal."""

import asyncio

import pytest

from movexd.safety import Refused
from tests.tickrig import TickRig


def test_timed_out_request_is_dropped_not_applied_and_the_cycle_survives():
    r, applied = TickRig(), []

    async def request():
        with pytest.raises(Refused, match="did not run the request within"):
            await r.d.run_in_tick(lambda: applied.append("late"), timeout_s=0.02)
    r.loop.run_until_complete(request())
    r.step()  # the stalled cycle resumes: applying it late would raise in the cycle thread
    assert applied == []
    fut = r.d.post(lambda: 42)
    r.step()
    assert fut.result() == 42
    r.close()


def test_a_request_posted_from_a_request_runs_at_the_next_cycle():
    r, order = TickRig(), []
    r.d.post(lambda: (order.append(("first", r.d.ticks)),
                      r.d.post(lambda: order.append(("second", r.d.ticks)))))
    r.step()
    r.step()
    assert order == [("first", 0), ("second", 1)]
    r.close()


def test_requests_are_judged_by_the_step_and_recorded(tmp_path):
    r = TickRig()
    got = []

    class Tel:
        def step_input(self, what, *, time_ns, **data):
            got.append((what, time_ns, data))

        def record(self, rec):
            pass

    r.d.cycle.telemetry = Tel()
    fut = r.d.cycle.post_request("mode", {"mode": "wop"})  # not armed: refused in the cycle
    r.step()
    with pytest.raises(Refused, match="not armed"):
        fut.result()
    assert got == [("request", r.t_ns, {"op": "mode", "args": {"mode": "wop"}, "ok": False})]
    asyncio.set_event_loop(None)
    r.close()

"""Requests posted to the tick: one the requester gave up on is neither applied nor fatal."""

import asyncio
from collections import deque

import pytest

from movexd.daemon import Daemon
from movexd.safety import Refused


class _Inbox:
    """Only Daemon's request machinery (post, run_in_tick, _drain_inbox)."""

    post = Daemon.post
    run_in_tick = Daemon.run_in_tick
    _drain_inbox = Daemon._drain_inbox

    def __init__(self):
        self.inbox = deque()


def test_timed_out_request_is_dropped_not_applied_and_the_tick_survives():
    d, applied = _Inbox(), []

    async def request():
        with pytest.raises(Refused, match="did not run the request within"):
            await d.run_in_tick(lambda: applied.append("late"), timeout_s=0.02)
    asyncio.run(request())
    d._drain_inbox()  # the stalled tick resumes: before the fix this raised in the tick thread
    assert applied == []
    fut = d.post(lambda: 42)
    d._drain_inbox()
    assert fut.result() == 42

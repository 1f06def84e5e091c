"""Fixtures for the hardware-in-the-loop suite: one parameter per link (unavailable ones skip)."""

from __future__ import annotations

import pytest

from .harness import LINKS, link_skip_reason


@pytest.fixture(params=LINKS)
def link(request: pytest.FixtureRequest) -> str:
    reason = link_skip_reason(request.param)
    if reason is not None:
        pytest.skip(reason)
    return str(request.param)

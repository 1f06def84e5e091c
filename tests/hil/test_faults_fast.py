"""A fast subset of the fault matrix (`make faults` runs all of it): a stale encoder on every
available link, one firmware-side and one link-corruption case, and one of each class that
issue 10 added (a frozen sensor, the stop with every slot held, a signal, a second instance,
the calibrate/arm race)."""

from __future__ import annotations

import pytest

from .faults import run_case
from .harness import link_skip_reason

FAST = [("encoder-stop", "uart"), ("encoder-stop", "slcan"), ("encoder-stop", "virtual"),
        ("encoder-stop", "vcan0"), ("imu-nan", "virtual"), ("daemon-sigkill", "uart"),
        ("crc-burst", "slcan"), ("frozen-encoder-l", "uart"), ("stop-all-slots", "virtual"),
        ("signal-sighup", "uart"), ("one-instance", "uart"), ("calibrate-arm-race", "virtual")]


@pytest.mark.parametrize(("kind", "link"), FAST, ids=[f"{k}-{x}" for k, x in FAST])
def test_fault_case(kind, link, tmp_path):
    reason = link_skip_reason(link)
    if reason is not None:
        pytest.skip(reason)
    r = run_case(kind, link, tmp_path)
    assert r.ok, f"{kind} on {link}: {r.error}"

"""The board is the clock: with the simulated board's timer running fast or slow against the
host's (±1000 ppm, ten times a crystal's tolerance, so the slip shows within seconds), the
daemon follows it: one command per sample, none late for the board, no fault."""

from __future__ import annotations

import time

import pytest

from .harness import Rig, link_skip_reason


@pytest.mark.parametrize("ppm", [1000.0, -1000.0])
def test_the_daemon_follows_a_drifting_board_clock(tmp_path, ppm):
    if link_skip_reason("uart") is not None:
        pytest.skip(link_skip_reason("uart"))
    rig = Rig("uart", tmp_path, mcu_args=("--clock-drift-ppm", f"{ppm:g}")).start()
    try:
        rig.assist("phi", 35.0)
        assert rig.mcu is not None
        rig.mcu.command("stats reset")
        time.sleep(3.0)
        st = rig.mcu.command("stats")
        status = rig.status()
    finally:
        assert rig.stop() == 0
    assert st is not None and st["clock"] == "board" and st["clock_drift_ppm"] == ppm
    assert status["faults"]["active"] is None
    assert status["loop"]["clock"] == "board"
    # the board's rate, as it counts it, is 500 Hz on its own clock: on the host's it is off by
    # the drift, and the daemon answered (nearly) every one of its samples
    assert st["samples"] > 1400
    # (the last sample or two may have their command in flight when the stats are taken)
    assert st["commands"] >= st["samples"] - st["cycles_without_command"] - 2, st
    assert st["cycles_without_command"] <= 0.01 * st["samples"], st
    assert st["stale_commands"] <= 0.01 * st["samples"], st
    assert st["board_latency_us"]["p50"] < 1000, st

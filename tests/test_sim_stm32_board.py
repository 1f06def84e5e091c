"""Board-clocked streaming in the simulated STM32: its own timer on a drifting clock, the pair
sent unasked, commands matched to samples, and what the board measures (injected clock)."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_protocol import codec
from firmware_protocol.client import Stm32Client
from firmware_protocol.codec import MSG, Fault, Op, Param, Result, State
from firmware_protocol.sim.boardclock import BoardClock, Histogram
from firmware_protocol.sim.gait import GaitSample, ScriptedTrajectory
from firmware_protocol.sim.stm32 import Stm32Model
from firmware_protocol.transport.uart import UartTransport
from tests.test_sim_stm32 import MS, Host

US = 1000
PERIOD_US = 2000


def streaming(host: Host, period_us: int = PERIOD_US) -> Host:
    r = host.request(Op.SET_CONFIG, Param.STREAM_PERIOD_US, period_us)
    assert r["result"] == Result.OK and r["value"] == period_us
    return host


def armed_streaming(period_us: int = PERIOD_US) -> Host:
    h = streaming(Host(), period_us)  # SET_CONFIG is refused while ARMED: configure first
    assert h.hello()["result"] == Result.OK and h.arm()["result"] == Result.OK
    return h


def run_to_next_sample(h: Host, limit_ns: int = 100 * MS) -> dict[str, dict]:
    """Advance to the model's own deadlines until a pair comes out; return it by name."""
    end = h.t + limit_ns
    while h.t < end:
        h.t = h.m.next_deadline_ns()
        out = h._collect(h.m.tick(h.t))
        pair = {codec.decode(i, d)[0]: codec.decode(i, d)[1] for i, d in out
                if i in (MSG.JOINT_STATE_L, MSG.JOINT_STATE_R)}
        if pair:
            assert set(pair) == {"JOINT_STATE_L", "JOINT_STATE_R"}
            return pair
    raise AssertionError("no sample within the limit")


def answer(h: Host, counter: int, tau: float = 0.0, mode: int = 0) -> list:
    return h.torque(tau, tau, mode=mode, counter=counter)


def test_stream_period_is_validated_and_refused_while_armed():
    h = Host()
    for bad in (1, codec.STREAM_PERIOD_US_MIN - 1, codec.STREAM_PERIOD_US_MAX + 1, -1):
        r = h.request(Op.SET_CONFIG, Param.STREAM_PERIOD_US, bad)
        assert r["result"] == Result.BAD_PARAM and r["value"] == 0
    for ok in (codec.STREAM_PERIOD_US_MIN, codec.STREAM_PERIOD_US_MAX, 0, PERIOD_US):
        assert h.request(Op.SET_CONFIG, Param.STREAM_PERIOD_US, ok)["result"] == Result.OK
    assert h.request(Op.GET_CONFIG, Param.STREAM_PERIOD_US)["value"] == PERIOD_US
    h.hello()
    h.arm()
    r = h.request(Op.SET_CONFIG, Param.STREAM_PERIOD_US, 0)
    assert r["result"] == Result.REFUSED_STATE and r["value"] == PERIOD_US


def test_pairs_come_unasked_on_the_timer_and_commands_get_no_reply():
    h = streaming(Host())
    t_set = h.t
    times, counters = [], []
    for _ in range(5):
        pair = run_to_next_sample(h)
        times.append(h.t)
        counters.append(pair["JOINT_STATE_L"]["sample_counter"])
        assert pair["JOINT_STATE_R"]["sample_counter"] == counters[-1]
        assert answer(h, counters[-1]) == []  # no JOINT_STATE in answer to a command
    assert times[0] == t_set + PERIOD_US * US
    assert [b - a for a, b in zip(times, times[1:], strict=False)] == [PERIOD_US * US] * 4
    assert [(c - counters[0]) & 0xFF for c in counters] == [0, 1, 2, 3, 4]


def test_host_clocked_again_after_period_zero_and_after_a_reboot():
    h = streaming(Host())
    run_to_next_sample(h)
    assert h.request(Op.SET_CONFIG, Param.STREAM_PERIOD_US, 0)["result"] == Result.OK
    n = len(h.named("JOINT_STATE_L"))
    h.advance(20 * MS)
    assert len(h.named("JOINT_STATE_L")) == n  # the timer stopped
    assert len(h.torque(0.0, 0.0, mode=0)) == 2  # answered per command again
    streaming(h)
    h._collect(h.m.inject_reboot(h.t))
    h.advance(50 * MS)
    assert h.m.config(Param.STREAM_PERIOD_US) == 0 and not h.m.board_clocked
    assert len(h.named("JOINT_STATE_L")) == n + 1


@pytest.mark.parametrize("ppm", [100.0, -100.0])
def test_the_timer_runs_on_the_board_clock_and_slips_against_the_host(ppm):
    h = Host(model=Stm32Model(now_ns=0, clock_drift_ppm=ppm))
    streaming(h, 1000)
    t0 = h.t
    mcu0 = h.m.mcu_time_us(t0)
    span = 20_000 * MS  # 20 s: 2 ms of slip at 100 ppm, two whole periods
    n = 0
    while True:
        nxt = h.m.next_deadline_ns()
        if nxt > t0 + span:
            break
        h.t = nxt
        n += sum(1 for i, _ in h.m.tick(h.t) if i == MSG.JOINT_STATE_L)
    assert n == 20_000 + round(ppm / 100) * 2  # one sample per board ms, not per host ms
    assert h.m.mcu_time_us(t0 + span) - mcu0 == pytest.approx(span / 1000 * (1 + ppm * 1e-6),
                                                               abs=1)
    stats = h.m.board_stats(h.t).as_dict(h.m.clock.board_ns(h.t))
    assert stats["samples"] == n and stats["samples_skipped"] == 0
    assert stats["cycles_without_command"] == n - 1  # nobody answered


def test_time_sync_dates_a_sample_when_board_clocked():
    h = streaming(Host(model=Stm32Model(now_ns=0, clock_drift_ppm=50.0)))
    h.advance(0)
    seen = []
    while len(seen) < 3:
        pair = run_to_next_sample(h)
        syncs = [codec.decode(i, d)[1] for i, d in h.m.tick(h.t) if i == MSG.TIME_SYNC]
        last = h.frames[-1]
        if last[1] == "TIME_SYNC" and last[0] == h.t:
            seen.append((last[2], pair["JOINT_STATE_L"]["sample_counter"], h.t))
        assert not syncs
    for sync, counter, t in seen:
        assert sync["sample_counter"] == counter
        assert sync["mcu_time_us"] == h.m.mcu_time_us(t)
    assert 95 * MS <= seen[1][2] - seen[0][2] <= 105 * MS  # still 10 Hz


def test_fresh_commands_feed_the_timeout_and_stale_ones_do_not():
    h = armed_streaming()
    for _ in range(50):  # answered at once: stays armed
        c = run_to_next_sample(h)["JOINT_STATE_L"]["sample_counter"]
        h.advance(200 * US, step_ns=200 * US)
        answer(h, c, 2.0, mode=1)
        answer(h, c, 9.0, mode=1)  # a second command for the same sample: stale
    assert h.m.state == State.ARMED
    assert h.m.applied_torque_nm == pytest.approx((2.0, 2.0))  # the stale 9 N·m never applied
    st = h.m.board_stats(h.t)
    assert st.commands == 50 and st.stale_commands == 50 and st.cycles_without_command == 0
    # one sample behind: every command names an older sample than the open one
    t_last_fresh = h.t
    prev = run_to_next_sample(h)["JOINT_STATE_L"]["sample_counter"]
    while h.m.state == State.ARMED:
        c = run_to_next_sample(h)["JOINT_STATE_L"]["sample_counter"]
        answer(h, prev, 2.0, mode=1)
        prev = c
    assert h.m.first_fault == Fault.CMD_TIMEOUT
    elapsed = h.t - t_last_fresh
    timeout = codec.CMD_TIMEOUT_MS_DEFAULT * MS
    assert timeout <= elapsed <= timeout + PERIOD_US * US
    assert h.m.applied_torque_nm == (0.0, 0.0)


def test_host_clocked_counters_do_not_feed_a_board_clocked_board():
    h = armed_streaming()
    run_to_next_sample(h)
    t0 = h.t
    while h.m.state == State.ARMED:  # a host that still counts its own commands
        h.torque(1.0, 1.0, counter=(h.counter + 100) & 0xFF)
        h.counter += 1
        h.advance(2 * MS)
    assert h.m.first_fault == Fault.CMD_TIMEOUT
    assert h.t - t0 <= codec.CMD_TIMEOUT_MS_DEFAULT * MS + 2 * MS


def test_latency_missing_and_late_commands_and_gaps_measured_on_the_board_clock():
    h = streaming(Host())
    h.m.reset_board_stats(h.t)
    delays_us = [100, 200, 300, 400, 500]
    for d in delays_us:  # samples 0..4 answered d us after each
        c = run_to_next_sample(h)["JOINT_STATE_L"]["sample_counter"]
        h.advance(d * US, step_ns=d * US)
        answer(h, c)
    run_to_next_sample(h)  # sample 5: no answer
    c6 = run_to_next_sample(h)["JOINT_STATE_L"]["sample_counter"]  # sample 6
    run_to_next_sample(h)  # sample 7 is out before 6 is answered: 6 is late
    answer(h, c6)
    run_to_next_sample(h)  # sample 8 judges 7 (unanswered)
    st = h.m.board_stats(h.t).as_dict(h.m.clock.board_ns(h.t))
    assert st["samples"] == 9
    assert st["cycles_without_command"] == 3  # samples 5, 6 (its command came late), 7
    assert st["stale_commands"] == 1 and st["commands"] == 5
    lat = st["board_latency_us"]
    assert (lat["p50"], lat["max"], lat["n"]) == (300.0, 500.0, 5)
    assert lat["p99"] == 500.0
    # gaps between consecutive fresh commands: 2 ms + 100 us each, at most
    assert st["max_gap_ms"] == pytest.approx(2.1)


def test_a_late_simulator_skips_slots_and_dates_the_sample_when_it_takes_it():
    h = streaming(Host())
    first = run_to_next_sample(h)["JOINT_STATE_L"]["sample_counter"]
    t_first = h.t
    h.t += 3 * PERIOD_US * US + PERIOD_US * US // 2  # woke 2.5 periods after slot 1 was due
    out = h._collect(h.m.tick(h.t))
    pairs = [codec.decode(i, d)[1] for i, d in out if i == MSG.JOINT_STATE_L]
    assert len(pairs) == 1 and pairs[0]["sample_counter"] == (first + 3) & 0xFF
    answer(h, pairs[0]["sample_counter"])
    st = h.m.board_stats(h.t).as_dict(h.m.clock.board_ns(h.t))
    assert st["samples_skipped"] == 2  # slots 1 and 2; slot 3 taken half a period late
    assert st["sample_emit_late_us"]["max"] == PERIOD_US / 2
    assert st["board_latency_us"]["max"] == 0.0  # answered at the instant it was sampled
    nxt = run_to_next_sample(h)["JOINT_STATE_L"]["sample_counter"]
    assert nxt == (first + 4) & 0xFF and (h.t - t_first) == 4 * PERIOD_US * US  # on the grid


def test_the_sample_carries_the_angle_at_its_own_instant():
    traj = ScriptedTrajectory(lambda t: GaitSample(0.5 * t, -0.5 * t, 0.0, 0.5, -0.5, 0.0))
    h = streaming(Host(model=Stm32Model(now_ns=0, trajectory=traj)))
    pair = run_to_next_sample(h)
    assert pair["JOINT_STATE_L"]["position"] == pytest.approx(0.5 * h.t * 1e-9, abs=2e-4)
    assert pair["JOINT_STATE_L"]["velocity"] == pytest.approx(0.5, abs=0.05)
    assert pair["JOINT_STATE_R"]["position"] == pytest.approx(-0.5 * h.t * 1e-9, abs=2e-4)


def test_resetting_the_stats_does_not_change_what_the_board_does():
    h = armed_streaming()
    c = run_to_next_sample(h)["JOINT_STATE_L"]["sample_counter"]
    h.m.reset_board_stats(h.t)
    answer(h, c, 1.0, mode=1)
    st = h.m.board_stats(h.t)
    assert st.commands == 1 and st.stale_commands == 0
    run_to_next_sample(h)
    assert h.m.board_stats(h.t).cycles_without_command == 0


def test_board_clock_inverse_and_limits():
    c = BoardClock(10_000, 123.456)
    for b in (10_000, 10_001, 3_000_000_007, 10**13 + 5):
        h = c.host_ns(b)
        assert c.board_ns(h) >= b > c.board_ns(h - 1)
    assert BoardClock(5, 0.0).board_ns(12345) == 12345
    with pytest.raises(ValueError, match="allowed -1000..\\+1000 ppm"):
        BoardClock(0, 2000.0)
    with pytest.raises(ValueError, match="ppm"):
        Stm32Model(now_ns=0, clock_drift_ppm=float("nan"))


def test_histogram_percentiles():
    hist = Histogram(max_us=1000)
    assert hist.summary() == {"p50": None, "p99": None, "max": None, "n": 0}
    for us in range(1, 101):  # 1..100 us, and a bit
        hist.add(us * 1000 + 400)
    s = hist.summary()
    assert (s["p50"], s["p99"], s["max"], s["n"]) == (50.0, 99.0, 100.4, 100)
    hist.add(5_000_000)  # beyond the last bin: the maximum, exactly
    assert hist.percentile_us(1.0) == 5000.0


def _sim_env() -> dict[str, str]:
    repo = str(Path(__file__).resolve().parents[1])
    return dict(os.environ, PYTHONPATH=repo + os.pathsep + os.environ.get("PYTHONPATH", ""))


def test_cli_drift_option_and_stats_on_stdin():
    bad = subprocess.run([sys.executable, "-m", "movexd.simcli", "stm32", "--uart", "pty",
                          "--clock-drift-ppm", "5000"], capture_output=True, text=True,
                         timeout=10, env=_sim_env())
    assert bad.returncode == 2 and "--clock-drift-ppm" in bad.stderr and "1000" in bad.stderr
    proc = subprocess.Popen([sys.executable, "-m", "movexd.simcli", "stm32", "--uart", "pty",
                             "--clock-drift-ppm", "-80"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=_sim_env())
    assert proc.stdin is not None and proc.stdout is not None
    try:
        path = proc.stdout.readline().strip()

        def ask(line: str) -> dict:
            proc.stdin.write(line + "\n")
            proc.stdin.flush()
            return json.loads(proc.stdout.readline())

        host = ask("stats")
        assert host["clock"] == "host" and host["board_latency_us"]["n"] == 0
        client = Stm32Client(UartTransport.open(path), snapshots=False)
        try:
            client.handshake()
            client.set_config(Param.STREAM_PERIOD_US, 1000)
            fd = client.fileno()
            assert fd is not None
            assert ask("stats reset")["clock"] == "board"
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                if select.select([fd], [], [], 0.05)[0] and client.read_available():
                    client.send_torque(0.0, 0.0, 0)
            st = ask("stats")
        finally:
            client.close()
        assert st["clock"] == "board" and st["stream_period_us"] == 1000
        assert st["clock_drift_ppm"] == -80.0
        assert 0.5 <= st["window_s"] < 5.0 and st["samples"] >= 300
        assert st["commands"] > 0 and st["board_latency_us"]["n"] == st["commands"]
        assert st["board_latency_us"]["p50"] is not None and st["max_gap_ms"] is not None
        assert set(st) >= {"cycles_without_command", "stale_commands", "samples_skipped",
                           "sample_emit_late_us", "t_ns"}
        assert "error" in ask("stats now")
    finally:
        proc.terminate()
        proc.wait(5)

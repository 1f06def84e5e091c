"""The real daemon end to end on the simulators (`movexd --sim`), each daemon in its own process.

Control goes through the socket, evidence comes from the telemetry files. One daemon serves the
fault table and the ramp and overrun tests (each test leaves it cleared and off); the tests that
need the process to end (schema mismatch at start, SIGTERM) start their own. Killing the daemon
is tested against the STM32 simulator as a separate process (test_daemon_kill.py).

Run with ``-s`` to see the observed fault table (kind, detected cause, ticks and ms from the
injection to zero torque).
"""

from __future__ import annotations

import math
import signal
import time

import numpy as np
import pytest

from movexd.control.client import ControlError
from movexd.controller import ControllerSpec, basis, load_controller
from movexd.telemetry.record import FLAG_CROSSFADE, FLAG_FAULT, FLAG_MCU_ARMED

from .daemon_proc import REPO, DaemonProc, tau_peak

# removing each injected cause (the simulated world, not the daemon)
ALL_OK = ("encoder-resume", "angle-ok", "hw-fault-clear", "imu-resume", "imu-unmute")


# Other work shares this host's two vCPUs (test suites, other daemons): thresholds with room
# for a loaded host, so that only the injected faults trip (detection takes longer in ticks).
# The joint limit stays below the board's command timeout (50 ms in sim.yaml): with the board
# streaming on its own clock, pairs that stop leave the daemon nothing to answer, and its
# staleness must win the race against the board's own timeout, as on the Pi (10 < 20 ms).
TOLERANT = {"limits": {"stale_joint_ms": 40.0}, "imu": {"stale_ms": 60.0},
            "loop": {"overrun_fault_count": 8}}


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = DaemonProc(tmp_path_factory.mktemp("e2e"), overrides=TOLERANT)
    yield d
    rc = d.stop()
    assert rc == 0, d.log()[-3000:]


@pytest.fixture
def clean(daemon):
    """The shared daemon cleared, off and disarmed before (and after) a test."""
    def reset():
        for k in ALL_OK:
            daemon.call("sim_inject", kind=k)
        daemon.call("mode", mode="off")
        end = time.monotonic() + 3.0
        while True:
            st = daemon.call("status")
            if st["faults"]["active"] is None and not st["armed"] and not st["mcu_armed"]:
                return
            if time.monotonic() > end:
                raise AssertionError(f"shared daemon not clean: {st['faults']}")
            if st["faults"]["active"] is not None:
                try:
                    daemon.call("clear")
                except Exception:  # noqa: BLE001 - retried until the deadline
                    pass
            time.sleep(0.05)
    reset()
    yield daemon
    reset()


def rows_between(col, t0_ns, t1_ns=None):
    t = col["time_ns"]
    m = t >= t0_ns
    if t1_ns is not None:
        m &= t < t1_ns
    return np.nonzero(m)[0]


# ------------------------------------------------------------------------------ faults

# (test id, assisting mode, injection, allowed detected kinds, inject to remove the cause)
FAULTS = [
    ("encoder-stop", "wop", "encoder-stop", {"stale_joint"}, ["encoder-resume"]),
    ("angle-range", "wop", "angle-range", {"rom"}, ["angle-ok"]),
    ("angle-garbage", "wop", "angle-garbage", {"rom", "nan"}, ["angle-ok"]),
    ("imu-stop-phi", "phi", "imu-stop", {"stale_imu"}, ["imu-resume"]),
    ("imu-nan-phi", "phi", "imu-nan=5", {"nan"}, []),
    ("imu-invalid-phi", "phi", "imu-invalid=5", {"nan"}, []),
    ("hw-fault", "wop", "hw-fault", {"mcu_fault"}, ["hw-fault-clear"]),
    ("reboot", "wop", "reboot", {"mcu_reset"}, []),
    ("crc-burst", "wop", "crc-burst", {"link", "mcu_fault"}, []),
    # last: the step stays in the simulated encoder; the test steps it back
    ("encoder-jump", "wop", "encoder-jump=0.3", {"velocity"}, []),
]

OBSERVED: list[tuple[str, str, str, int, float]] = []


def _fault_ticks_bound(kind: str, d: DaemonProc) -> int:
    """Ticks from the injection to detection allowed by the design, with a margin: staleness
    needs its threshold in ticks; MCU states arrive with STATUS at 50 Hz (10 ticks)."""
    period_ms = 1000.0 / d.config["loop"]["rate_hz"]
    if kind == "stale_joint":
        return math.ceil(d.config["limits"]["stale_joint_ms"] / period_ms) + 15
    if kind == "stale_imu":
        return math.ceil(d.config["imu"]["stale_ms"] / period_ms) + 15
    return 25


def _host_load_symptom(f) -> bool:
    """Faults a starved simulator thread produces on an overloaded host (nothing injected):
    late joint states or IMU samples, an MCU command timeout, an apparent encoder step."""
    return f is not None and (f["kind"] in ("stale_joint", "stale_imu", "velocity")
                              or "CMD_TIMEOUT" in f["detail"])


def _clear_retrying(d: DaemonProc, timeout_s: float = 3.0):
    end = time.monotonic() + timeout_s
    while True:
        try:
            return d.call("clear")
        except ControlError:  # e.g. joint states not yet fresh after a reboot
            if time.monotonic() > end:
                raise
            time.sleep(0.05)


@pytest.mark.parametrize("name,mode,inject,kinds,fix", FAULTS, ids=[f[0] for f in FAULTS])
def test_fault_zeroes_torque_latches_and_clears_only_to_off(clean, name, mode, inject, kinds,
                                                            fix):
    d = clean
    for attempt in range(3):
        d.assisting(mode)
        t_inj = time.monotonic_ns()
        d.call("sim_inject", kind=inject)
        st = d.wait_for(lambda s: s["faults"]["active"] is not None, 3.0,
                        what=f"a fault after {inject}")
        f = st["faults"]["active"]
        if f["kind"] in kinds or not _host_load_symptom(f) or name == "encoder-jump":
            break
        # a starved simulator beat the injection to it: undo, clear, repeat (said so)
        print(f"\n({inject}: unrelated {f['kind']} fault first ({f['detail']}); "
              f"attempt {attempt + 2})")
        for k in fix:
            d.call("sim_inject", kind=k)
        time.sleep(0.1)
        _clear_retrying(d)
    assert f["kind"] in kinds, f"{inject}: detected {f}, expected one of {kinds}"
    # latched and safe: off, disarmed on the host and (ARM refused) no way back but clear
    assert st["mode"] == "off" and not st["armed"]
    assert "clear" in d.refused("mode", mode="zero")
    assert "clear" in d.refused("arm")
    if name == "encoder-stop":
        assert "stale" in d.refused("clear")  # the cause is still there
    if name == "hw-fault":
        assert "FAULT_ACTIVE" in d.refused("clear")
    for k in fix:
        d.call("sim_inject", kind=k)
    time.sleep(0.2)  # the cause is gone; the fault stays latched
    st = d.call("status")
    assert st["faults"]["active"] is not None and st["faults"]["active"]["kind"] == f["kind"]
    assert st["tau_l"] == 0.0 and st["tau_r"] == 0.0 and not st["mcu_armed"]
    t_clear = time.monotonic_ns()

    col = d.telemetry(settle_s=0.1)
    t, flags, peak = col["time_ns"], col["flags"], tau_peak(col)
    after = rows_between(col, t_inj, t_clear)
    before = rows_between(col, t_inj - 100_000_000, t_inj)
    assert len(before) and peak[before].max() > 0.1, "not assisting before the injection"
    faulted = after[(flags[after] & FLAG_FAULT) != 0]
    assert len(faulted), "no tick with the fault flag after the injection"
    i_f = faulted[0]
    # the first tick that knows of the fault already commands zero, and every later one does
    assert peak[i_f] == 0.0
    assert (peak[i_f:after[-1] + 1] == 0.0).all()
    assert ((flags[i_f:after[-1] + 1] & FLAG_FAULT) != 0).all(), "fault not latched"
    assert all(flags[i] & FLAG_MCU_ARMED == 0 for i in range(i_f + 2, after[-1] + 1))
    ticks = int(i_f - after[0] + 1)  # ticks run after the injection, the zero one included
    ms = (t[i_f] - t_inj) / 1e6
    assert ticks <= _fault_ticks_bound(f["kind"], d), (ticks, f)
    OBSERVED.append((inject, mode, f"{f['kind']}: {f['detail']}", ticks, ms))
    print(f"\nFAULT {inject:<17} {mode:<4} -> {f['kind']:<11} {ticks:3d} ticks {ms:6.1f} ms  "
          f"({f['detail']})")
    assert f"kind={f['kind']}" in d.log()  # logged with its cause

    # recovery: clear (re-handshaking after a reboot), to off, never to assistance
    r = _clear_retrying(d)
    assert r["cleared"]["kind"] == f["kind"] and r["mode"] == "off"
    t_cleared = time.monotonic_ns()
    time.sleep(0.3)
    t_status = time.monotonic_ns()
    st = d.call("status")
    assert st["mode"] == "off" and not st["armed"]
    again = st["faults"]["active"]
    # the cleared fault does not come back by itself (a stale report of it, say); on a loaded
    # host an unrelated one may (the simulators starve): noted, and it must not assist either
    assert again is None or again["detail"] != f["detail"], f"re-latched: {again}"
    col = d.telemetry(settle_s=0.1)
    idx = rows_between(col, t_cleared, t_status)
    assert len(idx) > 20
    assert (tau_peak(col)[idx] == 0.0).all() and all(col["mode"][i] == "off" for i in idx)
    assert not (col["flags"][idx] & FLAG_MCU_ARMED).any()
    if again is None:
        assert not (col["flags"][idx] & FLAG_FAULT).any()
        try:
            d.call("mode", mode="zero")  # arming works again
        except ControlError as e:
            assert _host_load_symptom(d.call("status")["faults"]["active"]), e
        d.call("mode", mode="off")
    else:
        print(f"\n(after clear: unrelated {again['kind']} fault on a loaded host: "
              f"{again['detail']})")
        d.call("clear")
    if name == "encoder-jump":  # step the simulated encoder back (a second jump, cleared)
        d.call("sim_inject", kind="encoder-jump=-0.3")
        d.wait_for(lambda s: s["faults"]["active"] is not None, 2.0, what="the step back")
        d.call("clear")


def test_imu_stop_in_wop_keeps_assisting(clean):
    d = clean
    d.assisting("wop")
    t_inj = time.monotonic_ns()
    d.call("sim_inject", kind="imu-stop")
    time.sleep(0.4)
    st = d.call("status")
    assert st["faults"]["active"] is None and st["mode"] == "wop"
    col = d.telemetry()
    idx = rows_between(col, t_inj)
    peak = tau_peak(col)[idx]
    assert len(idx) > 100 and not (col["flags"][idx] & FLAG_FAULT).any()
    # assistance continues through the IMU outage: torque keeps following the gait
    assert peak[-100:].max() > 0.3 and np.count_nonzero(peak) > 0.9 * len(idx)
    d.call("sim_inject", kind="imu-resume")


def test_schema_mismatch_at_start_refuses_the_handshake(tmp_path):
    d = DaemonProc(tmp_path, "--sim-inject", "schema-mismatch@0", overrides=TOLERANT)
    try:
        st = d.call("status")
        f = st["faults"]["active"]
        assert f is not None and f["kind"] == "handshake", st["faults"]
        from firmware_protocol import codec
        host = f"0x{codec.SCHEMA_CRC32:08X}"
        fw = f"0x{codec.SCHEMA_CRC32 ^ 1:08X}"
        assert host in f["detail"] and fw in f["detail"], f["detail"]
        msg = d.refused("mode", mode="zero")
        assert "handshake" in msg and "clear" in msg
        msg = d.refused("clear")  # re-handshakes, and the firmware still disagrees
        assert host in msg and fw in msg
        time.sleep(0.3)
        st = d.call("status")
        assert st["faults"]["active"]["kind"] == "handshake" and not st["mcu_armed"]
    finally:
        assert d.stop() == 0
    col = d.telemetry(settle_s=0)
    assert len(col["time_ns"]) > 100
    assert (tau_peak(col) == 0.0).all() and not (col["flags"] & FLAG_MCU_ARMED).any()
    assert (col["flags"] & FLAG_FAULT).all()


# ------------------------------------------------------------------------------ ramps


def _slew_ok(col, idx, slew, period_ns, max_dt_s=0.05):
    """|Δτ| per tick ≤ slew·Δdeadline. The telemetry has wake times; the deadline step is the
    largest whole number of periods below Δwake + one period: ≤ P·ceil(Δwake / P)."""
    t = col["time_ns"][idx]
    dt_dead = np.minimum(np.ceil(np.diff(t) / period_ns) * period_ns / 1e9, max_dt_s)
    bound = slew * dt_dead + 1e-4  # float32 telemetry
    dl = np.abs(np.diff(col["tau_cmd_l"][idx]))
    dr = np.abs(np.diff(col["tau_cmd_r"][idx]))
    worst = max((dl / bound).max(), (dr / bound).max())
    return worst <= 1.0, worst


def _weights(col, idx, spec_a, spec_b):
    """The cross-fade weight w of mode b in u = (1-w)·u_a + w·u_b (u_a = 0 for zero), from the
    recorded controller inputs and blended output; only where the two modes differ clearly."""
    args = [col[k][idx] for k in ("theta_l", "theta_r", "dtheta_l", "dtheta_r")]
    zero = np.zeros(len(idx))
    ua = (np.zeros((2, len(idx))) if spec_a is None else
          np.array(spec_a.evaluate_many(*args, zero, zero) if spec_a.mode == "wop"
                   else spec_a.evaluate_many(*args, col["phi"][idx], col["dphi"][idx])))
    ub = np.array(spec_b.evaluate_many(*args, zero, zero) if spec_b.mode == "wop"
                  else spec_b.evaluate_many(*args, col["phi"][idx], col["dphi"][idx]))
    out = []
    for j, u in ((0, col["u_l"][idx]), (1, col["u_r"][idx])):
        den = ub[j] - ua[j]
        ok = np.abs(den) > 0.02
        out.append((col["time_ns"][idx][ok], (u[ok] - ua[j][ok]) / den[ok]))
    t = np.concatenate([o[0] for o in out])
    w = np.concatenate([o[1] for o in out])
    order = np.argsort(t)
    return t[order], w[order]


def _leak(spec, col, idx):
    """The leak terms' part of a controller's output on the recorded states."""
    leak = ControllerSpec(spec.mode, {k: v for k, v in spec.coefficients.items()
                                      if basis.get(k).cls == "leak"})
    args = [col[k][idx] for k in ("theta_l", "theta_r", "dtheta_l", "dtheta_r", "phi", "dphi")]
    return leak.evaluate_many(*args)


def test_mode_and_loa_changes_ramp_without_a_step(clean):
    d = clean
    cfg = d.config
    period_ns = int(1e9 / cfg["loop"]["rate_hz"])
    slew = cfg["limits"]["slew_nm_per_s"]
    xfade = cfg["ramps"]["mode_crossfade_s"]
    loa_rate = cfg["ramps"]["loa_rate_percent_per_s"] / 100.0
    mass = cfg["subject"]["body_mass_kg"]
    wop = load_controller(REPO / "config" / "controllers" / "wop.yaml")
    phi = load_controller(REPO / "config" / "controllers" / "phi.yaml")

    for attempt in range(3):
        try:
            if d.call("status")["faults"]["active"] is not None:
                _clear_retrying(d)
            d.call("loa", percent=20)
            d.wait_for(lambda s: abs(s["loa_percent"] - 20) < 1e-6
                       or s["faults"]["active"] is not None, 4.0, what="LOA 20 %")
            t_zero = time.monotonic_ns()
            d.call("mode", mode="zero")
            t_wop = time.monotonic_ns()
            d.call("mode", mode="wop")
            time.sleep(xfade + 0.4)
            t_phi = time.monotonic_ns()
            d.call("mode", mode="phi")
            time.sleep(xfade + 0.4)
            t_loa = time.monotonic_ns()
            d.call("loa", percent=50)
            time.sleep(0.3 / loa_rate + 0.3)  # 30 points at loa_rate, and some
            t_off = time.monotonic_ns()
            d.call("mode", mode="off")
            time.sleep(0.5)
            t_end = time.monotonic_ns()
            d.call("loa", percent=cfg["subject"]["loa_percent"])
        except ControlError as e:  # refused: an unrelated fault came first
            print(f"\n(ramps: {e}; attempt {attempt + 2})")
            d.call("mode", mode="off")
            continue
        col = d.telemetry()
        flags = col["flags"]
        run = rows_between(col, t_zero, t_end)
        if not (flags[run] & FLAG_FAULT).any():
            break
        # nothing was injected: a loaded host starved the simulators; say so and repeat
        print(f"\n(ramps: unrelated fault on a loaded host {d.call('faults')['past'][-1]}; "
              f"attempt {attempt + 2})")
        d.call("mode", mode="off")
    else:
        raise AssertionError(f"faults during every attempt: {d.call('faults')}")

    # 1. no step anywhere: per tick, |Δτ| ≤ slew·dt on both hips
    ok, worst = _slew_ok(col, run, slew, period_ns)
    assert ok, f"torque step {worst:.2f}× the slew limit"

    # 2. zero -> wop cross-fades: the WOP weight rises from 0 to 1 at 1/mode_crossfade_s
    seg = rows_between(col, t_wop, t_phi)
    xf = seg[(flags[seg] & FLAG_CROSSFADE) != 0]
    span = (col["time_ns"][xf[-1]] - col["time_ns"][xf[0]]) / 1e9
    assert xfade * 0.9 <= span <= xfade * 1.1 + 0.05, span
    tw, w = _weights(col, xf, None, wop)
    assert len(w) > 100
    expect = (tw - col["time_ns"][xf[0]]) / 1e9 / xfade
    assert np.abs(w - expect).max() < 0.06, np.abs(w - expect).max()
    assert peak_between(col, seg[:5]) < 0.05  # starts from nothing

    # 3. wop -> phi cross-fades the same way (the weights sum to one throughout)
    seg = rows_between(col, t_phi, t_loa)
    xf = seg[(flags[seg] & FLAG_CROSSFADE) != 0]
    span = (col["time_ns"][xf[-1]] - col["time_ns"][xf[0]]) / 1e9
    assert xfade * 0.9 <= span <= xfade * 1.1 + 0.05, span
    tw, w = _weights(col, xf, wop, phi)
    expect = (tw - col["time_ns"][xf[0]]) / 1e9 / xfade
    assert len(w) > 100 and np.abs(w - expect).max() < 0.06

    # 4. LOA 20 -> 50 %: rises at the configured rate, never faster, and scales the torque
    seg = rows_between(col, t_loa, t_off)
    seg = np.concatenate([[seg[0] - 1], seg])  # from the last tick before the request
    loa = col["loa"][seg]
    assert abs(loa[0] - 0.20) < 1e-6 and abs(loa[-1] - 0.50) < 1e-6, (loa[0], loa[-1])
    assert (np.diff(loa) >= -1e-7).all()
    dt_dead = np.ceil(np.diff(col["time_ns"][seg]) / period_ns) * period_ns / 1e9
    assert (np.diff(loa) <= loa_rate * dt_dead + 1e-6).all()
    rising = seg[(loa > 0.2 + 1e-6) & (loa < 0.5 - 1e-6)]
    rise_s = (col["time_ns"][rising[-1]] - col["time_ns"][rising[0]]) / 1e9
    assert 0.9 * 0.3 / loa_rate <= rise_s <= 1.1 * 0.3 / loa_rate + 0.05, rise_s
    clean_ticks = seg[(flags[seg] & 3) == 0]  # neither saturated nor slew-limited
    assert len(clean_ticks) > 50
    # PHI alone here: tau = LOA * mass * (u - (1 - fade) * leak), the energy tank's fade
    # taking out part of the leak terms' share (fade = 1 while the tank is above fade start)
    leak_l, leak_r = _leak(phi, col, clean_ticks)
    fade = col["tank_fade"][clean_ticks]
    for side, leak in (("l", leak_l), ("r", leak_r)):
        u = col[f"u_{side}"][clean_ticks] - (1.0 - fade) * leak
        want = col["loa"][clean_ticks] * mass * u
        assert np.allclose(col[f"tau_cmd_{side}"][clean_ticks], want, atol=2e-3, rtol=1e-4)

    # 5. off fades out within ramps.stop_fade_s (+ a tick), then disarms the MCU
    seg = rows_between(col, t_off, t_end)
    peak = tau_peak(col)[seg]
    zero_at = seg[np.nonzero(peak == 0.0)[0][0]]
    fade_s = (col["time_ns"][zero_at] - t_off) / 1e9
    assert fade_s <= cfg["ramps"]["stop_fade_s"] + 0.03, fade_s
    assert (tau_peak(col)[zero_at:seg[-1] + 1] == 0.0).all()
    assert not flags[seg[-1]] & FLAG_MCU_ARMED
    print(f"\nRAMPS wop/phi cross-fade {span:.3f} s, LOA 20->50 % in {rise_s:.3f} s, "
          f"off fade {fade_s * 1e3:.0f} ms, worst step {worst:.2f}× slew·dt")


def peak_between(col, idx):
    return float(tau_peak(col)[idx].max()) if len(idx) else 0.0


# ------------------------------------------------------------------------------ overruns


def test_overruns_up_to_the_limit_trip_the_overrun_fault(clean):
    d = clean
    n_fault = d.config["loop"]["overrun_fault_count"]
    for attempt in range(3):
        d.assisting("wop")
        before = d.call("status")["loop"]["overruns"]
        # fewer consecutive starved ticks than the limit: counted, no fault
        d.call("sim_inject", kind=f"stall=6:{n_fault - 2}")
        time.sleep(0.3)
        st = d.call("status")
        if not _host_load_symptom(st["faults"]["active"]):
            break
        print(f"\n(overruns: unrelated fault {st['faults']['active']}; attempt {attempt + 2})")
        _clear_retrying(d)
    assert st["faults"]["active"] is None and st["mode"] == "wop", st["faults"]
    assert st["loop"]["overruns"] >= before + n_fault - 2
    # as many as the limit (and more): the overrun fault, zero torque
    t_inj = time.monotonic_ns()
    d.call("sim_inject", kind=f"stall=6:{n_fault + 3}")
    st = d.wait_for(lambda s: s["faults"]["active"] is not None, 2.0, what="the overrun fault")
    f = st["faults"]["active"]
    assert f["kind"] == "overrun" and \
        f"{n_fault} loop overruns within the last {2 * n_fault} cycles" in f["detail"], f
    col = d.telemetry()
    idx = rows_between(col, t_inj)
    faulted = idx[(col["flags"][idx] & FLAG_FAULT) != 0]
    i_f = faulted[0]
    assert tau_peak(col)[i_f] == 0.0 and (tau_peak(col)[i_f:] == 0.0).all()
    # the ticks after each stall were not caught up: the overrun counter grew, the tick count
    # per stalled tick stayed one (each stall skipped deadlines instead of replaying them)
    assert col["overruns"][i_f] - col["overruns"][idx[0]] >= n_fault - 1
    print(f"\nFAULT stall=6:{n_fault + 3:<10} wop  -> overrun     {int(i_f - idx[0] + 1):3d} "
          f"ticks {(col['time_ns'][i_f] - t_inj) / 1e6:6.1f} ms  ({f['detail']})")
    assert "stall=" in d.refused("sim_inject", kind="stall=0")  # bad argument named
    r = d.call("clear")
    assert r["cleared"]["kind"] == "overrun"


# ------------------------------------------------------------------------------ SIGTERM


def test_sigterm_while_assisting_fades_to_zero_and_exits_0(tmp_path):
    d = DaemonProc(tmp_path, overrides=TOLERANT)
    try:
        for _ in range(3):
            d.assisting("wop", min_tau_nm=0.5)
            time.sleep(1.2)  # past the cross-fade: full assistance
            st = d.wait_for(lambda s: s["faults"]["active"] is not None or
                            max(abs(s["tau_l"]), abs(s["tau_r"])) > 0.5, 2.0)
            if st["faults"]["active"] is None:
                break
            print(f"\n(set-up: unrelated fault on a loaded host {st['faults']['active']})")
            d.call("clear")
        t_sig = time.monotonic_ns()
    finally:
        rc = d.stop(signal.SIGTERM)
    assert rc == 0, d.log()[-2000:]
    col = d.telemetry(settle_s=0)
    peak = tau_peak(col)
    before = rows_between(col, t_sig - 50_000_000, t_sig)
    after = rows_between(col, t_sig)
    assert peak[before].max() > 0.5
    zero = after[peak[after] == 0.0]
    assert len(zero), "torque never reached zero after SIGTERM"
    fade_s = (col["time_ns"][zero[0]] - t_sig) / 1e9
    assert fade_s <= 0.3, fade_s
    assert (peak[zero[0]:] == 0.0).all()
    fading = after[after < zero[0]]
    # a fade, not a cut: several ticks of falling, non-zero torque on the way down
    assert len(fading) >= 10 and peak[fading].min() > 0.0
    ok, worst = _slew_ok(col, after, d.config["limits"]["slew_nm_per_s"],
                         int(1e9 / d.config["loop"]["rate_hz"]))
    assert ok, worst
    out = d.log()
    assert not (col["flags"][after] & FLAG_FAULT).any(), [ln for ln in out.splitlines()
                                                          if "fault" in ln]
    assert not col["flags"][-1] & FLAG_MCU_ARMED
    assert "summary:" in out and "event=stopped" in out
    print(f"\nSIGTERM fade to zero {fade_s * 1e3:.0f} ms over {len(fading)} ticks")

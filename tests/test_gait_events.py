"""Heel strikes from the hip angle: against the normative strides (heel strike at 0 %), the
simulated gait, and signals that are not walking."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from firmware_protocol.sim.gait import FourierGait, StillStance
from movexd.tools.gait_events import HS_LAG_FRACTION, _extrema, heel_strikes

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "normative"


def _camargo(task: str = "level_walking"):
    path = DATA / "camargo2021" / f"gt21_{task}.csv"
    if not path.is_file():
        pytest.skip(f"normative data not found at {path} (../shared/data beside the repo)")
    rows = list(csv.DictReader(open(path)))
    for s in sorted({r["subject"] for r in rows}):
        sub = [r for r in rows if r["subject"] == s]
        theta = np.array([float(r["hip_flexion_angle_ipsi_rad"]) for r in sub])[:-1]
        yield s, theta, float(sub[0]["stride_duration_s"])


def _phase_error_percent(strikes, stride_s):
    return ((np.asarray(strikes) / stride_s + 0.5) % 1 - 0.5) * 100


def test_normative_strides_heel_strike_within_2_5_percent():
    worst = 0.0
    errors = []
    for subject, theta, stride in _camargo():
        x = np.tile(theta, 8)  # eight identical strides, heel strike at k * stride
        t = np.arange(len(x)) * stride / len(theta)
        hs = heel_strikes(t, x)
        assert len(hs) >= 6, subject
        e = _phase_error_percent(hs[1:-1], stride)  # inner strides: both neighbours known
        worst = max(worst, float(np.abs(e).max()))
        errors.append(float(e.mean()))
    print(f"\nheel strike error, 10 subjects: mean {np.mean(errors):+.2f} %, "
          f"worst {worst:.2f} % of the stride")
    assert worst < 2.5 and abs(np.mean(errors)) < 0.5


def test_the_lag_constant_is_what_the_data_say():
    lags = []
    for _, theta, _ in _camargo():
        i, j = int(np.argmax(theta)), None
        n = len(theta)
        level = 0.5 * (theta.max() + theta.min())
        for k in range(1, n):
            a, b = (i + k - 1) % n, (i + k) % n
            if theta[a] >= level > theta[b]:
                j = a + (theta[a] - level) / (theta[a] - theta[b])
                break
        assert j is not None
        lags.append((j % n) / n)
    assert np.mean(lags) == pytest.approx(HS_LAG_FRACTION, abs=0.002)


def test_simulated_gait_and_a_speed_change():
    # FourierGait starts each stride at right heel strike; its shape is only approximate,
    # so a few % of the stride is expected
    g = FourierGait(stride_s=1.1)
    t = np.arange(0, 12, 0.002)
    th = np.array([g.sample(x).theta_r for x in t])
    hs = heel_strikes(t, th)
    assert len(hs) >= 9
    assert np.abs(_phase_error_percent(hs, 1.1)).max() < 5.0
    # faster strides after 12 s: the detector follows the new period
    g2 = FourierGait(stride_s=0.9)
    t2 = np.arange(0, 9, 0.002)
    th2 = np.array([g2.sample(x).theta_r for x in t2])
    hs2 = heel_strikes(np.concatenate([t, 12 + t2]), np.concatenate([th, th2]))
    late = hs2[hs2 > 13.5] - 12
    assert len(late) >= 5 and np.abs(_phase_error_percent(late, 0.9)).max() < 5.0


def test_not_walking_gives_no_heel_strikes():
    t = np.arange(0, 5, 0.002)
    s = StillStance(theta_r=0.1)
    assert len(heel_strikes(t, [s.sample(x).theta_r for x in t])) == 0
    rng = np.random.default_rng(1)
    assert len(heel_strikes(t, 0.1 + 0.005 * rng.standard_normal(len(t)))) == 0  # sensor noise
    assert len(heel_strikes(t, np.full(len(t), np.nan))) == 0


def test_extrema_alternate_and_respect_hysteresis():
    x = np.array([0, 1, 0.9, 1.2, 0, 0.05, -0.2, 1.0, 0.0])
    assert _extrema(x, 0.5) == [(3, 1), (6, -1), (7, 1)]

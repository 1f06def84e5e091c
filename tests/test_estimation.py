"""θ̇ estimation against the shared gait with encoder quantisation and loop jitter."""

from __future__ import annotations

import math
import random

import pytest

from firmware_protocol.sim.gait import FourierGait
from movexd.estimation import LowPassDifferentiator

QUANT_RAD = 1e-4


def _errors(est, rate_hz=500.0, jitter=0.2, quant=QUANT_RAD, noise_rad=0.0, seconds=4.0,
            seed=1):
    """RMS and max |θ̇_est − θ̇_true| (rad/s) on the right hip after 0.2 s of settling."""
    gait = FourierGait()
    rng = random.Random(seed)
    period = 1.0 / rate_hz
    t = 0.0
    sq, worst, n = 0.0, 0.0, 0
    while t < seconds:
        s = gait.sample(t)
        theta = s.theta_r + rng.gauss(0.0, noise_rad) if noise_rad else s.theta_r
        theta = round(theta / quant) * quant if quant else theta
        v = est.update(theta, round(t * 1e9))
        if t > 0.2:
            err = v - s.dtheta_r
            sq += err * err
            worst = max(worst, abs(err))
            n += 1
        t += period * (1.0 + rng.uniform(-jitter, jitter))
    return math.sqrt(sq / n), worst


def _raw_difference():
    class Raw:
        prev = None

        def update(self, theta, t_ns):
            p, self.prev = self.prev, (theta, t_ns)
            return 0.0 if p is None else (theta - p[0]) / ((t_ns - p[1]) * 1e-9)

    return Raw()


@pytest.mark.parametrize("cutoff_hz", [25.0, 40.0])
def test_rate_tracks_gait_with_quantisation_and_jitter(cutoff_hz):
    rms, worst = _errors(LowPassDifferentiator(cutoff_hz))
    peak_rate = max(abs(FourierGait().sample(i / 1000).dtheta_r) for i in range(1000))
    print(f"low-pass {cutoff_hz:g} Hz: RMS {rms:.4f} rad/s, max {worst:.4f} rad/s "
          f"(peak true rate {peak_rate:.2f} rad/s)")
    assert rms < 0.03 * peak_rate
    assert worst < 0.1 * peak_rate


def test_filter_beats_raw_difference_on_a_noisy_encoder():
    # 2e-4 rad of noise (cable, backlash chatter): the raw difference amplifies it by 1/dt
    filt = _errors(LowPassDifferentiator(40.0), noise_rad=2e-4)[0]
    raw = _errors(_raw_difference(), noise_rad=2e-4)[0]
    print(f"noisy encoder: low-pass RMS {filt:.3f} rad/s, raw difference RMS {raw:.3f} rad/s")
    assert filt < raw / 2


def test_first_samples_and_repeated_timestamps():
    est = LowPassDifferentiator(25.0)
    assert est.update(0.5, 1_000_000) == 0.0 and not est.ready
    # second sample seeds with the plain difference: no ramp up from zero
    assert est.update(0.502, 3_000_000) == pytest.approx(1.0)
    assert est.ready
    assert est.update(0.9, 3_000_000) == pytest.approx(1.0)  # same time stamp: ignored
    est.update(0.504, 5_000_000)
    assert est.value == pytest.approx(1.0)


def test_gap_reseeds_instead_of_smearing():
    est = LowPassDifferentiator(25.0, max_gap_s=0.05)
    t = 0
    for i in range(100):
        est.update(i * 0.004, t)  # 2 rad/s
        t += 2_000_000
    est.update(0.396 + 0.0, t + 200_000_000)  # 0.2 s later, the subject stopped
    assert abs(est.value) < 0.01


def test_rate_is_independent_of_jitter_pattern():
    # the same motion sampled regularly and irregularly gives the same filtered rate
    reg = _errors(LowPassDifferentiator(25.0), jitter=0.0, quant=0.0)[0]
    jit = _errors(LowPassDifferentiator(25.0), jitter=0.4, quant=0.0)[0]
    assert jit < reg * 1.3 + 1e-3


def test_bad_cutoff_rejected():
    with pytest.raises(ValueError, match="cutoff_hz"):
        LowPassDifferentiator(0.0)

import math

import numpy as np
import pytest

from firmware_protocol.sim.gait import FourierGait
from movexd.controller import basis
from movexd.controller.compile import OUTPUTS, build_evaluator
from movexd.controller.files import ControllerSpec

RNG_SEED = 20240611


def random_coefficients(mode: str, rng: np.random.Generator, sparsity: float = 0.3):
    out = {}
    for t in basis.mode_terms(mode):
        v = 0.0 if rng.random() < sparsity else float(rng.normal())
        out[t.name] = -abs(v) if t.cls == "diss" else v
    return out


def random_states(rng: np.random.Generator, n: int):
    return (rng.uniform(-0.6, 1.4, n), rng.uniform(-0.6, 1.4, n), rng.normal(0, 3, n),
            rng.normal(0, 3, n), rng.uniform(-0.8, 1.2, n), rng.normal(0, 3, n))


def _expected_outputs(co, x):
    """What the evaluator must return, from the vectorised library: u, the leak and damping
    parts, and the conservative terms' potential (zero standing)."""
    def part(cls):
        return basis.evaluate_many({k: v for k, v in co.items() if basis.get(k).cls == cls}, *x)
    ul, ur = basis.evaluate_many(co, *x)
    nl, nr = part("leak")
    dl, dr = part("diss")
    v = sum(a * basis.potential(k, x[0], x[1]) for k, a in co.items()
            if basis.get(k).cls == "cons")
    return ul, ur, nl, nr, dl, dr, v + np.zeros_like(ul)


@pytest.mark.parametrize("mode", basis.MODES)
def test_compiled_matches_vectorised(mode):
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(5):
        co = random_coefficients(mode, rng)
        ev = build_evaluator(co)
        x = random_states(rng, 200)
        want = _expected_outputs(co, x)
        for i in range(200):
            got = ev(*(float(a[i]) for a in x))
            assert len(got) == len(OUTPUTS) and all(type(g) is float for g in got)
            for name, g, w in zip(OUTPUTS, got, want, strict=True):
                assert abs(g - w[i]) <= 1e-12 * max(1.0, abs(w[i])), name


def test_compiled_source_holds_only_nonzero_terms():
    ev = build_evaluator({"c_lin": 0.5, "g_sin": 0.0, "p_cosg": 0.0, "d_visc": -0.1})
    body = ev.source.split("def controller", 1)[1]
    assert "sin(" not in body and "cos(" not in body and "phi_l" not in body
    u_l, u_r, n_l, n_r, d_l, d_r, v = ev(0.2, -0.1, 1.0, 2.0, 99.0, 99.0)
    assert (u_l, u_r) == (0.5 * 0.2 - 0.1 * 1.0, 0.5 * -0.1 - 0.1 * 2.0)
    assert (n_l, n_r, d_l, d_r) == (0.0, 0.0, -0.1 * 1.0, -0.1 * 2.0)
    assert v == pytest.approx(0.5 * (0.2 ** 2 + 0.1 ** 2) / 2, abs=1e-15)


def test_split_evaluator_costs_little_source():
    """The split adds no term evaluation: each term appears once per hip, plus the potential."""
    co = {"c_sindiff": 0.3, "g_cub": -0.1, "p_sing": -0.2, "d_visc": -0.01}
    src = build_evaluator(co).source
    assert src.count("sin(theta_l - theta_r)") == 1 and src.count("sin(phi_l)") == 1


def test_wop_evaluator_ignores_phi():
    rng = np.random.default_rng(1)
    ev = ControllerSpec("wop", random_coefficients("wop", rng, 0.0)).compile()
    assert ev(0.3, -0.2, 1.0, -1.0, 0.0, 0.0) == ev(0.3, -0.2, 1.0, -1.0, 5.0, -7.0)


@pytest.mark.parametrize("term", [t for t in basis.TERMS if t.cls == "gyro"], ids=lambda t: t.name)
def test_gyroscopic_terms_inject_zero_power(term):
    rng = np.random.default_rng(2)
    x = random_states(rng, 1000)
    ul, ur = basis.evaluate_many({term.name: 1.0}, *x)
    power = ul * x[2] + ur * x[3]
    assert np.max(np.abs(power)) < 1e-12
    assert np.max(np.abs(ul)) > 0.1  # the term itself is not trivially zero


def _cycle_work(coefficients, gait, n=512):
    """Work done over one stride on the hip port, and the samples used."""
    ts = np.arange(n) * gait.stride_s / n
    s = [gait.sample(float(t)) for t in ts]
    x = [np.array([getattr(g, k) for g in s]) for k in
         ("theta_l", "theta_r", "dtheta_l", "dtheta_r", "phi", "dphi")]
    ul, ur = basis.evaluate_many(coefficients, *x)
    power = ul * x[2] + ur * x[3]
    return float(power.mean() * gait.stride_s)  # periodic trapezoid rule: spectrally exact


@pytest.mark.parametrize("term", [t for t in basis.TERMS if t.cls == "cons"], ids=lambda t: t.name)
def test_conservative_terms_do_no_work_over_a_closed_cycle(term):
    gait = FourierGait(stride_s=1.1, amplitude_scale=1.3)
    assert abs(_cycle_work({term.name: 1.0}, gait)) < 1e-12


def test_cycle_work_detects_nonconservative_terms():
    gait = FourierGait(stride_s=1.1, amplitude_scale=1.3)
    assert _cycle_work({"d_visc": -1.0}, gait) < -0.1  # damping absorbs energy
    assert abs(_cycle_work({"p_sinpsi": 1.0}, gait)) > 1e-4  # a leak term does net work


@pytest.mark.parametrize("term", [t for t in basis.TERMS if t.cls == "cons"], ids=lambda t: t.name)
def test_conservative_terms_are_gradients_of_their_potential(term):
    rng = np.random.default_rng(3)
    a, b = rng.uniform(-0.6, 1.2, 50), rng.uniform(-0.6, 1.2, 50)
    h = 1e-6
    ul, ur = basis.evaluate_many({term.name: 1.0}, a, b, 0.0, 0.0, 0.0, 0.0)
    dva = (basis.potential(term.name, a + h, b) - basis.potential(term.name, a - h, b)) / (2 * h)
    dvb = (basis.potential(term.name, a, b + h) - basis.potential(term.name, a, b - h)) / (2 * h)
    assert np.allclose(ul, dva, atol=1e-7) and np.allclose(ur, dvb, atol=1e-7)


@pytest.mark.parametrize("mode", basis.MODES)
def test_mirror_symmetry(mode):
    """Swapping the legs (the left thigh becomes the IMU thigh) swaps the torques."""
    rng = np.random.default_rng(4)
    co = random_coefficients(mode, rng, 0.0)
    tl, tr, dl, dr, ph, dph = random_states(rng, 300)
    ul, ur = basis.evaluate_many(co, tl, tr, dl, dr, ph, dph)
    phi_l, dphi_l = ph + tl - tr, dph + dl - dr
    ml, mr = basis.evaluate_many(co, tr, tl, dr, dl, phi_l, dphi_l)
    assert np.allclose(ml, ur, atol=1e-12) and np.allclose(mr, ul, atol=1e-12)


def test_other_rate_leak_term_power_and_work():
    """l_db: power 2*alpha*dtheta_l*dtheta_r, so with alpha < 0 it injects energy in walking."""
    rng = np.random.default_rng(6)
    x = random_states(rng, 500)
    ul, ur = basis.evaluate_many({"l_db": -0.5}, *x)
    assert np.allclose(ul * x[2] + ur * x[3], -1.0 * x[2] * x[3], atol=1e-12)
    gait = FourierGait(stride_s=1.1, amplitude_scale=1.3)  # hips in antiphase
    assert _cycle_work({"l_db": -0.5}, gait) > 1e-3


@pytest.mark.parametrize("term", [t for t in basis.TERMS if t.cls == "diss"], ids=lambda t: t.name)
def test_damping_terms_only_absorb_power(term):
    rng = np.random.default_rng(5)
    x = random_states(rng, 500)
    ul, ur = basis.evaluate_many({term.name: -0.7}, *x)
    power = ul * x[2] + ur * x[3]
    assert np.all(power <= 0.0) and np.min(power) < -0.1


@pytest.mark.parametrize("term", [t for t in basis.TERMS if t.cls == "cons"], ids=lambda t: t.name)
def test_potentials_are_zero_standing(term):
    assert basis.potential(term.name, 0.0, 0.0) == 0.0


def test_library_metadata():
    for t in basis.TERMS:
        assert t.cls in basis.CLASSES
        assert ("wop" in t.modes) == (not t.needs_imu)
    wop = {t.name for t in basis.mode_terms("wop")}
    assert len(wop) == 14 and len(basis.mode_terms("phi")) == 25
    # the base set is the design notes' basis: strict WOP has no leak term
    assert {t.cls for t in basis.fit_terms("wop", "base")} == {"cons", "gyro", "diss"}
    assert len(basis.fit_terms("wop", "base")) == 13 and len(basis.fit_terms("phi", "base")) == 23
    assert not set(basis.RETIRED) & {t.name for t in basis.fit_terms("phi", "extended")}
    assert {t.name for t in basis.fit_terms("wop", "extended")} == wop
    assert all(basis.get(n).cls == "leak" for n in basis.EXTENDED_ONLY)
    with pytest.raises(ValueError, match="allowed: base, extended"):
        basis.fit_terms("wop", "loose")
    assert all(not basis.get(n).inputs & {"phi", "dphi"} for n in wop)
    with pytest.raises(KeyError, match="allowed"):
        basis.get("c_nope")


def test_all_terms_except_cosg_vanish_upright():
    zl, zr = basis.design_matrix([t.name for t in basis.TERMS], *([0.0] * 6))
    nonzero = {t.name for t, v in zip(basis.TERMS, zl[0], strict=True) if v != 0.0}
    i = [t.name for t in basis.TERMS].index("p_cosg")
    assert nonzero == {"p_cosg"} and math.isclose(zr[0][i], 1.0)
    assert "p_cosg" in basis.RETIRED  # so no fit can give torque standing straight

"""The campaign driver (python -m movexd.fuzz): one line per target, exit status, ImuSample check.
The per-target fuzzers have their own tests (test_framing, test_mip_fuzz, test_fuzz_can,
test_fuzz_control); here the driver runs at a tiny count."""

from __future__ import annotations

import pytest

from movexd import fuzz


def test_every_target_prints_one_line_and_passes(capsys):
    assert fuzz.main(["--n", "300", "--server-n", "50", "--seed", "5"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in lines[:-1]] == list(fuzz.TARGETS)
    for ln in lines[:-1]:
        assert "crashes 0" in ln and "corrupted-accepted 0" in ln and ln.endswith("ok")
    assert lines[-1].startswith(f"fuzz: {len(fuzz.TARGETS)} targets, seed 5")
    assert lines[-1].endswith("PASS")


def test_only_and_bad_arguments(capsys):
    assert fuzz.main(["--n", "1e2", "--only", "can,control"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in out[:-1]] == ["can", "control"]
    for argv, needle in ((["--only", "can,bogus"], "unknown target(s) ['bogus']"),
                         (["--n", "0"], "positive count"), (["--n", "lots"], "such as 1e5")):
        with pytest.raises(SystemExit) as e:
            fuzz.main(argv)
        assert e.value.code == 2 and needle in capsys.readouterr().err


def test_a_crash_or_violation_fails_the_run(monkeypatch, capsys):
    bad = fuzz.TargetResult("can", 10, 1, {"crc8": 9}, 0, 1, 0.0, ok=False,
                            examples=["accepted 0x21 ..."])
    monkeypatch.setitem(fuzz.RUNNERS, "can", lambda n, seed: bad)
    assert fuzz.main(["--n", "10", "--only", "can"]) == 1
    out = capsys.readouterr().out
    assert "corrupted-accepted 1" in out and "e.g. accepted 0x21" in out and "FAIL (1 target" in out


def test_usable_imu_samples_always_have_finite_unit_attitude_and_rate():
    n, usable, refused, crashes, violations, examples = fuzz.fuzz_imu_samples(2_000, seed=9)
    assert crashes == 0 and violations == 0, examples
    assert usable > 300 and refused["nonfinite"] > 0 and refused["quat_norm"] > 0


def test_residual_is_judged_against_the_bound_not_required_zero():
    assert fuzz.poisson_at_least(0, 5.0) == 1.0
    assert fuzz.poisson_at_least(2, 1.0) == pytest.approx(0.2642, abs=1e-4)
    assert fuzz.poisson_at_least(30, 10.0) < fuzz.RESIDUAL_P_FAIL

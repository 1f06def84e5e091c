"""Configuration: typed, bounded by the hardware, every error reported at once."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from movexd.config import (
    ACTUATOR_TORQUE_RATING_NM,
    ConfigError,
    check_config_main,
    load_config,
    parse_config,
)

REPO = Path(__file__).resolve().parents[1]


def _errors(data) -> dict[str, object]:
    with pytest.raises(ConfigError) as ei:
        parse_config(data)
    return {e.key: e for e in ei.value.errors}


def test_defaults_are_safe():
    cfg = parse_config({})
    assert cfg.subject.mode == "off"
    assert cfg.limits.loa_max == pytest.approx(0.60)
    assert cfg.limits.torque_limit_nm <= ACTUATOR_TORQUE_RATING_NM
    assert cfg.loop.rate_hz == 500 and cfg.loop.period_ns == 2_000_000
    assert cfg.link.command_timeout_ms == 20
    assert str(cfg.control.socket) == "/run/movexd/control.sock"


@pytest.mark.parametrize("name", ["movexd.yaml", "sim.yaml"])
def test_shipped_files_parse(name):
    cfg = load_config(REPO / "config" / name, check_files=False)
    assert cfg.subject.mode == "off"
    # controller paths resolve beside the config file, not the working directory
    assert cfg.controllers.wop == REPO / "config" / "controllers" / "wop.yaml"


def test_sim_paths_stay_in_checkout():
    cfg = load_config(REPO / "config" / "sim.yaml", check_files=False)
    assert REPO.parent in cfg.telemetry.dir.parents
    assert cfg.link.can.interface == "virtual"


def test_torque_limit_cannot_exceed_actuator_rating():
    errs = _errors({"limits": {"torque_limit_nm": 12.81}})
    e = errs["limits.torque_limit_nm"]
    assert e.value == 12.81 and "12.8" in e.allowed


@pytest.mark.parametrize("mass", [19.9, 150.1, -1, ".nan", "heavy", True])
def test_body_mass_bounded(mass):
    value = float("nan") if mass == ".nan" else mass
    errs = _errors({"subject": {"body_mass_kg": value}})
    assert "subject.body_mass_kg" in errs
    assert "20" in errs["subject.body_mass_kg"].allowed


def test_all_errors_reported_at_once_with_key_value_allowed():
    data = {
        "link": {"kind": "spi", "command_timeout_ms": 100},
        "loop": {"rate_hz": 2000, "sched_fifo_priority": 120},
        "limits": {"torque_limit_nm": 40, "loa_max_percent": 150, "theta_min_rad": 1.0,
                   "theta_max_rad": 0.5},
        "subject": {"mode": "phi", "body_mass_kg": 300},
        "log": {"level": "loud"},
        "limts": {},
    }
    with pytest.raises(ConfigError) as ei:
        parse_config(data, source="x.yaml")
    keys = {e.key for e in ei.value.errors}
    assert keys >= {"link.kind", "link.command_timeout_ms", "loop.rate_hz",
                    "loop.sched_fifo_priority", "limits.torque_limit_nm",
                    "limits.loa_max_percent", "limits.theta_min_rad", "subject.mode",
                    "subject.body_mass_kg", "log.level", "limts"}
    text = str(ei.value)
    assert "x.yaml" in text and "'spi'" in text and "one of can, uart" in text
    assert text.count("\n  - ") == len(ei.value.errors)


def test_initial_mode_must_be_off_yaml_bare_off_accepted():
    cfg = parse_config(yaml.safe_load("subject:\n  mode: off\n"))
    assert cfg.subject.mode == "off"
    errs = _errors(yaml.safe_load("subject:\n  mode: on\n"))
    assert "subject.mode" in errs


def test_loa_percent_in_file_fraction_inside_and_bounded_by_max():
    cfg = parse_config({"limits": {"loa_max_percent": 50}, "subject": {"loa_percent": 35}})
    assert cfg.subject.loa == pytest.approx(0.35) and cfg.limits.loa_max == pytest.approx(0.5)
    errs = _errors({"limits": {"loa_max_percent": 50}, "subject": {"loa_percent": 55}})
    assert "subject.loa_percent" in errs and "50" in errs["subject.loa_percent"].allowed


def test_stale_threshold_needs_two_periods():
    errs = _errors({"loop": {"rate_hz": 100}, "limits": {"stale_joint_ms": 15}})
    assert "limits.stale_joint_ms" in errs


def test_cutoff_bounded_by_rate():
    errs = _errors({"loop": {"rate_hz": 100}, "estimation": {"theta_velocity_cutoff_hz": 40}})
    assert "estimation.theta_velocity_cutoff_hz" in errs


def test_wrong_section_type():
    errs = _errors({"limits": [1, 2]})
    assert errs["limits"].allowed == "a mapping of keys"


def test_config_is_frozen():
    cfg = parse_config({})
    with pytest.raises(AttributeError):
        cfg.limits.torque_limit_nm = 99  # type: ignore[misc]


def _controllers(d: Path) -> None:
    (d / "controllers").mkdir(parents=True, exist_ok=True)
    for name in ("wop", "phi"):
        src = REPO / "config" / "controllers" / f"{name}.yaml"
        (d / "controllers" / f"{name}.yaml").write_text(src.read_text())


class _Out:
    def __init__(self) -> None:
        self.out: list[str] = []
        self.err: list[str] = []

    def run(self, path, **kw) -> int:
        return check_config_main(path, out=self.out.append, err=self.err.append, **kw)


def test_check_config_cli(tmp_path, capsys):
    _controllers(tmp_path)
    good = tmp_path / "good.yaml"
    good.write_text("controllers: {wop: controllers/wop.yaml, phi: controllers/phi.yaml}\n"
                    f"calibration: {{file: {tmp_path / 'cal.json'}}}\n")
    assert check_config_main(good) == 0
    assert "OK" in capsys.readouterr().out

    bad = tmp_path / "bad.yaml"
    bad.write_text("controllers: {wop: missing.yaml, phi: controllers/phi.yaml}\n"
                   "limits: {torque_limit_nm: 20}\nloop: {rate_hz: 50}\n")
    assert check_config_main(bad) != 0
    err = capsys.readouterr().err
    assert "controllers.wop" in err and "limits.torque_limit_nm" in err and "loop.rate_hz" in err

    broken = tmp_path / "broken.yaml"
    broken.write_text("limits: {torque_limit_nm: 5\n")
    assert check_config_main(broken) != 0
    assert "line" in capsys.readouterr().err

    assert check_config_main(tmp_path / "absent.yaml") != 0
    assert "readable" in capsys.readouterr().err


def test_check_config_ok_only_when_every_named_file_is_ok(tmp_path):
    """A controller naming an unknown term: before, "OK" on stdout, the error on stderr, exit 1."""
    _controllers(tmp_path)
    cfg = tmp_path / "movexd.yaml"
    cfg.write_text(f"telemetry: {{dir: {tmp_path / 'tel'}}}\n"
                   f"control: {{socket: {tmp_path / 'run' / 'c.sock'}}}\n"
                   f"calibration: {{file: {tmp_path / 'cal.json'}}}\n")
    phi = tmp_path / "controllers" / "phi.yaml"
    shipped = phi.read_text()
    phi.write_text(shipped.replace("terms:\n", "terms:\n  p_bogus: 0.1\n", 1))
    o = _Out()
    assert o.run(cfg) == 1
    assert o.out == []
    assert "controllers.phi" in o.err[0] and "terms.p_bogus: unknown basis term" in o.err[0]

    phi.write_text((tmp_path / "controllers" / "wop.yaml").read_text())  # WOP where PHI goes
    o = _Out()
    assert o.run(cfg) == 1 and o.out == [] and "a phi controller file" in o.err[0]
    phi.write_text(shipped)

    cal = tmp_path / "cal.json"
    cal.write_text('{"theta_zero_l_rad": 0.1}')  # not what calibrate writes
    (tmp_path / "tel").write_text("")  # a file where the telemetry directory goes
    o = _Out()
    assert o.run(cfg) == 1 and o.out == []
    assert "calibration.file" in o.err[0] and "telemetry.dir" in o.err[0]
    assert "2 configuration error(s)" in o.err[0]

    cal.unlink()
    (tmp_path / "tel").unlink()
    o = _Out()
    assert o.run(cfg) == 0 and o.err == []
    assert o.out[0].startswith(f"{cfg}: OK") and "no calibration file yet" in o.out[0]
    assert "created at start" in o.out[0]


def test_check_config_root_resolves_absolute_paths_inside(tmp_path):
    stage = tmp_path / "stage"
    _controllers(stage / "etc" / "movexd")
    cfg = stage / "etc" / "movexd" / "movexd.yaml"
    cfg.write_text("controllers: {wop: /etc/movexd/controllers/wop.yaml, "
                   "phi: controllers/phi.yaml}\n")
    o = _Out()
    assert o.run(cfg) == 1  # /etc/movexd/controllers/wop.yaml on this machine: absent
    assert "controllers.wop" in o.err[0] and "/etc/movexd/controllers/wop.yaml" in o.err[0]
    o = _Out()
    assert o.run(cfg, root=stage) == 0, o.err
    (stage / "var").write_text("")  # /var/lib/movexd/telemetry inside the stage: blocked
    o = _Out()
    assert o.run(cfg, root=stage) == 1
    assert f"{stage}/var (on the way to it) is a file" in o.err[0]
    o = _Out()
    assert o.run(cfg, root=tmp_path / "nowhere") == 1 and "not a directory" in o.err[0]

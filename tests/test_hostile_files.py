"""Hostile files are bounded before they are parsed (issue 10: F5-F8 and the smaller bullets).

Each case asserts what a user sees: which rule refused the file, that the message names the
file, the key or the limit, and that no traceback or oversized message comes out. A bomb is shown
refused by the bounding rule (the composer's node count), never by a timeout.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from movexd import cli, config, safeio
from movexd.calibration import (
    MAX_ENCODER_ZERO_RAD,
    Calibration,
    load_calibration,
    save_calibration,
)
from movexd.config import ConfigError, ConfigIssue, load_config
from movexd.controller import ControllerFileError, load_controller
from movexd.controller.envelope import COMMAND_MULTIPLE, command_excess, shipped_envelope
from movexd.imu.attitude import MountingCalibration, axis_angle_matrix

REPO = Path(__file__).resolve().parents[1]
PHI = REPO / "config" / "controllers" / "phi.yaml"
WOP = REPO / "config" / "controllers" / "wop.yaml"
SHARED = REPO.parent / "shared" / "data" / "normative"

# 9**6 = 531441 leaves behind six short lines; the issue's F6 file
BOMB = ("a: &a [x,x,x,x,x,x,x,x,x]\nb: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\n"
        "c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\nd: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\n"
        "e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]\nf: [*e,*e,*e,*e,*e,*e,*e,*e,*e]\n")


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "movexd.cli", *args], capture_output=True,
                          text=True, timeout=60, cwd=cwd)


def _controller_with_provenance(tmp_path: Path, lines: str) -> Path:
    text = PHI.read_text()
    body = "".join(f"  {ln}\n" for ln in lines.splitlines())
    p = tmp_path / "phi-hostile.yaml"
    p.write_text(text[: text.index("provenance:")] + "provenance:\n" + body)
    return p


def _config_for(tmp_path: Path, **controllers: Path) -> Path:
    cfg = yaml.safe_load((REPO / "config" / "sim.yaml").read_text())
    cfg["controllers"] = {"wop": str(WOP), "phi": str(PHI),
                          **{k: str(v) for k, v in controllers.items()}}
    cfg["control"]["socket"] = str(tmp_path / "control.sock")
    cfg["telemetry"]["dir"] = str(tmp_path / "telemetry")
    cfg["calibration"]["file"] = str(tmp_path / "calibration.json")
    p = tmp_path / "movexd.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


# --- F6: an alias bomb in movexd.yaml ---------------------------------------------------------


def test_f6_config_alias_bomb_refused_by_the_node_count_with_a_short_message(tmp_path):
    p = tmp_path / "movexd.yaml"
    p.write_text(BOMB)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    (issue,) = ei.value.errors
    assert issue.key == "<alias>"  # the bounding rule, not a timeout or a MemoryError
    msg = str(ei.value)
    assert str(p) in msg and f"{safeio.CONFIG_YAML.max_nodes}" in msg and "*d" in msg
    assert len(msg) < 500


def test_f6_check_config_on_the_bomb_exits_1_without_a_traceback(tmp_path):
    p = tmp_path / "movexd.yaml"
    p.write_text(BOMB)
    r = _run("check-config", str(p))
    assert r.returncode == 1
    assert "Traceback" not in r.stderr and "alias" in r.stderr and p.name in r.stderr
    assert len(r.stderr) < 1000 and "OK" not in r.stdout


def test_messages_never_repr_an_unbounded_value():
    huge = ["x" * 1000] * 1000
    assert len(str(ConfigIssue("limits." + "k" * 10_000, huge, "a number"))) < 300
    errors = [ConfigIssue(f"k{i}", i, "nothing") for i in range(5000)]
    msg = str(ConfigError("f.yaml", errors))
    assert "5000 configuration error(s)" in msg and "and 4960 more" in msg and len(msg) < 5000


def test_control_characters_nul_and_unknown_homes_are_refused_not_raised(tmp_path):
    for text, key in (('control: {socket: "a\\0b"}\n', "control.socket"),
                      ("controllers: {wop: ~nosuchuser_xyz/w.yaml}\n", "controllers.wop"),
                      (f"controllers: {{wop: {'a' * 300}.yaml}}\n", "controllers.wop"),
                      ("imu: {port: \"x\\0\"}\n", "imu.port")):
        p = tmp_path / "c.yaml"
        p.write_text(text)
        with pytest.raises(ConfigError) as ei:
            load_config(p)
        assert key in {e.key for e in ei.value.errors}, (text, str(ei.value))
    p.write_bytes(b"link: {kind: can}\x00\n")  # a control character: refused by the reader
    with pytest.raises(ConfigError, match="<yaml>"):
        load_config(p)


# --- the 50 MB config, loaded once by check-config --------------------------------------------


def test_50_mb_config_refused_by_its_size_before_it_is_read(tmp_path, monkeypatch):
    p = tmp_path / "movexd.yaml"
    with open(p, "wb") as f:
        f.truncate(50 * 2**20)
    reads: list[int] = []
    real_read = os.read
    monkeypatch.setattr(safeio.os, "read", lambda fd, n: reads.append(n) or real_read(fd, n))
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    (issue,) = ei.value.errors
    assert issue.key == "<size>" and "50.0 MiB" in str(issue) and "256.0 KiB" in issue.allowed
    assert reads == []  # refused from fstat: not one byte read


def test_check_config_loads_the_config_once_and_the_controllers_as_the_daemon_does(
        tmp_path, monkeypatch, capsys):
    calls: list[str] = []
    real = config.load_yaml
    monkeypatch.setattr(config, "load_yaml", lambda p, lim: calls.append(str(p)) or real(p, lim))
    cfg = _config_for(tmp_path)
    assert cli.main(["check-config", str(cfg)]) == 0
    assert calls == [str(cfg)]
    out = capsys.readouterr().out
    assert "OK" in out


# --- F5: an alias bomb in a controller's provenance -------------------------------------------


def test_f5_controller_bomb_refused_by_the_loader_both_paths_share(tmp_path):
    bad = _controller_with_provenance(tmp_path, BOMB)
    with pytest.raises(ControllerFileError) as ei:
        load_controller(bad)
    assert ei.value.key == "<alias>" and str(bad) in str(ei.value)
    cycle = _controller_with_provenance(tmp_path, "note: &n [1, *n]\n")
    with pytest.raises(ControllerFileError, match="cycle"):
        load_controller(cycle)


def test_f5_check_config_and_the_daemon_agree_on_the_bomb(tmp_path):
    cfg = _config_for(tmp_path, phi=_controller_with_provenance(tmp_path, BOMB))
    check = _run("check-config", str(cfg))
    daemon = _run("--config", str(cfg), "--sim", "--duration", "1", "--no-telemetry")
    assert check.returncode == 1 and daemon.returncode == 2
    for r in (check, daemon):
        assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr
        assert "controllers.phi" in r.stderr and "<alias>" in r.stderr, r.stderr[-400:]
    assert "OK" not in check.stdout


def test_nesting_is_counted_through_aliases_and_deep_files_are_refused(tmp_path):
    lim = safeio.CONTROLLER_YAML.max_depth
    deep = _controller_with_provenance(tmp_path, "a: " + "[" * 50 + "]" * 50)
    with pytest.raises(ControllerFileError) as ei:
        load_controller(deep)
    assert ei.value.key == "<nesting depth>" and f"at most {lim} levels" in str(ei.value)
    inner = "[" * 20 + "1" + "]" * 20
    via_alias = f"a: &a {inner}\nb: {'[' * 20}*a{']' * 20}\n"
    with pytest.raises(safeio.FileRefused) as fr:
        safeio.parse_yaml(via_alias, "f.yaml", safeio.CONFIG_YAML)
    assert fr.value.rule == "nesting depth" and "*a" in str(fr.value)


# --- F7: a deeply nested calibration file -----------------------------------------------------


def test_f7_deep_calibration_json_is_ignored_with_a_note_not_a_recursion_error(tmp_path):
    p = tmp_path / "calibration.json"
    p.write_text("[" * 100_000 + "]" * 100_000)  # 200 KB: past the size limit too
    configured = MountingCalibration.from_axes("+x", "-z", "+y")
    cal, note = load_calibration(p, configured)
    assert cal.mounting == configured and cal.theta_zero_l == 0.0
    assert "size" in note and str(p) in note
    p.write_text('{"a":' * 5000 + "1" + "}" * 5000)  # 30 KB: under the size limit
    cal, note = load_calibration(p, configured)
    assert "nesting depth: 5000 levels; allowed: at most 8 levels" in note


# --- the 0.49 rad file, the mounting matrix ---------------------------------------------------


def _cal_doc(zl=0.02, zr=-0.01, m=None):
    return {"theta_zero_l_rad": zl, "theta_zero_r_rad": zr,
            "r_thigh_from_sensor": m or [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            "source": "test"}


def test_calibration_zeros_are_held_to_calibrates_own_limit(tmp_path):
    p = tmp_path / "calibration.json"
    configured = MountingCalibration()
    assert MAX_ENCODER_ZERO_RAD == 0.35
    p.write_text(json.dumps(_cal_doc(zl=0.49)))
    cal, note = load_calibration(p, configured)
    assert cal.theta_zero_l == 0.0 and "theta_zero_l_rad" in note and "±0.35 rad" in note
    p.write_text(json.dumps(_cal_doc(zr=-MAX_ENCODER_ZERO_RAD)))
    cal, note = load_calibration(p, configured)
    assert note == f"loaded {p}" and cal.theta_zero_r == -MAX_ENCODER_ZERO_RAD


@pytest.mark.parametrize("matrix, needle", [
    ([[1, 0, 0], [0, 1, 0], [0, 0, float("nan")]], "finite"),
    ([[1, 0, 0], [0, 1, 0]], "3 rows of 3"),
    ([[2, 0, 0], [0, 1, 0], [0, 0, 1]], "not a rotation"),
    ([[1, 0, 0], [0, 1, 0], [0, 0, -1]], "right-handed"),
    ([[1, 0, 0], [0, 1, 0], [0, 0, True]], "3 rows of 3"),
])
def test_calibration_mounting_must_be_a_rotation(tmp_path, matrix, needle):
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(_cal_doc(m=matrix)))  # NaN is written as the token NaN
    cal, note = load_calibration(p, MountingCalibration())
    assert note.startswith(f"ignored calibration file {p}: r_thigh_from_sensor")
    assert needle in note and cal.theta_zero_l == 0.0


def test_calibration_mounting_within_calibrates_30_degrees_of_the_configured_one(tmp_path):
    p = tmp_path / "calibration.json"
    for deg, ok in ((25.0, True), (40.0, False)):
        m = axis_angle_matrix((0.0, 1.0, 0.0), math.radians(deg))
        p.write_text(json.dumps(_cal_doc(m=[list(r) for r in m])))
        cal, note = load_calibration(p, MountingCalibration())
        assert (note == f"loaded {p}") is ok, note
        if not ok:
            assert "40° from the configured mounting" in note and "at most 30°" in note


# --- F8: calibrate followed a symlink planted at <calibration file>.tmp ------------------------


def test_f8_planted_links_are_never_followed(tmp_path, monkeypatch):
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    target = tmp_path / "state" / "calibration.json"
    target.parent.mkdir()
    (target.parent / "calibration.tmp").symlink_to(victim)  # the old fixed temporary name
    names = itertools.chain(["aaaaaaaaaaaa", "bbbbbbbbbbbb"],
                            (f"{k:012d}" for k in itertools.count()))
    monkeypatch.setattr(safeio.secrets, "token_hex", lambda n: next(names))
    (target.parent / ".calibration.json.aaaaaaaaaaaa.tmp").symlink_to(victim)  # guessed name
    cal = Calibration(0.01, -0.02, MountingCalibration(), "test")
    assert save_calibration(target, cal) == str(target)
    assert victim.read_text() == "precious\n"
    assert target.is_file() and not target.is_symlink()
    assert json.loads(target.read_text())["theta_zero_r_rad"] == -0.02
    assert sorted(p.name for p in target.parent.iterdir()) == [
        ".calibration.json.aaaaaaaaaaaa.tmp", "calibration.json",
        "calibration.json.history.jsonl", "calibration.tmp"]
    # the history is appended without following a link planted in its place either
    other = tmp_path / "state2" / "calibration.json"
    other.parent.mkdir()
    (other.parent / "calibration.json.history.jsonl").symlink_to(victim)
    said = save_calibration(other, cal)
    assert said.startswith(str(other)) and "its history not kept" in said
    assert victim.read_text() == "precious\n" and other.is_file()


def test_f8_a_link_at_the_calibration_file_is_refused_and_left_alone(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    target = tmp_path / "calibration.json"
    target.symlink_to(victim)
    saved = save_calibration(target, Calibration())
    assert saved.startswith("not saved (") and "symbolic link" in saved
    assert saved.endswith("applies until restart")
    assert target.is_symlink() and victim.read_text() == "precious\n"
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_write_atomic_leaves_no_temporary_file_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "f.json"
    target.write_text("old")

    def fail(fd):
        raise OSError(5, "Input/output error")
    monkeypatch.setattr(safeio.os, "fsync", fail)
    with pytest.raises(OSError):
        safeio.write_atomic(target, b"new")
    assert target.read_text() == "old" and sorted(tmp_path.iterdir()) == [target]


def test_special_files_are_refused_without_blocking(tmp_path):
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)  # no writer: opening it blocking would hang the daemon
    for p, needle in ((fifo, "not a regular file"), (Path("/dev/zero"), "not a regular file"),
                      (tmp_path, "not a regular file")):
        with pytest.raises(safeio.FileRefused, match=needle):
            safeio.load_yaml(p, safeio.CONFIG_YAML)


# --- controller gains: the command bound ------------------------------------------------------


def test_a_1e3_coefficient_is_refused_naming_the_term_and_the_figures(tmp_path):
    p = tmp_path / "phi.yaml"
    doc = yaml.safe_load(PHI.read_text())
    doc["terms"] = {"c_cub": 1000.0, "c_sindiff": 0.27}
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(ControllerFileError) as ei:
        load_controller(p)
    env = shipped_envelope()
    msg = str(ei.value)
    assert ei.value.key == "terms.c_cub" and "coefficient 1000" in msg
    assert f"{COMMAND_MULTIPLE:g} × the normative peak hip moment" in msg
    assert f"{env.limit_nm_kg:.3g} N·m/kg" in msg and "of the stride" in msg


def test_the_term_pushing_the_command_is_named_not_one_cancelling_it():
    big = {"c_lin": 50.0, "c_cross": -1.0}
    excess = command_excess(big)
    assert excess is not None and excess.term == "c_lin"
    assert excess.command_nm_kg > excess.limit_nm_kg and excess.coefficient == 50.0


def test_shipped_controllers_pass_well_inside_the_bound_and_zero_terms_may_be_omitted(tmp_path):
    env = shipped_envelope()
    for path in (WOP, PHI):
        spec = load_controller(path)
        u_l, u_r = spec.evaluate_many(*env.states)
        peak = max(abs(u_l).max(), abs(u_r).max())
        assert peak < 0.5 * env.limit_nm_kg, (path.name, peak)
        doc = yaml.safe_load(path.read_text())
        doc["terms"] = {k: v for k, v in doc["terms"].items() if v != 0.0}
        p = tmp_path / path.name
        p.write_text(yaml.safe_dump(doc))
        assert load_controller(p).coefficients == spec.coefficients


def test_the_bound_refuses_overflow_and_sits_between_fit_and_blunder():
    assert command_excess({"c_cub": 1e300, "c_mix": -1e300}) is not None  # inf - inf
    assert command_excess({"c_sindiff": 0.5}) is None  # a plain fitted-size gain
    assert command_excess({"c_sindiff": 10.0}) is not None


@pytest.mark.skipif(not (SHARED / "camargo2021").is_dir() or not (SHARED / "bovi2011").is_dir(),
                    reason="../shared/data/normative (camargo2021, bovi2011) is not present")
def test_shipped_envelope_is_what_movex_fit_envelope_derives_from_the_data():
    from movexd.controller.envelope import ENVELOPE_FILE
    from movexd.tools.fit.envelope import build

    doc = build([f"camargo2021:{SHARED / 'camargo2021'}", f"bovi2011:{SHARED / 'bovi2011'}"])
    shipped = json.loads(ENVELOPE_FILE.read_text())
    for key in ("format", "peak_moment_nm_kg", "peak_at", "ranges", "cycles"):
        assert doc[key] == shipped[key], key
    assert [d["sha256"] for d in doc["provenance"]["data"]] == \
        [d["sha256"] for d in shipped["provenance"]["data"]]


# --- the fuzz target, a seeded subset --------------------------------------------------------


def test_file_fuzz_subset_refuses_every_hostile_input_with_the_loaders_own_errors():
    from movexd import files_fuzz

    kinds: set[str] = set()
    r = files_fuzz.run(300, seed=7, on_case=lambda c: kinds.add(c.kind))
    assert r.crashes == 0 and r.corrupted_accepted == 0 and r.long_messages == 0, r.examples
    assert {"bomb-flow", "bomb-block", "bomb-merge", "deep-json", "oversize"} <= kinds
    for reason in ("alias", "nesting depth", "size", "yaml", "json"):
        assert r.rejected[reason] > 0, (reason, r.rejected)
    assert r.accepted > 0  # mutated files that are still valid load

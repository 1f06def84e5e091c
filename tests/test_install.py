"""tools/install.sh into a temporary DESTDIR, and systemd-analyze verify on the unit."""

from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
INSTALL = os.path.join(REPO, "tools", "install.sh")


def _install(destdir, **env):
    e = dict(os.environ, DESTDIR=str(destdir), PYTHON=sys.executable, **env)
    return subprocess.run(["bash", INSTALL], env=e, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def staged(tmp_path_factory):
    d = tmp_path_factory.mktemp("destdir")
    r = _install(d, MOVEX_SKIP_VENV="1", PREFIX="/opt/movex")
    assert r.returncode == 0, r.stderr
    return d, r


EXPECTED = {  # path -> mode
    "etc/systemd/system/movexd.service": 0o644,
    "etc/sysusers.d/movexd.conf": 0o644,
    "etc/udev/rules.d/99-movex-imu.rules": 0o644,
    "etc/systemd/network/80-can0.network": 0o644,
    "etc/movexd/controllers/wop.yaml": 0o644,
    "etc/movexd/controllers/phi.yaml": 0o644,
    "etc/movexd/sim.yaml": 0o644,
    "opt/movex/share/bash-completion/completions/movexctl": 0o644,
    "opt/movex/share/zsh/site-functions/_movex": 0o644,
    "opt/movex/share/doc/movexd/operating.md": 0o644,
    "etc/movexd": 0o755,
    "etc/movexd/controllers": 0o755,
    "opt/movex/bin": 0o755,
}


def test_files_modes_owners(staged):
    d, r = staged
    for rel, mode in EXPECTED.items():
        p = d / rel
        assert p.exists(), rel
        st = os.stat(p)
        assert stat.S_IMODE(st.st_mode) == mode, (rel, oct(st.st_mode))
        assert st.st_uid == os.geteuid() and st.st_gid == os.getegid()
    if os.path.exists(os.path.join(REPO, "config", "movexd.yaml")):
        assert (d / "etc/movexd/movexd.yaml").exists()
    else:
        assert "no config/movexd.yaml" in r.stdout
    # Staged install: no users made, and it says so.
    assert "not creating the movex user/group" in r.stdout


def test_unit_points_at_prefix(staged):
    d, _ = staged
    unit = (d / "etc/systemd/system/movexd.service").read_text()
    assert "ExecStart=/opt/movex/bin/movexd --config /etc/movexd/movexd.yaml" in unit
    for line in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "CPUSchedulingPolicy=fifo",
                 "LimitMEMLOCK=infinity", "User=movex", "SupplementaryGroups=dialout",
                 "RuntimeDirectory=movexd", "StateDirectory=movexd", "ProtectSystem=strict",
                 "NoNewPrivileges=yes", "AmbientCapabilities=CAP_SYS_NICE CAP_IPC_LOCK"):
        assert line in unit, line
    assert re.search(r"RestrictAddressFamilies=.*AF_UNIX.*AF_CAN.*AF_NETLINK", unit)


def _check_config(*args):
    return subprocess.run([sys.executable, "-m", "movexd.cli", "check-config", *args],
                          capture_output=True, text=True, timeout=60, cwd="/")


def test_staged_install_passes_check_config(staged):
    """A fresh install has everything the daemon needs to start (issue 13: it had no
    controllers/ directory, so check-config failed on the installed config)."""
    d, _ = staged
    for name in ("movexd.yaml", "sim.yaml"):
        conf = d / "etc/movexd" / name
        r = _check_config("--root", str(d), str(conf))
        assert r.returncode == 0, r.stdout + r.stderr
        assert r.stdout.startswith(f"{conf}: OK") and r.stderr == ""
    # The paths it checked are the stage's: the state directory is created at start there.
    assert f"{d}/var/lib/movexd/telemetry does not exist yet" in \
        _check_config("--root", str(d), str(d / "etc/movexd/movexd.yaml")).stdout


def test_staged_install_with_a_broken_controller_fails_check_config(tmp_path):
    r = _install(tmp_path, MOVEX_SKIP_VENV="1")
    assert r.returncode == 0, r.stderr
    phi = tmp_path / "etc/movexd/controllers/phi.yaml"
    phi.write_text(phi.read_text().replace("terms:\n", "terms:\n  p_unknown: 0.2\n", 1))
    r = _check_config("--root", str(tmp_path), str(tmp_path / "etc/movexd/movexd.yaml"))
    assert r.returncode == 1 and "OK" not in r.stdout
    assert "controllers.phi" in r.stderr and "p_unknown" in r.stderr


def test_installed_sim_config_keeps_its_state_in_the_home(staged):
    d, _ = staged
    import yaml
    cfg = yaml.safe_load((d / "etc/movexd/sim.yaml").read_text())
    assert cfg["control"]["socket"] == "~/.movexd-sim/control.sock"
    assert cfg["telemetry"]["dir"] == "~/.movexd-sim/telemetry"
    assert cfg["calibration"]["file"] == "~/.movexd-sim/calibration.json"


def test_completions_for_every_command(staged):
    d, _ = staged
    bashdir = d / "opt/movex/share/bash-completion/completions"
    names = subprocess.run([sys.executable, "-m", "movexd.completion", "commands"],
                           capture_output=True, text=True, check=True).stdout.split()
    from movexd.programs import PROGRAMS

    assert names == list(PROGRAMS)  # every console script, movex-live included
    for name in names:  # bash-completion looks a command's file up by its name
        assert (bashdir / name).resolve() == (bashdir / "movexctl").resolve(), name
    r = subprocess.run(["bash", "-n", str(bashdir / "movexctl")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    zsh_file = d / "opt/movex/share/zsh/site-functions/_movex"
    assert zsh_file.read_text().startswith("#compdef " + " ".join(names) + "\n")
    if shutil.which("zsh"):
        r = subprocess.run(["zsh", "-n", str(zsh_file)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr


def test_shipped_files_never_overwritten(tmp_path):
    assert _install(tmp_path, MOVEX_SKIP_VENV="1").returncode == 0
    mine = tmp_path / "etc/movexd/controllers/wop.yaml"
    mine.write_text(mine.read_text() + "# refit for subject 7\n")
    r = _install(tmp_path, MOVEX_SKIP_VENV="1")
    assert r.returncode == 0, r.stderr
    assert mine.read_text().endswith("# refit for subject 7\n")
    assert (tmp_path / "etc/movexd/controllers/wop.yaml.new").is_file()
    assert "kept your /etc/movexd/controllers/wop.yaml" in r.stdout
    assert not (tmp_path / "etc/movexd/controllers/phi.yaml.new").exists()  # unchanged: quiet


def test_config_never_overwritten(tmp_path):
    conf = tmp_path / "etc/movexd/movexd.yaml"
    conf.parent.mkdir(parents=True)
    conf.write_text("# mine\n")
    r = _install(tmp_path, MOVEX_SKIP_VENV="1")
    assert r.returncode == 0, r.stderr
    assert conf.read_text() == "# mine\n"


def test_systemd_analyze_verify(staged, tmp_path):
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd)")
    d, _ = staged
    unit = (d / "etc/systemd/system/movexd.service").read_text()
    # verify insists that ExecStart exists: point it at this interpreter for the check.
    unit = re.sub(r"^ExecStart=\S+", f"ExecStart={sys.executable} -m movexd.cli", unit,
                  flags=re.M)
    target = tmp_path / "movexd.service"
    target.write_text(unit)
    r = subprocess.run([exe, "verify", str(target)], capture_output=True, text=True, timeout=60)
    problems = [ln for ln in (r.stdout + r.stderr).splitlines()
                if "movexd.service" in ln and ln.strip()]
    assert r.returncode == 0 and not problems, r.stdout + r.stderr


def test_network_and_udev_files():
    net = open(os.path.join(REPO, "systemd", "80-can0.network")).read()
    assert "Name=can0" in net and "BitRate=1M" in net and "RestartSec=" in net
    rules = open(os.path.join(REPO, "systemd", "99-movex-imu.rules")).read()
    assert 'ATTRS{idVendor}=="199b"' in rules and 'SYMLINK+="movex-imu"' in rules
    users = open(os.path.join(REPO, "systemd", "movexd-sysusers.conf")).read()
    assert re.search(r"^u movex ", users, re.M)


@pytest.mark.skipif(os.environ.get("MOVEX_TEST_INSTALL_VENV") != "1",
                    reason="creating a venv and pip-installing takes ~1 min here; "
                           "set MOVEX_TEST_INSTALL_VENV=1 to run it")
def test_full_install_with_venv(tmp_path):
    r = _install(tmp_path, MOVEX_PIP_ARGS="--no-deps")
    assert r.returncode == 0, r.stderr
    script = tmp_path / "usr/local/lib/movexd/venv/bin/movexctl"
    assert script.read_text().splitlines()[0] == "#!/usr/local/lib/movexd/venv/bin/python"
    link = tmp_path / "usr/local/bin/movexctl"
    assert os.readlink(link) == "../lib/movexd/venv/bin/movexctl" and link.exists()
    # --no-deps above: the dependencies come from this test's environment, the package and
    # its console scripts from the staged venv.
    import site
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(site.getsitepackages()))
    py = tmp_path / "usr/local/lib/movexd/venv/bin/python"
    for name in ("movexd", "movexctl", "movex-sim", "movex-mip", "movex-fit", "movex-log"):
        script = tmp_path / "usr/local/lib/movexd/venv/bin" / name
        r = subprocess.run([str(py), str(script), "--version"], capture_output=True, text=True,
                           timeout=60, env=env)
        assert r.returncode == 0 and r.stdout.startswith(f"{name} "), (name, r.stderr)

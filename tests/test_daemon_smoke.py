"""The real daemon on the simulators, as `make demo` runs it, in its own process."""

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_daemon(tmp_path, *extra, timeout=40):
    cmd = [sys.executable, "-m", "movexd.cli", "--sim", "--socket", str(tmp_path / "c.sock"),
           "--telemetry-dir", str(tmp_path / "tel"), *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=tmp_path)


def test_sim_run_assists_and_exits_cleanly(tmp_path):
    p = run_daemon(tmp_path, "--duration", "4", "--sim-mode", "wop")
    assert p.returncode == 0, p.stderr + p.stdout
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("[")]
    assert len(lines) >= 3, p.stdout
    assert any("mode=wop" in ln for ln in lines), p.stdout + p.stderr
    assert all("fault=none" in ln for ln in lines), p.stdout + p.stderr
    peak = max(float(re.search(r"peak\|tau\|=\s*([\d.]+)Nm", ln).group(1)) for ln in lines)
    assert 0.5 < peak <= 10.0  # assisting, and never above the configured torque limit
    summary = [ln for ln in p.stdout.splitlines() if ln.startswith("summary:")]
    assert summary and "faults=[]" in summary[0]
    assert list((tmp_path / "tel").glob("*.msgpack")) or list((tmp_path / "tel").iterdir())


def test_bad_config_is_refused_with_the_key_named(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("limits:\n  torque_limit_nm: 40\nloop:\n  rate_hz: 5\n")
    p = subprocess.run([sys.executable, "-m", "movexd.cli", "--config", str(bad)],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2
    assert "limits.torque_limit_nm" in p.stderr and "loop.rate_hz" in p.stderr


def test_check_config_accepts_the_shipped_files():
    for name in ("sim.yaml",):
        p = subprocess.run([sys.executable, "-m", "movexd.cli", "check-config",
                            str(REPO / "config" / name)], capture_output=True, text=True,
                           timeout=30)
        assert p.returncode == 0, p.stdout + p.stderr

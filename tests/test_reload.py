"""`movexctl reload` on the real daemon while it assists in PHI: a valid new controller file is
cross-faded in with every tick's torque step within the slew limit; an invalid one is refused
with the reason and changes nothing."""

from __future__ import annotations

import shutil
import time

import numpy as np
import yaml

from movexd.telemetry.reader import read_logs
from tests.daemon_proc import REPO
from tests.realdaemon import RealDaemon, write_config


def test_reload_while_walking_in_phi(tmp_path):
    work = tmp_path / "d"
    work.mkdir()
    ctrl = tmp_path / "controllers"
    ctrl.mkdir()
    for m in ("wop", "phi"):
        shutil.copy(REPO / "config" / "controllers" / f"{m}.yaml", ctrl / f"{m}.yaml")
    cfg = write_config(work / "movexd.yaml", work)
    doc = yaml.safe_load(cfg.read_text())
    doc["controllers"] = {m: str(ctrl / f"{m}.yaml") for m in ("wop", "phi")}
    cfg.write_text(yaml.safe_dump(doc))
    d = RealDaemon(work, "--telemetry-dir", str(tmp_path / "tel"), config=cfg)
    try:
        d.start()
        d.wait_ready()
        d.ok("LOA target", "loa", "30")
        d.ok("mode phi", "mode", "phi")
        time.sleep(2.5)
        # an invalid file: refused, the reason named, the controllers in use stay
        good = (ctrl / "phi.yaml").read_text()
        (ctrl / "phi.yaml").write_text(good.replace("mode: phi", "mode: wop", 1))
        why = d.refused("reload refused", "reload")
        assert "controllers.phi" in why
        (ctrl / "phi.yaml").write_text(good)
        # a valid new PHI: half the coefficients
        new = yaml.safe_load(good)
        new["terms"] = {k: v / 2 for k, v in new["terms"].items()}
        (ctrl / "phi.yaml").write_text(yaml.safe_dump(new))
        t0 = time.monotonic_ns()
        d.ok("cross-fading", "reload")
        time.sleep(2.0)
        st = d.status()
        assert st["faults"]["active"] is None and st["mode"] == "phi"
        assert d.stop() == 0
    finally:
        d.cleanup()
    log = read_logs(sorted((tmp_path / "tel").glob("*.msgpack")))
    c = log.columns()
    t = c["time_ns"]
    sel = (t >= t0) & (t < t0 + 2_000_000_000)
    tau = np.stack([c["tau_cmd_l"][sel], c["tau_cmd_r"][sel]], axis=1)
    steps = np.abs(np.diff(tau, axis=0)).max(axis=1)
    dt = np.diff(t[sel]) / 1e9
    slew = doc["limits"]["slew_nm_per_s"]
    # never more than the slew limit allows for the time between two ticks (the float32 of the
    # file adds a few µN·m)
    assert (steps <= slew * np.minimum(dt, 0.05) + 1e-4).all(), steps.max()
    reloading = (c["flags"][sel].astype(int) & 512) != 0
    assert reloading.any() and not reloading[-100:].any()  # faded in, then done
    ops = [e["op"] for e in log.events]
    assert ops.count("reload") == 2 and "controllers" in ops
    print(f"\nreload in PHI: largest torque step {steps.max():.4f} N·m per tick "
          f"(slew limit {slew * 0.002:.2f} at 500 Hz)")

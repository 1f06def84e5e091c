"""The configuration sections for lab time alignment: telemetry.max_total_mb, lsl, sync_pulse."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from movexd.config import ConfigError, load_config, parse_config

REPO = Path(__file__).resolve().parents[1]


def test_defaults():
    cfg = parse_config({})
    assert cfg.telemetry.max_total_mb == 4096.0
    assert not cfg.lsl.enabled and cfg.lsl.stream_name == "movexd" and cfg.lsl.markers
    sp = cfg.sync_pulse
    assert not sp.enabled and sp.chip == "/dev/gpiochip0" and sp.line == 17
    assert sp.interval_s == 1.0 and not sp.active_low


def test_values_and_null_cap():
    cfg = parse_config({"telemetry": {"max_total_mb": None},
                        "lsl": {"enabled": True, "stream_name": "movex-lab2", "markers": False},
                        "sync_pulse": {"enabled": True, "line": 27, "interval_s": 0.5,
                                       "active_low": True, "chip": "/dev/gpiochip4"}})
    assert cfg.telemetry.max_total_mb is None
    assert cfg.lsl.enabled and cfg.lsl.stream_name == "movex-lab2" and not cfg.lsl.markers
    assert cfg.sync_pulse.line == 27 and cfg.sync_pulse.chip == "/dev/gpiochip4"


def test_every_bad_value_named_with_what_is_allowed():
    with pytest.raises(ConfigError) as e:
        parse_config({"telemetry": {"rotate_mb": 64, "max_total_mb": 10},
                      "lsl": {"enabled": "yes", "stream_name": "", "rate": 5},
                      "sync_pulse": {"line": -1, "interval_s": 0, "chip": 3}})
    text = str(e.value)
    for needle in ("telemetry.max_total_mb: got 10; allowed: null (no cap) or a number of MB "
                   "from telemetry.rotate_mb (64)",
                   "lsl.enabled: got 'yes'; allowed: true or false",
                   "lsl.stream_name: got ''; allowed: a non-empty string",
                   "lsl.rate: got 5; allowed: one of the keys enabled, stream_name, markers",
                   "sync_pulse.line: got -1; allowed: an integer from 0 to 511",
                   "sync_pulse.interval_s: got 0; allowed: a number from 0.1 to 10 s",
                   "sync_pulse.chip: got 3"):
        assert needle in text, text
    assert len(e.value.errors) == 7


@pytest.mark.parametrize("name", ["movexd.yaml", "sim.yaml"])
def test_shipped_files_carry_the_sections(name):
    path = REPO / "config" / name
    raw = yaml.safe_load(path.read_text())
    assert {"lsl", "sync_pulse"} <= set(raw) and "max_total_mb" in raw["telemetry"]
    cfg = load_config(path, check_files=False)
    assert not cfg.lsl.enabled and not cfg.sync_pulse.enabled

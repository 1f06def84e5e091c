"""The bench's statistics and cyclictest parsing (figures themselves are never asserted)."""

from __future__ import annotations

import importlib.util
import json
from array import array
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


refs = _load("refs")
run = _load("run")

HIST = """# /dev/cpu_dma_latency set to 0us
000003 000000
000004 000090
000005 000009
000006 000000
000100 000001
# Total: 000000102
# Min Latencies: 00004
# Max Latencies: 28038
# Histogram Overflows: 00002
"""


def test_cyclictest_histogram_percentiles_count_overflows_as_max():
    buckets, info = refs.parse_cyclictest_histogram(HIST)
    assert buckets == [(4, 90), (5, 9), (100, 1)]
    assert info["Total"] == 102 and info["Histogram Overflows"] == 2
    s = refs.histogram_summary(buckets, info["Histogram Overflows"], info["Max Latencies"])
    assert s["p50"] == 4 and s["p99"] == 28038 and s["max"] == 28038


def test_run_record_from_timestamps():
    T = 2_000_000
    wakes = array("q", [0, T + 10_000, 2 * T + 5_000, 5 * T + 1_000, 6 * T])
    deadlines = array("q", [0, T, 2 * T, 3 * T, 6 * T])
    rec = refs.run_record("x-500", 500.0, 1.0, wakes, deadlines, cpu_s=0.01, wall_s=1.0)
    assert rec["late_periods"] == 1  # the 3T gap
    assert rec["lateness_us"]["max"] == pytest.approx(4001.0)  # 5T+1 µs against 3T
    assert rec["period_error_us"]["p50"] == pytest.approx(5.0)  # of 1, 5, 10, 3999 µs
    assert rec["achieved_hz"] == pytest.approx(4 / 0.012, abs=0.01)
    assert rec["cpu_percent"] == pytest.approx(1.0)
    assert set(rec) >= {"name", "rate_hz", "seconds", "achieved_hz", "late_periods",
                        "period_error_us", "lateness_us", "tick_cost_us", "latency_us",
                        "cpu_percent", "rss_mb"}


def test_merge_keeps_layout_and_replaces_by_name(tmp_path):
    out = tmp_path / "results.json"
    a = {"name": "tick-500", "lateness_us": {"p99": 50.0}, "period_error_us": {"p99": 10.0}}
    c = {"name": "cyclictest-500", "lateness_us": {"p99": 40.0}, "period_error_us": None}
    o = {"name": "osl-500", "lateness_us": {"p99": 9e5}, "period_error_us": {"p99": 900.0}}
    run.merge_runs(out, [a, c, o], {"kernel": "k"})
    doc = run.merge_runs(out, [dict(a, lateness_us={"p99": 44.0})])
    assert [r["name"] for r in doc["runs"]] == ["cyclictest-500", "osl-500", "tick-500"]
    assert doc["machine"] == {"kernel": "k"}
    assert doc["ratios"]["tick-500"] == {"lateness_p99_over_cyclictest": 1.1,
                                         "osl_period_error_p99_over_ours": 90.0,
                                         "max_gap_over_cyclictest_max": None}
    assert json.loads(out.read_text()) == doc


def test_bad_run_name_rejected():
    with pytest.raises(ValueError, match="REFERENCE-RATE"):
        run.split_name("tick")


def test_decode_bench_runs_both_trees_and_reports_every_case(tmp_path):
    import shutil
    import subprocess
    import sys

    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("needs a git checkout (the 'before' tree is exported with git archive)")
    out = tmp_path / "decode.json"
    r = subprocess.run([sys.executable, str(REPO / "bench" / "decode_bench.py"), "--rounds", "1",
                        "--n", "50", "--base", "HEAD", "--cases", "uart_pair,imu_packet",
                        "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert set(res["cases"]) == {"uart_pair", "imu_packet"}
    for row in res["cases"].values():
        assert row["before"]["median_ns"] > 0 and row["after"]["p99_ns"] > 0
    assert "uart_pair" in r.stdout and "ratio" in r.stdout

"""python -m firmware_protocol: bench, fuzz and uart2candump entry points."""

import json
import subprocess
import sys

from firmware_protocol import codec, framing
from firmware_protocol.schema import DBC_PATH
from firmware_protocol.uart2candump import uart_to_candump


def _run(*args, stdin=None):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          input=stdin, timeout=120)


def test_bench_reports_every_message_encode_and_decode():
    res = _run("firmware_protocol", "bench", "--number", "1", "--repeat", "1", "--json")
    assert res.returncode == 0, res.stderr
    rows = json.loads(res.stdout)
    pairs = {(r["message"], r["function"]) for r in rows}
    for name in codec.LAYOUTS:
        assert (name, "encode") in pairs and (name, "decode") in pairs
    assert ("TORQUE_CMD", "encode_torque_cmd") in pairs
    assert all(r["median_us"] > 0 for r in rows)


def test_fuzz_cli_prints_figures_and_rejects_bad_n():
    res = _run("firmware_protocol", "fuzz", "--n", "2000")
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert report["corrupted_frames"] == 2000 and report["accepted_corrupted"] == 0
    bad = _run("firmware_protocol", "fuzz", "--n", "-5")
    assert bad.returncode == 2 and "expected a positive integer, got '-5'" in bad.stderr


def _capture() -> bytes:
    parts = []
    for i in range(4):
        parts.append(framing.encode_frame(i, codec.MSG.TORQUE_CMD,
                                          codec.encode_torque_cmd(0.25 * i, -1.0, 1, i)))
        parts.append(b"\x7e\x00junk")
    return b"".join(parts)


def test_uart_capture_becomes_candump_lines():
    lines, stats = uart_to_candump(_capture(), period_s=0.002)
    data = codec.encode_torque_cmd(0.25, -1.0, 1, 1)
    assert lines[1] == f"(0.002000) uart0 021#{data.hex().upper()}"
    assert lines[1].startswith("(0.002000) uart0 021#FA0018FC010001")
    assert len(lines) == 4 and stats["frames"] == 4 and stats["bytes_dropped"] == 4 * 6


def test_uart2candump_pipes_into_cantools_decode(tmp_path):
    cap = tmp_path / "capture.bin"
    cap.write_bytes(_capture())
    res = _run("firmware_protocol", "uart2candump", str(cap))
    assert res.returncode == 0 and '"frames": 4' in res.stderr
    dec = _run("cantools", "decode", "--single-line", str(DBC_PATH), stdin=res.stdout)
    assert dec.returncode == 0, dec.stderr
    assert dec.stdout.count("TORQUE_CMD(") == 4 and "tau_l: 0.75 Nm" in dec.stdout


def test_uart2candump_reports_unreadable_file():
    res = _run("firmware_protocol", "uart2candump", "/nonexistent/capture.bin")
    assert res.returncode == 2 and "cannot read '/nonexistent/capture.bin'" in res.stderr

"""The generated C codec agrees with the Python codec on the golden vectors (compiled with gcc)."""

import copy
import shutil
import subprocess
import sys

import pytest

from firmware_protocol import cgen
from firmware_protocol.vectors import golden_vectors

GCC = shutil.which("gcc")
pytestmark = pytest.mark.skipif(GCC is None, reason="gcc not found on PATH")
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Wconversion", "-Wshadow", "-Werror"]


@pytest.fixture(scope="module")
def codec_object(tmp_path_factory):
    """The generated codec, compiled once as the firmware would (-O2, warnings are errors)."""
    d = tmp_path_factory.mktemp("cgen")
    (d / cgen.HEADER).write_text(cgen.generate_header())
    (d / cgen.SOURCE).write_text(cgen.generate_source())
    obj = d / "movex_protocol.o"
    subprocess.run([GCC, *CFLAGS, "-O2", "-c", "-o", str(obj), str(d / cgen.SOURCE)],
                   check=True, capture_output=True, text=True)
    return obj


def _build_and_run(codec_object, tmp_path, vectors):
    (tmp_path / cgen.TEST).write_text(cgen.generate_test_harness(vectors))
    exe = tmp_path / "movex_test"
    subprocess.run([GCC, *CFLAGS, "-O0", "-I", str(codec_object.parent), "-o", str(exe),
                    str(tmp_path / cgen.TEST), str(codec_object)],
                   check=True, capture_output=True, text=True)
    return subprocess.run([str(exe)], capture_output=True, text=True, timeout=30)


def test_c_codec_matches_golden_vectors(codec_object, tmp_path):
    vectors = golden_vectors()
    assert {v["message"] for v in vectors} == set(cgen.codec.LAYOUTS)
    run = _build_and_run(codec_object, tmp_path, vectors)
    assert run.returncode == 0, run.stdout
    assert run.stdout.strip() == f"OK {len(vectors)} vectors, 0 failures"


def test_harness_catches_a_drifted_vector(codec_object, tmp_path):
    vectors = copy.deepcopy(golden_vectors())
    v = next(x for x in vectors if x["message"] == "TORQUE_CMD" and x["signals"]["tau_l"])
    v["signals"]["tau_l"] += 0.001  # Python and C now disagree by one step
    run = _build_and_run(codec_object, tmp_path, vectors)
    assert run.returncode == 1
    assert "FAIL TORQUE_CMD vector" in run.stdout
    assert "pack bytes" in run.stdout and "unpack tau_l" in run.stdout


def test_cli_writes_header_and_source(tmp_path):
    out = tmp_path / "gen"
    res = subprocess.run([sys.executable, "-m", "firmware_protocol", "cgen", "--out", str(out)],
                         check=True, capture_output=True, text=True)
    assert sorted(p.name for p in out.iterdir()) == sorted([cgen.HEADER, cgen.SOURCE])
    assert cgen.HEADER in res.stdout
    header = (out / cgen.HEADER).read_text()
    assert f"#define MOVEX_SCHEMA_CRC32 0x{cgen.SCHEMA_CRC32:08X}u" in header
    assert "#define MOVEX_CMD_TIMEOUT_MS_DEFAULT 20u" in header
    assert "MOVEX_FAULT_CODE_CMD_TIMEOUT = 1" in header
    assert "#define MOVEX_STREAM_PERIOD_US_MIN 500u" in header
    assert "MOVEX_CONFIG_PARAM_STREAM_PERIOD_US = 4" in header

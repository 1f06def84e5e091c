"""movex-mip decode: one JSON object per packet, then a summary line."""

import io
import json
import sys

from movexd.tools.mip import main

EXAMPLE_B = (
    "75 65 80 2A 0E 04 00000000 00000000 BF800000 0E 05 3F000000 BE800000 3E000000 "
    "0E 12 40934A0000000000 08FC 0006 EA C7"
)


def lines(capsys):
    return [json.loads(x) for x in capsys.readouterr().out.splitlines()]


def test_decode_hex_prints_fields_and_summary(capsys):
    assert main(["decode", "--hex", EXAMPLE_B + " FF FF " + "7565 0C04 04F1 4000 1F2A"]) == 0
    out = lines(capsys)
    assert out[0] == {
        "descriptor_set": 128,
        "fields": {
            "scaled_accel_g": [0.0, 0.0, -1.0],
            "scaled_gyro_rad_s": [0.5, -0.25, 0.125],
            "gps_timestamp": {"tow_s": 1234.5, "week": 2300, "flags": 6},
        },
    }
    assert out[1]["fields"]["ack_nack"] == {"command": 0x40, "code": 0, "meaning": "ACK"}
    assert out[2]["summary"]["packets"] == 2 and out[2]["summary"]["bytes_skipped"] == 2


def test_decode_file_and_stdin_with_a_corrupted_packet(tmp_path, capsys, monkeypatch):
    good = bytes.fromhex(EXAMPLE_B.replace(" ", ""))
    bad = bytearray(good)
    bad[20] ^= 1
    f = tmp_path / "capture.bin"
    f.write_bytes(bytes(bad) + good)
    assert main(["decode", str(f)]) == 0
    out = lines(capsys)
    assert len(out) == 2 and out[1]["summary"]["checksum_errors"] >= 1
    assert out[1]["summary"]["bytes_skipped"] == len(bad)

    class Stdin:
        buffer = io.BytesIO(good)

    monkeypatch.setattr(sys, "stdin", Stdin)
    assert main(["decode", "-"]) == 0
    assert lines(capsys)[0]["fields"]["scaled_gyro_rad_s"] == [0.5, -0.25, 0.125]


def test_decode_nan_is_printed_as_standard_json(capsys):
    nan_quat = "7565 8214 1403 7FC00000 7FC00000 7FC00000 7FC00000 0001"
    from movexd.imu.mip import checksum

    raw = bytes.fromhex(nan_quat.replace(" ", ""))
    ck = checksum(raw)
    assert main(["decode", "--hex", raw.hex() + f"{ck:04x}"]) == 0
    out = lines(capsys)
    assert out[0]["fields"]["filter_quaternion"] == ["NaN"] * 4
    assert out[0]["fields"]["filter_quaternion_valid"] == 1


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    assert main(["decode", "--hex", "75 6g"]) == 2
    assert "'g' is not hexadecimal" in capsys.readouterr().err
    assert main(["decode", str(tmp_path / "missing.bin")]) == 1
    assert "cannot read" in capsys.readouterr().err

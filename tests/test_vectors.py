"""Golden vectors: shape, coverage, and agreement with cantools and the UART parser."""

import json
import subprocess
import sys

import cantools

from firmware_protocol import codec
from firmware_protocol.framing import FrameParser
from firmware_protocol.schema import DBC_PATH
from firmware_protocol.vectors import golden_vectors

DB = cantools.database.load_file(str(DBC_PATH))


def test_cli_prints_the_vectors_as_json():
    res = subprocess.run([sys.executable, "-m", "firmware_protocol", "vectors"], check=True,
                         capture_output=True, text=True)
    vectors = json.loads(res.stdout)
    assert vectors == json.loads(json.dumps(golden_vectors()))
    for v in vectors:
        assert set(v) == {"message", "signals", "can_id", "data_hex", "uart_frame_hex"}


def test_every_message_has_several_vectors_including_extremes():
    vectors = golden_vectors()
    for name, lay in codec.LAYOUTS.items():
        mine = [v for v in vectors if v["message"] == name]
        assert len(mine) >= 4, name
        for s in lay.signals:
            seen = {v["signals"][s.name] for v in mine}
            assert min(seen) == s.minimum and max(seen) == s.maximum, (name, s.name)


def test_vectors_agree_with_cantools_and_the_frame_parser():
    parser = FrameParser()
    for v in golden_vectors():
        data = bytes.fromhex(v["data_hex"])
        msg = DB.get_message_by_name(v["message"])
        assert msg.frame_id == v["can_id"]
        theirs = msg.decode(data, decode_choices=False)
        assert theirs.pop("crc8") == data[7]
        assert theirs == v["signals"]
        assert msg.encode({**v["signals"], "crc8": data[7]}) == data
        (seq, can_id, payload), = parser.feed(bytes.fromhex(v["uart_frame_hex"]))
        assert (can_id, payload) == (v["can_id"], data)
    assert parser.stats["bytes_dropped"] == 0

"""The DBC as single source of truth: loads in cantools, schema hash normalisation, attributes."""

import re

import cantools
import pytest

from firmware_protocol import codec, schema
from firmware_protocol.schema import DBC_PATH, DBC_TEXT, SchemaError, parse_dbc, schema_crc32_of

DB = cantools.database.load_file(str(DBC_PATH))


def test_loads_in_cantools_with_cycle_times_tables_and_comments():
    cyc = {m.name: m.cycle_time for m in DB.messages}
    assert cyc["TORQUE_CMD"] == 2 and cyc["STATUS"] == 20 and cyc["TIME_SYNC"] == 100
    assert cyc["VERSION_INFO"] == cyc["SCHEMA_ID"] == 1000
    status = DB.get_message_by_name("STATUS")
    assert dict(status.get_signal_by_name("state").choices) == {0: "BOOT", 1: "IDLE",
                                                                 2: "ARMED", 3: "FAULT"}
    faults = DB.get_message_by_name("FAULT_EVENT").get_signal_by_name("code").choices
    assert {k: str(v) for k, v in faults.items()} == {int(f): f.name for f in codec.Fault}
    assert "20 ms" in DB.get_message_by_name("TORQUE_CMD").comment
    assert DB.get_message_by_name("TORQUE_CMD").get_signal_by_name("tau_l").unit == "Nm"
    assert DB.dbc.attributes["CmdTimeoutMs"].value == schema.CMD_TIMEOUT_MS_DEFAULT == 20


def test_own_parser_matches_cantools_for_every_signal():
    for m in DB.messages:
        mine = schema.SCHEMA.message(m.name)
        assert mine.frame_id == m.frame_id and mine.cycle_time_ms == m.cycle_time
        assert [s.name for s in mine.signals] == [s.name for s in m.signals]
        for s in m.signals:
            o = mine.signal(s.name)
            assert (o.start_bit, o.length, o.signed, o.scale, o.offset, o.minimum, o.maximum,
                    o.unit) == (s.start, s.length, s.is_signed, s.scale, s.offset, s.minimum,
                                s.maximum, s.unit or "")
            assert o.choices == {k: str(v) for k, v in (s.choices or {}).items()}


def test_timeout_rule_comes_from_the_dbc():
    assert (schema.CMD_TIMEOUT_MS_MIN, schema.CMD_TIMEOUT_MS_DEFAULT,
            schema.CMD_TIMEOUT_MS_MAX) == (5, 20, 50)
    assert schema.LINK_LOST_MISSED_FRAMES == 3
    assert codec.PROTOCOL_VERSION == schema.PROTOCOL_VERSION == (2, 0)


def test_stream_period_rule_comes_from_the_dbc():
    assert (schema.STREAM_PERIOD_US_MIN, schema.STREAM_PERIOD_US_NOMINAL,
            schema.STREAM_PERIOD_US_MAX) == (500, 2000, 20000)
    assert DB.dbc.attributes["StreamPeriodUs"].value == 2000
    assert codec.Param.STREAM_PERIOD_US == 4
    js = DB.get_message_by_name("JOINT_STATE_L")
    assert "Board-clocked" in js.comment and js.get_signal_by_name("sample_counter").start == 48
    sync = DB.get_message_by_name("TIME_SYNC").get_signal_by_name("sample_counter")
    assert (sync.start, sync.length) == (32, 8)


def test_hash_ignores_line_endings_indentation_and_comments():
    h = schema_crc32_of(DBC_TEXT)
    assert h == schema.SCHEMA_CRC32 == codec.SCHEMA_CRC32
    assert schema_crc32_of(DBC_TEXT.replace("\n", "\r\n")) == h
    assert schema_crc32_of(DBC_TEXT.replace(" SG_ ", "\t SG_   ")) == h
    assert schema_crc32_of(DBC_TEXT.replace("Reserved, send 0.", "Reserved; must be 0.")) == h
    assert schema_crc32_of(DBC_TEXT + "\n\n\n") == h


@pytest.mark.parametrize(
    "old, new",
    [
        ("(0.001,0) [-32.768|32.767] \"Nm\" MCU", "(0.01,0) [-327.68|327.67] \"Nm\" MCU"),
        ("BO_ 33 TORQUE_CMD", "BO_ 34 TORQUE_CMD"),
        ('2 "ESTOP"', '2 "E_STOP"'),
        ('BA_ "GenMsgCycleTime" BO_ 33 2;', 'BA_ "GenMsgCycleTime" BO_ 33 1;'),
        ('VERSION "2.0"', 'VERSION "2.1"'),
        ('BA_ "StreamPeriodUs" 2000;', 'BA_ "StreamPeriodUs" 1000;'),
    ],
)
def test_hash_changes_with_wire_relevant_edits(old, new):
    assert old in DBC_TEXT
    assert schema_crc32_of(DBC_TEXT.replace(old, new, 1)) != schema.SCHEMA_CRC32


def test_normalised_text_has_no_comments_or_crlf():
    norm = schema.normalise_dbc_text(DBC_TEXT.replace("\n", "\r\n"))
    assert "\r" not in norm and "CM_ " not in norm and "  " not in norm
    assert not re.search(r"^\s|\s$", norm, re.M)


@pytest.mark.parametrize(
    "old, new, pattern",
    [
        (" SG_ tau_r : 16|16@1-", " SG_ tau_r : 12|16@1-", "byte-aligned"),
        (" SG_ tau_r : 16|16@1-", " SG_ tau_r : 8|16@1-", "overlaps"),
        (" SG_ mode : 32|8@1+ (1,0) [0|1]", " SG_ mode : 32|8@1+ (1,0) [0|300]", "exceeds"),
        ("BO_ 50 JOINT_STATE_R: 8 MCU", "BO_ 50 JOINT_STATE_R: 6 MCU", "8-byte frames"),
        ("BO_ 50 JOINT_STATE_R", "BO_ 49 JOINT_STATE_R", "duplicate"),
        (" SG_ tau_l : 0|16@1-", " SG_ tau_l : 0|16@0-", "big-endian"),
        ("BU_: PI MCU", "BU_: PI MCU\nSIG_GROUP_ 1 x 1 : a;", "unsupported DBC statement"),
    ],
)
def test_parser_rejects_layouts_the_codecs_cannot_honour(old, new, pattern):
    assert old in DBC_TEXT
    with pytest.raises(SchemaError, match=pattern):
        parse_dbc(DBC_TEXT.replace(old, new, 1))

"""Codec: round trips, agreement with cantools on the same DBC, hot paths, clear errors."""

import math

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import codec
from firmware_protocol.schema import DBC_PATH, SignalSpec

DB = cantools.database.load_file(str(DBC_PATH))
NAMES = sorted(codec.LAYOUTS)


def _raw_bounds(sig: SignalSpec) -> tuple[int, int]:
    lo = math.ceil((sig.minimum - sig.offset) / sig.scale - 1e-9)
    hi = math.floor((sig.maximum - sig.offset) / sig.scale + 1e-9)
    return max(lo, sig.raw_min), min(hi, sig.raw_max)


def _phys(sig: SignalSpec, raw: int) -> float | int:
    return raw if sig.is_integer else raw * sig.scale + sig.offset


@st.composite
def message_values(draw, name=None):
    """(message name, physical values on the DBC grid within min/max)."""
    name = name or draw(st.sampled_from(NAMES))
    lay = codec.LAYOUTS[name]
    values = {}
    for s in lay.signals:
        lo, hi = _raw_bounds(s)
        values[s.name] = _phys(s, draw(st.integers(lo, hi)))
    return name, values


@st.composite
def free_values(draw):
    """Arbitrary (off-grid) finite physical values within min/max."""
    name = draw(st.sampled_from(NAMES))
    lay = codec.LAYOUTS[name]
    values = {}
    for s in lay.signals:
        if s.is_integer:
            values[s.name] = draw(st.integers(int(s.minimum), int(s.maximum)))
        else:
            values[s.name] = draw(st.floats(s.minimum, s.maximum, allow_nan=False))
    return name, values


def test_every_dbc_message_has_a_layout_and_an_id():
    assert {m.name for m in DB.messages} == set(codec.LAYOUTS)
    for m in DB.messages:
        assert codec.MSG[m.name] == m.frame_id
        assert m.length == 8


@settings(max_examples=400, deadline=None)
@given(message_values())
def test_round_trip_is_exact_on_the_grid(mv):
    name, values = mv
    can_id, data = codec.encode(name, values)
    assert can_id == codec.MSG[name] and len(data) == 8
    assert codec.decode(can_id, data) == (name, values)


@settings(max_examples=400, deadline=None)
@given(free_values())
def test_round_trip_within_half_a_step(mv):
    name, values = mv
    _, got = codec.decode(*codec.encode(name, values))
    for s in codec.LAYOUTS[name].signals:
        assert abs(got[s.name] - values[s.name]) <= s.scale / 2 + 1e-12, s.name


@settings(max_examples=400, deadline=None)
@given(free_values())
def test_encode_agrees_with_cantools(mv):
    name, values = mv
    can_id, data = codec.encode(name, values)
    msg = DB.get_message_by_name(name)
    # cantools knows crc8 only as a plain signal: hand it the byte our codec computed.
    assert msg.encode({**values, "crc8": data[7]}, strict=True) == data
    assert msg.frame_id == can_id


@settings(max_examples=600, deadline=None)
@given(st.sampled_from(NAMES), st.binary(min_size=7, max_size=7))
def test_decode_agrees_with_cantools_on_any_body(name, body):
    """Every 7-byte body with a valid crc8 decodes the same in both codecs."""
    from firmware_protocol.crc import can_crc8

    can_id = codec.MSG[name]
    data = body + bytes((can_crc8(can_id, body),))
    got_name, got = codec.decode(can_id, data)
    theirs = DB.decode_message(can_id, data, decode_choices=False, scaling=True)
    assert got_name == name
    assert theirs.pop("crc8") == data[7]
    assert got == theirs


@settings(max_examples=300, deadline=None)
@given(st.floats(-32.768, 32.767), st.floats(-32.768, 32.767), st.sampled_from([0, 1]),
       st.integers(0, 255))
def test_torque_hot_path_matches_generic(tau_l, tau_r, mode, counter):
    data = codec.encode_torque_cmd(tau_l, tau_r, mode, counter)
    generic = codec.encode("TORQUE_CMD", dict(tau_l=tau_l, tau_r=tau_r, mode=mode, flags=0,
                                              counter=counter))
    assert (codec.MSG.TORQUE_CMD, data) == generic
    tl, tr, m, c = codec.decode_torque_cmd(data)
    _, vals = codec.decode(codec.MSG.TORQUE_CMD, data)
    assert (tl, tr, m, c) == (vals["tau_l"], vals["tau_r"], vals["mode"], vals["counter"])


@settings(max_examples=300, deadline=None)
@given(st.sampled_from("LR"), st.floats(-3.2768, 3.2767), st.floats(-32.768, 32.767),
       st.floats(-32.768, 32.767), st.integers(0, 255))
def test_joint_state_hot_path_matches_generic(joint, pos, vel, tau, echo):
    can_id, data = codec.encode_joint_state(joint, pos, vel, tau, echo)
    name = "JOINT_STATE_" + joint
    assert (can_id, data) == codec.encode(name, dict(position=pos, velocity=vel, torque=tau,
                                                     sample_counter=echo))
    _, vals = codec.decode(can_id, data)
    assert codec.decode_joint_state(can_id, data) == (
        vals["position"], vals["velocity"], vals["torque"], vals["sample_counter"])


def test_resolution_covers_the_device():
    tq = codec.LAYOUTS["TORQUE_CMD"].spec.signal("tau_l")
    js = codec.LAYOUTS["JOINT_STATE_L"].spec
    assert tq.minimum <= -2 * 12.8 and tq.maximum >= 2 * 12.8 and tq.scale <= 0.01
    assert js.signal("position").minimum < -math.pi < math.pi < js.signal("position").maximum
    assert js.signal("velocity").maximum >= 20 and js.signal("velocity").minimum <= -20
    assert codec.decode_joint_state(*codec.encode_joint_state("L", math.pi, 20.0, -12.8, 1))[0] \
        == pytest.approx(math.pi, abs=1e-4)


@pytest.mark.parametrize("name", NAMES)
def test_every_bit_flip_is_rejected(name):
    lay = codec.LAYOUTS[name]
    values = {s.name: _phys(s, _raw_bounds(s)[1]) for s in lay.signals}
    can_id, data = codec.encode(name, values)
    for i in range(64):
        bad = bytearray(data)
        bad[i // 8] ^= 1 << (i % 8)
        with pytest.raises(codec.DecodeError, match="bad crc8"):
            codec.decode(can_id, bytes(bad))


def test_crc_binds_the_id():
    can_id, data = codec.encode_joint_state("L", 0.1, 0.2, 0.3, 4)
    with pytest.raises(codec.DecodeError, match="JOINT_STATE_R: bad crc8"):
        codec.decode_joint_state(codec.MSG.JOINT_STATE_R, data)
    with pytest.raises(codec.DecodeError, match="bad crc8"):
        codec.decode(codec.MSG.JOINT_STATE_R, data)


def test_decode_errors_are_clear():
    good = codec.encode_torque_cmd(0.0, 0.0, 0, 0)
    with pytest.raises(codec.DecodeError, match="unknown CAN id 0x7AB"):
        codec.decode(0x7AB, good)
    with pytest.raises(codec.DecodeError, match="length 7, expected 8"):
        codec.decode(codec.MSG.TORQUE_CMD, good[:7])
    with pytest.raises(codec.DecodeError, match="length 9"):
        codec.decode_torque_cmd(good + b"\0")
    with pytest.raises(codec.DecodeError, match="not JOINT_STATE"):
        codec.decode_joint_state(codec.MSG.TORQUE_CMD, good)
    assert issubclass(codec.DecodeError, ValueError)


def _tq(**kw):
    return {"tau_l": 0.0, "tau_r": 0.0, "mode": 0, "flags": 0, "counter": 0, **kw}


@pytest.mark.parametrize(
    "values, pattern",
    [
        (_tq(tau_l=33.0), r"TORQUE_CMD\.tau_l: value 33\.0 out of range \[-32\.768, 32\.767\] Nm"),
        (_tq(tau_r=-40), r"TORQUE_CMD\.tau_r: value -40 out of range"),
        (_tq(tau_l=float("nan")), r"tau_l: value nan is not finite"),
        (_tq(tau_l=float("inf")), r"tau_l: value inf is not finite"),
        (_tq(mode=2), r"TORQUE_CMD\.mode: value 2 out of range \[0, 1\]"),
        (_tq(counter=256), r"counter: value 256 out of range \[0, 255\]"),
        (_tq(counter=1.5), r"counter: value 1\.5 must be an integer"),
        (_tq(counter="x"), r"counter: unknown label 'x'"),
        (_tq(mode=True), r"mode: value True is not a number"),
        ({"tau_l": 0.0}, r"missing \['counter', 'flags', 'mode', 'tau_r'\]"),
        (_tq(crc8=0), r"unknown \['crc8'\] \(crc8 is computed by the codec\)"),
        (_tq(tau_x=1), r"unknown \['tau_x'\]"),
    ],
)
def test_encode_errors_name_message_signal_value_and_range(values, pattern):
    with pytest.raises(codec.EncodeError, match=pattern):
        codec.encode("TORQUE_CMD", values)


def test_unknown_message_lists_the_known_ones():
    with pytest.raises(codec.EncodeError, match="unknown message 'NOPE'; known: ESTOP"):
        codec.encode("NOPE", {})


def test_hot_path_encode_errors():
    with pytest.raises(codec.EncodeError, match=r"TORQUE_CMD\.tau_r: value 50\.0 out of range"):
        codec.encode_torque_cmd(0.0, 50.0, 1, 0)
    with pytest.raises(codec.EncodeError, match="tau_l: value nan"):
        codec.encode_torque_cmd(float("nan"), 0.0, 1, 0)
    with pytest.raises(codec.EncodeError, match="mode: value 3"):
        codec.encode_torque_cmd(0.0, 0.0, 3, 0)
    with pytest.raises(codec.EncodeError, match="counter: value 256"):
        codec.encode_torque_cmd(0.0, 0.0, 1, 256)
    with pytest.raises(codec.EncodeError, match=r"JOINT_STATE_L\.position: value 4\.0"):
        codec.encode_joint_state("L", 4.0, 0.0, 0.0, 0)
    with pytest.raises(codec.EncodeError, match=r"joint 'X', allowed 'L' or 'R'"):
        codec.encode_joint_state("X", 0.0, 0.0, 0.0, 0)
    with pytest.raises(codec.EncodeError, match="sample_counter: value -1"):
        codec.encode_joint_state("R", 0.0, 0.0, 0.0, -1)


def test_non_strict_allows_out_of_contract_but_not_out_of_field():
    can_id, data = codec.encode("TORQUE_CMD", _tq(mode=7), strict=False)
    assert codec.decode(can_id, data)[1]["mode"] == 7
    with pytest.raises(codec.EncodeError, match=r"does not fit 8 bits"):
        codec.encode("TORQUE_CMD", _tq(mode=256), strict=False)


def test_labels_and_enums():
    _, data = codec.encode("STATUS", dict(state="ARMED", first_fault="CMD_TIMEOUT",
                                          active_faults=codec.fault_mask([codec.Fault.ESTOP]),
                                          limit_flags=int(codec.LimitFlag.CLAMP_R),
                                          rx_errors=0, counter=9))
    _, vals = codec.decode(codec.MSG.STATUS, data)
    assert vals["state"] == codec.State.ARMED and vals["first_fault"] == codec.Fault.CMD_TIMEOUT
    assert codec.faults_from_mask(vals["active_faults"]) == [codec.Fault.ESTOP]
    assert codec.label("STATUS", "state", vals["state"]) == "ARMED"
    assert codec.label("STATUS", "rx_errors", 3) == "3"
    # VERSION is a DBC keyword: the message is VERSION_INFO, with an alias for callers.
    assert codec.MSG.VERSION == codec.MSG.VERSION_INFO == 0x071
    vi = dict(proto_major=1, proto_minor=0, fw_major=0, fw_minor=1, fw_patch=2, board_rev=3,
              reset_cause="IWDG")
    assert codec.encode("VERSION", vi) == codec.encode("VERSION_INFO", vi)
    assert codec.decode(*codec.encode("VERSION", vi))[1]["reset_cause"] == codec.ResetCause.IWDG


def test_schema_crc_as_arm_value_round_trips():
    v = codec.u32_to_i32(codec.SCHEMA_CRC32)
    _, data = codec.encode("REQUEST", dict(op=codec.Op.ARM, token=1, param=0, value=v))
    assert codec.i32_to_u32(codec.decode(codec.MSG.REQUEST, data)[1]["value"]) == \
        codec.SCHEMA_CRC32
    assert codec.u32_to_i32(0xFFFFFFFF) == -1 and codec.u32_to_i32(5) == 5

"""CAN decoder fuzz: hypothesis properties on arbitrary frames, and a seeded 1e4 subset of the
campaign (`make fuzz` runs 1e5). Bit flips on encoder output and cantools agreement are
covered in test_codec.py; here the inputs are arbitrary bytes, ids and lengths."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import codec
from firmware_protocol.client import Stm32Client
from firmware_protocol.crc import can_crc8
from firmware_protocol.fuzz_can import (
    KNOWN_IDS,
    _NullTransport,
    canonical,
    oracle_decode,
    out_of_contract,
    run_client,
    run_decoder,
)

JS_IDS = (codec.MSG.JOINT_STATE_L, codec.MSG.JOINT_STATE_R)
known_ids = st.sampled_from(KNOWN_IDS)
bodies = st.binary(min_size=7, max_size=7)


def _with_crc(can_id: int, body: bytes) -> bytes:
    return body + bytes((can_crc8(can_id, body),))


@settings(max_examples=300, deadline=None)
@given(known_ids, bodies, st.integers(1, 255))
def test_any_payload_with_a_wrong_crc8_is_rejected_by_every_decoder(can_id, body, delta):
    data = body + bytes(((can_crc8(can_id, body) ^ delta),))
    with pytest.raises(codec.DecodeError, match="bad crc8"):
        codec.decode(can_id, data)
    if can_id in JS_IDS:
        with pytest.raises(codec.DecodeError, match="bad crc8"):
            codec.decode_joint_state(can_id, data)
    if can_id == codec.MSG.TORQUE_CMD:
        with pytest.raises(codec.DecodeError, match="bad crc8"):
            codec.decode_torque_cmd(data)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, (1 << 29) - 1).filter(lambda i: i not in KNOWN_IDS), bodies)
def test_ids_outside_the_dbc_are_rejected_even_with_their_own_crc(can_id, body):
    data = _with_crc(can_id & 0xFFFF, body)
    with pytest.raises(codec.DecodeError, match=f"unknown CAN id 0x{can_id:03X}"):
        codec.decode(can_id, data)
    with pytest.raises(codec.DecodeError, match="is not JOINT_STATE_L/R"):
        codec.decode_joint_state(can_id, data)


@settings(max_examples=200, deadline=None)
@given(known_ids, st.binary(max_size=64).filter(lambda b: len(b) != 8))
def test_wrong_lengths_are_rejected(can_id, data):
    with pytest.raises(codec.DecodeError, match=f"data length {len(data)}, expected 8"):
        codec.decode(can_id, data)
    with pytest.raises(codec.DecodeError, match="data length"):
        codec.decode_torque_cmd(data)


@settings(max_examples=400, deadline=None)
@given(known_ids, bodies, st.sampled_from([bytes, bytearray, memoryview]))
def test_any_crc_valid_frame_decodes_to_the_dbc_meaning_and_round_trips(can_id, body, kind):
    data = _with_crc(can_id, body)
    name, values = codec.decode(can_id, kind(data))
    want = oracle_decode(can_id, data)
    assert want is not None and values.keys() == want.keys()
    assert all(values[k] == pytest.approx(want[k], rel=1e-12, abs=1e-12) for k in want)
    # within the field always; within [min, max] unless the DBC narrows it (enums)
    for sig in codec.LAYOUTS[name].signals:
        lo = sig.raw_min * sig.scale + sig.offset
        hi = sig.raw_max * sig.scale + sig.offset
        assert lo - 1e-9 <= values[sig.name] <= hi + 1e-9
    assert set(out_of_contract(can_id, values)) <= {"mode", "state", "first_fault", "reset_cause",
                                                    "code", "joint"}
    assert codec.encode(name, values, strict=False) == (can_id, canonical(can_id, data))
    if not out_of_contract(can_id, values):
        assert codec.encode(name, values) == (can_id, canonical(can_id, data))


def _client() -> Stm32Client:
    return Stm32Client(_NullTransport())  # type: ignore[arg-type]


@settings(max_examples=300, deadline=None)
@given(st.sampled_from([codec.MSG.STATUS, codec.MSG.FAULT_EVENT, codec.MSG.VERSION_INFO]), bodies)
def test_client_never_publishes_a_value_outside_the_dbc(can_id, body):
    client = _client()
    data = _with_crc(can_id, body)
    client._on_body(can_id, data, 0, len(data), 1)
    values = oracle_decode(can_id, data)
    assert values is not None
    published = client.status or client.identity or (client.fault_events or [None])[0]
    if out_of_contract(can_id, values):
        assert published is None and client.health.decode_errors == 1
    else:
        assert published is not None and client.health.decode_errors == 0


def test_fault_event_with_an_unknown_joint_is_a_decode_error_not_an_event():
    """Found by the fuzz: joint 119 (DBC allows 0..2) used to be published as a FaultEvent."""
    client = _client()
    can_id, data = codec.encode("FAULT_EVENT", {"code": 5, "joint": 119, "value": 1.0,
                                                "mcu_time_ms": 7, "counter": 0}, strict=False)
    client._on_body(can_id, data, 0, len(data), 1)
    assert list(client.fault_events) == [] and client.health.decode_errors == 1
    can_id, data = codec.encode("FAULT_EVENT", {"code": 5, "joint": 2, "value": 1.0,
                                                "mcu_time_ms": 7, "counter": 0})
    client._on_body(can_id, data, 0, len(data), 2)
    (ev,) = client.fault_events
    assert ev.code == codec.Fault.ENCODER and ev.joint == 2 and ev.value == 1.0


def test_seeded_decoder_campaign_subset():
    r = run_decoder(10_000, seed=101)
    assert r.crashes == 0 and r.corrupted_accepted == 0 and r.mismatch == 0, r.examples
    assert r.accepted > 1_000 and sum(r.rejected.values()) + r.accepted == r.inputs
    assert set(r.rejected) == {"crc8", "length", "unknown_id"}
    assert r.crc_residual < 0.01 * r.kinds["corrupt"] + 0.01 * r.kinds["random"] + 5


def test_seeded_client_campaign_subset():
    r = run_client(10_000, seed=102)
    assert r.crashes == 0 and r.corrupted_accepted == 0, r.examples
    assert r.rejected["invalid"] > 5_000 and r.rejected["out_of_contract"] > 0
    assert r.accepted > 1_000

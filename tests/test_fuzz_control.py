"""Control API fuzz: hypothesis over arbitrary msgpack values, and seeded subsets of the
campaign (`make fuzz` runs 1e5 through the decoder and 1e4 through a live server). Fixed
abuse cases (garbage, oversized, bypass attempts) are in test_control.py."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from movexd.control.fuzz import expected, run_decoder, run_server
from movexd.control.protocol import decode
from movexd.control.schema import SchemaError, validate_args, validate_request

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(),
    st.text(max_size=8), st.binary(max_size=8),
    st.sampled_from(["status", "mode", "loa", "mass", "telemetry", "phi", "percent", "kg",
                     "max", "since_ns", "args", "op", "id"]),
)
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4),
    st.dictionaries(st.one_of(st.text(max_size=8), st.sampled_from(["op", "args", "percent"])),
                    inner, max_size=4)), max_leaves=12)
requests = st.one_of(
    values,
    st.fixed_dictionaries({"op": st.sampled_from(["loa", "mass", "mode", "telemetry", "arm",
                                                  "test_torque"])},
                          optional={"args": st.dictionaries(
                              st.sampled_from(["percent", "kg", "mode", "max", "since_ns", "x",
                                               "joint", "torque_nm", "seconds"]),
                              scalars, max_size=3), "id": scalars}),
)


@settings(max_examples=500, deadline=None)
@given(requests)
def test_validator_agrees_with_the_documented_predicate_on_any_msgpack_value(req):
    body = msgpack.packb(req, use_bin_type=True)
    obj = decode(body)
    want = expected(obj)
    try:
        got = validate_request(obj)
    except SchemaError as e:
        assert want is None, f"{obj!r} refused ({e.code}: {e.message}) but is valid"
        assert e.code in {"bad_request", "unknown_op", "invalid_argument"} and e.message
        return
    assert want is not None, f"{obj!r} accepted as {got}"
    assert got == want and all(type(got[1][k]) is type(want[1][k]) for k in want[1])


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
def test_decoder_raises_only_value_error_on_any_bytes(body):
    try:
        decode(body)
    except ValueError:
        pass


@pytest.mark.parametrize("value", [10**400, -(10**400), 2**1024])
def test_integer_beyond_float_range_is_out_of_range_not_a_crash(value):
    """Found by the fuzz: float(10**400) raised OverflowError out of validate_args."""
    for op, key in (("loa", "percent"), ("mass", "kg")):
        with pytest.raises(SchemaError, match="out of range: allowed") as e:
            validate_args(op, {key: value})
        assert e.value.code == "invalid_argument"
    assert validate_args("telemetry", {"since_ns": 2**1024})[1]["since_ns"] == 2**1024
    assert math.isinf(float("inf"))  # inf itself stays the 'finite' refusal (test_control)


def test_seeded_decoder_campaign_subset():
    r = run_decoder(10_000, seed=201)
    assert r.crashes == 0 and r.corrupted_accepted == 0 and r.mismatch == 0, r.examples
    assert r.accepted > 300 and {"undecodable", "bad_request", "unknown_op",
                                 "invalid_argument"} <= set(r.rejected)


def test_seeded_server_campaign_subset():
    r = run_server(1_000, seed=202)
    assert r.crashes == 0 and r.corrupted_accepted == 0 and r.mismatch == 0, r.examples
    assert r.accepted > 20 and r.rejected["too_large"] > 0 and r.rejected["hangup"] > 0

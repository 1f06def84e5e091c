"""Seeded fuzz of the CAN decoder (codec.decode and the two hot paths) and the client's frame
handling (Stm32Client._on_body, driven directly, no thread).

Every input is built from a known original so the oracle can judge the decoder:

- ``valid``: an 8-byte frame of a known id with random raw fields and its crc8. It must decode,
  to exactly the values an independent bit-level decoder reads from the DBC layout, and
  re-encoding those values must give the same 8 bytes.
- ``bad_crc``: a valid frame with byte 7 changed. Must be rejected.
- ``flip1`` / ``corrupt``: a valid frame with one bit, or several random bytes, changed. Must
  be rejected unless the corrupted bytes happen to carry a correct crc8 (possible for
  multi-byte errors only, about 1 in 256): then they are a valid encoding of other values,
  counted as ``crc_residual`` and judged like a valid frame.
- ``id_swap``: a valid body sent under another known id (the crc binds the id). Rejected.
- ``unknown_id``: a random 11- or 29-bit id outside the DBC, crc computed for it. Rejected.
- ``length``: 0..7 or 9..64 bytes under a known id. Rejected.
- ``random``: 8 random bytes under a known id: accepted exactly when byte 7 is the crc8.

A violation (``corrupted_accepted``) is an accepted frame whose crc8 is wrong, whose id is
unknown, whose length is not 8, or whose decoded values differ from the independent decode;
``mismatch`` counts hot-path / generic disagreements. The client campaign feeds the same
inputs to ``_on_body`` and checks that nothing it publishes (joint states, status, identity,
fault events) carries a value outside the DBC range, and that every rejected frame is counted
in ``decode_errors``.
"""

from __future__ import annotations

import random
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from . import codec
from .crc import can_crc8
from .schema import SCHEMA, MessageSpec, SignalSpec

KNOWN_IDS = tuple(sorted(m.frame_id for m in SCHEMA.messages))
_SPECS: dict[int, MessageSpec] = {m.frame_id: m for m in SCHEMA.messages}
_SIGNALS: dict[int, tuple[SignalSpec, ...]] = {
    m.frame_id: tuple(s for s in m.signals if s.name != "crc8") for m in SCHEMA.messages}
KINDS = ("valid", "bad_crc", "flip1", "corrupt", "id_swap", "unknown_id", "length", "random")
# CRC-8/SAE-J1850 detects every one-bit error, and the id is in the crc: these never pass.
CRC_GUARANTEED = ("bad_crc", "flip1", "id_swap")
_JS_IDS = (int(codec.MSG.JOINT_STATE_L), int(codec.MSG.JOINT_STATE_R))


def field_raw(sig: SignalSpec, data: bytes) -> int:
    """Raw value of a signal read bit by bit from the little-endian frame (oracle decoder)."""
    word = int.from_bytes(data, "little")
    raw = (word >> sig.start_bit) & ((1 << sig.length) - 1)
    if sig.signed and raw >> (sig.length - 1):
        raw -= 1 << sig.length
    return raw


def oracle_decode(can_id: int, data: bytes) -> dict[str, float | int] | None:
    """What the DBC says these bytes mean, or None when the decoder must reject them."""
    sigs = _SIGNALS.get(can_id)
    if sigs is None or len(data) != 8 or can_crc8(can_id, data[:7]) != data[7]:
        return None
    out: dict[str, float | int] = {}
    for s in sigs:
        raw = field_raw(s, data)
        out[s.name] = raw if s.is_integer else raw * s.scale + s.offset
    return out


def canonical(can_id: int, data: bytes) -> bytes:
    """The frame with every bit no signal covers cleared and its crc8 recomputed."""
    mask = 0
    for s in _SIGNALS[can_id]:
        mask |= ((1 << s.length) - 1) << s.start_bit
    body = (int.from_bytes(data, "little") & mask).to_bytes(8, "little")[:7]
    return body + bytes((can_crc8(can_id, body),))


def out_of_contract(can_id: int, values: dict[str, float | int]) -> list[str]:
    """Signals whose decoded value lies outside the DBC [min, max] (e.g. STATUS.state 7)."""
    return [s.name for s in _SIGNALS[can_id] if not s.minimum <= values[s.name] <= s.maximum]


def _random_raw(rng: random.Random, sig: SignalSpec) -> int:
    """Mostly in the DBC range, sometimes anywhere in the field (out-of-contract values)."""
    if rng.random() < 0.9:
        lo = max(sig.raw_min, int((sig.minimum - sig.offset) / sig.scale))
        hi = min(sig.raw_max, int((sig.maximum - sig.offset) / sig.scale))
        return rng.randint(min(lo, hi), max(lo, hi))
    return rng.randint(sig.raw_min, sig.raw_max)


def valid_frame(rng: random.Random, can_id: int | None = None) -> tuple[int, bytes]:
    """A frame of a known id with random fields, packed bit by bit, with its crc8."""
    if can_id is None:
        can_id = rng.choice(KNOWN_IDS)
    word = 0
    for s in _SIGNALS[can_id]:
        word |= (_random_raw(rng, s) & ((1 << s.length) - 1)) << s.start_bit
    body = word.to_bytes(8, "little")[:7]
    return can_id, body + bytes((can_crc8(can_id, body),))


def make_input(rng: random.Random, kind: str) -> tuple[int, bytes, tuple[int, bytes]]:
    """(can_id, data, original) for one input of ``kind``."""
    can_id, data = valid_frame(rng)
    orig = (can_id, data)
    b = bytearray(data)
    if kind == "bad_crc":
        b[7] ^= rng.randrange(1, 256)
    elif kind == "flip1":
        i = rng.randrange(64)
        b[i // 8] ^= 1 << (i % 8)
    elif kind == "corrupt":
        for i in rng.sample(range(8), rng.randint(2, 8)):
            b[i] ^= rng.randrange(1, 256)
    elif kind == "id_swap":
        can_id = rng.choice([i for i in KNOWN_IDS if i != can_id])
    elif kind == "unknown_id":
        while can_id in _SPECS:
            can_id = rng.randrange(0x800) if rng.random() < 0.8 else rng.randrange(1 << 29)
        b[7] = can_crc8(can_id, b[:7]) if can_id < 0x10000 else b[7]
    elif kind == "length":
        n = rng.choice((*range(8), *range(9, 17), rng.randint(17, 64)))
        b = bytearray(rng.randbytes(n)) if n > 8 else b[:n]
    elif kind == "random":
        b = bytearray(rng.randbytes(8))
    return can_id, bytes(b), orig


def _as_buffer(rng: random.Random, data: bytes) -> bytes | bytearray | memoryview:
    r = rng.random()
    return data if r < 0.6 else bytearray(data) if r < 0.8 else memoryview(data)


@dataclass
class CanFuzzResult:
    target: str
    inputs: int = 0
    accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    crashes: int = 0
    corrupted_accepted: int = 0
    mismatch: int = 0  # hot path vs generic, or round trip not exact
    crc_residual: int = 0  # corrupted multi-byte inputs that are themselves a valid encoding
    out_of_contract_decoded: int = 0  # crc-valid, value outside DBC range (decode's by design)
    kinds: Counter[str] = field(default_factory=Counter)
    examples: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def fail(self, what: str) -> None:
        if len(self.examples) < 5:
            self.examples.append(what)

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["rejected"] = dict(sorted(self.rejected.items()))
        d["kinds"] = dict(sorted(self.kinds.items()))
        return d


def _reason(msg: str) -> str:
    if "unknown CAN id" in msg or "is not JOINT_STATE" in msg:
        return "unknown_id"
    if "data length" in msg:
        return "length"
    if "bad crc8" in msg:
        return "crc8"
    return "other"


def _close(a: float | int, b: float | int) -> bool:
    return a == b or abs(a - b) <= 1e-9 * max(1.0, abs(b))


def run_decoder(n: int = 100_000, seed: int = 7) -> CanFuzzResult:
    """codec.decode, decode_joint_state and decode_torque_cmd on n seeded inputs."""
    rng = random.Random(seed)
    res = CanFuzzResult("can_decoder")
    tq_id = int(codec.MSG.TORQUE_CMD)
    t0 = time.perf_counter()
    for _ in range(n):
        kind = rng.choice(KINDS)
        can_id, data, orig = make_input(rng, kind)
        res.inputs += 1
        res.kinds[kind] += 1
        want = oracle_decode(can_id, data)
        if want is not None and kind != "valid" and (can_id, data) != orig:
            res.crc_residual += 1
            if kind in CRC_GUARANTEED:
                res.corrupted_accepted += 1
                res.fail(f"{kind} kept a valid crc8: 0x{can_id:X} {data.hex()}")
        buf = _as_buffer(rng, data)
        try:
            got = codec.decode(can_id, buf)
        except codec.DecodeError as e:
            res.rejected[_reason(str(e))] += 1
            if want is not None:
                res.mismatch += 1
                res.fail(f"valid frame rejected: 0x{can_id:X} {data.hex()} {e}")
            got = None
        except Exception as e:  # noqa: BLE001 - counting is the point
            res.crashes += 1
            res.fail(f"decode 0x{can_id:X} {data.hex()}: {e!r}")
            continue
        if got is not None:
            res.accepted += 1
            name, values = got
            if want is None or name != _SPECS[can_id].name or values.keys() != want.keys() \
                    or not all(_close(values[k], want[k]) for k in want):
                res.corrupted_accepted += 1
                res.fail(f"accepted 0x{can_id:X} {data.hex()} as {values}, oracle {want}")
                continue
            if out_of_contract(can_id, values):
                res.out_of_contract_decoded += 1
            try:
                again = codec.encode(name, values, strict=False)
            except Exception as e:  # noqa: BLE001
                res.crashes += 1
                res.fail(f"re-encode {name} {values}: {e!r}")
                continue
            # Bits no signal covers are ignored on decode and sent as 0: a crc-valid frame with
            # such bits set decodes like its canonical form, which re-encoding must give.
            if again != (can_id, canonical(can_id, data)):
                res.mismatch += 1
                res.fail(f"round trip {name}: {data.hex()} -> {again[1].hex()}")
        # hot paths, judged by the same oracle (decode_torque_cmd takes no id: TORQUE_CMD's)
        if can_id == tq_id or (kind == "length" and rng.random() < 0.5):
            keys: tuple[str, ...] = ("tau_l", "tau_r", "mode", "counter")
            ref = oracle_decode(tq_id, data)
        elif can_id in _JS_IDS or rng.random() < 0.1:
            keys = ("position", "velocity", "torque", "sample_counter")
            ref = oracle_decode(can_id, data) if can_id in _JS_IDS else None
        else:
            continue
        try:
            hot: tuple[Any, ...] | None = (codec.decode_torque_cmd(buf) if keys[0] == "tau_l"
                                           else codec.decode_joint_state(can_id, buf))
        except codec.DecodeError:
            hot = None
        except Exception as e:  # noqa: BLE001
            res.crashes += 1
            res.fail(f"hot path 0x{can_id:X} {data.hex()}: {e!r}")
            continue
        want_hot = None if ref is None else tuple(ref[k] for k in keys)
        if hot is not None and want_hot is None:
            res.corrupted_accepted += 1
            res.fail(f"hot path accepted 0x{can_id:X} {data.hex()} as {hot}")
        elif (hot is None) != (want_hot is None) or (
                hot is not None and want_hot is not None and not all(map(_close, hot, want_hot))):
            res.mismatch += 1
            res.fail(f"hot path 0x{can_id:X} {data.hex()}: {hot}, oracle {want_hot}")
    res.seconds = time.perf_counter() - t0
    return res


class _NullTransport:
    """Enough of a Transport for Stm32Client without a link (frames go to _on_body)."""

    name = "fuzz"
    stats: dict[str, int] = {}

    def send(self, can_id: int, data: bytes) -> None:
        pass

    def receive(self, timeout_s: float | None = None) -> None:
        return None

    def fileno(self) -> None:
        return None

    def close(self) -> None:
        pass


def _published_out_of_contract(client: Any) -> list[str]:
    """Fields of what the client published that the DBC does not allow."""
    bad: list[str] = []
    js = client.joint_states
    if js is not None:
        for side in (js.left, js.right):
            if not (-3.2768 <= side.position_rad <= 3.2767 and -32.768 <= side.velocity_rad_s
                    <= 32.767 and -32.768 <= side.torque_nm <= 32.767
                    and 0 <= side.echo_counter <= 255):
                bad.append(f"joint state {side}")
    st = client.status
    if st is not None and not (0 <= st.state <= 3 and 0 <= st.first_fault <= 11):
        bad.append(f"status {st}")
    ident = client.identity
    if ident is not None and not 0 <= ident.reset_cause <= 4:
        bad.append(f"identity {ident}")
    for ev in client.fault_events:
        if not (0 <= ev.code <= 11 and 0 <= ev.joint <= 2 and -32.768 <= ev.value <= 32.767):
            bad.append(f"fault event {ev}")
    return bad


def run_client(n: int = 100_000, seed: int = 8) -> CanFuzzResult:
    """Stm32Client._on_body on n seeded inputs, in this thread (no reader thread)."""
    from .client import Stm32Client

    rng = random.Random(seed)
    res = CanFuzzResult("can_client")
    clock = iter(range(0, 1 << 62, 2_000_000))
    client = Stm32Client(_NullTransport(), clock_ns=lambda: next(clock))  # type: ignore[arg-type]
    t0 = time.perf_counter()
    for _ in range(n):
        kind = rng.choice(KINDS)
        can_id, data, orig = make_input(rng, kind)
        res.inputs += 1
        res.kinds[kind] += 1
        want = oracle_decode(can_id, data)
        if want is not None and kind != "valid" and (can_id, data) != orig:
            res.crc_residual += 1
        bad_value = want is not None and bool(out_of_contract(can_id, want))
        client.fault_events.clear()  # so only this frame's event is checked
        before = client._decode_errors
        try:
            client._on_body(can_id, data, 0, len(data), next(clock))
        except Exception as e:  # noqa: BLE001
            res.crashes += 1
            res.fail(f"_on_body 0x{can_id:X} {data.hex()}: {e!r}")
            continue
        counted = client._decode_errors - before
        if want is None:
            if counted != 1:
                res.corrupted_accepted += 1
                res.fail(f"invalid frame not counted: 0x{can_id:X} {data.hex()}")
            else:
                res.rejected["invalid"] += 1
        elif counted:
            res.rejected["out_of_contract"] += 1
        else:
            res.accepted += 1
        bad = _published_out_of_contract(client)
        if bad:
            res.corrupted_accepted += 1
            res.fail(f"published out of contract after 0x{can_id:X} {data.hex()}: {bad[0]}")
            client.status = None
            client.identity = None
        if bad_value:
            res.out_of_contract_decoded += 1
    res.seconds = time.perf_counter() - t0
    return res

"""Seeded fuzz of the control API request path: protocol.decode + schema.validate_request, and
the ControlServer end to end over a Unix socket.

Inputs are hostile requests (wrong types, NaN/inf/bool/huge numbers, boundary values, unknown
ops and keys, missing arguments, deep nesting, non-map requests), their msgpack encodings
corrupted (truncated, bit-flipped, garbage), and raw garbage. Judged by ``expected()``, a
predicate of validity written here from the documented API (docs/control.md, the schema's
docstrings), not from schema.OPS:

- decode may raise only ValueError (msgpack's errors all derive from it), validate_request only
  SchemaError; anything else is a crash;
- a request the predicate refuses must be refused (``corrupted_accepted``); one it accepts must
  be accepted with the same normalised args (``mismatch`` otherwise).

End to end, the same requests go over a socket inside frames, with empty, truncated and
oversized length prefixes among them; every answer must match the predicate, the handler must
see exactly the accepted requests, and the server must still answer at the end.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import random
import socket
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import msgpack

from movexd.control.protocol import HEADER, MAX_REQUEST_BYTES, decode
from movexd.control.schema import SchemaError, validate_request

# The documented API, restated: op -> {arg: (kind, required)}.
_MODES = ("off", "zero", "wop", "phi")
_API: dict[str, dict[str, tuple[str, bool]]] = {
    "status": {}, "arm": {}, "disarm": {}, "clear": {}, "faults": {}, "calibrate": {},
    "mode": {"mode": ("mode", True)},
    "loa": {"percent": ("loa", True)},
    "mass": {"kg": ("mass", True)},
    "telemetry": {"max": ("count", False), "since_ns": ("since", False)},
    "test_torque": {"joint": ("joint", True), "torque_nm": ("test_nm", True),
                    "seconds": ("test_s", True)},
}
_JOINTS = ("left", "right")
# test_torque: a nonzero torque within ±2 N·m, for more than 0 and at most 1 s.
_TEST_NM, _TEST_S = 2.0, 1.0
_RANGES = {"loa": (0.0, 100.0), "mass": (20.0, 150.0)}
_MAX_ARGS = 8


def _real(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _arg_ok(kind: str, v: Any) -> tuple[bool, Any]:
    if kind == "mode":
        return isinstance(v, str) and v in _MODES, v
    if kind in _RANGES:
        lo, hi = _RANGES[kind]
        # exact comparison (Python compares int and float exactly, so no float() overflow)
        ok = _real(v) and not (isinstance(v, float) and math.isnan(v)) and lo <= v <= hi
        return ok, float(v) if ok else None
    if kind == "count":
        return isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 2000, v
    if kind == "joint":
        return isinstance(v, str) and v in _JOINTS, v
    if kind in ("test_nm", "test_s"):
        real = _real(v) and not (isinstance(v, float) and math.isnan(v))
        ok = real and (-_TEST_NM <= v <= _TEST_NM and v != 0 if kind == "test_nm"
                       else 0 < v <= _TEST_S)
        return ok, float(v) if ok else None
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0, v  # since (ns)


def expected(req: Any) -> tuple[str, dict[str, Any]] | None:
    """(op, normalised args) if ``req`` is a valid request, else None."""
    if not isinstance(req, dict) or "op" not in req or not set(req) <= {"op", "args", "id"}:
        return None
    op = req["op"]
    if not isinstance(op, str) or op not in _API:
        return None
    args = req.get("args")
    args = {} if args is None else args
    if not isinstance(args, dict) or len(args) > _MAX_ARGS:
        return None
    spec = _API[op]
    if any(k not in spec for k in args):
        return None
    out = {}
    for name, (kind, required) in spec.items():
        if name not in args:
            if required:
                return None
            continue
        ok, v = _arg_ok(kind, args[name])
        if not ok:
            return None
        out[name] = v
    return op, out


# --- generators ---------------------------------------------------------------------------

_NASTY: tuple[Any, ...] = (
    math.nan, -math.nan, math.inf, -math.inf, True, False, None, 0, -0.0, 1, -1, 0.5,
    2**31, 2**53 + 1, 2**63 - 1, -(2**63), 2**64 - 1, 1e308, -1e308, 5e-324, 1.7976931348623157e308,
    "35", "", "phi ", "PHI", "ph\x00i", "\u00e9", b"35", b"phi", [],
    [1], {}, {"x": 1}, msgpack.ExtType(5, b"x"), msgpack.Timestamp(1, 2),
)
_BOUNDARY = (0, 0.0, 100, 100.0, 100.00000000000001, 99.99999999999999, -1e-300, 20, 19.999999,
             150, 150.0000001, 1, 2000, 2001, 0.0, 35.5, 70.0)
_OPS = tuple(_API)
_OP_NEAR = ("Status", "status ", " status", "stat", "", "loa\x00", "mode2", "__init__", "OPS",
            "handle", "shutdown", "é", "s" * 5000)


def _value(rng: random.Random) -> Any:
    r = rng.random()
    if r < 0.45:
        return rng.choice(_NASTY)
    if r < 0.75:
        return rng.choice(_BOUNDARY)
    if r < 0.85:
        return rng.choice(_MODES)
    if r < 0.92:
        return rng.uniform(-1e3, 1e3)
    return rng.randint(-(2**63), 2**64 - 1)


def _nested(rng: random.Random, depth: int) -> Any:
    leaf: Any = rng.choice((1, "x", None, 1.5))
    for _ in range(depth):
        leaf = [leaf] if rng.random() < 0.5 else {"k": leaf}
    return leaf


def _valid(rng: random.Random) -> dict[str, Any]:
    op = rng.choice(_OPS)
    args: dict[str, Any] = {}
    for name, (kind, required) in _API[op].items():
        if not required and rng.random() < 0.5:
            continue
        if kind == "mode":
            args[name] = rng.choice(_MODES)
        elif kind in _RANGES:
            lo, hi = _RANGES[kind]
            args[name] = rng.uniform(lo, hi) if rng.random() < 0.7 else rng.randint(int(lo),
                                                                                    int(hi))
        elif kind == "count":
            args[name] = rng.randint(1, 2000)
        elif kind == "joint":
            args[name] = rng.choice(_JOINTS)
        elif kind == "test_nm":
            args[name] = rng.choice((-1, 1)) * rng.uniform(0.01, _TEST_NM)
        elif kind == "test_s":
            args[name] = rng.uniform(0.01, _TEST_S)
        else:
            args[name] = rng.randint(0, 2**63)
    req: dict[str, Any] = {"op": op}
    if args or rng.random() < 0.5:
        req["args"] = args if args or rng.random() < 0.7 else None
    if rng.random() < 0.5:
        req["id"] = rng.choice((rng.randint(0, 2**32), "abc", None, [1], 1.5))
    return req


REQUEST_KINDS = ("valid", "bad_value", "boundary", "unknown_op", "unknown_key", "extra_key",
                 "missing", "not_a_map", "nested", "too_many_args", "bytes_keys")


def make_request(rng: random.Random, kind: str) -> Any:
    req = _valid(rng)
    args = req.get("args") if isinstance(req.get("args"), dict) else {}
    if kind in ("bad_value", "boundary"):
        keys = list(_API[req["op"]]) or ["percent"]
        args = dict(args or {})
        args[rng.choice(keys)] = _value(rng) if kind == "bad_value" else rng.choice(_BOUNDARY)
        req["args"] = args
    elif kind == "unknown_op":
        req["op"] = rng.choice(_OP_NEAR) if rng.random() < 0.7 else rng.choice(
            (1, None, True, 1.5, b"status", ["status"], {"op": "status"}))
    elif kind == "unknown_key":
        req["args"] = {**(args or {}), rng.choice(("force", "Percent", "mode ", "", "max_",
                                                   "sudo", "kg")): _value(rng)}
    elif kind == "extra_key":
        req[rng.choice(("sudo", "Op", "ARGS", "", "id2"))] = _value(rng)
    elif kind == "missing":
        if rng.random() < 0.5 or not args:
            req.pop("op")
        else:
            req["args"] = {}
    elif kind == "not_a_map":
        return rng.choice(([1, 2, 3], "status", None, 42, 1.5, True, b"\x81", [req], []))
    elif kind == "nested":
        depth = rng.choice((1, 5, 50, 500, 2000))
        where = rng.random()
        if where < 0.4:
            req["args"] = {"percent": _nested(rng, depth)}
        elif where < 0.7:
            req["args"] = _nested(rng, depth)
        else:
            return _nested(rng, depth)
    elif kind == "too_many_args":
        req["args"] = {f"a{i}": i for i in range(rng.randint(9, 40))}
    elif kind == "bytes_keys":
        return {(k.encode() if rng.random() < 0.5 else k): v for k, v in req.items()}
    return req


def _pack(obj: Any) -> bytes | None:
    try:
        return msgpack.packb(obj, use_bin_type=True)
    except (ValueError, OverflowError, TypeError):  # e.g. nesting deeper than msgpack packs
        return None


BYTE_KINDS = ("intact", "intact", "intact", "truncate", "bitflip", "bytes", "garbage", "empty")


def make_body(rng: random.Random) -> tuple[str, Any, bytes | None]:
    """(kind label, the Python request or None, the msgpack body or None for direct calls)."""
    kind = rng.choice(REQUEST_KINDS)
    req = make_request(rng, kind)
    body = _pack(req)
    how = rng.choice(BYTE_KINDS)
    if body is None:
        return kind, req, None
    if how == "truncate" and len(body) > 1:
        return kind + "/truncate", None, body[:rng.randrange(len(body))]
    if how == "bitflip":
        b = bytearray(body)
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return kind + "/bitflip", None, bytes(b)
    if how == "bytes":
        b = bytearray(body)
        b[rng.randrange(len(b))] = rng.randrange(256)
        return kind + "/byte", None, bytes(b)
    if how == "garbage":
        return "garbage", None, rng.randbytes(rng.randint(1, 64))
    if how == "empty":
        return "empty", None, b""
    return kind, req, body


@dataclass
class ControlFuzzResult:
    target: str
    inputs: int = 0
    accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    crashes: int = 0
    corrupted_accepted: int = 0
    mismatch: int = 0  # valid requests refused, or accepted with other values
    corrupt_decoded_valid: int = 0  # damaged bytes that still spell a valid request
    kinds: Counter[str] = field(default_factory=Counter)
    examples: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def fail(self, what: str) -> None:
        if len(self.examples) < 5:
            self.examples.append(what[:300])

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["rejected"] = dict(sorted(self.rejected.items()))
        d["kinds"] = dict(sorted(self.kinds.items()))
        return d


def _same(a: tuple[str, dict[str, Any]], b: tuple[str, dict[str, Any]]) -> bool:
    return a[0] == b[0] and a[1].keys() == b[1].keys() and all(
        type(a[1][k]) is type(b[1][k]) and a[1][k] == b[1][k] for k in a[1])


def judge(res: ControlFuzzResult, label: str, req: Any, body: bytes | None) -> None:
    """Decode (when bytes) and validate one input; count the outcome against the oracle."""
    res.inputs += 1
    res.kinds[label.split("/")[0]] += 1
    if body is not None:
        try:
            req = decode(body)
        except ValueError:
            res.rejected["undecodable"] += 1
            return
        except Exception as e:  # noqa: BLE001 - counting is the point
            res.crashes += 1
            res.fail(f"decode {body[:40]!r}: {e!r}")
            return
    want = expected(req)
    try:
        got = validate_request(req)
    except SchemaError as e:
        res.rejected[e.code] += 1
        if want is not None:
            res.mismatch += 1
            res.fail(f"valid request refused: {req!r:.200} ({e.code}: {e.message})")
        return
    except Exception as e:  # noqa: BLE001
        res.crashes += 1
        res.fail(f"validate {req!r:.200}: {e!r}")
        return
    res.accepted += 1
    if want is None:
        res.corrupted_accepted += 1
        res.fail(f"accepted invalid request {req!r:.200} as {got}")
    elif not _same(got, want):
        res.mismatch += 1
        res.fail(f"{req!r:.200}: validator {got}, oracle {want}")
    elif "/" in label:
        res.corrupt_decoded_valid += 1


def _direct(rng: random.Random) -> Any:
    """Requests only a Python caller can build (movexctl validates before sending)."""
    op = rng.choice(("loa", "mass", "telemetry"))
    key = {"loa": "percent", "mass": "kg", "telemetry": rng.choice(("max", "since_ns"))}[op]
    v = rng.choice((10**400, -(10**400), 2**1024, 10**20, 2**64, 1.0e308 * 10, -(2**70)))
    return {"op": op, "args": {key: v}}


def run_decoder(n: int = 100_000, seed: int = 9) -> ControlFuzzResult:
    """decode + validate_request on n seeded inputs (a few per cent direct Python calls)."""
    rng = random.Random(seed)
    res = ControlFuzzResult("control_decoder")
    t0 = time.perf_counter()
    for _ in range(n):
        if rng.random() < 0.03:
            judge(res, "direct", _direct(rng), None)
            continue
        label, req, body = make_body(rng)
        judge(res, label, req, body)
    res.seconds = time.perf_counter() - t0
    return res


# --- end to end over a Unix socket ---------------------------------------------------------

class _Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple[str, dict[str, Any]]] = []

    def handle(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        self.calls.append((op, args))
        return {"op": op}


def _serve(path: str, handler: Any) -> tuple[asyncio.AbstractEventLoop, threading.Thread, Any]:
    from movexd.control.server import ControlServer

    loop = asyncio.new_event_loop()
    server = ControlServer(path, handler, group=None, rate_per_s=1e9, burst=10**9,
                           global_rate_per_s=1e9, frame_timeout_s=2.0)
    ready = threading.Event()

    def run() -> None:
        asyncio.set_event_loop(loop)
        loop.run_until_complete(server.start())
        ready.set()
        loop.run_forever()
        loop.run_until_complete(server.close())
        loop.close()

    thread = threading.Thread(target=run, name="control-fuzz-server", daemon=True)
    thread.start()
    if not ready.wait(10):
        raise RuntimeError("control server did not start")
    return loop, thread, server


def _recv_frame(sock: socket.socket) -> dict[str, Any] | None:
    def exact(k: int) -> bytes | None:
        buf = bytearray()
        while len(buf) < k:
            chunk = sock.recv(k - len(buf))
            if not chunk:
                return None
            buf += chunk
        return bytes(buf)

    head = exact(HEADER.size)
    if head is None:
        return None
    body = exact(HEADER.unpack(head)[0])
    return None if body is None else msgpack.unpackb(body, raw=False)


def run_server(n: int = 10_000, seed: int = 10) -> ControlFuzzResult:
    """n frames to a live ControlServer; each answer judged by the oracle."""
    rng = random.Random(seed)
    res = ControlFuzzResult("control_server")
    tmp = tempfile.mkdtemp(prefix="movexd-fuzz-")
    path = os.path.join(tmp, "control.sock")
    rec = _Recorder()
    loop, thread, server = _serve(path, rec)
    expected_calls: list[tuple[str, dict[str, Any]]] = []
    sock: socket.socket | None = None
    t0 = time.perf_counter()
    try:
        for _ in range(n):
            if sock is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                sock.settimeout(5.0)
                sock.connect(path)
            res.inputs += 1
            r = rng.random()
            if r < 0.02:  # oversized length prefix: refused from the header, then closed
                res.kinds["oversized_prefix"] += 1
                sock.sendall(HEADER.pack(rng.randint(MAX_REQUEST_BYTES + 1, 2**32 - 1)))
                resp = _recv_frame(sock)
                code = (resp or {}).get("error", {}).get("code")
                if code != "too_large" or _recv_frame(sock) is not None:
                    res.crashes += 1
                    res.fail(f"oversized prefix answered {resp!r}")
                res.rejected["too_large"] += 1
                sock.close()
                sock = None
                continue
            if r < 0.04:  # truncated frame, then hang up
                res.kinds["truncated_frame"] += 1
                k = rng.randint(1, 200)
                sock.sendall(HEADER.pack(k) + rng.randbytes(rng.randrange(k)))
                sock.close()
                sock = None
                res.rejected["hangup"] += 1
                continue
            label, req, body = make_body(rng)
            if body is None:
                res.inputs -= 1  # not sendable as msgpack; the decoder campaign covers it
                continue
            if len(body) > MAX_REQUEST_BYTES:
                body = body[:MAX_REQUEST_BYTES]
                label += "/truncate"
            res.kinds[label.split("/")[0]] += 1
            try:
                obj = decode(body)
                want = expected(obj)
            except ValueError:
                want = None
            sock.sendall(HEADER.pack(len(body)) + body)
            resp = _recv_frame(sock)
            if not isinstance(resp, dict) or "ok" not in resp:
                res.crashes += 1
                res.fail(f"no answer to {body[:40]!r}: {resp!r}")
                sock.close()
                sock = None
                continue
            if resp["ok"]:
                res.accepted += 1
                if want is None:
                    res.corrupted_accepted += 1
                    res.fail(f"server accepted {body[:60]!r}")
                expected_calls.append(want or ("?", {}))
            else:
                code = resp["error"]["code"]
                res.rejected[code] += 1
                if code == "internal":
                    res.crashes += 1
                    res.fail(f"internal error for {body[:60]!r}: {resp['error']['message']}")
                elif want is not None:
                    res.mismatch += 1
                    res.fail(f"server refused valid {body[:60]!r}: {code}")
        if sock is not None:
            sock.close()
            sock = None
        # still alive and still serving
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(5.0)
            s.connect(path)
            s.sendall(HEADER.pack(len(b := msgpack.packb({"op": "status"}))) + b)
            final = _recv_frame(s)
        if not (isinstance(final, dict) and final.get("ok")):
            res.crashes += 1
            res.fail(f"server not answering at the end: {final!r}")
        else:
            expected_calls.append(("status", {}))
        if len(rec.calls) != len(expected_calls) or not all(
                _same(a, b) for a, b in zip(rec.calls, expected_calls, strict=True)):
            res.mismatch += 1
            res.fail(f"handler saw {len(rec.calls)} calls, {len(expected_calls)} expected")
    finally:
        if sock is not None:
            sock.close()
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)
        with contextlib.suppress(OSError):
            os.rmdir(tmp)
    res.seconds = time.perf_counter() - t0
    return res

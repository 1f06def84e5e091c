"""Host-side client of the motor board, the same over every link (CAN or UART transport).

    client = Stm32Client(open_link("uart:/dev/pts/3")).start()   # reader thread
    ident = client.handshake()              # checks protocol version AND schema CRC-32
    client.arm()                            # REQUEST/REPLY with token, retried every 25 ms
    counter = client.send_torque(1.0, -1.0) # never blocks on the reply
    js = client.joint_states                # latest matched L/R pair, rx stamps in monotonic ns

Two ways to run it:

- Threaded (``start()``): a reader thread takes frames off the link and publishes
  ``joint_states`` / ``status`` (atomic reference reads of immutable objects, no locks on the
  hot path); the control loop calls send_torque() and reads them.
- Caller-driven, for a cycle thread that owns the link fd in its own selector: register
  ``fileno()``, and when it is readable call ``read_available()``. It reads without blocking,
  frames and decodes every complete frame in place into preallocated state, and returns how
  many JOINT_STATE pairs completed; the latest is in ``pair`` (a ``JointPair`` updated in
  place: ``pair.rx_ns`` is when the last byte of it was read). ``Stm32Client(...,
  snapshots=False)`` skips the JointStates objects the threaded API publishes. Requests
  (``submit``) are answered when read_available() sees their REPLY; after
  ``set_external_reader()`` the blocking helpers (request, handshake, ...) wait for that
  instead of reading the link themselves.

Clocking (protocol 2.0): host-clocked (the boot default) the board answers each command with
the pair; board-clocked (``set_config(Param.STREAM_PERIOD_US, period_us)``) the board sends a
pair every period on its own timer and ``send_torque`` answers the latest pair (its
sample_counter). ``clock`` (a ``ClockSync``) maps the board's clock to ours from TIME_SYNC.
"""

from __future__ import annotations

import select
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Any

from . import codec
from .clocksync import ClockSync
from .codec import MSG, Fault, Joint, Op, Param, ResetCause, Result, State
from .crc import CRC8_TABLE
from .transport.base import Transport, TransportClosed

RETRY_INTERVAL_S = 0.025
MAX_ATTEMPTS = 8
REBOOT_DEFICIT_US = 250_000  # MCU clock back by more than this: it restarted
WRAP_WINDOW_US = 10_000_000  # a step from the last 10 s of the u32 to its first 10 s: a wrap


class ClientError(RuntimeError):
    pass


class HandshakeError(ClientError):
    """Protocol version or schema identity differ between host and firmware (or no answer)."""


class RequestError(ClientError):
    def __init__(self, message: str, op: Op, result: int | None = None, value: int = 0) -> None:
        super().__init__(message)
        self.op = op
        self.result = result
        self.value = value


class RequestTimeout(RequestError):
    """No REPLY after every retry."""


class RequestRefused(RequestError):
    """The firmware answered with a result other than OK."""


class JointPair:
    """The latest JOINT_STATE pair, preallocated and overwritten in place (no object per
    frame). Read it in the thread that calls read_available(); ``seq`` counts pairs."""

    __slots__ = ("position_l_rad", "velocity_l_rad_s", "torque_l_nm", "position_r_rad",
                 "velocity_r_rad_s", "torque_r_nm", "counter", "rx_ns", "sample_ns",
                 "cmd_sent_ns", "seq")

    def __init__(self) -> None:
        self.position_l_rad = self.velocity_l_rad_s = self.torque_l_nm = 0.0
        self.position_r_rad = self.velocity_r_rad_s = self.torque_r_nm = 0.0
        self.counter = 0  # sample_counter of the pair
        self.rx_ns = 0  # monotonic ns when the read that completed the pair returned
        self.sample_ns = 0  # host-time estimate of the sample (see Stm32Client._complete)
        self.cmd_sent_ns = 0  # host-clocked: when we sent the command it answers; else 0
        self.seq = 0  # pairs completed so far (0: none yet)


@dataclass(frozen=True, slots=True)
class JointState:
    position_rad: float
    velocity_rad_s: float
    torque_nm: float  # measured
    echo_counter: int  # the sample_counter (host-clocked: the command it answers)
    rx_ns: int


@dataclass(frozen=True, slots=True)
class JointStates:
    """One JOINT_STATE pair (same sample counter: host-clocked, the command it answers)."""

    left: JointState
    right: JointState
    echo_counter: int  # the sample_counter (host-clocked: the command it answers)
    rx_ns: int  # receipt of the later of the two frames (monotonic ns)
    cmd_sent_ns: int  # when we sent the command it answers (0: board-clocked, or not ours)


@dataclass(frozen=True, slots=True)
class Status:
    state: State
    first_fault: Fault
    active_faults: tuple[Fault, ...]
    limit_flags: int
    rx_errors: int
    counter: int
    rx_ns: int


@dataclass(frozen=True, slots=True)
class FaultEvent:
    code: Fault
    joint: int
    value: float
    mcu_time_ms: int
    rx_ns: int


@dataclass(frozen=True, slots=True)
class FirmwareIdentity:
    proto_version: tuple[int, int]
    fw_version: tuple[int, int, int]
    board_rev: int
    reset_cause: ResetCause
    schema_crc32: int | None
    build_id: int | None
    rx_ns: int


@dataclass(frozen=True, slots=True)
class Reply:
    op: int
    token: int
    result: int
    value: int
    rx_ns: int


@dataclass(frozen=True, slots=True)
class LinkHealth:
    frames_rx: int
    decode_errors: int  # bad crc8 / unknown id / length, counted by the client
    transport_bad_frames: int  # rejected below the codec (UART CRC-16, CAN error frames, ...)
    commands_sent: int
    joint_states_rx: int  # matched L/R pairs
    missed_joint_states: int  # commands whose pair never came (counter gaps)
    awaiting_states: int  # commands sent since the last one answered (>= 3: link lost)
    tx_dropped: int
    reboots_detected: int
    last_rx_ns: int


class _Pending:
    __slots__ = ("op", "token", "param", "can_id", "data", "attempts", "next_ns", "future")

    def __init__(self, op: Op, token: int, param: int, can_id: int, data: bytes) -> None:
        self.op = op
        self.token = token
        self.param = param
        self.can_id = can_id
        self.data = data
        self.attempts = 0
        self.next_ns = 0
        self.future: Future[Reply] = Future()


class Stm32Client:
    def __init__(self, transport: Transport, *,
                 protocol_version: tuple[int, int] = codec.PROTOCOL_VERSION,
                 schema_crc32: int = codec.SCHEMA_CRC32,
                 retry_interval_s: float = RETRY_INTERVAL_S, max_attempts: int = MAX_ATTEMPTS,
                 on_joint_states: Callable[[JointStates], None] | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 snapshots: bool = True) -> None:
        if max_attempts < 1 or not retry_interval_s > 0:
            raise ValueError("max_attempts must be >= 1 and retry_interval_s > 0")
        self.transport = transport
        self.protocol_version: tuple[int, int] = (int(protocol_version[0]),
                                                  int(protocol_version[1]))
        self.schema_crc32 = schema_crc32 & 0xFFFFFFFF
        self._retry_ns = int(retry_interval_s * 1e9)
        self._max_attempts = max_attempts
        self.on_joint_states = on_joint_states  # called in the receiving thread; keep it light
        self._clock = clock_ns
        self.snapshots = snapshots  # publish JointStates objects (threaded API) per pair
        self.pair = JointPair()
        self.clock = ClockSync()
        self.stream_period_us = 0  # 0 host-clocked; else the board's sample period
        self._read = getattr(transport, "read_available", None)
        self._crc8_verified = bool(getattr(transport, "crc8_verified", False))
        self._external_reader = False
        # published state (immutable objects, replaced whole)
        self.joint_states: JointStates | None = None
        self.status: Status | None = None
        self.identity: FirmwareIdentity | None = None
        self.mcu_time: tuple[int, int] | None = None  # (mcu_time_us, rx_ns) of last TIME_SYNC
        self.fault_events: deque[FaultEvent] = deque(maxlen=256)
        self.fault_events_total = 0
        self.handshake_ok = False
        self.handshake_error: str | None = None
        # counters (written by the receiving thread only)
        self._frames_rx = 0
        self._decode_errors = 0
        self._js_rx = 0
        self._missed = 0
        self._reboots = 0
        self._last_rx_ns = 0
        self._commands_sent = 0
        # hot path state
        self._counter = 0xFF
        self._sent_ns = [0] * 256
        self._sent_index = [0] * 256  # commands_sent when each counter value was last used
        self._answered_index = 0  # commands_sent index of the last command answered
        self._last_echo: int | None = None  # sample counter of the last pair
        self._half_l: tuple[int, int, int, int] | None = None  # raw (pos, vel, tau, counter)
        self._half_r: tuple[int, int, int, int] | None = None
        self._ver: tuple[tuple[int, int], tuple[int, int, int], int, ResetCause, int] | None = None
        self._schema: tuple[int, int, int] | None = None
        # requests
        self._token = 0
        self._pending: dict[tuple[int, int], _Pending] = {}
        self._req_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.closed_reason: str | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Stm32Client:
        """Start the reader thread (idempotent)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._reader, name="stm32-client-rx",
                                            daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(1.0)
        self.transport.close()
        with self._req_lock:
            for p in self._pending.values():
                if not p.future.done():
                    p.future.set_exception(RequestTimeout(f"{p.op.name}: client closed", p.op))
            self._pending.clear()

    def __enter__(self) -> Stm32Client:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _reader(self) -> None:
        try:
            while not self._stop.is_set():
                self.poll(0.0125 if self._pending else 0.1)
        except TransportClosed as e:
            if not self._stop.is_set():
                self.closed_reason = str(e)

    def fileno(self) -> int | None:
        """The fd to select on for read_available() (for python-can's virtual bus, an eventfd
        its deliveries signal); None when the link has none (then poll with a timeout)."""
        return self.transport.fileno() if self._read is not None else None

    def read_available(self) -> int:
        """Non-blocking: decode every frame the link has now into the client's state, drive
        request retries; returns the number of JOINT_STATE pairs completed (the latest in
        ``pair``). Raises TransportClosed."""
        before = self._js_rx
        if self._read is not None:
            self._read(self._on_body)
        else:  # a transport with only receive()
            rx = self.transport.receive(0.0)
            while rx is not None:
                self._on_body(rx.can_id, rx.data, 0, len(rx.data), rx.rx_ns)
                rx = self.transport.receive(0.0)
        if self._pending:
            self._service(self._clock())
        return self._js_rx - before

    def poll(self, timeout_s: float = 0.0) -> int:
        """read_available(), first waiting up to timeout_s for the link to have something.
        For callers without a selector of their own. Returns frames processed."""
        before = self._frames_rx
        if timeout_s > 0:
            fd = self.fileno()
            if fd is not None:
                try:
                    select.select([fd], [], [], timeout_s)
                except (OSError, ValueError) as e:
                    raise TransportClosed(f"{self.transport.name}: {e}") from e
            else:
                rx = self.transport.receive(timeout_s)
                if rx is not None:
                    self._on_body(rx.can_id, rx.data, 0, len(rx.data), rx.rx_ns)
        self.read_available()
        return self._frames_rx - before

    def set_external_reader(self, external: bool = True) -> None:
        """Another thread now calls read_available(): request(), handshake() and friends wait
        for it to see the replies instead of reading the link themselves."""
        self._external_reader = external

    def _reads_here(self) -> bool:
        if self._external_reader:
            return False
        return self._thread is None or not self._thread.is_alive()

    # ------------------------------------------------------------------ torque stream
    def send_torque(self, tau_l_nm: float, tau_r_nm: float, mode: int = 1) -> int:
        """Send one TORQUE_CMD (mode 1 = torque, 0 = heartbeat); returns its counter:
        host-clocked the next one, board-clocked the latest pair's sample_counter (the command
        for that sample). Raises codec.EncodeError for values the wire cannot carry."""
        c = self.pair.counter if self.stream_period_us else (self._counter + 1) & 0xFF
        data = codec.encode_torque_cmd(tau_l_nm, tau_r_nm, mode, c)
        self._counter = c
        self._sent_ns[c] = self._clock()
        self._commands_sent += 1
        self._sent_index[c] = self._commands_sent
        self.transport.send(MSG.TORQUE_CMD, data)
        return c

    def send_heartbeat(self) -> int:
        return self.send_torque(0.0, 0.0, mode=0)

    def estop(self, reason: int = codec.EstopReason.HOST_FAULT) -> None:
        self.transport.send(*codec.encode("ESTOP", {"reason": int(reason),
                                                    "counter": self._counter}))

    # ------------------------------------------------------------------ receive path
    def _on_body(self, can_id: int, buf: Any, off: int, n: int, rx_ns: int) -> None:
        """One frame, its data in buf[off:off + n] (the transport's buffer: read it now)."""
        self._frames_rx += 1
        self._last_rx_ns = rx_ns
        if can_id == _JS_L or can_id == _JS_R:
            if n != 8 or (not self._crc8_verified and (
                    _T[_T[_T[_T[_T[_T[_T[_JS_SEED[can_id] ^ buf[off]] ^ buf[off + 1]]
                                   ^ buf[off + 2]] ^ buf[off + 3]] ^ buf[off + 4]]
                          ^ buf[off + 5]] ^ buf[off + 6]] ^ 0xFF) != buf[off + 7]):
                self._decode_errors += 1
                return
            raw = _JS_UNPACK_FROM(buf, off)  # (position, velocity, torque, counter), raw
            if can_id == _JS_L:
                other = self._half_r
                if other is not None and other[3] == raw[3]:
                    self._complete(raw, other, rx_ns)
                else:
                    self._half_l = raw
            else:
                other = self._half_l
                if other is not None and other[3] == raw[3]:
                    self._complete(other, raw, rx_ns)
                else:
                    self._half_r = raw
            return
        data = buf if off == 0 and len(buf) == n else buf[off:off + n]
        try:
            self._on_message(*codec.decode(can_id, data), rx_ns)
        except ValueError:  # DecodeError, or a value outside its value table (e.g. state 7)
            self._decode_errors += 1

    def _complete(self, left: tuple[int, int, int, int], right: tuple[int, int, int, int],
                  rx_ns: int) -> None:
        """Both halves of sample ``left[3]`` are in: write them into ``pair``."""
        counter = left[3]
        self._half_l = self._half_r = None
        last = self._last_echo
        if last is not None:
            gap = (counter - last) & 0xFF
            if gap > 1:
                self._missed += gap - 1
        self._last_echo = counter
        self._js_rx += 1
        rec = self.pair
        rec.position_l_rad = left[0] * _POS_SCALE
        rec.velocity_l_rad_s = left[1] * _VEL_SCALE
        rec.torque_l_nm = left[2] * _TAU_SCALE
        rec.position_r_rad = right[0] * _POS_SCALE
        rec.velocity_r_rad_s = right[1] * _VEL_SCALE
        rec.torque_r_nm = right[2] * _TAU_SCALE
        rec.counter = counter
        rec.rx_ns = rx_ns
        rec.seq = self._js_rx
        if self.stream_period_us:
            # the board is the clock: every command so far predates this pair
            self._answered_index = self._commands_sent
            rec.cmd_sent_ns = 0
            at = self.clock.sample_host_ns(counter, self.stream_period_us)
            rec.sample_ns = rx_ns if at is None else at
        else:
            # host-clocked, the board sampled when our command arrived: date it by the send
            self._answered_index = self._sent_index[counter]
            sent = self._sent_ns[counter]
            rec.cmd_sent_ns = sent
            rec.sample_ns = sent or rx_ns
        if self.snapshots:
            pair = JointStates(
                JointState(rec.position_l_rad, rec.velocity_l_rad_s, rec.torque_l_nm, counter,
                           rx_ns),
                JointState(rec.position_r_rad, rec.velocity_r_rad_s, rec.torque_r_nm, counter,
                           rx_ns),
                counter, rx_ns, rec.cmd_sent_ns)
            self.joint_states = pair
            if self.on_joint_states is not None:
                self.on_joint_states(pair)

    def _on_message(self, name: str, s: dict[str, float | int], rx_ns: int) -> None:
        if name == "STATUS":
            self.status = Status(State(int(s["state"])), _fault(s["first_fault"]),
                                 tuple(codec.faults_from_mask(int(s["active_faults"]))),
                                 int(s["limit_flags"]), int(s["rx_errors"]), int(s["counter"]),
                                 rx_ns)
        elif name == "REPLY":
            self._on_reply(Reply(int(s["op"]), int(s["token"]), int(s["result"]),
                                 int(s["value"]), rx_ns))
        elif name == "TIME_SYNC":
            us = int(s["mcu_time_us"])
            if self.mcu_time is not None:
                # A restarted MCU's clock went back (to its few ms since boot); a u32 wrap is
                # not a restart. Our receive times cannot judge it: frames buffered while this
                # process was stopped or starved arrive late and together, so an MCU clock
                # "behind our prediction" is what any host stall looks like.
                last_us = self.mcu_time[0]
                wrapped = last_us > 0xFFFFFFFF - WRAP_WINDOW_US and us < WRAP_WINDOW_US
                if us + REBOOT_DEFICIT_US < last_us and not wrapped:
                    self._on_reboot()
            self.mcu_time = (us, rx_ns)
            self.clock.update(us, rx_ns,
                              int(s["sample_counter"]) if self.stream_period_us else None)
        elif name == "VERSION_INFO":
            cause = ResetCause(int(s["reset_cause"]))
            self._ver = ((int(s["proto_major"]), int(s["proto_minor"])),
                         (int(s["fw_major"]), int(s["fw_minor"]), int(s["fw_patch"])),
                         int(s["board_rev"]), cause, rx_ns)
            self._publish_identity()
        elif name == "SCHEMA_ID":
            self._schema = (int(s["schema_crc32"]), int(s["build_id"]), rx_ns)
            self._publish_identity()
        elif name == "FAULT_EVENT":
            # Joint(...) refuses a joint outside the DBC's 0..2 (a decode error, as for code)
            self.fault_events.append(FaultEvent(_fault(s["code"]), int(Joint(int(s["joint"]))),
                                                float(s["value"]), int(s["mcu_time_ms"]), rx_ns))
            self.fault_events_total += 1

    def _publish_identity(self) -> None:
        v = self._ver
        if v is None:
            return
        sc = self._schema
        self.identity = FirmwareIdentity(v[0], v[1], v[2], v[3], sc[0] if sc else None,
                                         sc[1] if sc else None, max(v[4], sc[2] if sc else 0))

    def _on_reboot(self) -> None:
        self._reboots += 1
        self.handshake_ok = False  # the firmware forgot our HELLO; a new handshake is needed
        self._last_echo = None  # its counter history is gone too
        self.stream_period_us = 0  # it boots host-clocked
        self.clock.reset()

    def _on_reply(self, r: Reply) -> None:
        with self._req_lock:
            p = self._pending.pop((r.op, r.token), None)
        if p is None:
            return
        if (p.param == Param.STREAM_PERIOD_US and r.result == Result.OK
                and p.op in (Op.SET_CONFIG, Op.GET_CONFIG)):
            self._set_clocking(r.value)  # here, in the reading thread, before anyone waits
        if not p.future.done():
            p.future.set_result(r)

    def _service(self, now_ns: int) -> None:
        due: list[_Pending] = []
        with self._req_lock:
            for key, p in list(self._pending.items()):
                if now_ns < p.next_ns:
                    continue
                if p.attempts >= self._max_attempts:
                    del self._pending[key]
                    p.future.set_exception(RequestTimeout(
                        f"{p.op.name}: no reply after {p.attempts} attempts "
                        f"{self._retry_ns / 1e6:.0f} ms apart on {self.transport.name}", p.op))
                    continue
                p.attempts += 1
                p.next_ns = now_ns + self._retry_ns
                due.append(p)
        for p in due:
            try:
                self.transport.send(p.can_id, p.data)
            except TransportClosed as e:
                with self._req_lock:
                    self._pending.pop((int(p.op), p.token), None)
                if not p.future.done():
                    p.future.set_exception(RequestTimeout(f"{p.op.name}: {e}", p.op))

    # ------------------------------------------------------------------ requests
    def submit(self, op: Op, param: int = 0, value: int = 0) -> Future[Reply]:
        """Send a REQUEST now and retry it every retry interval until its REPLY (a Future;
        asyncio callers can await asyncio.wrap_future(...)). Never blocks."""
        with self._req_lock:
            self._token = (self._token + 1) & 0xFF
            token = self._token
            can_id, data = codec.encode("REQUEST", {"op": int(op), "token": token,
                                                    "param": int(param), "value": int(value)})
            p = _Pending(Op(op), token, int(param), can_id, data)
            self._pending[(int(op), token)] = p
        self._service(self._clock())
        return p.future

    def request(self, op: Op, param: int = 0, value: int = 0,
                timeout_s: float | None = None) -> Reply:
        """Blocking request; returns the REPLY whatever its result. Raises RequestTimeout."""
        fut = self.submit(op, param, value)
        budget = timeout_s if timeout_s is not None else (
            self._retry_ns * (self._max_attempts + 1) / 1e9 + 0.1)
        end = time.monotonic() + budget
        threaded = not self._reads_here()
        while True:
            try:
                if threaded:
                    return fut.result(max(0.0, end - time.monotonic()))
                self.poll(0.002)
                if fut.done():
                    return fut.result()
                if time.monotonic() >= end:
                    raise FutureTimeout
            except FutureTimeout:
                with self._req_lock:
                    self._pending = {k: v for k, v in self._pending.items() if v.future is not fut}
                raise RequestTimeout(f"{Op(op).name}: no reply within {budget:.3f} s on "
                                     f"{self.transport.name}", Op(op)) from None

    def _ok(self, op: Op, param: int = 0, value: int = 0, what: str = "") -> Reply:
        r = self.request(op, param, value)
        if r.result != Result.OK:
            res = _result_name(r.result)
            raise RequestRefused(f"{op.name}{what} refused by the firmware: {res} "
                                 f"(value {r.value})", op, r.result, r.value)
        return r

    def handshake(self, timeout_s: float = 1.0) -> FirmwareIdentity:
        """HELLO; then check the firmware's protocol version and schema CRC-32 against ours.
        Raises HandshakeError naming both sides on any mismatch; arm() refuses until it passed."""
        self.handshake_ok = False
        host_v = self.protocol_version
        t0 = self._clock()
        r = self.request(Op.HELLO, value=host_v[0] << 8 | host_v[1])
        fw_v = (r.value >> 8 & 0xFF, r.value & 0xFF)
        if r.result == Result.VERSION_MISMATCH or fw_v != host_v:
            self.handshake_error = (f"protocol version mismatch: host speaks {_v(host_v)}, "
                                    f"firmware speaks {_v(fw_v)}; refusing to arm")
            raise HandshakeError(self.handshake_error)
        if r.result != Result.OK:
            self.handshake_error = f"HELLO refused: {_result_name(r.result)}"
            raise HandshakeError(self.handshake_error)
        end = time.monotonic() + timeout_s
        while True:
            ident = self.identity
            if (ident is not None and ident.schema_crc32 is not None and ident.rx_ns >= t0
                    and self._schema is not None and self._schema[2] >= t0):
                break
            if time.monotonic() >= end:
                self.handshake_error = "no VERSION/SCHEMA_ID after HELLO"
                raise HandshakeError(f"{self.handshake_error} within {timeout_s} s on "
                                     f"{self.transport.name}")
            if self._reads_here():
                self.poll(0.002)
            else:
                time.sleep(0.001)
        problems = []
        if ident.proto_version != host_v:
            problems.append(f"protocol version: host {_v(host_v)}, firmware "
                            f"{_v(ident.proto_version)}")
        if ident.schema_crc32 != self.schema_crc32:
            problems.append(f"schema CRC-32: host 0x{self.schema_crc32:08X}, firmware "
                            f"0x{ident.schema_crc32:08X}")
        if problems:
            self.handshake_error = "handshake mismatch (" + "; ".join(problems) + \
                "); refusing to arm"
            raise HandshakeError(self.handshake_error)
        self.handshake_error = None
        self.handshake_ok = True
        return ident

    def arm(self) -> None:
        if not self.handshake_ok:
            raise HandshakeError("refusing to arm: " + (self.handshake_error or
                                                        "no successful handshake yet"))
        self._ok(Op.ARM, value=codec.u32_to_i32(self.schema_crc32))

    def disarm(self) -> None:
        self._ok(Op.DISARM)

    def clear(self) -> None:
        """CLEAR a latched fault: the firmware returns to IDLE (arm again to assist)."""
        self._ok(Op.CLEAR)

    def set_config(self, param: Param, value: int) -> int:
        """Set a firmware parameter (only while not ARMED); returns the value now in force."""
        p = Param(param)
        if p == Param.NONE:
            raise ValueError("set_config: choose a parameter: " +
                             ", ".join(x.name for x in Param if x != Param.NONE))
        return self._ok(Op.SET_CONFIG, p, value, what=f" {p.name}={value}").value

    def get_config(self, param: Param) -> int:
        return self._ok(Op.GET_CONFIG, param, 0, what=f" {Param(param).name}").value

    def _set_clocking(self, period_us: int) -> None:
        """The board's REPLY to SET/GET_CONFIG STREAM_PERIOD_US says how it streams now."""
        if period_us != self.stream_period_us:
            self.stream_period_us = period_us
            self._last_echo = None  # board samples and our commands count apart
            self._half_l = self._half_r = None

    # ------------------------------------------------------------------ health
    @property
    def health(self) -> LinkHealth:
        ts = self.transport.stats
        # counted in commands, not counter values, so it cannot wrap at 256 on a dead link
        awaiting = self._commands_sent - self._answered_index
        return LinkHealth(
            frames_rx=self._frames_rx, decode_errors=self._decode_errors,
            transport_bad_frames=int(ts.get("bad_frames", 0)),
            commands_sent=self._commands_sent, joint_states_rx=self._js_rx,
            missed_joint_states=self._missed, awaiting_states=awaiting,
            tx_dropped=int(ts.get("tx_dropped", 0)), reboots_detected=self._reboots,
            last_rx_ns=self._last_rx_ns)

    def drain_fault_events(self) -> list[FaultEvent]:
        out = []
        while self.fault_events:
            out.append(self.fault_events.popleft())
        return out


_JS_L = int(MSG.JOINT_STATE_L)
_JS_R = int(MSG.JOINT_STATE_R)
_JS_SEED = {_JS_L: codec.LAYOUTS["JOINT_STATE_L"].crc_seed,
            _JS_R: codec.LAYOUTS["JOINT_STATE_R"].crc_seed}
_JS_UNPACK_FROM = codec.LAYOUTS["JOINT_STATE_L"].struct.unpack_from  # bytes 0..6, L = R
_POS_SCALE, _VEL_SCALE, _TAU_SCALE = codec.JOINT_STATE_SCALES
_T = CRC8_TABLE


def _v(v: tuple[int, int]) -> str:
    return f"{v[0]}.{v[1]}"


def _fault(x: float | int) -> Fault:
    return Fault(int(x))  # ValueError for codes outside the table: counted as a decode error


def _result_name(r: int) -> str:
    try:
        return Result(r).name
    except ValueError:
        return f"result {r}"

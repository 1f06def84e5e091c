"""Simulated 3DM-CX5-25 speaking MIP over a pseudo-terminal (or any pair of fds).

The thigh attitude comes from a gait source (firmware_protocol.sim.gait) sampled on a clock
shared with the simulated STM32, so theta_r and phi agree: gait time is
``(clock() - epoch_ns) / 1e9``. Run it in-process (``SimulatedImu``) or as a process
(``movex-sim imu`` / ``python -m movexd.imu.sim``), which prints the device path first.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import random
import select
import signal
import struct
import sys
import termios
import threading
import time
import tty
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from firmware_protocol.sim.gait import FourierGait, StillStance, TrajectorySource

from . import commands as cmd
from .attitude import (
    IDENTITY,
    Mat3,
    MountingCalibration,
    euler_to_matrix,
    matmul,
    matrix_to_quat,
    matvec,
    transpose,
)
from .fields import (
    ACK_NACK_DESC,
    BASE_CMD_SET,
    DM3_CMD_SET,
    FILTER_SET,
    REPLY_BAUD,
    REPLY_DEVICE_INFO,
    REPLY_FILTER_BASE_RATE,
    REPLY_FILTER_FORMAT,
    REPLY_IMU_BASE_RATE,
    REPLY_IMU_FORMAT,
    REPLY_STREAM_ENABLE,
    SENSOR_SET,
    DeviceInfo,
)
from .mip import StreamParser, build_field, build_packet

SIM_FIELDS: dict[int, frozenset[int]] = {
    SENSOR_SET: frozenset({0x04, 0x05, 0x07, 0x08, 0x0A, 0x0C, 0x12, 0xD5}),
    FILTER_SET: frozenset({0x03, 0x05, 0x0D, 0x0E, 0x10, 0x11, 0x13, 0x1C, 0xD5}),
}
GRAVITY_M_S2 = 9.80665
_BAUD_CONST = {
    getattr(termios, f"B{b}"): b for b in cmd.SUPPORTED_BAUDS if hasattr(termios, f"B{b}")
}


@dataclass
class Faults:
    """Fault injection; counts are packets still to affect."""

    muted: bool = False  # no output and no command replies at all (device dead)
    stream_stopped: bool = False  # streaming stops, commands still answered
    nan_packets: int = 0  # NaN in attitude and rate, valid flags still 1
    invalid_packets: int = 0  # valid flags 0, filter state 3 with the NaN flag
    corrupt_packets: int = 0  # one byte changed per packet
    dropout_prob: float = 0.0
    corrupt_prob: float = 0.0
    frozen: bool = False  # attitude and rate repeat the last values bit-for-bit (stuck filter)
    flipped: bool = False  # sensor turned 180° about the thigh axis: phi and its rate negated


# A live 3DM-CX5-25 is never bit-for-bit quiet: its gyro noise density (0.005 °/s/√Hz in its
# data sheet) is ~1.4e-3 rad/s RMS at a 500 Hz output. `movexd --sim` and `movex-sim imu`
# default to these, so that a stuck filter (identical samples) is something only a fault makes.
REALISTIC_GYRO_NOISE_RAD_S = 1.4e-3
REALISTIC_ATTITUDE_NOISE_RAD = 1e-4


@dataclass
class SimStats:
    packets_sent: int = 0
    bytes_sent: int = 0
    replies_sent: int = 0
    dropped: int = 0  # by dropout injection
    overflow_drops: int = 0  # nobody reading, or the configured output exceeds the baud
    corrupted: int = 0
    commands: int = 0
    garbled_commands: int = 0  # arrived while the host's baud differed from the device's
    last_leave_ns: int = 0


@dataclass
class _DeviceState:
    baud: int
    idle: bool = False
    formats: dict[int, list[tuple[int, int]]] = field(default_factory=dict)
    enabled: dict[int, bool] = field(default_factory=lambda: {SENSOR_SET: True, FILTER_SET: True})


class SimulatedImu:
    """A MIP device: answers commands, streams sets 0x80/0x82 from a gait source."""

    def __init__(
        self,
        gait: TrajectorySource | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
        epoch_ns: int | None = None,
        *,
        mounting: MountingCalibration | None = None,
        heading_rad: float = 0.0,
        baud: int = 115200,
        imu_base_rate_hz: int = 1000,
        filter_base_rate_hz: int = 500,
        power_on_rate_hz: int = 10,
        attitude_noise_rad: float = 0.0,
        gyro_noise_rad_s: float = 0.0,
        gyro_bias_rad_s: Sequence[float] = (0.0, 0.0, 0.0),
        dropout_prob: float = 0.0,
        corrupt_prob: float = 0.0,
        emulate_baud: bool = True,
        seed: int | None = None,
        device_info: DeviceInfo | None = None,
    ) -> None:
        if baud not in cmd.SUPPORTED_BAUDS:
            raise ValueError(f"baud {baud} not supported; choose from {cmd.SUPPORTED_BAUDS}")
        for name, p in (("dropout_prob", dropout_prob), ("corrupt_prob", corrupt_prob)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be within 0..1, got {p}")
        self.gait = gait if gait is not None else FourierGait()
        self.clock = clock
        self.epoch_ns = clock() if epoch_ns is None else epoch_ns
        self.mounting = mounting or MountingCalibration()
        self._heading = heading_rad
        self.base_rate = {SENSOR_SET: imu_base_rate_hz, FILTER_SET: filter_base_rate_hz}
        self.attitude_noise_rad = attitude_noise_rad
        self.gyro_noise_rad_s = gyro_noise_rad_s
        self.gyro_bias_rad_s = tuple(gyro_bias_rad_s)
        self.emulate_baud = emulate_baud
        self.info = device_info or DeviceInfo(
            1234, "3DM-CX5-25", "6294-4220", "SIM00001", "sim", "movex-sim"
        )
        self.faults = Faults(dropout_prob=dropout_prob, corrupt_prob=corrupt_prob)
        self.stats = SimStats()
        self._rng = random.Random(seed)
        self._last_qr: tuple[tuple[float, float, float, float], tuple[float, ...]] | None = None
        self._state = _DeviceState(baud=baud)
        if power_on_rate_hz:
            dec = max(1, filter_base_rate_hz // power_on_rate_hz)
            self._state.formats[FILTER_SET] = [(0x05, dec), (0x10, dec)]
        self._parser = StreamParser()
        self._lock = threading.Lock()  # device state and writes
        self._stop = threading.Event()
        self._wake = threading.Event()  # stream schedule changed
        self._threads: list[threading.Thread] = []
        self._rfd = self._wfd = -1
        self._slave_fd: int | None = None
        self._owned_fds: list[int] = []
        self._line_free_ns = 0
        self.path: str | None = None

    # --- lifecycle -----------------------------------------------------------------------

    def start_pty(self) -> str:
        """Serve on a new pseudo-terminal; returns the device path for the host to open."""
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo or line editing before the host configures the port
        self._slave_fd = slave
        self.path = os.ttyname(slave)
        self._owned_fds += [master, slave]
        self.start_fds(master, master)
        return self.path

    def start_fds(self, read_fd: int, write_fd: int) -> None:
        """Serve on already-open fds (e.g. one end of a socketpair)."""
        os.set_blocking(write_fd, False)
        self._rfd, self._wfd = read_fd, write_fd
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._command_loop, name="sim-imu-cmd", daemon=True),
            threading.Thread(target=self._stream_loop, name="sim-imu-stream", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        for fd in self._owned_fds:
            try:
                os.close(fd)
            except OSError:
                pass
        self._owned_fds = []

    def __enter__(self) -> SimulatedImu:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- fault injection (thread-safe: plain attribute writes) -----------------------------

    def stop_stream(self) -> None:
        self.faults.stream_stopped = True

    def resume_stream(self) -> None:
        self.faults.stream_stopped = False
        self._wake.set()

    def mute(self, muted: bool = True) -> None:
        self.faults.muted = muted
        self._wake.set()

    def inject_nan(self, packets: int = 1) -> None:
        self.faults.nan_packets += packets

    def inject_invalid(self, packets: int = 1) -> None:
        self.faults.invalid_packets += packets

    def inject_corruption(self, packets: int = 1) -> None:
        self.faults.corrupt_packets += packets

    def freeze(self, frozen: bool = True) -> None:
        """Attitude and rate stop changing (packets keep coming, timestamps advance)."""
        self.faults.frozen = frozen

    def flip(self, flipped: bool = True) -> None:
        """As if the sensor were strapped on reversed: phi and dphi change sign."""
        self.faults.flipped = flipped

    @property
    def baud(self) -> int:
        return self._state.baud

    @property
    def streaming(self) -> bool:
        s = self._state
        return not s.idle and any(s.enabled.get(k) and v for k, v in s.formats.items())

    # --- physics -------------------------------------------------------------------------

    def gait_time_s(self, t_ns: int) -> float:
        return (t_ns - self.epoch_ns) * 1e-9

    def attitude(self, t_s: float) -> tuple[Mat3, tuple[float, float, float]]:
        """(R sensor->NED, angular rate in sensor axes) at gait time t_s, noise-free."""
        g = self.gait.sample(t_s)
        phi, dphi = (-g.phi, -g.dphi) if self.faults.flipped else (g.phi, g.dphi)
        # Thigh frame in the world: heading about down, then flexion phi about the thigh's y.
        r_wt = euler_to_matrix(0.0, phi, self._heading)
        # v_world = R_wt v_thigh and v_thigh = R_ts v_sensor.
        r_ws = matmul(r_wt, self.mounting.r_thigh_from_sensor)
        omega_s = matvec(transpose(self.mounting.r_thigh_from_sensor), (0.0, dphi, 0.0))
        return r_ws, omega_s

    def _noisy(self, t_s: float) -> tuple[tuple[float, float, float, float], tuple[float, ...]]:
        if self.faults.frozen and self._last_qr is not None:
            return self._last_qr
        self._last_qr = qr = self._fresh(t_s)
        return qr

    def _fresh(self, t_s: float) -> tuple[tuple[float, float, float, float], tuple[float, ...]]:
        r_ws, omega = self.attitude(t_s)
        if self.attitude_noise_rad:
            n = self.attitude_noise_rad
            rng = self._rng
            small = euler_to_matrix(rng.gauss(0, n), rng.gauss(0, n), rng.gauss(0, n))
            r_ws = matmul(r_ws, small)
        q = matrix_to_quat(r_ws)
        rate = tuple(
            w + b + (self._rng.gauss(0, self.gyro_noise_rad_s) if self.gyro_noise_rad_s else 0.0)
            for w, b in zip(omega, self.gyro_bias_rad_s, strict=True)
        )
        return q, rate

    def _data_fields(self, dset: int, descs: Sequence[int], t_s: float, leave_ns: int) -> bytes:
        q, rate = self._noisy(t_s)
        r_ws = _quat_matrix(q)
        f = self.faults
        valid = 1
        state, flags = 2, 0
        if f.nan_packets > 0:
            f.nan_packets -= 1
            q = (math.nan,) * 4
            rate = (math.nan,) * 3
        elif f.invalid_packets > 0:
            f.invalid_packets -= 1
            valid, state, flags = 0, 3, 0x0080
        # NED down in sensor axes; an accelerometer at rest reads -1 g along it.
        down_s = (r_ws[2][0], r_ws[2][1], r_ws[2][2])
        out = []
        for d in descs:
            if dset == SENSOR_SET:
                if d == 0x04:
                    data = struct.pack(">3f", *(-v for v in down_s))
                elif d == 0x05:
                    data = struct.pack(">3f", *rate)
                elif d == 0x07:
                    dt = 1.0 / self.base_rate[SENSOR_SET]
                    data = struct.pack(">3f", *(w * dt for w in rate))
                elif d == 0x08:
                    dt = 1.0 / self.base_rate[SENSOR_SET]
                    data = struct.pack(">3f", *(-v * dt for v in down_s))
                elif d == 0x0A:
                    data = struct.pack(">4f", *q)
                elif d == 0x0C:
                    data = struct.pack(">3f", *_matrix_euler(r_ws))
                elif d == 0x12:
                    data = struct.pack(">dHH", t_s, 0, 0)
                else:  # 0xD5
                    data = struct.pack(">Q", leave_ns)
            else:
                if d == 0x03:
                    data = struct.pack(">4fH", *q, valid)
                elif d == 0x05:
                    data = struct.pack(">3fH", *_matrix_euler(r_ws), valid)
                elif d == 0x0E:
                    data = struct.pack(">3fH", *rate, valid)
                elif d in (0x0D,):
                    data = struct.pack(">3fH", 0.0, 0.0, 0.0, valid)
                elif d == 0x1C:
                    data = struct.pack(">3fH", *(-v * GRAVITY_M_S2 for v in down_s), valid)
                elif d == 0x13:
                    data = struct.pack(">3fH", *(v * GRAVITY_M_S2 for v in down_s), valid)
                elif d == 0x10:
                    data = struct.pack(">HHH", state, 1, flags)
                elif d == 0x11:
                    data = struct.pack(">dHH", t_s, 0, 1)
                else:  # 0xD5
                    data = struct.pack(">Q", leave_ns)
            out.append(build_field(d, data))
        return b"".join(out)

    # --- command handling ------------------------------------------------------------------

    def _client_baud(self) -> int | None:
        if self._slave_fd is None:
            return None
        try:
            speed = termios.tcgetattr(self._slave_fd)[5]
        except (termios.error, OSError):
            return None
        return _BAUD_CONST.get(speed)

    def _command_loop(self) -> None:
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self._rfd], [], [], 0.05)
                if not r:
                    continue
                chunk = os.read(self._rfd, 4096)
            except OSError:
                # EIO on a pty master while no host holds the slave; wait and retry.
                time.sleep(0.02)
                continue
            if not chunk:
                time.sleep(0.02)
                continue
            client = self._client_baud()
            if client is not None and client != self._state.baud:
                self.stats.garbled_commands += 1
                continue
            for packet in self._parser.feed(chunk):
                if self.faults.muted:
                    continue
                reply = self.handle_command(packet.descriptor_set, packet.fields)
                if reply:
                    self._write(reply, count_as_reply=True)

    def handle_command(self, dset: int, fields: Sequence[tuple[int, bytes]]) -> bytes | None:
        """Reply packet (bytes) for a command packet; updates device state. Pure of I/O."""
        if dset not in (BASE_CMD_SET, DM3_CMD_SET, 0x0D):
            return None
        out: list[bytes] = []
        after: list[Callable[[], None]] = []
        with self._lock:
            for desc, data in fields:
                self.stats.commands += 1
                code, reply = self._execute(dset, desc, data, after)
                out.append(build_field(ACK_NACK_DESC, bytes((desc, code))))
                out.extend(reply)
        self._wake.set()
        packet = build_packet(dset, out)
        if after:
            # e.g. a baud change applies after the ACK has gone out at the old baud.
            def later() -> None:
                time.sleep(0.25)
                for fn in after:
                    fn()

            threading.Thread(target=later, daemon=True).start()
        return packet

    def _execute(
        self, dset: int, desc: int, data: bytes, after: list[Callable[[], None]]
    ) -> tuple[int, list[bytes]]:
        s = self._state
        bad: tuple[int, list[bytes]] = (0x03, [])
        if dset == BASE_CMD_SET:
            if desc == cmd.PING:
                return 0, []
            if desc == cmd.IDLE:
                s.idle = True
                return 0, []
            if desc == cmd.RESUME:
                s.idle = False
                return 0, []
            if desc == cmd.DEVICE_INFO:
                return 0, [build_field(REPLY_DEVICE_INFO, self.info.to_bytes())]
            return 0x01, []
        if dset != DM3_CMD_SET:
            return 0x01, []
        if desc in (cmd.IMU_BASE_RATE, cmd.FILTER_BASE_RATE):
            if data:
                return bad
            which = SENSOR_SET if desc == cmd.IMU_BASE_RATE else FILTER_SET
            reply = REPLY_IMU_BASE_RATE if which == SENSOR_SET else REPLY_FILTER_BASE_RATE
            return 0, [build_field(reply, struct.pack(">H", self.base_rate[which]))]
        if desc in (cmd.IMU_MESSAGE_FORMAT, cmd.FILTER_MESSAGE_FORMAT):
            which = SENSOR_SET if desc == cmd.IMU_MESSAGE_FORMAT else FILTER_SET
            if not data:
                return bad
            fn = data[0]
            if fn == cmd.FN_APPLY:
                if len(data) < 2 or len(data) != 2 + 3 * data[1]:
                    return bad
                entries = [
                    (data[2 + 3 * i], int.from_bytes(data[3 + 3 * i : 5 + 3 * i]))
                    for i in range(data[1])
                ]
                if any(d not in SIM_FIELDS[which] or dec == 0 for d, dec in entries):
                    return bad
                s.formats[which] = entries
                return 0, []
            if fn == cmd.FN_READ and len(data) == 1:
                entries = s.formats.get(which, [])
                body = bytes((len(entries),)) + b"".join(
                    struct.pack(">BH", d, dec) for d, dec in entries
                )
                reply = REPLY_IMU_FORMAT if which == SENSOR_SET else REPLY_FILTER_FORMAT
                return 0, [build_field(reply, body)]
            if fn in (cmd.FN_SAVE, cmd.FN_LOAD, cmd.FN_DEFAULT) and len(data) == 1:
                return 0, []
            return bad
        if desc == cmd.STREAM_ENABLE:
            if len(data) < 2:
                return bad
            sel = {v: k for k, v in cmd.STREAM_SELECTOR.items()}.get(data[1])
            if sel is None:
                return bad
            if data[0] == cmd.FN_APPLY and len(data) == 3 and data[2] in (0, 1):
                s.enabled[sel] = bool(data[2])
                return 0, []
            if data[0] == cmd.FN_READ and len(data) == 2:
                return 0, [build_field(REPLY_STREAM_ENABLE, bytes((data[1], int(s.enabled[sel]))))]
            return bad
        if desc == cmd.UART_BAUD:
            if data[:1] == bytes((cmd.FN_APPLY,)) and len(data) == 5:
                baud = struct.unpack(">I", data[1:])[0]
                if baud not in cmd.SUPPORTED_BAUDS:
                    return bad

                def apply() -> None:
                    with self._lock:
                        s.baud = baud

                after.append(apply)
                return 0, []
            if data == bytes((cmd.FN_READ,)):
                return 0, [build_field(REPLY_BAUD, struct.pack(">I", s.baud))]
            return bad
        if desc == cmd.DEVICE_SETTINGS:
            return (0, []) if data in (b"\x03", b"\x04", b"\x05") else bad
        return 0x01, []

    # --- streaming ------------------------------------------------------------------------

    def _write(self, data: bytes, count_as_reply: bool = False) -> bool:
        client = self._client_baud()
        if client is not None and client != self._state.baud:
            # The host listens at another baud: it would see framing garbage.
            data = bytes(self._rng.getrandbits(8) for _ in range(len(data)))
        with self._lock:
            try:
                n = os.write(self._wfd, data)
            except (BlockingIOError, OSError):
                self.stats.overflow_drops += 1
                return False
        if n < len(data):
            self.stats.overflow_drops += 1
        self.stats.bytes_sent += n
        if count_as_reply:
            self.stats.replies_sent += 1
        return True

    def _schedule(self) -> list[tuple[int, int, list[tuple[int, int]]]]:
        s = self._state
        out: list[tuple[int, int, list[tuple[int, int]]]] = []
        if s.idle or self.faults.muted or self.faults.stream_stopped:
            return out
        for dset, entries in s.formats.items():
            if entries and s.enabled.get(dset):
                out.append((dset, self.base_rate[dset], list(entries)))
        return out

    def _stream_loop(self) -> None:
        # Per set: next base tick index due. Ticks count from the epoch on the shared clock.
        next_tick: dict[int, int] = {}
        while not self._stop.is_set():
            with self._lock:
                sched = self._schedule()
            if not sched:
                next_tick.clear()
                self._wake.wait(0.05)
                self._wake.clear()
                continue
            now = self.clock()
            due: list[tuple[int, int, int, list[int]]] = []
            for dset, rate, entries in sched:
                k = next_tick.get(dset)
                if k is None or (now - self.epoch_ns) * rate // 1_000_000_000 - k > rate // 10:
                    # Start, or more than 100 ms behind (a host stall): do not burst.
                    k = (now - self.epoch_ns) * rate // 1_000_000_000 + 1
                k = _next_due(k, [dec for _, dec in entries])
                next_tick[dset] = k
                t_ns = self.epoch_ns + k * 1_000_000_000 // rate
                due.append((t_ns, dset, k, [d for d, dec in entries if k % dec == 0]))
            t_ns, dset, k, descs = min(due)
            wait = (t_ns - self.clock()) * 1e-9
            if wait > 0:
                if self._wake.wait(wait):
                    self._wake.clear()
                    continue  # schedule may have changed
            self._emit(dset, t_ns, descs)
            next_tick[dset] = k + 1

    def _emit(self, dset: int, t_ns: int, descs: list[int]) -> None:
        f = self.faults
        if f.dropout_prob and self._rng.random() < f.dropout_prob:
            self.stats.dropped += 1
            return
        size = 6 + sum(2 + _field_size(dset, d) for d in descs)
        if self.emulate_baud:
            now = self.clock()
            tx_ns = size * 10 * 1_000_000_000 // self._state.baud
            start = max(now, self._line_free_ns)
            if start - now > 100_000_000:  # output exceeds the line: the device drops it
                self.stats.overflow_drops += 1
                return
            self._line_free_ns = start + tx_ns
            wait = (self._line_free_ns - now) * 1e-9
            if wait > 0:
                time.sleep(wait)
        leave_ns = self.clock()
        packet = build_packet(
            dset, self._data_fields(dset, descs, self.gait_time_s(t_ns), leave_ns)
        )
        if f.corrupt_packets > 0 or (f.corrupt_prob and self._rng.random() < f.corrupt_prob):
            if f.corrupt_packets > 0:
                f.corrupt_packets -= 1
            b = bytearray(packet)
            i = self._rng.randrange(len(b))
            b[i] ^= 1 << self._rng.randrange(8)
            packet = bytes(b)
            self.stats.corrupted += 1
        if self._write(packet):
            self.stats.packets_sent += 1
            self.stats.last_leave_ns = leave_ns


def _next_due(k: int, decimations: list[int]) -> int:
    return min(-(-k // d) * d for d in decimations)


_SIZES = {
    (SENSOR_SET, 0x0A): 16,
    (SENSOR_SET, 0x12): 12,
    (SENSOR_SET, 0xD5): 8,
    (FILTER_SET, 0x03): 18,
    (FILTER_SET, 0x10): 6,
    (FILTER_SET, 0x11): 12,
    (FILTER_SET, 0xD5): 8,
}


def _field_size(dset: int, d: int) -> int:
    return _SIZES.get((dset, d), 12 if dset == SENSOR_SET else 14)


def _quat_matrix(q: Sequence[float]) -> Mat3:
    from .attitude import quat_to_matrix

    if not all(math.isfinite(v) for v in q):
        return IDENTITY
    return quat_to_matrix(q)


def _matrix_euler(m: Mat3) -> tuple[float, float, float]:
    pitch = math.asin(max(-1.0, min(1.0, -m[2][0])))
    roll = math.atan2(m[2][1], m[2][2])
    yaw = math.atan2(m[1][0], m[0][0])
    return roll, pitch, yaw


# --- process entry point -----------------------------------------------------------------


def _parse_mounting(text: str) -> MountingCalibration:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(
            f"--mounting {text!r}: expected FORWARD,RIGHT,DISTAL sensor axes, e.g. +x,-z,+y"
        )
    try:
        return MountingCalibration.from_axes(*parts)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _probability(text: str) -> float:
    p = float(text)
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"{text}: a probability must be within 0..1")
    return p


def build_arg_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="movex-sim imu",
        description="Simulated 3DM-CX5-25 IMU on a pseudo-terminal. Prints the device path, "
        "then serves until SIGTERM. Stdin accepts fault commands, one per line: stop, resume, "
        "mute, unmute, nan N, invalid N, corrupt N, freeze, unfreeze, flip, unflip.",
    )
    p.add_argument(
        "--baud",
        type=int,
        default=115200,
        choices=cmd.SUPPORTED_BAUDS,
        help="device baud at power-on (default 115200)",
    )
    p.add_argument(
        "--rate",
        type=int,
        default=10,
        metavar="HZ",
        help="filter streaming rate at power-on before any configuration, 0 = silent",
    )
    p.add_argument("--imu-base-rate", type=int, default=1000, metavar="HZ")
    p.add_argument("--filter-base-rate", type=int, default=500, metavar="HZ")
    p.add_argument("--stride", type=float, default=1.0, metavar="S", help="gait stride time")
    p.add_argument("--amplitude", type=float, default=1.0, help="gait amplitude scale")
    p.add_argument("--still", action="store_true", help="stand still upright (calibration)")
    p.add_argument(
        "--epoch-ns",
        type=int,
        default=None,
        help="CLOCK_MONOTONIC ns of gait time 0, to share with the simulated STM32",
    )
    p.add_argument(
        "--mounting",
        type=_parse_mounting,
        default=None,
        metavar="F,R,D",
        help="sensor axes pointing forward, right, distal (default +x,+y,+z)",
    )
    p.add_argument("--heading-deg", type=float, default=0.0)
    p.add_argument("--noise", type=float, default=REALISTIC_ATTITUDE_NOISE_RAD, metavar="RAD",
                   help="attitude noise SD (default %(default)g, a real sensor's; 0: none)")
    p.add_argument("--gyro-noise", type=float, default=REALISTIC_GYRO_NOISE_RAD_S,
                   metavar="RAD_S", help="gyro noise SD (default %(default)g; 0: none)")
    p.add_argument("--gyro-bias", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar="RAD_S")
    p.add_argument(
        "--dropout",
        type=_probability,
        default=0.0,
        metavar="P",
        help="probability of dropping each data packet",
    )
    p.add_argument(
        "--corrupt",
        type=_probability,
        default=0.0,
        metavar="P",
        help="probability of a flipped bit in each data packet",
    )
    p.add_argument(
        "--no-baud-emulation",
        action="store_true",
        help="do not pace output at the serial line's byte rate",
    )
    p.add_argument("--seed", type=int, default=None)
    return p


def _stdin_commands(sim: SimulatedImu, done: threading.Event) -> None:
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        verb, n = words[0].lower(), int(words[1]) if len(words) > 1 and words[1].isdigit() else 1
        actions: dict[str, Callable[[], None]] = {
            "stop": sim.stop_stream,
            "resume": sim.resume_stream,
            "mute": lambda: sim.mute(True),
            "unmute": lambda: sim.mute(False),
            "nan": functools.partial(sim.inject_nan, n),
            "invalid": functools.partial(sim.inject_invalid, n),
            "corrupt": functools.partial(sim.inject_corruption, n),
            "freeze": sim.freeze,
            "unfreeze": lambda: sim.freeze(False),
            "flip": sim.flip,
            "unflip": lambda: sim.flip(False),
        }
        act = actions.get(verb)
        if act is None:
            print(f"unknown command {verb!r}; expected {', '.join(actions)}", file=sys.stderr)
        else:
            act()
        if done.is_set():
            return


def main(argv: list[str] | None = None) -> int:
    args = build_arg_parser().parse_args(argv)
    gait: TrajectorySource = (
        StillStance()
        if args.still
        else FourierGait(stride_s=args.stride, amplitude_scale=args.amplitude)
    )
    sim = SimulatedImu(
        gait,
        epoch_ns=args.epoch_ns,
        mounting=args.mounting,
        heading_rad=math.radians(args.heading_deg),
        baud=args.baud,
        imu_base_rate_hz=args.imu_base_rate,
        filter_base_rate_hz=args.filter_base_rate,
        power_on_rate_hz=args.rate,
        attitude_noise_rad=args.noise,
        gyro_noise_rad_s=args.gyro_noise,
        gyro_bias_rad_s=args.gyro_bias,
        dropout_prob=args.dropout,
        corrupt_prob=args.corrupt,
        emulate_baud=not args.no_baud_emulation,
        seed=args.seed,
    )
    done = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        done.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    path = sim.start_pty()
    print(path, flush=True)
    threading.Thread(target=_stdin_commands, args=(sim, done), daemon=True).start()
    try:
        while not done.wait(0.5):
            pass
    finally:
        sim.stop()
    st = sim.stats
    print(
        f"sim imu: {st.packets_sent} packets, {st.replies_sent} replies, {st.dropped} dropped, "
        f"{st.corrupted} corrupted, {st.overflow_drops} overflow drops",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

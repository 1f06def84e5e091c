"""Configure a MIP device and start streaming (the I/O edge).

``ImuSession.open(port, ...)`` idles the device, flushes, pings, reads the base rates, sets the
message formats (decimation = base rate / rate), optionally switches baud, enables the streams
and resumes; every command has a timeout and bounded retries and every failure is an ImuError
naming the port and the step.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from . import commands as cmd
from .errors import ImuConfigError, ImuError, ImuNackError, ImuTimeoutError
from .fields import (
    BY_NAME,
    FILTER_SET,
    REPLY_FILTER_BASE_RATE,
    REPLY_IMU_BASE_RATE,
    SENSOR_SET,
    SPECS,
    DeviceInfo,
)
from .layout import PacketLayout
from .mip import StreamParser
from .reader import ImuReader, Transport
from .sample import ImuSample

# What the cycle reads (sample.py, attitude.phi_and_rate): attitude, rate, validity. Add
# "filter_timestamp" for the device's time of each sample (e.g. to compare with a trajectory).
DEFAULT_FILTER_FIELDS = (
    "filter_quaternion",
    "comp_angular_rate_rad_s",
    "filter_status",
)
BITS_PER_BYTE = 10  # 8N1
SET_NAMES = {SENSOR_SET: "IMU", FILTER_SET: "filter"}


def _resolve_fields(dset: int, fields: Sequence[str | int]) -> tuple[int, ...]:
    out = []
    for f in fields:
        if isinstance(f, int):
            key = (dset, f)
        else:
            spec = BY_NAME.get(f)
            key = (spec.descriptor_set, spec.descriptor) if spec else (dset, -1)
            if spec is None and f.startswith("shared_"):
                key = next(
                    (k for k, s in SPECS.items() if k[0] == dset and s.name == f[7:]), (dset, -1)
                )
        if key not in SPECS or key[0] != dset:
            allowed = sorted(s.name for k, s in SPECS.items() if k[0] == dset and k[1] < 0xD0)
            raise ImuConfigError(
                f"{SET_NAMES[dset]} field {f!r} is not a known field of set 0x{dset:02X}; "
                f"allowed: {', '.join(allowed)} (or shared_<name> for 0xD0-0xD8)"
            )
        out.append(key[1])
    if len(set(out)) != len(out):
        raise ImuConfigError(f"{SET_NAMES[dset]} fields list a field twice: {list(fields)}")
    return tuple(out)


@dataclass(frozen=True, slots=True)
class StreamPlan:
    """What to stream: per data set, descriptors and rate; checked against the line rate."""

    rates_hz: dict[int, int]
    fields: dict[int, tuple[int, ...]]
    baud: int

    def packet_bytes(self, dset: int) -> int:
        return 6 + sum(2 + SPECS[(dset, d)].size for d in self.fields[dset])

    @property
    def bits_per_s(self) -> int:
        return sum(self.packet_bytes(d) * BITS_PER_BYTE * self.rates_hz[d] for d in self.fields)


def plan_streams(
    rate_hz: int,
    baud: int,
    filter_fields: Sequence[str | int] = DEFAULT_FILTER_FIELDS,
    imu_fields: Sequence[str | int] = (),
    imu_rate_hz: int | None = None,
    max_line_use: float = 0.75,
) -> StreamPlan:
    """Validate a stream configuration (pure). Raises ImuConfigError saying what to change."""
    if baud not in cmd.SUPPORTED_BAUDS:
        raise ImuConfigError(f"baud {baud} is not supported; choose from {cmd.SUPPORTED_BAUDS}")
    fields: dict[int, tuple[int, ...]] = {}
    rates: dict[int, int] = {}
    if filter_fields:
        fields[FILTER_SET] = _resolve_fields(FILTER_SET, filter_fields)
        rates[FILTER_SET] = rate_hz
    if imu_fields:
        fields[SENSOR_SET] = _resolve_fields(SENSOR_SET, imu_fields)
        rates[SENSOR_SET] = imu_rate_hz if imu_rate_hz is not None else rate_hz
    if not fields:
        raise ImuConfigError("no IMU fields requested: give filter_fields and/or imu_fields")
    for dset, r in rates.items():
        if not (isinstance(r, int) and r > 0):
            raise ImuConfigError(f"{SET_NAMES[dset]} rate must be a positive integer Hz, got {r!r}")
    plan = StreamPlan(rates, fields, baud)
    need = plan.bits_per_s
    if need > max_line_use * baud:
        parts = ", ".join(
            f"{SET_NAMES[d]} {plan.packet_bytes(d)} B x {rates[d]} Hz" for d in fields
        )
        faster = [b for b in cmd.SUPPORTED_BAUDS if need <= max_line_use * b]
        hint = f"set baud >= {faster[0]}" if faster else "no baud is fast enough"
        raise ImuConfigError(
            f"IMU stream needs {need / 1000:.0f} kbit/s ({parts}), {100 * need / baud:.0f} % of "
            f"{baud} baud; at most {100 * max_line_use:.0f} % is allowed. Lower the rate, drop "
            f"fields, or {hint}"
        )
    return plan


def divisor_rates(base_rate_hz: int) -> list[int]:
    return [base_rate_hz // d for d in range(1, base_rate_hz + 1) if base_rate_hz % d == 0]


class FdTransport:
    """A Transport over a raw fd (socketpair or pipe), for in-process simulation."""

    def __init__(self, fd: int, baudrate: int = 115200, timeout_s: float = 0.01) -> None:
        self._fd = fd
        self.baudrate = baudrate
        self._timeout = timeout_s

    def fileno(self) -> int:
        return self._fd

    def read(self, size: int = 1) -> bytes:
        import select

        r, _, _ = select.select([self._fd], [], [], self._timeout)
        return os.read(self._fd, max(size, 4096)) if r else b""

    def write(self, data: bytes) -> int:
        return os.write(self._fd, data)

    def reset_input_buffer(self) -> None:
        import select

        while select.select([self._fd], [], [], 0)[0]:
            if not os.read(self._fd, 65536):
                break

    def close(self) -> None:
        try:
            os.close(self._fd)
        except OSError:
            pass


def open_serial(port: str, baud: int) -> Transport:
    import serial  # pyserial

    try:
        return serial.Serial(port, baudrate=baud, timeout=0.01, write_timeout=1.0, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as e:
        raise ImuError(f"cannot open IMU port {port} at {baud} baud: {e}") from e


class ImuSession:
    """A configured device. Use ``ImuSession.open(...)``; then ``start_reader()``."""

    def __init__(
        self,
        transport: Transport,
        port: str,
        baud: int,
        timeout_s: float = 0.2,
        retries: int = 3,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if timeout_s <= 0 or retries < 1:
            raise ImuConfigError(
                f"timeout_s must be > 0 and retries >= 1, got {timeout_s}, {retries}"
            )
        self.transport = transport
        self.port = port
        self.baud = baud
        self.timeout_s = timeout_s
        self.retries = retries
        self._clock = clock
        self._parser = StreamParser()
        self.device_info: DeviceInfo | None = None
        self.base_rates_hz: dict[int, int] = {}
        self.plan: StreamPlan | None = None
        self.reader: ImuReader | None = None

    @classmethod
    def open(
        cls,
        port: str,
        baud: int = 115200,
        rate_hz: int = 500,
        filter_fields: Sequence[str | int] = DEFAULT_FILTER_FIELDS,
        imu_fields: Sequence[str | int] = (),
        imu_rate_hz: int | None = None,
        target_baud: int | None = None,
        timeout_s: float = 0.2,
        retries: int = 3,
        max_line_use: float = 0.75,
        transport: Transport | None = None,
    ) -> ImuSession:
        """Open ``port`` at ``baud`` (the device's current baud), configure and start streaming.

        ``target_baud`` switches the device to a faster baud before streaming (not saved: the
        device returns to its saved baud at power-up). The configuration is checked before the
        port is touched.
        """
        final_baud = target_baud or baud
        plan = plan_streams(
            rate_hz, final_baud, filter_fields, imu_fields, imu_rate_hz, max_line_use
        )
        if baud not in cmd.SUPPORTED_BAUDS:
            raise ImuConfigError(f"baud {baud} is not supported; choose from {cmd.SUPPORTED_BAUDS}")
        t = transport if transport is not None else open_serial(port, baud)
        session = cls(t, port, baud, timeout_s, retries)
        try:
            session.configure(plan)
        except BaseException:
            session.close(send_idle=False)
            raise
        return session

    # --- commands --------------------------------------------------------------------------

    def command(self, c: cmd.Command, retries: int | None = None) -> cmd.Reply:
        """Send ``c`` and wait for its ACK/NACK, retrying on silence. NACK raises ImuNackError."""
        raw = c.to_bytes()
        tries = self.retries if retries is None else retries
        t = self.transport
        for _ in range(tries):
            t.write(raw)
            deadline = self._clock() + self.timeout_s
            while self._clock() < deadline:
                waiting = getattr(t, "in_waiting", 0)
                chunk = t.read(max(1, waiting))
                if not chunk:
                    continue
                for packet in self._parser.feed(chunk):
                    reply = cmd.match_reply(packet, c)
                    if reply is None:
                        continue
                    if not reply.ok:
                        raise ImuNackError(
                            f"IMU on {self.port} refused {c.name}: {reply.meaning}",
                            c.name,
                            reply.code,
                        )
                    return reply
        raise ImuTimeoutError(
            f"IMU on {self.port} did not answer {c.name} at {self.transport.baudrate} baud "
            f"({tries} tries, {self.timeout_s:g} s each); check power, wiring and the baud setting"
        )

    def _flush(self) -> None:
        self.transport.reset_input_buffer()
        self._parser.reset()

    def configure(self, plan: StreamPlan) -> None:
        # The device may be streaming: IDLE first; its ACK can be lost in the stream, so a
        # missing ACK is not fatal here — the PING after the flush is the real check.
        try:
            self.command(cmd.idle(), retries=2)
        except ImuTimeoutError:
            pass
        time.sleep(0.01)
        self._flush()
        self.command(cmd.ping())
        reply = self.command(cmd.device_info())
        data = dict(reply.fields).get(0x81)
        if data is not None and len(data) == 82:
            self.device_info = DeviceInfo.from_bytes(data)
        for dset in plan.fields:
            r = self.command(cmd.base_rate(dset))
            want = REPLY_IMU_BASE_RATE if dset == SENSOR_SET else REPLY_FILTER_BASE_RATE
            d = dict(r.fields).get(want)
            if d is None or len(d) != 2:
                raise ImuError(
                    f"IMU on {self.port} sent no {SET_NAMES[dset]} base rate in its reply"
                )
            self.base_rates_hz[dset] = int.from_bytes(d)
        for dset, descs in plan.fields.items():
            base, rate = self.base_rates_hz[dset], plan.rates_hz[dset]
            if base <= 0 or base % rate:
                raise ImuConfigError(
                    f"{SET_NAMES[dset]} rate {rate} Hz does not divide the device's "
                    f"{SET_NAMES[dset]} base rate {base} Hz; possible rates: "
                    f"{', '.join(map(str, divisor_rates(base)))}"
                )
            self.command(cmd.message_format(dset, [(d, base // rate) for d in descs]))
        if plan.baud != self.baud:
            self.command(cmd.uart_baud(plan.baud))
            time.sleep(0.3)  # the device switches about 0.25 s after its ACK
            old = self.baud
            self.transport.baudrate = plan.baud
            self.baud = plan.baud
            self._flush()
            try:
                self.command(cmd.ping())
            except ImuTimeoutError as e:
                raise ImuTimeoutError(
                    f"IMU on {self.port} did not answer PING at {plan.baud} baud after switching "
                    f"from {old}"
                ) from e
        for dset in (SENSOR_SET, FILTER_SET):
            self.command(cmd.stream_enable(dset, dset in plan.fields))
        self.command(cmd.resume())
        self.plan = plan

    # --- streaming -------------------------------------------------------------------------

    def start_reader(self, on_sample: Callable[[ImuSample], None] | None = None) -> ImuReader:
        """A reader thread publishing ImuSample objects (``latest()``)."""
        self.reader = ImuReader(self.transport, self.port, self._primary_set(), on_sample).start()
        return self.reader

    def cycle_reader(self) -> ImuReader:
        """A reader without a thread, for a cycle thread: select on ``reader.fileno()``, call
        ``reader.read_available()``; the newest sample is ``reader.state``, decoded with a
        layout precompiled for the configured fields."""
        primary = self._primary_set()
        assert self.plan is not None
        layout = PacketLayout(primary, self.plan.fields[primary])
        self.reader = ImuReader(self.transport, self.port, primary, layout=layout)
        return self.reader

    def _primary_set(self) -> int:
        if self.plan is None:
            raise ImuError(f"IMU on {self.port} is not configured")
        return FILTER_SET if FILTER_SET in self.plan.fields else SENSOR_SET

    def close(self, send_idle: bool = True) -> None:
        if self.reader is not None:
            self.reader.stop()
            self.reader = None
        if send_idle:
            try:
                self.command(cmd.idle(), retries=1)
            except ImuError:
                pass
        self.transport.close()

    def __enter__(self) -> ImuSession:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

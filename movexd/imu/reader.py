"""IMU reader: parses the stream and keeps the latest sample, never blocking.

Two ways to run it:

- Threaded (``start()``): a background thread reads and publishes ImuSample objects; consumers
  call ``latest()`` (an attribute read) and ``age_ns()`` from any thread. It does little per
  packet (one read, parse, one frozen object) because any Python work it does competes with
  the control loop for the GIL (design/timing.md).
- Caller-driven (``ImuSession.cycle_reader()``): no thread. A cycle thread selects on
  ``fileno()`` and calls ``read_available()``, which reads without blocking, decodes every
  complete packet with the session's precompiled layout (``PacketLayout``) into ``state``, an
  ``ImuState`` overwritten in place, and returns how many new samples came.
"""

from __future__ import annotations

import os
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from firmware_protocol.transport.base import read_nonblocking

from .errors import ImuError
from .fields import FILTER_SET, SENSOR_SET, DecodeCounters
from .layout import ImuState, PacketLayout
from .mip import StreamParser
from .sample import ImuSample, sample_from_packet

READ_SIZE = 4096


class Transport(Protocol):
    """What the driver needs of a serial port (pyserial's Serial fits)."""

    baudrate: int

    def read(self, size: int = 1) -> bytes: ...
    def write(self, data: bytes) -> int | None: ...
    def reset_input_buffer(self) -> None: ...
    def close(self) -> None: ...


@dataclass(frozen=True, slots=True)
class ReaderCounters:
    bytes_in: int
    packets: int  # valid packets of any set
    samples: int  # data packets published as samples
    other_packets: int  # command replies and unknown sets
    checksum_errors: int
    malformed_packets: int
    bytes_skipped: int
    unknown_fields: int
    malformed_fields: int
    unknown_sets: int


class ImuReader:
    """Reads ``transport`` in a daemon thread; ``latest()`` is the newest primary-set sample."""

    def __init__(
        self,
        transport: Transport,
        port: str = "IMU",
        primary_set: int = FILTER_SET,
        on_sample: Callable[[ImuSample], None] | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
        layout: PacketLayout | None = None,
    ) -> None:
        if layout is not None and layout.descriptor_set != primary_set:
            raise ValueError(f"layout is for set 0x{layout.descriptor_set:02X}, the primary set "
                             f"is 0x{primary_set:02X}")
        self._t = transport
        self.port = port
        self.primary_set = primary_set
        self._on_sample = on_sample
        self._clock = clock
        self._layout = layout
        self.state: ImuState = layout.state if layout is not None else ImuState()
        self._parser = StreamParser(fast=layout)
        self._fd: int | None = None
        self._dc = DecodeCounters()
        self._latest: dict[int, ImuSample | None] = {FILTER_SET: None, SENSOR_SET: None}
        self._primary: ImuSample | None = None
        self._samples = 0
        self._other = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: ImuError | None = None

    # --- consumer side (any thread, never blocks) -----------------------------------------

    def latest(self) -> ImuSample | None:
        if self._layout is not None:  # caller-driven: the state is the latest
            return self.state.snapshot() if self.state.seq else None
        return self._primary

    def latest_of(self, descriptor_set: int) -> ImuSample | None:
        return self._latest.get(descriptor_set)

    def age_ns(self, now_ns: int | None = None) -> int | None:
        """Nanoseconds since the latest primary sample was received, None if none yet."""
        if self._layout is not None:
            recv_ns = self.state.recv_ns if self.state.seq else None
        else:
            recv_ns = self._primary.recv_ns if self._primary is not None else None
        if recv_ns is None:
            return None
        return (self._clock() if now_ns is None else now_ns) - recv_ns

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def counters(self) -> ReaderCounters:
        p = self._parser.counters
        d = self._dc
        if self._layout is not None:
            lc = self._layout.counters
            d = DecodeCounters(d.unknown_fields + lc.unknown_fields,
                               d.malformed_fields + lc.malformed_fields,
                               d.unknown_sets + lc.unknown_sets)
        return ReaderCounters(
            bytes_in=p.bytes_in,
            packets=p.packets,
            samples=self._samples,
            other_packets=self._other,
            checksum_errors=p.checksum_errors,
            malformed_packets=p.malformed_packets,
            bytes_skipped=p.bytes_skipped,
            unknown_fields=d.unknown_fields,
            malformed_fields=d.malformed_fields,
            unknown_sets=d.unknown_sets,
        )

    # --- lifecycle -------------------------------------------------------------------------

    def start(self) -> ImuReader:
        if self.running:
            return self
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="imu-reader", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def __enter__(self) -> ImuReader:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- reader thread ----------------------------------------------------------------------

    def fileno(self) -> int | None:
        fileno = getattr(self._t, "fileno", None)
        return fileno() if fileno is not None else None

    def read_available(self) -> int:
        """Non-blocking: read what the port holds, decode every complete packet; returns the
        number of new primary-set samples (the newest is ``state``). Raises ImuError when the
        port is gone."""
        fd = self._fd
        if fd is None:
            fd = self.fileno()
            if fd is None:
                raise ImuError(f"IMU on {self.port}: the port has no file descriptor to read "
                               "without blocking")
            os.set_blocking(fd, False)
            self._fd = fd
        n = 0
        while True:
            try:
                chunk = read_nonblocking(fd, READ_SIZE)
            except (EOFError, OSError, ValueError) as e:
                raise ImuError(f"IMU on {self.port}: reading stopped: {e}") from e
            if chunk is None:
                return n
            n += self.feed(chunk, self._clock())
            if len(chunk) < READ_SIZE:
                return n

    def feed(self, chunk: bytes, recv_ns: int) -> int:
        """Parse one chunk; returns how many new primary-set samples it completed (the
        thread calls this; tests may call it directly)."""
        lay = self._layout
        before = lay.samples if lay is not None else 0
        n = 0
        for packet in self._parser.feed(chunk, recv_ns):
            dset = packet.descriptor_set
            if dset != FILTER_SET and dset != SENSOR_SET:
                self._other += 1
                if dset >= 0x80:
                    self._dc.unknown_sets += 1
                continue
            s = sample_from_packet(packet, recv_ns, self._dc)
            if s is None:
                continue
            self._latest[dset] = s
            if dset == self.primary_set:
                self._primary = s  # one reference store: atomic for readers
                n += 1
            self._samples += 1
            if self._on_sample is not None:
                self._on_sample(s)
        if lay is not None:
            k = lay.samples - before
            self._samples += k
            n += k
        return n

    def _run(self) -> None:
        t = self._t
        fileno = getattr(t, "fileno", None)
        fd = fileno() if fileno is not None else None
        try:
            while not self._stop.is_set():
                if fd is not None:
                    r, _, _ = select.select([fd], [], [], 0.05)
                    if not r:
                        continue
                    chunk = os.read(fd, 4096)
                    if not chunk:
                        raise OSError("end of stream (device disconnected?)")
                else:
                    waiting = getattr(t, "in_waiting", 0)
                    chunk = t.read(max(1, waiting))
                    if not chunk:
                        continue
                self.feed(chunk, self._clock())
        except (OSError, ValueError) as e:  # ValueError: select on a closed fd
            if not self._stop.is_set():
                self.error = ImuError(f"IMU on {self.port}: reading stopped: {e}")

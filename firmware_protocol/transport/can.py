"""CAN backend over any python-can bus (virtual, slcan, socketcan, ...), configured the python-can
way: ``CanTransport(interface="socketcan", channel="vcan0")`` or an already open ``bus=``.

python-can traps handled here (see the design's timing notes):
- ``virtual``: a receiver's queue that is bounded and full makes ``send()`` block forever when
  the timeout is None; an unbounded queue grows without limit when nobody reads. We open our
  virtual buses with a bounded queue and always send with a finite timeout (0 by default), so a
  stalled peer costs a counted drop, never a hung control loop or unbounded memory.
- ``slcan``: the driver sleeps 2 s after opening unless ``sleep_after_open=0`` (we default it).
  It also reads one byte per system call, too slow for 500 Hz here; ``slcan_chunked=True``
  swaps in a subclass that only reads in chunks (see slcan_chunked.py).
- ``msg.timestamp`` is wall clock: we stamp ``time.monotonic_ns()`` on receipt.

Non-blocking receive for a caller with its own selector: ``fileno()`` then
``read_available(sink)``, which drains every frame waiting and hands each to
``sink(can_id, data, 0, dlc, rx_ns)`` (``data`` is python-can's own bytearray: no copy). socketcan
and slcan have a file descriptor. ``virtual`` has none, so ``fileno()`` gives an eventfd that
each delivery to this bus signals (``VirtualWakeup``): the sender's ``put`` into our queue also
writes the eventfd, one extra system call (~1 us) in the sending thread per frame, and the
reader clears it with one read per drain.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import can

from .base import Received, TransportClosed, TransportError

FrameSink = Callable[[int, Any, int, int, int], None]

VIRTUAL_RX_QUEUE = 4096


def _usable(msg: can.Message) -> bool:
    """A classic 8-byte data frame with an 11-bit id: the only kind this protocol sends."""
    return not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd
                or msg.dlc != 8)


class VirtualWakeup:
    """An eventfd that python-can's virtual bus signals whenever it delivers to ``bus``.

    The virtual bus is a list of per-receiver ``queue.Queue`` objects, and a sender ``put``s a
    copy into each. Wrapping our queue's ``put`` (after the item is in) makes every delivery
    selectable. The reader must clear the eventfd *before* draining the queue, so a frame
    put in between signals again instead of waiting unseen.
    """

    def __init__(self, bus: can.BusABC) -> None:
        q = getattr(bus, "queue", None)
        if not isinstance(q, queue.Queue):
            raise TransportError(f"{type(bus).__name__}: no delivery queue to watch")
        self.fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self._queue = q
        self._open = [True]
        put = q.put
        fd = self.fd
        write = os.eventfd_write
        is_open = self._open

        def signalling_put(item: Any, block: bool = True, timeout: float | None = None) -> None:
            put(item, block, timeout)  # queue.Full propagates: not delivered, not signalled
            if is_open[0]:
                write(fd, 1)

        q.put = signalling_put  # type: ignore[method-assign]
        write(fd, 1)  # a frame put just before the wrap is seen by the first drain

    def drain(self) -> list[can.Message]:
        """Clear the eventfd, then take what the queue holds (a frame put after the clear
        signals again). Straight from the queue: python-can's recv() costs ~3 us a frame in
        filtering and debug logging, and this bus has neither filters nor anything to log."""
        try:
            os.eventfd_read(self.fd)
        except BlockingIOError:
            pass
        q = self._queue
        get = q.get_nowait
        return [get() for _ in range(q.qsize())]  # we are the only consumer: all there

    def close(self) -> None:
        """Stop signalling first: a closed fd's number may be reused by another file."""
        if self._open[0]:
            self._open[0] = False
            del self._queue.put  # the queue's own put again
            os.close(self.fd)


class CanTransport:
    """Classic 8-byte, 11-bit-id frames on a python-can bus."""

    crc8_verified = False  # CAN's own CRC only: the client checks the end-to-end crc8

    def __init__(self, bus: can.BusABC | None = None, *, interface: str = "virtual",
                 channel: str | None = "movex", bitrate: int | None = 1_000_000,
                 send_timeout_s: float = 0.0, slcan_chunked: bool = False,
                 **bus_kwargs: Any) -> None:
        if bus is None:
            kwargs = dict(bus_kwargs)
            if interface == "virtual":
                kwargs.setdefault("rx_queue_size", VIRTUAL_RX_QUEUE)
            if interface == "slcan":
                kwargs.setdefault("sleep_after_open", 0)
            if bitrate is not None and interface != "socketcan":  # socketcan: set by `ip link`
                kwargs["bitrate"] = bitrate
            try:
                if interface == "slcan" and slcan_chunked:
                    from .slcan_chunked import ChunkedSlcanBus

                    bus = ChunkedSlcanBus(channel=channel or "", **kwargs)
                else:
                    bus = can.Bus(interface=interface, channel=channel, **kwargs)
            except (can.CanError, OSError, ValueError, ImportError) as e:
                raise TransportError(f"cannot open CAN bus interface={interface!r} "
                                     f"channel={channel!r}: {e}") from e
            self.name = f"{interface}:{channel}"
        else:
            self.name = f"{type(bus).__name__}:{getattr(bus, 'channel_info', '?')}"
        self.bus = bus
        self._send_timeout = send_timeout_s
        self._lock = threading.Lock()  # the client's tick and reader thread both send
        self._closed = False
        self._stats = {"frames_rx": 0, "frames_tx": 0, "tx_dropped": 0, "bad_frames": 0}
        self._wakeup: VirtualWakeup | None = None
        self._fd: int | None = None
        self._fd_known = False

    def send(self, can_id: int, data: bytes) -> None:
        if self._closed:
            raise TransportClosed(f"{self.name}: closed")
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
        with self._lock:
            try:
                self.bus.send(msg, timeout=self._send_timeout)
            except can.CanOperationError:
                self._stats["tx_dropped"] += 1  # a full receiver queue / tx buffer
                return
            except (can.CanError, OSError, ValueError) as e:
                raise TransportClosed(f"{self.name}: send failed: {e}") from e
        self._stats["frames_tx"] += 1

    def receive(self, timeout_s: float | None = None) -> Received | None:
        if self._closed:
            raise TransportClosed(f"{self.name}: closed")
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            msg = self._recv(timeout_s)
            if msg is None:
                return None
            rx_ns = time.monotonic_ns()
            if _usable(msg):
                self._stats["frames_rx"] += 1
                return Received(msg.arbitration_id, bytes(msg.data), rx_ns)
            self._stats["bad_frames"] += 1
            if deadline is not None:
                timeout_s = max(0.0, deadline - time.monotonic())

    def _deliver(self, msg: can.Message, sink: FrameSink, rx_ns: int) -> int:
        if not _usable(msg):
            self._stats["bad_frames"] += 1
            return 0
        sink(msg.arbitration_id, msg.data, 0, 8, rx_ns)
        return 1

    def _recv(self, timeout_s: float | None) -> can.Message | None:
        while True:
            try:
                return self.bus.recv(timeout_s)
            except (ValueError, TypeError) as e:
                if self._closed:
                    raise TransportClosed(f"{self.name}: closed") from e
                # a garbled line from a serial adapter (python-can's slcan parser raises on
                # one, e.g. after its buffer overflowed): a bad frame, not a closed link;
                # the line is consumed, so read on
                self._stats["bad_frames"] += 1
                timeout_s = 0.0
            except (can.CanError, OSError) as e:
                if self._closed:
                    raise TransportClosed(f"{self.name}: closed") from e
                raise TransportClosed(f"{self.name}: receive failed: {e}") from e

    def read_available(self, sink: FrameSink) -> int:
        """Non-blocking: hand every frame waiting to ``sink(can_id, data, 0, dlc, rx_ns)``;
        returns the frames delivered. Raises TransportClosed."""
        if self._closed:
            raise TransportClosed(f"{self.name}: closed")
        n = 0
        if self._wakeup is not None:
            msgs = self._wakeup.drain()
            rx_ns = time.monotonic_ns()
            for queued in msgs:
                n += self._deliver(queued, sink, rx_ns)
        else:
            while (msg := self._recv(0.0)) is not None:
                n += self._deliver(msg, sink, time.monotonic_ns())
        self._stats["frames_rx"] += n
        return n

    def fileno(self) -> int | None:
        """The bus's file descriptor; for ``virtual`` a delivery eventfd (set up on the first
        call, so buses nobody selects on pay nothing); None when there is neither."""
        if not self._fd_known:
            self._fd_known = True
            try:
                fd = self.bus.fileno()
            except (NotImplementedError, AttributeError, OSError, can.CanError):
                fd = None
            if not (isinstance(fd, int) and fd >= 0):
                fd = None
                from can.interfaces.virtual import VirtualBus

                if isinstance(self.bus, VirtualBus):
                    self._wakeup = VirtualWakeup(self.bus)
                    fd = self._wakeup.fd
            self._fd = fd
        return self._fd

    @property
    def stats(self) -> dict[str, int]:
        return dict(self._stats)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self.bus.shutdown()
            except (can.CanError, OSError):
                pass
            if self._wakeup is not None:
                self._wakeup.close()

"""An emulated serial CAN adapter (LAWICEL / slcan ASCII protocol) in front of the simulated STM32.

The simulator serves one end of a pty as if it were a USB-serial CAN adapter with the board on
its bus, so python-can's real ``slcan`` driver in another process can talk to it and the CAN code
path crosses a process boundary on a machine without SocketCAN.

Understood commands (each ends with CR): ``O`` open, ``L`` listen-only open, ``C`` close,
``S0``..``S8`` bit rate, ``sxxyy`` BTR, ``V``/``v`` version, ``N`` serial number, ``F`` status
flags, ``Z0``/``Z1`` timestamps (accepted, not used), ``tIIIL<data>`` standard data frame,
empty line. Replies are CR for OK and BEL for errors; frames to the host are ``tIIIL<data>CR``.
Transmit commands get no ``z`` acknowledgement (python-can ignores it; it would only add bytes).
Frames flow only while the channel is open, as on a real adapter.
"""

from __future__ import annotations

import os
import select
import threading
import time
from collections import deque

from ..transport.base import FdReceiver, Received, TransportClosed

OK = b"\r"
ERR = b"\a"
_HEX = set(b"0123456789abcdefABCDEF")


class SlcanAdapterTransport(FdReceiver):
    """The adapter side of an slcan link on a byte stream (e.g. a pty master), as a Transport
    for the simulator: receive() yields frames the host transmitted, send() puts frames from the
    board onto the host's line."""

    def __init__(self, fd: int, *, name: str = "slcan-adapter", owner: object = None) -> None:
        self.fd = fd
        self.name = name
        self._owner = owner
        self._buf = bytearray()
        self._pending: deque[Received] = deque()
        self._lock = threading.Lock()
        self.is_open = False
        self.bitrate_code: str | None = None
        self._closed = False
        self._stats = {"frames_rx": 0, "frames_tx": 0, "tx_dropped": 0, "bad_frames": 0,
                       "commands": 0, "dropped_closed": 0}
        os.set_blocking(fd, False)

    # host -> adapter ---------------------------------------------------------------------
    def _handle_line(self, line: bytes, rx_ns: int) -> bytes:
        self._stats["commands"] += 1
        if not line:
            return OK
        c = line[:1]
        if c == b"t":
            try:
                can_id = int(line[1:4], 16)
                dlc = int(line[4:5])
                data = bytes.fromhex(line[5:5 + 2 * dlc].decode("ascii"))
            except (ValueError, UnicodeDecodeError):
                self._stats["bad_frames"] += 1
                return ERR
            if len(data) != dlc or len(line) != 5 + 2 * dlc or not set(line[1:]) <= _HEX:
                self._stats["bad_frames"] += 1
                return ERR
            if not self.is_open:
                self._stats["dropped_closed"] += 1
                return ERR
            self._pending.append(Received(can_id, data, rx_ns))
            self._stats["frames_rx"] += 1
            return b""
        if c in (b"T", b"r", b"R", b"d", b"D", b"b", b"B"):
            self._stats["bad_frames"] += 1  # extended / remote / FD: not on this bus
            return ERR
        if c in (b"O", b"L"):
            self.is_open = True
            return OK
        if c == b"C":
            self.is_open = False
            return OK
        if c == b"S" and line[1:2] in b"012345678" and len(line) == 2:
            self.bitrate_code = line.decode()
            return OK
        if c == b"s" or c == b"Z" or c == b"M" or c == b"m":
            return OK
        if c in (b"V", b"v"):
            return b"V1013\r"
        if c == b"N":
            return b"NMVX1\r"
        if c == b"F":
            return b"F00\r"
        return ERR

    def _read_available(self) -> None:
        try:
            chunk = os.read(self.fd, 4096)
        except BlockingIOError:
            return
        except OSError as e:
            raise TransportClosed(f"{self.name}: {e}") from e
        if not chunk:
            raise TransportClosed(f"{self.name}: end of stream")
        rx_ns = time.monotonic_ns()
        self._buf += chunk
        replies = bytearray()
        while True:
            i = self._buf.find(b"\r")
            if i < 0:
                if len(self._buf) > 64:  # no command is this long: garbage
                    self._buf.clear()
                break
            line = bytes(self._buf[:i]).strip(b"\n")
            del self._buf[:i + 1]
            replies += self._handle_line(line, rx_ns)
        if replies:
            self._write(bytes(replies))

    # adapter -> host ---------------------------------------------------------------------
    def send(self, can_id: int, data: bytes) -> None:
        if self._closed:
            raise TransportClosed(f"{self.name}: closed")
        if not self.is_open:
            self._stats["dropped_closed"] += 1
            return
        line = b"t%03X%d%s\r" % (can_id, len(data), data.hex().upper().encode())
        if self._write(line):
            self._stats["frames_tx"] += 1

    def _write(self, payload: bytes) -> bool:
        with self._lock:
            view = memoryview(payload)
            while view:
                try:
                    view = view[os.write(self.fd, view):]
                except BlockingIOError:
                    if len(view) == len(payload) or not select.select([], [self.fd], [], 0.002)[1]:
                        self._stats["tx_dropped"] += 1
                        return False
                except OSError as e:
                    raise TransportClosed(f"{self.name}: write failed: {e}") from e
        return True

    def fileno(self) -> int | None:
        return self.fd

    @property
    def stats(self) -> dict[str, int]:
        return dict(self._stats)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                os.close(self.fd)
            except OSError:
                pass

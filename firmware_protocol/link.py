"""Link specifications: one string names a transport, as in configs and on command lines.

    uart:/dev/ttyAMA0@1000000    UART via pyserial (baud default 1000000)
    virtual:movex                python-can virtual bus (in-process loopback)
    socketcan:vcan0              python-can socketcan
    slcan:/dev/ttyACM0           python-can slcan (serial CAN adapter; sleep_after_open=0)
    INTERFACE:CHANNEL            any other python-can interface

Extra python-can keyword arguments can be passed to ``open_link`` (e.g. ``bitrate``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .transport.base import Transport

DEFAULT_UART_BAUD = 1_000_000


class LinkSpecError(ValueError):
    pass


@dataclass(frozen=True)
class LinkSpec:
    kind: str  # "uart" or "can"
    interface: str  # "uart" or the python-can interface name
    channel: str
    baudrate: int = DEFAULT_UART_BAUD

    def __str__(self) -> str:
        if self.kind == "uart":
            return f"uart:{self.channel}@{self.baudrate}"
        return f"{self.interface}:{self.channel}"


def parse_link(spec: str) -> LinkSpec:
    """Parse 'uart:PORT[@BAUD]' or 'INTERFACE:CHANNEL' (python-can); raises LinkSpecError."""
    head, sep, rest = spec.partition(":")
    if not head or (not sep and head != "virtual"):
        raise LinkSpecError(f"link {spec!r}: expected 'uart:PORT[@BAUD]' or "
                            f"'INTERFACE:CHANNEL' (e.g. virtual:movex, socketcan:vcan0, "
                            f"slcan:/dev/ttyACM0)")
    if head == "uart":
        port, _, baud = rest.partition("@")
        if not port:
            raise LinkSpecError(f"link {spec!r}: missing serial port after 'uart:'")
        try:
            rate = int(baud) if baud else DEFAULT_UART_BAUD
        except ValueError:
            raise LinkSpecError(f"link {spec!r}: baud {baud!r} is not an integer") from None
        if rate <= 0:
            raise LinkSpecError(f"link {spec!r}: baud must be positive, got {rate}")
        return LinkSpec("uart", "uart", port, rate)
    if not rest and head != "virtual":
        raise LinkSpecError(f"link {spec!r}: missing channel after '{head}:'")
    return LinkSpec("can", head, rest or "movex")


def open_link(spec: str | LinkSpec, **can_kwargs: Any) -> Transport:
    """Open the transport a link spec names."""
    ls = parse_link(spec) if isinstance(spec, str) else spec
    if ls.kind == "uart":
        from .transport.uart import UartTransport

        return UartTransport.open(ls.channel, ls.baudrate)
    from .transport.can import CanTransport

    return CanTransport(interface=ls.interface, channel=ls.channel, **can_kwargs)

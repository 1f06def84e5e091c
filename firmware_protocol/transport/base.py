"""The transport interface shared by the CAN and UART backends."""

from __future__ import annotations

from typing import NamedTuple, Protocol


class Received(NamedTuple):
    can_id: int
    data: bytes
    rx_ns: int  # time.monotonic_ns() when the frame was taken off the link


class TransportError(RuntimeError):
    """A link could not be opened or used (the message names the link and the cause)."""


class TransportClosed(TransportError):
    """The link is gone (closed locally, or the peer hung up)."""


class Transport(Protocol):
    name: str

    def send(self, can_id: int, data: bytes) -> None: ...

    def receive(self, timeout_s: float | None = None) -> Received | None: ...

    def fileno(self) -> int | None: ...

    @property
    def stats(self) -> dict[str, int]: ...

    def close(self) -> None: ...

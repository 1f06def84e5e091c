"""MIP commands the driver sends (builders, pure) and how to read their replies."""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from .fields import (
    ACK_NACK_DESC,
    BASE_CMD_SET,
    DM3_CMD_SET,
    FILTER_SET,
    NACK_MEANING,
    SENSOR_SET,
)
from .mip import Packet, build_field, build_packet

# Function selectors of settings commands.
FN_APPLY, FN_READ, FN_SAVE, FN_LOAD, FN_DEFAULT = 1, 2, 3, 4, 5

# Command descriptors.
PING, IDLE, DEVICE_INFO, RESUME = 0x01, 0x02, 0x03, 0x06
IMU_BASE_RATE, FILTER_BASE_RATE = 0x06, 0x0B
IMU_MESSAGE_FORMAT, FILTER_MESSAGE_FORMAT = 0x08, 0x0A
STREAM_ENABLE = 0x11
DEVICE_SETTINGS = 0x30
UART_BAUD = 0x40

# On 5-series devices the stream selector is 1 (IMU) / 3 (filter), not the data set.
STREAM_SELECTOR = {SENSOR_SET: 0x01, FILTER_SET: 0x03}
FORMAT_COMMAND = {SENSOR_SET: IMU_MESSAGE_FORMAT, FILTER_SET: FILTER_MESSAGE_FORMAT}
BASE_RATE_COMMAND = {SENSOR_SET: IMU_BASE_RATE, FILTER_SET: FILTER_BASE_RATE}

SUPPORTED_BAUDS = (9600, 19200, 115200, 230400, 460800, 921600)

COMMAND_NAMES: dict[tuple[int, int], str] = {
    (BASE_CMD_SET, PING): "PING",
    (BASE_CMD_SET, IDLE): "IDLE",
    (BASE_CMD_SET, DEVICE_INFO): "device info",
    (BASE_CMD_SET, RESUME): "RESUME",
    (DM3_CMD_SET, IMU_BASE_RATE): "IMU base rate",
    (DM3_CMD_SET, FILTER_BASE_RATE): "filter base rate",
    (DM3_CMD_SET, IMU_MESSAGE_FORMAT): "IMU message format",
    (DM3_CMD_SET, FILTER_MESSAGE_FORMAT): "filter message format",
    (DM3_CMD_SET, STREAM_ENABLE): "stream enable",
    (DM3_CMD_SET, DEVICE_SETTINGS): "save settings",
    (DM3_CMD_SET, UART_BAUD): "baud rate",
}


@dataclass(frozen=True, slots=True)
class Command:
    descriptor_set: int
    descriptor: int
    data: bytes = b""

    @property
    def name(self) -> str:
        return COMMAND_NAMES.get(
            (self.descriptor_set, self.descriptor),
            f"command 0x{self.descriptor_set:02X},0x{self.descriptor:02X}",
        )

    def to_bytes(self) -> bytes:
        return build_packet(self.descriptor_set, build_field(self.descriptor, self.data))


def ping() -> Command:
    return Command(BASE_CMD_SET, PING)


def idle() -> Command:
    return Command(BASE_CMD_SET, IDLE)


def device_info() -> Command:
    return Command(BASE_CMD_SET, DEVICE_INFO)


def resume() -> Command:
    return Command(BASE_CMD_SET, RESUME)


def base_rate(descriptor_set: int) -> Command:
    return Command(DM3_CMD_SET, BASE_RATE_COMMAND[descriptor_set])


def message_format(
    descriptor_set: int, entries: Sequence[tuple[int, int]], function: int = FN_APPLY
) -> Command:
    """Set (or read, ``function=FN_READ``) which fields a data set streams, with decimations."""
    if function == FN_APPLY:
        body = bytes((FN_APPLY, len(entries))) + b"".join(
            struct.pack(">BH", d, dec) for d, dec in entries
        )
    else:
        body = bytes((function,))
    return Command(DM3_CMD_SET, FORMAT_COMMAND[descriptor_set], body)


def stream_enable(descriptor_set: int, enable: bool, function: int = FN_APPLY) -> Command:
    sel = STREAM_SELECTOR[descriptor_set]
    body = (
        bytes((function, sel, 1 if enable else 0))
        if function == FN_APPLY
        else bytes((function, sel))
    )
    return Command(DM3_CMD_SET, STREAM_ENABLE, body)


def uart_baud(baud: int, function: int = FN_APPLY) -> Command:
    body = struct.pack(">BI", FN_APPLY, baud) if function == FN_APPLY else bytes((function,))
    return Command(DM3_CMD_SET, UART_BAUD, body)


def save_settings() -> Command:
    return Command(DM3_CMD_SET, DEVICE_SETTINGS, bytes((FN_SAVE,)))


@dataclass(frozen=True, slots=True)
class Reply:
    """The device's answer to one command: ACK/NACK code and any reply fields after it."""

    code: int
    fields: tuple[tuple[int, bytes], ...]

    @property
    def ok(self) -> bool:
        return self.code == 0

    @property
    def meaning(self) -> str:
        return NACK_MEANING.get(self.code, f"error code 0x{self.code:02X}")


def match_reply(packet: Packet, command: Command) -> Reply | None:
    """The Reply in ``packet`` to ``command``, or None if the packet is about something else."""
    if packet.descriptor_set != command.descriptor_set:
        return None
    fields = packet.fields
    for i, (desc, data) in enumerate(fields):
        if desc == ACK_NACK_DESC and len(data) == 2 and data[0] == command.descriptor:
            # Reply data fields follow their ACK, up to the next ACK field.
            rest = []
            for d, v in fields[i + 1 :]:
                if d == ACK_NACK_DESC:
                    break
                rest.append((d, v))
            return Reply(data[1], tuple(rest))
    return None


def describe_command_field(descriptor_set: int, descriptor: int, data: bytes) -> dict[str, Any]:
    """A JSON-friendly view of a command field host -> device (for `movex-mip decode`)."""
    out: dict[str, Any] = {"command": COMMAND_NAMES.get((descriptor_set, descriptor), "unknown")}
    try:
        if (descriptor_set, descriptor) in (
            (DM3_CMD_SET, IMU_MESSAGE_FORMAT),
            (DM3_CMD_SET, FILTER_MESSAGE_FORMAT),
        ):
            out["function"] = data[0]
            if data[0] == FN_APPLY:
                n = data[1]
                out["entries"] = [
                    {
                        "descriptor": data[2 + 3 * i],
                        "decimation": int.from_bytes(data[3 + 3 * i : 5 + 3 * i]),
                    }
                    for i in range(n)
                ]
        elif (descriptor_set, descriptor) == (DM3_CMD_SET, STREAM_ENABLE):
            out["function"], out["selector"] = data[0], data[1]
            if data[0] == FN_APPLY:
                out["enable"] = data[2]
        elif (descriptor_set, descriptor) == (DM3_CMD_SET, UART_BAUD):
            out["function"] = data[0]
            if data[0] == FN_APPLY:
                out["baud"] = struct.unpack(">I", data[1:5])[0]
        elif data:
            out["data"] = data.hex()
    except (IndexError, struct.error):
        out["data"] = data.hex()
        out["malformed"] = True
    return out

"""movex-mip: inspect MIP traffic (captured serial bytes) and probe a device.

  movex-mip decode FILE        raw bytes from the serial port ("-" for stdin)
  movex-mip decode --hex HEX   e.g. "7565 0C02 0206 F0F7"
  movex-mip info PORT [--baud B]

decode prints one JSON object per packet, then a summary line. Non-finite floats are printed
as the strings "NaN", "Infinity", "-Infinity" so that every line is standard JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import string
import sys
from collections.abc import Iterable, Iterator
from typing import Any, BinaryIO, TextIO

from movexd.imu.commands import SUPPORTED_BAUDS, describe_command_field
from movexd.imu.fields import ACK_NACK_DESC, DecodeCounters, decode_packet
from movexd.imu.mip import Packet, StreamParser
from movexd.programs import add_version


def _jsonable(v: Any) -> Any:
    if isinstance(v, float):
        if math.isfinite(v):
            return v
        return "NaN" if math.isnan(v) else ("Infinity" if v > 0 else "-Infinity")
    if isinstance(v, tuple | list):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, bytes):
        return v.hex()
    return v


def packet_to_json(packet: Packet, counters: DecodeCounters | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"descriptor_set": packet.descriptor_set}
    if packet.descriptor_set < 0x80:
        # A command set carries host commands (descriptor < 0x80) or device replies.
        cmds = [
            describe_command_field(packet.descriptor_set, d, data)
            for d, data in packet.fields
            if d < 0x80 and d != ACK_NACK_DESC
        ]
        reply_fields = tuple((d, x) for d, x in packet.fields if d >= 0x80)
        fields, unknown = decode_packet(Packet(packet.descriptor_set, reply_fields, packet.raw))
        if cmds:
            out["commands"] = cmds
    else:
        fields, unknown = decode_packet(packet, counters)
    out["fields"] = _jsonable(fields)
    if unknown:
        out["unknown_fields"] = [{"descriptor": d, "data": x.hex()} for d, x in unknown]
    return out


def decode_stream(chunks: Iterable[bytes], out: TextIO) -> dict[str, int]:
    parser = StreamParser()
    dc = DecodeCounters()
    for chunk in chunks:
        for p in parser.feed(chunk):
            out.write(json.dumps(packet_to_json(p, dc)) + "\n")
    c = parser.counters
    summary = {
        "packets": c.packets,
        "checksum_errors": c.checksum_errors,
        "malformed_packets": c.malformed_packets,
        "bytes_skipped": c.bytes_skipped + parser.pending,
        "unknown_fields": dc.unknown_fields,
        "malformed_fields": dc.malformed_fields,
        "unknown_sets": dc.unknown_sets,
        "bytes": c.bytes_in,
    }
    out.write(json.dumps({"summary": summary}) + "\n")
    return summary


def _chunks(f: BinaryIO, size: int = 65536) -> Iterator[bytes]:
    while True:
        b = f.read(size)
        if not b:
            return
        yield b


def parse_hex(text: str) -> bytes:
    cleaned = text.replace("0x", "").replace("0X", "")
    cleaned = "".join(ch for ch in cleaned if ch not in string.whitespace + ":,-")
    bad = sorted({ch for ch in cleaned if ch not in string.hexdigits})
    if bad:
        raise ValueError(
            f"--hex: {''.join(bad)!r} is not hexadecimal (allowed: 0-9, a-f, spaces, ':', ',')"
        )
    if len(cleaned) % 2:
        raise ValueError(f"--hex: odd number of hex digits ({len(cleaned)}); bytes need two each")
    return bytes.fromhex(cleaned)


def _cmd_decode(args: argparse.Namespace) -> int:
    if args.hex is not None:
        if args.file is not None:
            print("movex-mip decode: give FILE or --hex, not both", file=sys.stderr)
            return 2
        try:
            data = parse_hex(args.hex)
        except ValueError as e:
            print(f"movex-mip decode: {e}", file=sys.stderr)
            return 2
        decode_stream([data], sys.stdout)
        return 0
    if args.file is None:
        print("movex-mip decode: give FILE ('-' for stdin) or --hex HEX", file=sys.stderr)
        return 2
    if args.file == "-":
        decode_stream(_chunks(sys.stdin.buffer), sys.stdout)
        return 0
    try:
        with open(args.file, "rb") as f:
            decode_stream(_chunks(f), sys.stdout)
    except OSError as e:
        print(f"movex-mip decode: cannot read {args.file}: {e.strerror}", file=sys.stderr)
        return 1
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from movexd.imu import commands as cmd
    from movexd.imu.errors import ImuError
    from movexd.imu.fields import FILTER_SET, SENSOR_SET, DeviceInfo
    from movexd.imu.session import ImuSession, open_serial

    try:
        t = open_serial(args.port, args.baud)
        s = ImuSession(t, args.port, args.baud, timeout_s=args.timeout)
        try:
            try:
                s.command(cmd.idle(), retries=2)
            except ImuError:
                pass
            s.transport.reset_input_buffer()
            s.command(cmd.ping())
            info = DeviceInfo.from_bytes(dict(s.command(cmd.device_info()).fields)[0x81])
            rates = {}
            for dset, key, reply in ((SENSOR_SET, "imu", 0x83), (FILTER_SET, "filter", 0x8A)):
                f = dict(s.command(cmd.base_rate(dset)).fields).get(reply)
                rates[f"{key}_base_rate_hz"] = int.from_bytes(f) if f else None
        finally:
            s.close(send_idle=False)
    except (ImuError, KeyError) as e:
        print(f"movex-mip info: {e}", file=sys.stderr)
        return 1
    out = {k: getattr(info, k) for k in DeviceInfo.__slots__} | rates
    print(json.dumps(out))
    print("device left idle; the daemon resumes streaming when it starts", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="movex-mip", description=__doc__.split("\n\n")[0])
    add_version(p)
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("decode", help="decode captured MIP bytes to JSON lines")
    d.add_argument("file", nargs="?", help="capture file, '-' for stdin")
    d.add_argument("--hex", help="decode these hex bytes instead of a file")
    d.set_defaults(func=_cmd_decode)
    i = sub.add_parser("info", help="ping a device and print its info and base rates")
    i.add_argument("port")
    i.add_argument("--baud", type=int, default=115200, choices=SUPPORTED_BAUDS)
    i.add_argument("--timeout", type=float, default=0.3, help="seconds per try")
    i.set_defaults(func=_cmd_info)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())

"""``python -m firmware_protocol {vectors,fuzz,bench,cgen,uart2candump}``."""

from __future__ import annotations

import argparse
import json
import sys


def _positive_int(text: str) -> int:
    try:
        v = int(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _version() -> str:
    from .codec import PROTOCOL_VERSION, SCHEMA_CRC32

    return (f"firmware_protocol: protocol {'.'.join(map(str, PROTOCOL_VERSION))}, "
            f"schema CRC-32 0x{SCHEMA_CRC32:08X}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m firmware_protocol",
                                 description="Movex wire protocol tools (DBC: movex.dbc)")
    ap.add_argument("--version", action="version", version=_version(),
                    help="print the protocol version and schema CRC this package speaks")
    sub = ap.add_subparsers(dest="cmd", required=True)

    f = sub.add_parser("fuzz", help="fuzz the UART frame parser and print the figures (JSON)")
    f.add_argument("--n", type=_positive_int, default=100_000,
                   help="number of corrupted frames (default 100000; 1e6 accepted)")
    f.add_argument("--seed", type=int, default=20240601)
    f.add_argument("--no-crc8", action="store_true",
                   help="parser checks CRC-16 only (shows what the CAN crc8 check adds)")

    v = sub.add_parser("vectors", help="print the golden vectors (JSON list)")
    v.add_argument("--seed", type=int, default=2)

    c = sub.add_parser("cgen", help="generate the C codec (header + source) for the firmware")
    c.add_argument("--out", required=True, help="output directory (created if missing)")
    c.add_argument("--with-test", action="store_true",
                   help="also write movex_protocol_test.c, a golden-vector test main()")

    b = sub.add_parser("bench", help="codec µs per message, encode and decode")
    b.add_argument("--number", type=_positive_int, default=2000, help="calls per timed loop")
    b.add_argument("--repeat", type=_positive_int, default=15, help="timed loops (median taken)")
    b.add_argument("--json", action="store_true", help="print JSON instead of a table")

    u = sub.add_parser("uart2candump", help="raw UART capture -> candump log lines on stdout")
    u.add_argument("file", help="raw capture file ('-' for stdin)")
    u.add_argument("--channel", default="uart0")
    u.add_argument("--period-s", type=float, default=0.002,
                   help="timestamp step per frame; raw captures carry no time (default 0.002)")
    u.add_argument("--keep-bad-crc8", action="store_true",
                   help="keep frames whose CRC-16 is good but CAN crc8 is wrong")

    args = ap.parse_args(argv)
    if args.cmd == "uart2candump":
        from .uart2candump import uart_to_candump

        try:
            raw = sys.stdin.buffer.read() if args.file == "-" else open(args.file, "rb").read()
        except OSError as e:
            print(f"uart2candump: cannot read {args.file!r}: {e.strerror}", file=sys.stderr)
            return 2
        try:
            lines, stats = uart_to_candump(raw, channel=args.channel, period_s=args.period_s,
                                           verify_can_crc8=not args.keep_bad_crc8)
        except ValueError as e:
            print(f"uart2candump: {e}", file=sys.stderr)
            return 2
        for line in lines:
            print(line)
        print("uart2candump: " + json.dumps(stats), file=sys.stderr)
        return 0
    if args.cmd == "bench":
        from .bench import format_rows, run_bench

        rows = run_bench(args.number, args.repeat)
        print(json.dumps(rows, indent=1) if args.json else format_rows(rows))
        return 0
    if args.cmd == "cgen":
        from pathlib import Path

        from .cgen import write

        for path in write(Path(args.out), with_test=args.with_test):
            print(path)
        return 0
    if args.cmd == "vectors":
        from .vectors import golden_vectors

        print(json.dumps(golden_vectors(args.seed), indent=1))
        return 0
    if args.cmd == "fuzz":
        from .fuzz import run_fuzz

        report = run_fuzz(args.n, args.seed, verify_can_crc8=not args.no_crc8)
        print(json.dumps(report, indent=2))
        return 1 if report["accepted_corrupted"] else 0
    return 2


if __name__ == "__main__":
    sys.exit(main())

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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m firmware_protocol",
                                 description="Movex wire protocol tools (DBC: movex.dbc)")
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

    args = ap.parse_args(argv)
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

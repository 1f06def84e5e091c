"""The fuzz campaign over every input parser: ``python -m movexd.fuzz [--n N] [--seed S]
[--only uart,can,...]`` (``make fuzz`` runs 1e5 per target).

Targets, each reusing its module's seeded fuzzer and oracle:

  uart            firmware_protocol.fuzz: UART FrameParser, corrupted frames among good ones
  can             firmware_protocol.fuzz_can: codec.decode + decode_joint_state/torque_cmd
  can_client      firmware_protocol.fuzz_can: Stm32Client._on_body (no thread)
  mip             movexd.imu.fuzz: MIP StreamParser (random, 1-error, framing, multi-error
                  campaigns) + field decoders, and here: ImuSample validity on hostile values
  control         movexd.control.fuzz: protocol.decode + schema.validate_request
  control_server  movexd.control.fuzz: ControlServer over a Unix socket (N/10 frames)
  files           movexd.files_fuzz: config, controller and calibration loaders on YAML/JSON
                  bombs, deep nesting, oversize and special files, and mutated shipped files
                  (N/50 files: each is written and parsed); time per input and peak RSS

One line per target: inputs, accepted, rejected by reason, crashes (must be 0), corrupted-
accepted (must be 0), time. For MIP the device's 16-bit Fletcher checksum lets a framing or
multi-byte error through with probability ~2**-16; that residual is printed as a rate against
the bound movexd.imu.fuzz documents instead of being required to be 0. Exit status 1 on any
crash, violation, or residual above its bound.
"""

from __future__ import annotations

import argparse
import math
import random
import re
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

TARGETS = ("uart", "can", "can_client", "mip", "control", "control_server", "files")


@dataclass
class TargetResult:
    target: str
    inputs: int
    accepted: int
    rejected: dict[str, int]
    crashes: int
    corrupted_accepted: int
    seconds: float
    extra: str = ""
    ok: bool = True
    examples: list[str] = field(default_factory=list)

    def line(self) -> str:
        rej = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items()) if v)
        return (f"{self.target:<14} inputs {self.inputs:>7}  accepted {self.accepted:>7}  "
                f"rejected {sum(self.rejected.values()):>7} ({rej})  crashes {self.crashes}  "
                f"corrupted-accepted {self.corrupted_accepted}"
                + (f"  {self.extra}" if self.extra else "")
                + f"  {self.seconds:.1f} s  {'ok' if self.ok else 'FAIL'}")


def _crashed(target: str, exc: BaseException, t0: float) -> TargetResult:
    return TargetResult(target, 0, 0, {}, 1, 0, time.perf_counter() - t0,
                        f"campaign aborted: {exc!r}"[:200], ok=False)


def fuzz_uart(n: int, seed: int) -> TargetResult:
    from firmware_protocol.fuzz import run_fuzz

    t0 = time.perf_counter()
    try:
        r = run_fuzz(n, seed)
    except Exception as e:  # noqa: BLE001 - a crash is a figure
        return _crashed("uart", e, t0)
    p = r["parser"]
    rejected = {"crc16": p["crc_errors"], "crc8": p["crc8_errors"], "length": p["bad_lengths"],
                "id": p["bad_ids"], "truncated": p["truncated"]}
    extra = (f"(rejections are sync candidates) intact lost {r['intact_frames_lost']}/"
             f"{r['intact_frames_sent']}, corrupted with bytes intact "
             f"{r['corrupted_but_bytes_intact_accepted']}")
    return TargetResult("uart", r["corrupted_frames"] + r["intact_frames_sent"], p["frames"],
                        rejected, 0, r["accepted_corrupted"], time.perf_counter() - t0, extra,
                        ok=r["accepted_corrupted"] == 0)


def fuzz_can(n: int, seed: int) -> TargetResult:
    from firmware_protocol.fuzz_can import run_decoder

    t0 = time.perf_counter()
    try:
        r = run_decoder(n, seed)
    except Exception as e:  # noqa: BLE001
        return _crashed("can", e, t0)
    extra = (f"mismatch {r.mismatch}, crc8 residual {r.crc_residual} "
             f"(multi-byte errors; ~1/256 expected), out-of-contract decoded "
             f"{r.out_of_contract_decoded} (refused by consumers)")
    return TargetResult("can", r.inputs, r.accepted, dict(r.rejected), r.crashes,
                        r.corrupted_accepted, r.seconds, extra,
                        ok=r.crashes == 0 and r.corrupted_accepted == 0 and r.mismatch == 0,
                        examples=r.examples)


def fuzz_can_client(n: int, seed: int) -> TargetResult:
    from firmware_protocol.fuzz_can import run_client

    t0 = time.perf_counter()
    try:
        r = run_client(n, seed)
    except Exception as e:  # noqa: BLE001
        return _crashed("can_client", e, t0)
    extra = f"crc8 residual {r.crc_residual}"
    return TargetResult("can_client", r.inputs, r.accepted, dict(r.rejected), r.crashes,
                        r.corrupted_accepted, r.seconds, extra,
                        ok=r.crashes == 0 and r.corrupted_accepted == 0, examples=r.examples)


# --- ImuSample validity on hostile field values --------------------------------------------

_NASTY_F = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, 0.0, 2.0, 1e6)


def _codes(fmt: str) -> list[str]:
    return [c for k, c in re.findall(r"(\d*)([a-zA-Z])", fmt) for _ in range(int(k or 1))]


def _field_bytes(rng: random.Random, spec: object, hostile: bool) -> bytes:
    fmt: str = spec.fmt  # type: ignore[attr-defined]
    codes = _codes(fmt)
    vals: list[float | int] = list(struct.unpack(">" + fmt, rng.randbytes(struct.calcsize(
        ">" + fmt))))
    name: str = spec.name  # type: ignore[attr-defined]
    if not hostile and name.endswith("quaternion"):
        q = [rng.gauss(0, 1) for _ in range(4)]
        norm = math.sqrt(sum(v * v for v in q)) or 1.0
        vals[:4] = [v / norm for v in q]
    for i, c in enumerate(codes):
        if c in "fd":
            if hostile and rng.random() < 0.3:
                vals[i] = rng.choice(_NASTY_F)
            elif not hostile and not name.endswith("quaternion"):
                vals[i] = rng.uniform(-10, 10)
        elif c == "H" and i == len(codes) - 1 and spec.kind == "vec_valid":  # type: ignore
            vals[i] = 1 if rng.random() < 0.9 else rng.randrange(65536)
    if name == "filter_status" and rng.random() < 0.8:
        vals[0] = 2
        vals[2] = rng.choice((0, 0, 0, 0x80, rng.randrange(65536)))
    return struct.pack(">" + fmt, *vals)


def _reason_key(reason: str) -> str:
    for needle, key in (("not finite", "nonfinite"), ("norm", "quat_norm"),
                        ("valid flag is 0", "valid_flag_0"), ("no attitude", "no_attitude"),
                        ("no angular-rate", "no_rate")):
        if needle in reason:
            return key
    return "filter_status"


def fuzz_imu_samples(n: int, seed: int) -> tuple[int, int, Counter[str], int, int, list[str]]:
    """(inputs, usable, refused by reason, crashes, violations, examples): a sample the
    controller may use (``invalid_reason() is None``) must have a finite unit quaternion or
    finite Euler angles, a finite rate, and both valid flags set."""
    from movexd.imu.fields import FILTER_SET, SENSOR_SET, SPECS
    from movexd.imu.mip import StreamParser, build_field, build_packet
    from movexd.imu.sample import sample_from_packet

    rng = random.Random(seed)
    must = {FILTER_SET: (0x03, 0x0E, 0x10), SENSOR_SET: (0x0A, 0x05)}
    refused: Counter[str] = Counter()
    usable = crashes = violations = 0
    examples: list[str] = []
    parser = StreamParser()
    for _ in range(n):
        dset = rng.choice((FILTER_SET, SENSOR_SET))
        descs = list(must[dset]) + [d for s, d in SPECS if s == dset and rng.random() < 0.1]
        rng.shuffle(descs)
        hostile = rng.random() < 0.5
        fields = [build_field(d, _field_bytes(rng, SPECS[(dset, d)], hostile))
                  for d in descs if rng.random() < 0.95]
        (pkt,) = parser.feed(build_packet(dset, fields[:12]))
        try:
            s = sample_from_packet(pkt, 0)
            reason = None if s is None else s.invalid_reason()
        except Exception as e:  # noqa: BLE001
            crashes += 1
            if len(examples) < 5:
                examples.append(f"sample {pkt.raw.hex()}: {e!r}")
            continue
        if s is None:
            refused["malformed"] += 1
            continue
        if reason is not None:
            refused[_reason_key(reason)] += 1
            continue
        usable += 1
        att = s.quaternion if s.quaternion is not None else s.euler_rpy
        sane = (att is not None and s.angular_rate is not None and s.attitude_valid
                and s.rate_valid and all(map(math.isfinite, (*att, *s.angular_rate)))
                and (s.quaternion is None or abs(sum(v * v for v in s.quaternion) - 1) < 0.5))
        if not sane:
            violations += 1
            if len(examples) < 5:
                examples.append(f"usable sample with bad values: {s}")
    return n, usable, refused, crashes, violations, examples


RESIDUAL_P_FAIL = 1e-3  # fail when the residual count would be this unlikely at the bound


def poisson_at_least(k: int, lam: float) -> float:
    """P(X >= k) for X ~ Poisson(lam)."""
    if k <= 0:
        return 1.0
    term = total = math.exp(-lam)
    for i in range(1, k):
        term *= lam / i
        total += term
    return max(0.0, 1.0 - total)


def fuzz_mip(n: int, seed: int) -> TargetResult:
    from movexd.imu.fuzz import RESIDUAL_LIMIT, fuzz_field_decoders, run_all

    t0 = time.perf_counter()
    try:
        strict, residual = run_all(n, seed)
        field_n = max(1, n // 10)
        field_errors = fuzz_field_decoders(field_n, seed + 4)
        s_n, s_ok, s_refused, s_crash, s_bad, examples = fuzz_imu_samples(field_n, seed + 5)
    except Exception as e:  # noqa: BLE001
        return _crashed("mip", e, t0)
    campaigns = strict + residual
    res_bad = sum(r.bad_accepted for r in residual)
    res_sent = sum(r.corrupted_sent for r in residual)
    rate = res_bad / max(1, res_sent)
    # Over the bound only if the count is implausible at the bound's rate (small n is noisy)
    p_bound = poisson_at_least(res_bad, RESIDUAL_LIMIT * res_sent)
    crashes = sum(r.exceptions for r in campaigns) + field_errors + s_crash
    bad = sum(r.bad_accepted for r in strict) + s_bad
    intact = sum(r.intact_recovered for r in campaigns), sum(r.intact_sent for r in campaigns)
    rejected = {"checksum": sum(r.checksum_errors for r in campaigns),
                **{f"sample:{k}": v for k, v in s_refused.items()}}
    extra = (f"residual {res_bad}/{res_sent} = {rate:.1e} per framing/multi-error packet "
             f"(bound {RESIDUAL_LIMIT:g}, P(>= {res_bad} at bound) {p_bound:.2g}; "
             f"2**-16 = 1.5e-05), intact {intact[0]}/{intact[1]}, "
             f"samples usable {s_ok}/{s_n}")
    return TargetResult("mip", sum(r.chunks for r in campaigns) + field_n + s_n,
                        sum(r.packets_yielded for r in campaigns) + s_ok, rejected, crashes, bad,
                        time.perf_counter() - t0, extra,
                        ok=crashes == 0 and bad == 0 and p_bound >= RESIDUAL_P_FAIL,
                        examples=examples)


def _control(which: str) -> Callable[[int, int], TargetResult]:
    def run(n: int, seed: int) -> TargetResult:
        from movexd.control import fuzz as cf

        t0 = time.perf_counter()
        try:
            r = cf.run_decoder(n, seed) if which == "control" else cf.run_server(n, seed)
        except Exception as e:  # noqa: BLE001
            return _crashed(which, e, t0)
        extra = (f"mismatch {r.mismatch}, damaged bytes still a valid request "
                 f"{r.corrupt_decoded_valid}")
        return TargetResult(which, r.inputs, r.accepted, dict(r.rejected), r.crashes,
                            r.corrupted_accepted, r.seconds, extra,
                            ok=r.crashes == 0 and r.corrupted_accepted == 0 and r.mismatch == 0,
                            examples=r.examples)
    return run


def fuzz_files(n: int, seed: int) -> TargetResult:
    from movexd import files_fuzz

    t0 = time.perf_counter()
    try:
        r = files_fuzz.run(n, seed)
    except Exception as e:  # noqa: BLE001
        return _crashed("files", e, t0)
    return TargetResult("files", r.inputs, r.accepted, dict(r.rejected), r.crashes,
                        r.corrupted_accepted, r.seconds, "(hostile accepted counts as "
                        "corrupted) " + r.figures(), ok=r.ok, examples=r.examples)


RUNNERS: dict[str, Callable[[int, int], TargetResult]] = {
    "uart": fuzz_uart, "can": fuzz_can, "can_client": fuzz_can_client, "mip": fuzz_mip,
    "control": _control("control"), "control_server": _control("control_server"),
    "files": fuzz_files,
}


def _target_count(target: str, n: int, server_n: int | None, files_n: int | None) -> int:
    if target == "control_server":
        return server_n or max(1, n // 10)
    if target == "files":
        return files_n or max(1, n // 50)
    return n


def run(targets: tuple[str, ...] = TARGETS, n: int = 100_000, seed: int = 1,
        server_n: int | None = None, files_n: int | None = None) -> list[TargetResult]:
    return [RUNNERS[t](_target_count(t, n, server_n, files_n), seed + 100 * i)
            for i, t in enumerate(targets)]


def _count(text: str) -> int:
    try:
        v = int(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a positive count such as 1e5, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive count, got {text!r}")
    return v


def _targets(text: str) -> tuple[str, ...]:
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    unknown = [t for t in names if t not in TARGETS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown target(s) {unknown or text!r}; "
                                         f"choose from {','.join(TARGETS)}")
    return names


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m movexd.fuzz",
                                 description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("--n", type=_count, default=100_000, help="inputs per target (default 1e5)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", type=_targets, default=TARGETS,
                    help=f"comma-separated subset of {','.join(TARGETS)}")
    ap.add_argument("--server-n", type=_count, default=None,
                    help="frames for control_server (default n/10: each is a socket round trip)")
    ap.add_argument("--files-n", type=_count, default=None,
                    help="inputs for files (default n/50: each is a file written and parsed)")
    a = ap.parse_args(argv)
    from movexd.logging import configure

    configure("warning", stream=sys.stderr)  # the test server's start-up line is not a figure
    t0 = time.perf_counter()
    failed = 0
    for i, t in enumerate(a.only):
        r = RUNNERS[t](_target_count(t, a.n, a.server_n, a.files_n), a.seed + 100 * i)
        print(r.line(), flush=True)
        for ex in r.examples:
            print(f"    e.g. {ex}")
        failed += not r.ok
    verdict = "PASS" if not failed else f"FAIL ({failed} target(s))"
    print(f"fuzz: {len(a.only)} targets, seed {a.seed}, {time.perf_counter() - t0:.1f} s: "
          f"{verdict}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

"""Seeded fuzz of the file loaders: configuration, controller files, the calibration file.

Inputs, written to a temporary directory and loaded as the daemon loads them
(``load_config``, ``load_controller``, ``Calibration.from_json(load_json(...))`` and
``load_calibration``):

- hostile by construction, each of which must be refused: YAML alias bombs (flow, block and
  merge-key styles, in a config or in a controller's provenance), alias cycles, nesting past the
  limit (YAML flow and block, JSON arrays and objects), files past the size limit (sparse), an
  integer of more than 4300 digits, bytes that are not UTF-8, a FIFO, a device, a directory;
- random mutations of the shipped config, controllers and a valid calibration file (byte flips,
  cut and repeated ranges, YAML/JSON tokens spliced in), which may be accepted or refused.

Oracle: each load returns or raises the loader's own error (ConfigError, ControllerFileError,
CalibrationError, FileRefused); anything else is a crash. A hostile input accepted is counted as
``corrupted_accepted``. Each message is at most ``MAX_MESSAGE`` characters; each input takes at
most ``TIME_FACTOR`` x the time this run measures for loading the most expensive file the limits
allow (plus ``TIME_SLACK_S``); the process's peak RSS grows by at most ``MAX_RSS_GROWTH_MIB``.
"""

from __future__ import annotations

import math
import os
import random
import resource
import statistics
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from movexd.calibration import Calibration, load_calibration
from movexd.config import ConfigError, load_config
from movexd.controller.files import ControllerFileError, load_controller
from movexd.imu.attitude import CalibrationError, MountingCalibration
from movexd.safeio import (
    CALIBRATION_JSON,
    CONFIG_YAML,
    CONTROLLER_YAML,
    RULES,
    FileRefused,
    brief,
    load_json,
    load_yaml,
)

REPO = Path(__file__).resolve().parent.parent
MAX_MESSAGE = 20_000
TIME_FACTOR = 3.0
TIME_SLACK_S = 0.05
MAX_RSS_GROWTH_MIB = 256

_TOKENS = ("&a ", "*a", " *a", "<<: *a\n", "!!python/object/apply:os.system ['true']",
           "!!binary x", "{", "}", "[", "]", ": ", "- ", "? ", "\t", "\0", "'", '"', "|\n",
           ">\n", "%YAML 1.1\n", "---\n", "...\n", "~", ".nan", "-.inf", "1e309", "0x1F",
           "0o17", "2024-13-45", "190:20:30", "\ufeff", "\\u0000", "9" * 5000, "null",
           "\n" + " " * 40, "&b [*a, *a, *a]")


@dataclass
class Case:
    kind: str  # what generated it, e.g. "bomb", "deep-json", "mutate-config"
    target: str  # config | controller | calibration
    data: bytes | None = None  # None: ``special`` says what to create
    hostile: bool = False  # must be refused
    special: str = ""  # "sparse:N", "fifo", "device", "directory"


@dataclass
class FileFuzzResult:
    inputs: int = 0
    accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    crashes: int = 0
    corrupted_accepted: int = 0
    slow: int = 0
    long_messages: int = 0
    times_s: list[float] = field(default_factory=list)
    hostile_times_s: dict[str, float] = field(default_factory=dict)  # kind -> max
    reference_s: float = 0.0
    rss_start_mib: float = 0.0
    rss_peak_mib: float = 0.0
    seconds: float = 0.0
    examples: list[str] = field(default_factory=list)

    @property
    def time_bound_s(self) -> float:
        return TIME_FACTOR * self.reference_s + TIME_SLACK_S

    @property
    def rss_growth_mib(self) -> float:
        return self.rss_peak_mib - self.rss_start_mib

    @property
    def ok(self) -> bool:
        return (self.crashes == 0 and self.corrupted_accepted == 0 and self.slow == 0
                and self.long_messages == 0 and self.rss_growth_mib <= MAX_RSS_GROWTH_MIB)

    def figures(self) -> str:
        t = sorted(self.times_s) or [0.0]
        worst_hostile = ", ".join(f"{k} {v * 1e3:.1f}" for k, v in
                                  sorted(self.hostile_times_s.items()))
        return (f"per input median {statistics.median(t) * 1e3:.2f} ms, max {t[-1] * 1e3:.0f} ms "
                f"(bound {self.time_bound_s * 1e3:.0f} ms = {TIME_FACTOR:g} x the "
                f"{self.reference_s * 1e3:.0f} ms worst allowed file + {TIME_SLACK_S * 1e3:.0f}), "
                f"slow {self.slow}, messages over {MAX_MESSAGE} chars {self.long_messages}; "
                f"hostile refused within (max ms) {worst_hostile}; peak RSS "
                f"{self.rss_peak_mib:.0f} MiB (+{self.rss_growth_mib:.0f}, bound "
                f"+{MAX_RSS_GROWTH_MIB})")


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


# --- inputs ----------------------------------------------------------------------------------


def _seeds() -> dict[str, bytes]:
    cfg = (REPO / "config" / "movexd.yaml").read_bytes()
    sim = (REPO / "config" / "sim.yaml").read_bytes()
    phi = (REPO / "config" / "controllers" / "phi.yaml").read_bytes()
    wop = (REPO / "config" / "controllers" / "wop.yaml").read_bytes()
    small = phi[: phi.index(b"provenance:")] + b"provenance: {tool: fuzz}\n"
    cal = (b'{"theta_zero_l_rad": 0.021, "theta_zero_r_rad": -0.013, "r_thigh_from_sensor": '
           b'[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "source": "fuzz"}\n')
    return {"config": cfg, "sim": sim, "phi": phi, "wop": wop, "small": small, "cal": cal}


def _bomb(rng: random.Random, limit: int, block: bool, merge: bool) -> tuple[str, int]:
    """An alias bomb as YAML lines under a top-level key, and the node count it expands to."""
    w = rng.randint(2, 16)
    levels = math.ceil(math.log(10 * limit) / math.log(w)) + rng.randint(0, 3)
    size, lines = w, []
    if merge:
        lines.append("l0: &l0 {" + ", ".join(f"k{i}: x" for i in range(w)) + "}")
        for i in range(1, levels):
            lines.append(f"l{i}: &l{i} {{<<: [" + ", ".join([f"*l{i - 1}"] * w) + "]}")
            size *= w
        return "\n".join(lines), size
    if block:
        lines.append("l0: &l0\n" + "".join("  - x\n" for _ in range(w)).rstrip("\n"))
        for i in range(1, levels):
            lines.append(f"l{i}: &l{i}\n" + "".join(f"  - *l{i - 1}\n" for _ in range(w))
                         .rstrip("\n"))
            size *= w
    else:
        lines.append("l0: &l0 [" + ", ".join(["x"] * w) + "]")
        for i in range(1, levels):
            lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * w) + "]")
            size *= w
    return "\n".join(lines), size


def _in_provenance(seed: bytes, yaml_lines: str) -> bytes:
    head = seed[: seed.index(b"provenance:")]
    body = "".join(f"  {ln}\n" for ln in yaml_lines.splitlines())
    return head + b"provenance:\n" + body.encode()


def _mutate(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        op = rng.random()
        i = rng.randrange(len(b) + 1)
        if op < 0.25 and b:  # mostly printable: a stray high byte is refused at once
            b[min(i, len(b) - 1)] = rng.randrange(256) if rng.random() < 0.1 \
                else rng.randrange(32, 127)
        elif op < 0.4:
            del b[i: i + rng.randint(1, 200)]
        elif op < 0.5 and b:
            j = rng.randrange(len(b))
            b[i:i] = b[j: j + rng.randint(1, 400)] * rng.randint(1, 3)
        else:
            b[i:i] = rng.choice(_TOKENS).encode()
    return bytes(b)


def generate(rng: random.Random, seeds: dict[str, bytes]) -> Case:
    """One input. Costly kinds (big files) are rare: the mean input parses in milliseconds."""
    r = rng.random()
    limit = {"config": CONFIG_YAML, "controller": CONTROLLER_YAML}
    if r < 0.08:
        target = rng.choice(("config", "controller"))
        style = rng.choice(("flow", "block", "merge"))
        text, size = _bomb(rng, limit[target].max_nodes, style == "block", style == "merge")
        data = (text.encode() + b"\n" if target == "config"
                else _in_provenance(seeds["small"], text))
        return Case(f"bomb-{style}", target, data, hostile=size > limit[target].max_nodes)
    if r < 0.10:
        target = rng.choice(("config", "controller"))
        text = rng.choice(("a: &a [1, *a]\n", "a: &a {b: [c, *a]}\n", "a: &a\n  b: *a\n"))
        data = text.encode() if target == "config" else _in_provenance(seeds["small"], text)
        return Case("alias-cycle", target, data, hostile=True)
    if r < 0.16:
        target = rng.choice(("config", "controller"))
        lim = limit[target].max_depth
        d = rng.choice((rng.randint(1, lim - 1), rng.randint(lim + 1, 4 * lim),
                        rng.randint(lim + 1, 100_000)))
        if rng.random() < 0.5:
            text = "a: " + "[" * d + "1" + "]" * d + "\n"
            kind, extra = "deep-yaml-flow", 1
        else:
            d = min(d, 300)  # indentation grows as d^2
            text = "".join(" " * i + "a:\n" for i in range(d)) + " " * d + "1\n"
            kind, extra = "deep-yaml-block", 0
        data = text.encode() if target == "config" else _in_provenance(seeds["small"], text)
        # levels above the text: the document's mapping, and in a controller provenance's
        extra += 0 if target == "config" else 1
        return Case(kind, target, data,
                    hostile=d + extra > lim or len(data) > limit[target].max_bytes)
    if r < 0.21:
        d = rng.choice((rng.randint(1, 7), rng.randint(9, 64), rng.randint(65, 200_000)))
        if rng.random() < 0.5:
            text = "[" * d + "]" * d
        else:
            text = '{"a": ' * d + "1" + "}" * d
        return Case("deep-json", "calibration", text.encode(), hostile=d > 8)
    if r < 0.23:
        target = rng.choice(("config", "controller", "calibration"))
        lim = {"config": CONFIG_YAML.max_bytes, "controller": CONTROLLER_YAML.max_bytes,
               "calibration": CALIBRATION_JSON.max_bytes}[target]
        n = rng.choice((lim + 1, rng.randint(lim + 1, 100 * 2**20)))
        return Case("oversize", target, None, hostile=True, special=f"sparse:{n}")
    if r < 0.24:
        target = rng.choice(("config", "controller"))
        digits = "9" * rng.randint(4301, 20_000)
        data = (f"loop:\n  rate_hz: {digits}\n".encode() if target == "config"
                else seeds["small"].replace(b"c_mix:", f"c_mix: {digits} #".encode(), 1))
        return Case("huge-int", target, data, hostile=True)
    if r < 0.26:
        target = rng.choice(("config", "controller", "calibration"))
        seed = seeds[{"config": "config", "controller": "small", "calibration": "cal"}[target]]
        i = rng.randrange(len(seed))
        return Case("not-utf8", target, seed[:i] + b"\xff" + seed[i:], hostile=True)
    if r < 0.265:
        return Case("special", rng.choice(("config", "controller", "calibration")), None,
                    hostile=True, special=rng.choice(("fifo", "device", "directory")))
    if r < 0.30:  # one coefficient scaled by a random power of ten: the command bound
        lines = seeds["small"].split(b"\n")
        start = lines.index(b"terms:")
        rows = [i for i, ln in enumerate(lines) if i > start and ln.startswith(b"  ")
                and not ln.endswith(b": 0.0") and b"provenance" not in ln]
        i = rng.choice(rows)
        key, _, value = lines[i].partition(b": ")
        lines[i] = key + b": " + repr(float(value) * 10.0 ** rng.randint(-2, 6)).encode()
        return Case("gain", "controller", b"\n".join(lines))
    target, name = rng.choice((("config", "config"), ("config", "config"), ("config", "sim"),
                               ("controller", "small"), ("controller", "small"),
                               ("controller", "wop"), ("calibration", "cal"),
                               ("calibration", "cal")))
    if name == "wop" and rng.random() < 0.7:
        name = "small"  # the full files cost 40-80 ms a parse
    return Case(f"mutate-{name}", target, _mutate(rng, seeds[name]))


# --- running ---------------------------------------------------------------------------------


def _materialise(case: Case, d: Path, i: int) -> Path:
    p = d / f"in{i}.{'json' if case.target == 'calibration' else 'yaml'}"
    if case.special.startswith("sparse:"):
        with open(p, "wb") as f:
            f.truncate(int(case.special.partition(":")[2]))
    elif case.special == "fifo":
        os.mkfifo(p)
    elif case.special == "device":
        return Path("/dev/zero")
    elif case.special == "directory":
        p.mkdir()
    else:
        assert case.data is not None
        p.write_bytes(case.data)
    return p


def _reason(e: BaseException) -> str:
    if isinstance(e, FileRefused):
        return e.rule
    if isinstance(e, ConfigError):
        key = e.errors[0].key.strip("<>") if e.errors else ""
        return key if key in RULES else "config"
    if isinstance(e, ControllerFileError):
        if e.key.strip("<>") in RULES:
            return e.key.strip("<>")
        return "command bound" if "normative" in e.problem else "controller"
    return "calibration"


def _load(target: str, path: Path) -> None:
    if target == "config":
        load_config(path, check_files=False)
    elif target == "controller":
        load_controller(path)
    else:
        configured = MountingCalibration()
        Calibration.from_json(load_json(path, CALIBRATION_JSON), configured)
        load_calibration(path, configured)  # the daemon's call: never raises


def _remove(p: Path) -> None:
    if p == Path("/dev/zero"):
        return
    if p.is_dir() and not p.is_symlink():
        p.rmdir()
    else:
        p.unlink(missing_ok=True)


def _reference_s(d: Path) -> float:
    """The load time of the most expensive controller file the limits allow, measured now: the
    slower of a list of max_nodes scalars and a block of text of max_bytes."""
    lim = CONTROLLER_YAML
    wide = d / "ref-wide.yaml"
    wide.write_text("[" + ",".join(["a"] * (lim.max_nodes - 10)) + "]\n")
    text = d / "ref-text.yaml"
    text.write_text("a: |\n" + ("  " + "x" * 78 + "\n") * (lim.max_bytes // 81))
    times = []
    for p in (wide, text):
        best = math.inf
        for _ in range(2):
            t0 = time.perf_counter()
            load_yaml(p, lim)
            best = min(best, time.perf_counter() - t0)
        times.append(best)
        p.unlink()
    return max(times)


def run(n: int, seed: int, *, on_case: Callable[[Case], None] | None = None) -> FileFuzzResult:
    rng = random.Random(seed)
    seeds = _seeds()
    res = FileFuzzResult()
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="movexd-filefuzz-") as tmp:
        d = Path(tmp)
        res.reference_s = _reference_s(d)
        res.rss_start_mib = _rss_mib()
        for i in range(n):
            case = generate(rng, seeds)
            if on_case is not None:
                on_case(case)
            p = _materialise(case, d, i)
            res.inputs += 1
            t0 = time.perf_counter()
            try:
                _load(case.target, p)
                res.accepted += 1
                if case.hostile:
                    res.corrupted_accepted += 1
                    if len(res.examples) < 5:
                        res.examples.append(f"{case.kind} {case.target} accepted: "
                                            f"{brief(case.data)}")
            except (ConfigError, ControllerFileError, CalibrationError, FileRefused) as e:
                res.rejected[_reason(e)] += 1
                if len(str(e)) > MAX_MESSAGE:
                    res.long_messages += 1
                    if len(res.examples) < 5:
                        res.examples.append(f"{case.kind}: message of {len(str(e))} chars")
            except Exception as e:  # noqa: BLE001 - a crash is a figure
                res.crashes += 1
                if len(res.examples) < 5:
                    res.examples.append(f"{case.kind} {case.target}: {type(e).__name__}: "
                                        f"{brief(str(e))} on {brief(case.data)}")
            dt = time.perf_counter() - t0
            res.times_s.append(dt)
            if case.hostile:
                res.hostile_times_s[case.kind] = max(res.hostile_times_s.get(case.kind, 0.0), dt)
            if dt > res.time_bound_s:
                res.slow += 1
                if len(res.examples) < 5:
                    res.examples.append(f"{case.kind} {case.target}: {dt * 1e3:.0f} ms")
            _remove(p)
        res.rss_peak_mib = _rss_mib()
    res.seconds = time.perf_counter() - t_start
    return res

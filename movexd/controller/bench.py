"""Per-tick cost of the controller evaluation, both hips: python -m movexd.controller.bench

Prints median and p99 in microseconds for the shipped WOP and PHI controllers: the compiled
evaluator the daemon calls (u and its passivity split), the plain u-only evaluator it replaced
(baseline, same run), vectorised numpy on a single sample, and the safety layer's step with its
energy tank fed by that evaluator. Figures only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from firmware_protocol.sim.gait import FourierGait
from movexd.config import Config
from movexd.controller.compile import build_evaluator
from movexd.controller.files import load_controller
from movexd.safety import NO_OUTPUT, Mode, SafetyLayer

DEFAULT_DIR = Path(__file__).resolve().parents[2] / "config" / "controllers"


def _time_calls(fn, states, repeat: int, batch: int = 50) -> list[float]:
    """Per-call times in us, each the mean of `batch` back-to-back calls (timer resolution)."""
    out = []
    n = len(states)
    clock = time.perf_counter_ns
    for r in range(repeat):
        s = states[r % n]
        t0 = clock()
        for _ in range(batch):
            fn(*s)
        out.append((clock() - t0) / batch / 1000.0)
    return out


def _stats(xs: list[float]) -> tuple[float, float]:
    xs = sorted(xs)
    return statistics.median(xs), xs[min(len(xs) - 1, int(0.99 * len(xs)))]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m movexd.controller.bench")
    p.add_argument("--dir", default=str(DEFAULT_DIR), help="folder with wop.yaml and phi.yaml")
    p.add_argument("--repeat", type=int, default=4000)
    args = p.parse_args(argv)
    gait = FourierGait(stride_s=1.1)
    states = []
    for i in range(500):
        g = gait.sample(i * 0.0021)
        states.append((g.theta_l, g.theta_r, g.dtheta_l, g.dtheta_r, g.phi, g.dphi))
    print(f"{'controller':<10} {'path':<22} {'terms':>5} {'median us':>10} {'p99 us':>8}")
    cfg = Config()
    for mode in ("wop", "phi"):
        spec = load_controller(Path(args.dir) / f"{mode}.yaml")
        compiled = spec.compile()
        plain = build_evaluator(spec.nonzero, split=False)
        base, _ = _stats(_time_calls(plain, states, args.repeat))
        print(f"{mode:<10} {'compiled u only (old)':<22} {len(spec.nonzero):>5} {base:>10.2f}")
        med, p99 = _stats(_time_calls(compiled, states, args.repeat))
        print(f"{mode:<10} {'compiled with split':<22} {len(spec.nonzero):>5} {med:>10.2f} "
              f"{p99:>8.2f}  (x{med / base:.2f})")
        layer = SafetyLayer(cfg.limits, cfg.ramps, 75.0, passivity=cfg.passivity)
        layer.loa = layer.loa_target = 0.35
        layer.arm()
        m = Mode.PHI if mode == "phi" else Mode.WOP
        layer.request_mode(m)
        layer.w_wop, layer.w_phi = (0.0, 1.0) if m is Mode.PHI else (1.0, 0.0)
        layer.tank.capacity_j = layer.tank.level_j = 1e12  # the bench never empties it

        def tick(*s, _ev=compiled, _layer=layer, _phi=m is Mode.PHI):
            o = _ev(*s)
            if _phi:
                return _layer.step(0.002, NO_OUTPUT, o, s[2], s[3])
            return _layer.step(0.002, o, NO_OUTPUT, s[2], s[3])

        med, p99 = _stats(_time_calls(tick, states, args.repeat))
        print(f"{mode:<10} {'evaluate + safety step':<22} {len(spec.nonzero):>5} {med:>10.2f} "
              f"{p99:>8.2f}")

        def vectorised(*s, _spec=spec):
            u_l, u_r = _spec.evaluate_many(*s)
            return float(u_l[0]), float(u_r[0])

        med, p99 = _stats(_time_calls(vectorised, states, max(200, args.repeat // 20), batch=5))
        print(f"{mode:<10} {'vectorised':<22} {len(spec.coefficients):>5} {med:>10.2f} "
              f"{p99:>8.2f}")
    print("(each sample = mean of a batch of back-to-back calls; both hips per call)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""`make faults`: the fault-injection matrix over every available link, as deployed.

Each case starts its own daemon and simulators (separate processes, own temporary directory,
own control socket and ptys), so cases are independent; --jobs run at a time (default 1,
FAULTS_JOBS: on this 2-vCPU VM two cases at a time stall each other's daemon and simulators
past the thresholds, which shows up as faults before any injection).

    python tools/faults/run.py [--jobs N] [--kinds a,b] [--links uart,slcan] [--json PATH]

Prints a table per case (time to zero torque in daemon ticks and ms, the fault code) and ends
with one line: ``faults: K kinds, L links, N cases, P passed, F failed``. Exit 1 on a failure.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from tests.hil.faults import KINDS, CaseResult, cases, not_applicable, run_case  # noqa: E402
from tests.hil.harness import LINKS, link_skip_reason  # noqa: E402

HEAD = ["kind", "link", "result", "fault", "ticks", "ms", "zeroed by", "note"]


def table(rows: list[list[str]]) -> str:
    w = [max(len(r[i]) for r in [HEAD, *rows]) for i in range(len(HEAD) - 1)]
    out = []
    for r in [HEAD, ["-" * x for x in w] + ["-" * 4], *rows]:
        out.append("  ".join(c.ljust(w[i]) for i, c in enumerate(r[:-1])) + "  " + r[-1])
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--jobs", type=int, default=int(os.environ.get("FAULTS_JOBS", 1)),
                   help="cases at a time (default 1, FAULTS_JOBS: two at a time on this 2-vCPU "
                        "VM stall each other past the thresholds)")
    p.add_argument("--kinds", default=None, help="comma-separated subset of: " + ", ".join(KINDS))
    p.add_argument("--links", default=None, help="comma-separated subset of: " + ", ".join(LINKS))
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    a = p.parse_args(argv)
    # an interrupted run ends at once; each case's processes follow (PR_SET_PDEATHSIG)
    signal.signal(signal.SIGTERM, lambda *_: os._exit(143))
    kinds = a.kinds.split(",") if a.kinds else list(KINDS)
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        p.error(f"unknown kinds {unknown}; allowed: {', '.join(KINDS)}")
    wanted = a.links.split(",") if a.links else list(LINKS)
    links = [x for x in wanted if link_skip_reason(x) is None]
    for x in wanted:
        if x not in LINKS:
            p.error(f"unknown link {x!r}; allowed: {', '.join(LINKS)}")
        if (why := link_skip_reason(x)) is not None:
            print(f"link {x}: skipped ({why})")
    todo = cases(links, kinds)
    for k, link, why in not_applicable(links):
        if k in kinds:
            print(f"{k} on {link}: not applicable ({why})")
    print(f"running {len(todo)} cases on {', '.join(links)} with {a.jobs} at a time ...",
          flush=True)
    t0 = time.monotonic()
    results: list[CaseResult] = []
    with tempfile.TemporaryDirectory(prefix="movexd-faults-") as root, \
            ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        futs = {}
        for i, (k, link) in enumerate(todo):
            d = Path(root) / f"{i:02d}-{k}-{link}"
            d.mkdir()
            futs[pool.submit(run_case, k, link, d)] = (k, link)
        for f in as_completed(futs):
            r = f.result()
            results.append(r)
            print(f"  {'PASS' if r.ok else 'FAIL'} {r.kind} on {r.link} ({r.seconds:.1f} s)"
                  + (f": {r.error}" if r.error else ""), flush=True)
    order = {(k, link): i for i, (k, link) in enumerate(todo)}
    results.sort(key=lambda r: order[(r.kind, r.link)])
    print()
    print(table([r.row() for r in results]))
    passed = sum(r.ok for r in results)
    used_kinds = {r.kind for r in results}
    print(f"\n({time.monotonic() - t0:.0f} s; ticks/ms: from the injection to the first "
          "faulted tick with zero torque, daemon side; 'firmware': the board's applied torque)")
    if a.json is not None:
        a.json.write_text(json.dumps([r.__dict__ for r in results], indent=1))
    print(f"faults: {len(used_kinds)} kinds, {len(links)} links, {len(results)} cases, "
          f"{passed} passed, {len(results) - passed} failed")
    return 0 if passed == len(results) else 1


if __name__ == "__main__":
    raise SystemExit(main())

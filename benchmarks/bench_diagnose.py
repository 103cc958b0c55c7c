"""Blind benchmark of the mismatch discovery (issue 6): confusion matrix and targets.

    python benchmarks/bench_diagnose.py [--level trajectory|impact|both] [--cases 20] [--seed 2026]
                                        [--out runs/bench_diagnose] [--reports]

Calls :func:`rockpipe.diagnose.benchmark.run_benchmark` (the code behind ``rockpipe diagnose
benchmark``): cases with one hidden mechanism (random kind, magnitude and zone/area), null cases and an
out-of-catalogue effect, diagnosed blind. Prints the confusion matrix, the scores against the targets
(>= 90 % right mechanism and location, >= 95 % consistent nulls, fit improved in every correctly named
case), the machine load, and the time per case as a ratio to one baseline simulation measured in the
same run.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path


def _baseline_seconds(out: Path) -> float:
    from rockpipe.diagnose.synthetic import write_synthetic_scenario
    from rockpipe.diagnose.trajectory import TrajectoryLevel
    from rockpipe.diagnose.benchmark import N_SIMULATED, SLOPE
    lv = TrajectoryLevel(write_synthetic_scenario(out / "timing", **SLOPE), n_boulders=N_SIMULATED)
    lv.simulate(None, None, 123)               # compile / warm up
    t = time.perf_counter()
    lv.simulate(None, None, 124)
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", choices=["trajectory", "impact", "both"], default="trajectory")
    ap.add_argument("--cases", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--out", default="runs/bench_diagnose")
    ap.add_argument("--reports", action="store_true", help="write every case's report")
    args = ap.parse_args()
    from rockpipe.diagnose.benchmark import format_confusion, run_benchmark
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"load before: {os.getloadavg()}")
    base = _baseline_seconds(out)
    print(f"one baseline simulation ({args.level} timing reference, 3000 boulders): {base:.2f} s")
    ok = True
    for level in (["trajectory", "impact"] if args.level == "both" else [args.level]):
        s = run_benchmark(level, args.cases, args.seed, out / level, reports=args.reports, progress=True)
        print(format_confusion(s))
        print(json.dumps(s["scores"], indent=2))
        per_case = s["case_seconds"] / max(len(s["cases"]), 1)
        resumed = f", {s['resumed_cases']} of them diagnosed by an earlier run" if s["resumed_cases"] else ""
        print(f"{level}: {s['case_seconds']:.0f} s over the cases{resumed} ({s['seconds']:.0f} s this run), "
              f"{per_case:.1f} s per case = {per_case / base:.1f} x one baseline simulation")
        ok = ok and s["scores"]["targets_met"]
    print(f"load after: {os.getloadavg()}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

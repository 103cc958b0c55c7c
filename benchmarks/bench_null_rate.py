"""False-alarm rate of the locate stage on null recordings (issue 6, trajectory level).

    python benchmarks/bench_null_rate.py [--sets 500] [--seed 0] [--out runs/bench_null_rate]

A diagnosis returns "consistent" exactly when the locate stage finds no significant component
(:meth:`rockpipe.diagnose.core.Diagnosis.run`), so the share of null recording sets with a
significant component is one minus the null-consistent rate of the blind benchmark. A benchmark run
has five or six null cases, too few to tell 95 % from 80 %; this draws many null sets (recordings of
the benchmark's size, ``N_OBSERVED`` boulders, simulated from the described scenario itself, seeds
``5_000_000 + seed * 10_000 + i``) and checks each against the diagnosis's baseline (root seed 0, as in
the benchmark). Prints the rate with its binomial 95 % interval, the components that fired, and the
time per set as a ratio to one baseline simulation measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import Counter
from pathlib import Path


def main() -> int:
    import numpy as np
    from scipy.stats import beta

    from rockpipe.diagnose.benchmark import N_OBSERVED, N_SIMULATED, SLOPE
    from rockpipe.diagnose.locate import compare_components
    from rockpipe.diagnose.synthetic import write_synthetic_scenario
    from rockpipe.diagnose.trajectory import TrajectoryLevel

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/bench_null_rate")
    args = ap.parse_args()
    print("load before:", os.getloadavg())
    path = write_synthetic_scenario(Path(args.out) / "scenario", **SLOPE)
    level = TrajectoryLevel(path, n_boulders=N_SIMULATED)
    gen = TrajectoryLevel(path, n_boulders=N_OBSERVED)
    base = level.simulate(None, None, 0)
    gen._axis, gen.l_ref, gen.pass_distances, gen.bands = level._axis, level.l_ref, level.pass_distances, level.bands
    t = time.perf_counter()
    level.simulate(None, None, 1)
    t_base = time.perf_counter() - t

    fired, who = 0, Counter()
    t = time.perf_counter()
    for i in range(args.sets):
        obs = gen.simulate(None, None, 5_000_000 + 10_000 * args.seed + i)
        table = compare_components(level.features(obs), level.features(base), level.components(obs, base))
        sig = table[table["significant"]]
        fired += bool(len(sig))
        who.update(zip(sig["quantity"], sig["where"]))
    per_set = (time.perf_counter() - t) / args.sets
    lo, hi = (beta.ppf(0.025, fired, args.sets - fired + 1) if fired else 0.0,
              beta.ppf(0.975, fired + 1, args.sets - fired))
    print(f"null sets with a significant component: {fired}/{args.sets} = {fired / args.sets:.1%} "
          f"(95 % interval {lo:.1%}-{hi:.1%}); null-consistent rate {1 - fired / args.sets:.1%} (target >= 95 %)")
    for (q, w), n in who.most_common():
        print(f"  {n:4d}  {q} @ {w}")
    print(f"{per_set:.3f} s per set = {per_set / t_base:.2f} x one baseline simulation ({t_base:.2f} s)")
    print("load after:", os.getloadavg())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

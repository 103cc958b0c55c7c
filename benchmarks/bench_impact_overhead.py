"""Benchmark: the cost of one impact through rockpipe against the bare deck.

Both sides run in this process, on the same sample and the same rendered
decks: "bare" is LAMMPS reading the deck rockpipe rendered, with nothing
else; "rockpipe" adds settings validation, the start position, rendering,
the log checks and the dump analysis. Prints mean times and the ratio
(target: overhead <= 20 %, i.e. ratio <= 1.20).

    ./run.sh bench            # or: python benchmarks/bench_impact_overhead.py [--impacts N]
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import tempfile
import time
from pathlib import Path

from rockpipe.dem.impact import run_impact
from rockpipe.dem.sample import generate_sample
from rockpipe.dem.settings import ImpactSettings, SampleSettings
from rockpipe.engine import find_engine
from rockpipe.engine.inprocess import new_instance


def bare_run(deck: Path, log: Path) -> float:
    start = time.perf_counter()
    lmp = new_instance(log)
    lmp.file(str(deck))
    lmp.close()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--impacts", type=int, default=24, help="impacts per side (default 24)")
    parser.add_argument("--repeats", type=int, default=3, help="alternating rounds (default 3)")
    parser.add_argument("--width-ratio", type=float, default=150.0,
                        help="sample width / R_m (default 150, the campaign bed)")
    args = parser.parse_args()
    engine = find_engine("python")
    work = Path(tempfile.mkdtemp(prefix="rockpipe-bench-"))
    sample = generate_sample(SampleSettings(width_ratio=args.width_ratio, seed=11), work / "sample", engine=engine,
                             n_points=20)
    grid = list(itertools.product(range(0, 20, 5), (5.0, 15.0, 25.0), (0.0, 45.0)))[: args.impacts]
    settings = [ImpactSettings(speed=v, angle_deg=a, point=p) for p, v, a in grid]
    wrapped, bare = [], []
    for rnd in range(args.repeats):  # alternate so that drift hits both sides alike
        for k, s in enumerate(settings):
            folder = work / f"r{rnd}" / f"{k:03d}"
            start = time.perf_counter()
            run_impact(sample, s, folder, engine=engine)
            wrapped.append(time.perf_counter() - start)
            bare.append(bare_run(folder / "in.lmp", folder / "bare.log"))
    w, b = statistics.mean(wrapped), statistics.mean(bare)
    print(f"sample: {sample.n_grains} discs, {len(settings)} impacts x {args.repeats} rounds")
    print(f"bare LAMMPS deck   : {b * 1e3:8.2f} ms per impact (median {statistics.median(bare) * 1e3:.2f})")
    print(f"through rockpipe   : {w * 1e3:8.2f} ms per impact (median {statistics.median(wrapped) * 1e3:.2f})")
    print(f"ratio rockpipe/bare: {w / b:.3f}  (target <= 1.20)  -> {'PASS' if w / b <= 1.2 else 'FAIL'}")


if __name__ == "__main__":
    main()

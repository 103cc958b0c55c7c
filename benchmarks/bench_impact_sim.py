"""Cost of the impact-level diagnosis simulator (rockpipe.diagnose.impact_sim).

Prints ms per impact of ``simulate_impacts`` with one persistent worker
(cold and warm), two worker processes (cold and warm pool) and a fully
cached call, each as a ratio against a fresh LAMMPS instance per impact
(``run_impact``) measured in the same run on the same bed.

    python benchmarks/bench_impact_sim.py
"""
import os, sys, tempfile, time, shutil, subprocess
import pandas as pd, numpy as np
from rockpipe.diagnose.impact_sim import (ImpactSetup, SimulationSpec, bed_for, impact_points,
                                          impact_settings, simulate_impacts)
from rockpipe.dem.impact import run_impact
def main():
    print("load:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    work = tempfile.mkdtemp(prefix="rockpipe-bench-impact-sim-")
    cache = os.path.join(work, "cache")
    setup = ImpactSetup(simulation=SimulationSpec(width_ratio=60.0, points=50, seed=1))
    rows = [(a, v) for a in (90.0, 60.0, 30.0) for v in (10.0, 20.0) for _ in range(10)]
    cond = pd.DataFrame(rows, columns=["alpha_in", "v_in"]).assign(omega_in=0.0)
    s = setup.with_mechanism("contact_damping", 0.5)   # a value not run before: every impact runs
    bed = bed_for(s, 0, cache)
    impacts = [impact_settings(s, r, p) for (_, r), p in zip(cond.iterrows(), impact_points(s, 0, len(cond)))]
    t = time.perf_counter()
    for i, imp in enumerate(impacts[::6]):
        run_impact(bed, imp, os.path.join(work, "fresh", str(i)), engine="python")
    fresh = (time.perf_counter() - t) / len(impacts[::6]) * 1000
    def timed(workers, tag):
        shutil.rmtree(os.path.join(str(bed.folder), "impacts"), ignore_errors=True)
        t = time.perf_counter()
        out = simulate_impacts(s, cond, seed=0, cache_dir=cache, workers=workers)
        wall = time.perf_counter() - t
        m = out.attrs["impact_sim"]
        print(f"{tag}: {m['n_run']} impacts, {1000*wall/m['n_run']:.0f} ms/impact wall (incl. pool start-up), {m['ms_per_impact']:.0f} ms/impact in the run")
        return 1000 * wall / m["n_run"]
    one = timed(1, "workers=1 (cold instance)")
    one_warm = timed(1, "workers=1 (warm instance)")
    two_cold = timed(2, "workers=2 (cold pool)")
    two_warm = timed(2, "workers=2 (warm pool)")
    t = time.perf_counter(); again = simulate_impacts(s, cond, seed=0, cache_dir=cache); cached = 1000 * (time.perf_counter() - t) / len(cond)
    print(f"fresh instance per impact (run_impact): {fresh:.0f} ms/impact")
    print(f"ratios to fresh: workers=1 warm {one_warm/fresh:.2f}, workers=2 warm {two_warm/fresh:.2f}, fully cached call {cached/fresh:.3f} ({cached:.1f} ms/row)")
    print("load:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

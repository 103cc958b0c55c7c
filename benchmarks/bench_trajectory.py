"""Benchmark: trajectories per second on the RockGIS comparison slope.

Slope (as in the issue): 570 m long (x, downslope) and 100 m wide (y), 2 m cells, 38 deg for the first
400 m, its gradient then decreasing linearly to 0 over 70 m (the flattening) and a flat run-out to 570 m;
uniform roughness of +-0.3 m (seeded). 10,000 boulders of 0.8 +- 0.15 m^3 released near the top after a
5 m free fall, matrix test law (``default_test_law``), one evaluation line at x = 185 m.

Timed: the batch engine (compiled kernel, all boulders, ``--workers`` threads) and, in the same run, a
plain per-boulder loop (``simulate(..., n_boulders=1, engine="numpy")`` called once per boulder, same
physics) on a subset; the ratio is per trajectory. The peer (RockGIS) is ~1,500 trajectories/s on one core.

Also printed: the machine load (``os.getloadavg``, other processes share the cores: the wall time is only
meaningful next to it), the CPU time of the batch run, whether the numba compile came from the on-disk cache,
and the physics summary (impacts and events per boulder, end reasons, runout, H^max / Ec^max at the line).

Run: .venv/bin/python benchmarks/bench_trajectory.py [--n 10000] [--loop 100] [--workers 2] [--repeat 3]
"""

from __future__ import annotations

import argparse
import glob
import os
import time

import numpy as np

from rockpipe.trajectory import GridSpec, Raster, Release, SoilParams, Zones, default_test_law, simulate, \
    surface_from_dem

PEER = 1500.0


def bench_slope(seed: int = 0, cell: float = 2.0, length: float = 570.0, width: float = 100.0,
                angle: float = 38.0, x_flat: float = 400.0, transition: float = 70.0, rough: float = 0.3) -> Raster:
    """The benchmark DEM (x downslope): 38 deg, flattening between ``x_flat`` and ``x_flat + transition``."""
    spec = GridSpec(0.0, 0.0, cell, cell, int(round(length / cell)), int(round(width / cell)))
    xc, yc = spec.centres()
    t = np.tan(np.radians(angle))
    # gradient t up to x_flat, linearly down to 0 at x_flat + transition; z = integral, 0 at the far end
    s = np.clip((xc - x_flat) / transition, 0.0, 1.0)
    grad = t * (1.0 - s)
    z = np.concatenate([[0.0], np.cumsum(0.5 * (grad[1:] + grad[:-1]) * np.diff(xc))])
    z = z[-1] - z
    Z = np.tile(z, (spec.nrows, 1)) + np.random.default_rng(seed).uniform(-rough, rough, (spec.nrows, spec.ncols))
    return Raster(Z, spec)


def setup():
    surf = surface_from_dem(bench_slope())
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    rel = Release(polygons=[np.array([[4, 40], [12, 40], [12, 60], [4, 60]], float)],
                  volume=("normal", 0.8, 0.15), fall_height=5.0)
    return surf, zones, rel, default_test_law(), [[[185.0, 0.0], [185.0, 100.0]]]


def _load() -> str:
    return "load average %.2f %.2f %.2f" % os.getloadavg()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000, help="boulders of the batch run")
    ap.add_argument("--loop", type=int, default=100, help="boulders of the per-boulder loop")
    ap.add_argument("--workers", type=int, default=2, help="threads of the compiled kernel")
    ap.add_argument("--repeat", type=int, default=3, help="batch runs (the fastest is reported)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    import rockpipe.trajectory.kernel as kn
    cached = bool(glob.glob(os.path.join(os.path.dirname(kn.__file__), "__pycache__", "kernel.run_chunk*.nbi")))
    surf, zones, rel, law, lines = setup()
    print(f"before: {_load()}")
    t = time.perf_counter()
    simulate(surf, zones, rel, law, 4, seed=a.seed, lines=lines, record_paths=2, workers=a.workers)
    print(f"warm-up {time.perf_counter() - t:.1f} s ({'numba cache found: loaded, not compiled' if cached else 'numba compile (no cache yet; cached for the next run)'})")
    best = None
    for _ in range(max(a.repeat, 1)):
        t, c = time.perf_counter(), os.times()
        r = simulate(surf, zones, rel, law, a.n, seed=a.seed, lines=lines, record_paths=100, record_impacts=100,
                     workers=a.workers)
        dt, c2 = time.perf_counter() - t, os.times()
        cpu = (c2.user - c.user) + (c2.system - c.system)
        print(f"  batch run: {dt:.2f} s wall, {cpu:.2f} s CPU ({_load()})")
        if best is None or dt < best[0]:
            best = (dt, cpu)
    dt, cpu = best
    rate = a.n / dt
    print(f"batch ({r.settings['engine']}, {a.workers} workers): {a.n} trajectories in {dt:.2f} s wall "
          f"({cpu:.2f} s CPU): {rate:.0f} trajectories/s, {rate / PEER:.2f} x the peer (RockGIS, 1,500/s on one core)")
    print(f"  CPU per trajectory {1e6 * cpu / a.n:.0f} us -> {a.n / cpu:.0f} trajectories/s per core of CPU, "
          f"{a.n / cpu / PEER:.2f} x the peer per core (load-independent to first order; wall depends on free cores)")
    print(f"  {r.n_impacts.mean():.1f} impacts/boulder (bounces and rolling onsets), {r.n_steps.mean():.0f} events/boulder "
          f"(flight cell steps and rolling steps)")
    ro = r.reason == 1
    print("  reasons:", r.reason_counts(), " stop x of stopped boulders 5/50/95 % [m]:",
          np.round(np.percentile(r.stop_position[ro, 0], [5, 50, 95]), 1))
    print(f"  EL1 (x = 185 m): crossed {100 * r.line_crossed[:, 0].mean():.1f} %, H^max {np.nanmean(r.line_hmax):.2f}"
          f" +- {np.nanstd(r.line_hmax):.2f} m, Ec^max {np.nanmean(r.line_ecmax) / 1e3:.0f} +- "
          f"{np.nanstd(r.line_ecmax) / 1e3:.0f} kJ; max energy along the path {r.max_energy.mean() / 1e3:.0f} kJ")
    if a.loop:
        t = time.perf_counter()
        for k in range(a.loop):
            simulate(surf, zones, rel, law, 1, seed=a.seed + k, lines=lines, record_paths=0, engine="numpy")
        dl = time.perf_counter() - t
        lr = a.loop / dl
        print(f"per-boulder loop (numpy, one boulder per call): {a.loop} trajectories in {dl:.2f} s: {lr:.1f} "
              f"trajectories/s ({_load()})")
        print(f"ratio batch / per-boulder loop: {rate / lr:.0f} x")
    print(f"target: {a.n} trajectories in <= 2 s on 2 cores -> {'met' if dt <= 2.0 else 'NOT met'} ({dt:.2f} s wall; "
          f"{_load()})")


if __name__ == "__main__":
    main()

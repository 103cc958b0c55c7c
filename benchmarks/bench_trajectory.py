"""Benchmark: boulders per second, 10,000 boulders on a 200 x 200 synthetic slope.

Run: .venv/bin/python benchmarks/bench_trajectory.py [n_boulders]
"""

from __future__ import annotations

import sys
import time

import numpy as np

from rockpipe.trajectory import GridSpec, Raster, Release, SoilParams, Zones, default_test_law, simulate, \
    surface_from_dem


def main(n: int = 10_000) -> None:
    spec = GridSpec(0.0, 0.0, 1.0, 1.0, 200, 200)
    xc, yc = spec.centres()
    X, Y = np.meshgrid(xc, yc)
    # 35 deg slope over 120 m with some roughness, then a flat runout
    rough = 0.3 * np.sin(X / 3.0) * np.cos(Y / 4.0)
    Z = np.where(X < 120, (120 - X) * np.tan(np.radians(35)), 0.0) + rough
    surf = surface_from_dem(Raster(Z, spec))
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    rel = Release(polygons=[np.array([[3, 80], [10, 80], [10, 120], [3, 120]], float)],
                  volume=("normal", 0.8, 0.15), fall_height=5.0)
    t = time.perf_counter()
    r = simulate(surf, zones, rel, default_test_law(), n, seed=0, lines=[[[130, 0], [130, 200]]], record_paths=100)
    dt = time.perf_counter() - t
    print(f"{n} boulders in {dt:.2f} s: {n / dt:.0f} boulders/s, {len(r.impacts) / dt:.0f} impacts/s, "
          f"mean impacts/boulder {r.n_impacts.mean():.1f}")
    print("reasons:", r.reason_counts(), " stop x 5/50/95 %:", np.percentile(r.stop_position[:, 0], [5, 50, 95]))


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 10_000)

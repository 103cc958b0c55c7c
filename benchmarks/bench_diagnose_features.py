"""Benchmark: the features of resampled roughness ensembles (the inner loop of a diagnosis's bootstrap).

The resampling bootstrap of an ensemble (:meth:`rockpipe.diagnose.core.Diagnosis._bootstrap_interval`)
computes the features of every resample and of its 16 realisations; the per-line records
(:meth:`TrajectorySample.line_arrays` and :meth:`TrajectorySample.line_crossings`) were most of that
time while they were read with row-masked DataFrame copies. Timed in the same run, on the same
resamples: the current column-array readers, and a reference with the row-masked copies (the readers of
session 8, patched in); every feature is checked equal between the two, and the ratio is printed.

Set-up: the blind benchmark's slope (``benchmark.SLOPE``), one terrain-roughness ensemble of
``benchmark.N_SIMULATED`` boulders per realisation at 0.8 m, ``--resamples`` bootstrap resamples.

Run: .venv/bin/python benchmarks/bench_diagnose_features.py [--resamples 10] [--seed 3]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np


def _masked_line_arrays(self, name):
    """Reference reader (row-masked DataFrame copy) of ``TrajectorySample.line_arrays``."""
    cache = self.__dict__.setdefault("_by_line", {})
    if name not in cache:
        rec = self.lines[self.lines["line"].to_numpy() == name]
        cache[name] = (rec["height"].to_numpy(float), rec["energy"].to_numpy(float), rec["speed"].to_numpy(float))
    return cache[name]


def _masked_line_crossings(self, name, release=None):
    """Reference reader (``.loc[mask, cols]`` copy) of ``TrajectorySample.line_crossings``."""
    cache = self.__dict__.setdefault("_crossings", {})
    if (name, release) not in cache:
        if {"x", "y"} <= set(self.lines.columns):
            here = self.lines["line"].to_numpy() == name
            if release is not None:
                here &= self.release_of("lines") == release
            xy = self.lines.loc[here, ["x", "y"]].to_numpy(float)
            cache[(name, release)] = xy[np.isfinite(xy).all(1)]
        else:
            cache[(name, release)] = np.zeros((0, 2))
    return cache[(name, release)]


def _features_of(level, resamples) -> tuple[float, list]:
    """Wall time [s] of the features of every resample and of its parts, and those features."""
    t = time.perf_counter()
    out = []
    for r in resamples:
        out.append(level.features(r))
        out.extend(level.features(p) for p in getattr(r, "parts", ()))
    return time.perf_counter() - t, out


def _drop_caches(samples) -> None:
    for s in samples:
        for p in (s, *getattr(s, "parts", ())):
            for key in ("_by_line", "_crossings", "_features", "_columns", "_on_line_masks"):
                p.__dict__.pop(key, None)


def _same(a: list, b: list) -> bool:
    for fa, fb in zip(a, b):
        if fa.keys() != fb.keys():
            return False
        for k in fa:
            x, y = np.asarray(fa[k], float), np.asarray(fb[k], float)
            if x.shape != y.shape or not np.array_equal(x, y, equal_nan=True):
                return False
    return len(a) == len(b)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resamples", type=int, default=10, help="bootstrap resamples of the ensemble")
    ap.add_argument("--seed", type=int, default=3)
    a = ap.parse_args()
    from rockpipe.diagnose import benchmark as B
    from rockpipe.diagnose.synthetic import write_synthetic_scenario
    from rockpipe.diagnose.trajectory import TrajectoryLevel, TrajectorySample

    with tempfile.TemporaryDirectory() as tmp:
        level = TrajectoryLevel(write_synthetic_scenario(tmp, **B.SLOPE), n_boulders=B.N_SIMULATED)
        level.simulate(None, None, 0)
        rough = next(c for c in level.candidates() if c.mechanism == "terrain_roughness")
        ensemble = level.simulate(rough, 0.8, a.seed)
    rng = np.random.default_rng(a.seed)
    resamples = [level.resample(ensemble, rng) for _ in range(a.resamples)]
    print("load before: %.2f %.2f %.2f" % os.getloadavg())
    _drop_caches(resamples)
    t_new, f_new = _features_of(level, resamples)
    _drop_caches(resamples)
    current = TrajectorySample.line_arrays, TrajectorySample.line_crossings
    TrajectorySample.line_arrays, TrajectorySample.line_crossings = _masked_line_arrays, _masked_line_crossings
    try:
        t_ref, f_ref = _features_of(level, resamples)
    finally:
        TrajectorySample.line_arrays, TrajectorySample.line_crossings = current
    print(f"features of {a.resamples} resampled ensembles ({len(f_new)} feature sets): column arrays "
          f"{t_new:.2f} s, row-masked copies (reference, same run) {t_ref:.2f} s; "
          f"ratio {t_ref / t_new:.2f}x; identical features: {_same(f_new, f_ref)}")
    print("load after: %.2f %.2f %.2f" % os.getloadavg())


if __name__ == "__main__":
    main()

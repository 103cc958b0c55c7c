"""``rockpipe trajectory run SCENARIO.toml --out DIR [--boulders N] [--seed S]``.

Wire into :mod:`rockpipe.cli` with::

    from .trajectory.cli import add_parser as _add_trajectory_parser
    _add_trajectory_parser(sub)
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``trajectory`` command (with its ``run`` sub-command) to ``subparsers``."""
    traj = subparsers.add_parser("trajectory", help="3D rockfall trajectories (paper section 4.2)")
    tsub = traj.add_subparsers(dest="trajectory_command", required=True)
    run = tsub.add_parser("run", help="simulate a scenario and write the run folder (rasters, lines, stops, "
                                      "trajectories, contour, maps, manifest)")
    run.add_argument("scenario", help="scenario file (TOML, see docs/trajectory.md)")
    run.add_argument("--out", required=True, help="run folder to write (created; files are overwritten)")
    run.add_argument("--boulders", type=int, default=None, help="number of boulders (overrides "
                                                                "simulation.n_boulders)")
    run.add_argument("--seed", type=int, default=None, help="random seed (overrides simulation.seed)")
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.set_defaults(func=cmd_run)
    return traj


def run_scenario(scenario_path, out, *, boulders: int | None = None, seed: int | None = None):
    """Load, simulate and write; returns ``(result, manifest)``."""
    from .engine import simulate
    from .outputs import write_outputs
    from .scenario import load_scenario

    from rockpipe.errors import InputError

    if boulders is not None and boulders < 1:
        raise InputError("--boulders", boulders, "an integer >= 1")
    if seed is not None and seed < 0:
        raise InputError("--seed", seed, "an integer >= 0")
    t0 = time.perf_counter()
    sc = load_scenario(scenario_path, overrides={"n_boulders": boulders, "seed": seed})
    surf, zones, release, law, lines = sc.load()
    t1 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        result = simulate(surf, zones, release, law, sc.n_boulders, sc.seed, lines=[p for _, p in lines],
                          **sc.simulate_kwargs)
    t2 = time.perf_counter()
    result.settings["density"] = release.density
    result.settings["warnings"] = [str(w.message) for w in caught]
    o = sc.outputs
    manifest = write_outputs(result, out, surf, lines=lines, inputs=sc.input_files(), scenario=sc.source,
                             contour_level=o["contour_level"], percentiles=tuple(o["percentiles"]),
                             trajectories=o["trajectories"], histogram_bins=o["histogram_bins"], png=o["png"],
                             timings={"load": round(t1 - t0, 3), "simulate": round(t2 - t1, 3)})
    return result, manifest


def _fmt(v, unit=""):
    return "-" if v is None else f"{v:.4g}{unit}"


def cmd_run(args) -> int:
    out = Path(args.out)
    result, man = run_scenario(args.scenario, out, boulders=args.boulders, seed=args.seed)
    summary = {"folder": str(out.resolve()), "n_boulders": man["n_boulders"], "seed": man["seed"],
               "end_reasons": man["end_reasons"], "runout_stopped": man["runout_stopped"], "lines": man["lines"],
               "timings": man["timings"]}
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
        return 0
    t = man["timings"]
    print(f"{man['n_boulders']} boulders, seed {man['seed']}: simulated in {t['simulate']:.1f} s "
          f"({man['n_boulders'] / max(t['simulate'], 1e-9):.0f} boulders/s), {man['n_impacts']} impacts")
    print("  end reasons: " + ", ".join(f"{k} {v}" for k, v in man["end_reasons"].items()))
    ro = man["runout_stopped"]
    if ro:
        print(f"  runout of stopped boulders [m]: p5 {ro['p5']:.1f}  p50 {ro['p50']:.1f}  p95 {ro['p95']:.1f}  "
              f"max {ro['max']:.1f}")
    for ln in man["lines"]:
        print(f"  line {ln['line']}: crossed by {ln['n_crossed']} ({100 * ln['fraction']:.1f} %)  "
              f"H^max p50 {_fmt(ln['H_max_p50'], ' m')} p95 {_fmt(ln['H_max_p95'], ' m')}  "
              f"Ec^max p50 {_fmt(ln['Ec_max_p50'] and ln['Ec_max_p50'] / 1e3, ' kJ')} "
              f"p95 {_fmt(ln['Ec_max_p95'] and ln['Ec_max_p95'] / 1e3, ' kJ')}")
    if man["n_clamped"]:
        print(f"  warning: {man['n_clamped']} impacts had R_b/R_m clamped to the bounce law's fitted range")
    print(f"  run folder {out.resolve()} (manifest.json, rasters/, stops, lines, trajectories.vtu, "
          f"contour.geojson, maps); outputs written in {t['write_outputs']:.1f} s")
    return 0

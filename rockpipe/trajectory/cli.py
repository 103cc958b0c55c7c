"""``rockpipe trajectory run SCENARIO.toml --out DIR [--boulders N] [--seed S]`` and
``rockpipe trajectories --terrain T --zones Z --release R --posterior-library L --n N --seed S --out DIR``.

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
    run.add_argument("--workers", type=int, default=None, help="threads of the compiled kernel (default: all)")
    run.add_argument("--energy-cap", dest="energy_cap", action=argparse.BooleanOptionalAction, default=None,
                     help="cap the kinetic energy after a bounce at its value before (overrides "
                          "simulation.energy_cap; default on; --no-energy-cap = the paper's law)")
    run.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="run the boulder chunks on this Dask scheduler (tcp://host:port); same results")
    run.set_defaults(func=cmd_run)

    tr = subparsers.add_parser("trajectories", help="simulate trajectories from files (terrain, zones, release, "
                                                    "posterior library) without a scenario file")
    tr.add_argument("--terrain", required=True, help="DEM (.asc, .tif) or mesh (.stl, .obj, .vtu, ...)")
    tr.add_argument("--zones", required=True, help="zones: GeoJSON polygons with R_m / grain_shape properties, "
                                                   "or a zone-id raster (.asc, .tif) with --soil")
    tr.add_argument("--soil", action="append", default=[], metavar="ID:R_m[:SHAPE]",
                    help="soil of a zone id (repeatable; completes or overrides the GeoJSON properties)")
    tr.add_argument("--release", required=True, help="release areas (GeoJSON polygons) or a point 'x,y'")
    tr.add_argument("--posterior-library", required=True, dest="library",
                    help="posterior library (rockpipe.bouncing.library.PosteriorLibrary.load)")
    tr.add_argument("--n", type=int, default=10_000, help="number of boulders (10000)")
    tr.add_argument("--seed", type=int, default=0, help="random seed (0)")
    tr.add_argument("--out", required=True, help="run folder to write")
    tr.add_argument("--lines", default=None, help="evaluation lines (GeoJSON LineStrings)")
    tr.add_argument("--volume", type=float, nargs=2, default=(0.8, 0.15), metavar=("MEAN", "SD"),
                    help="boulder volume, normal [m^3] (0.8 0.15)")
    tr.add_argument("--density", type=float, default=2650.0, help="rock density [kg/m^3] (2650)")
    tr.add_argument("--fall-height", type=float, default=0.0, help="free-fall height [m] (0)")
    tr.add_argument("--crs", default=None, help="CRS of the terrain when the file has none")
    tr.add_argument("--workers", type=int, default=None, help="threads of the compiled kernel (default: all)")
    tr.add_argument("--energy-cap", dest="energy_cap", action=argparse.BooleanOptionalAction, default=None,
                    help="cap the kinetic energy after a bounce at its value before (default on; "
                         "--no-energy-cap = the paper's law)")
    tr.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="run the boulder chunks on this Dask scheduler (tcp://host:port); same results")
    tr.add_argument("--json", action="store_true", help="print the summary as JSON")
    tr.set_defaults(func=cmd_trajectories)
    return traj


def scenario_for_files(terrain, zones, release, library, *, n=10_000, seed=0, lines=None, soils=(),
                       volume=(0.8, 0.15), density=2650.0, fall_height=0.0, crs=None) -> dict:
    """The scenario document of ``rockpipe trajectories`` (validated like a scenario file)."""
    from rockpipe.errors import InputError
    doc = {"terrain": {"path": str(terrain)}, "zones": {}, "release": {}, "bounce": {"law": "library",
                                                                                      "library": str(library)},
           "simulation": {"n_boulders": n, "seed": seed}}
    if crs:
        doc["terrain"]["crs"] = crs
    z = str(zones)
    doc["zones"]["polygons" if z.lower().endswith((".geojson", ".json")) else "raster"] = z
    st = {}
    for item in soils:
        parts = str(item).split(":")
        try:
            st[parts[0]] = {"R_m": float(parts[1])}
            int(parts[0])
        except (IndexError, ValueError):
            raise InputError("--soil", item, "ID:R_m or ID:R_m:SHAPE, e.g. 1:0.25:sphere") from None
        if len(parts) > 2:
            st[parts[0]]["grain_shape"] = parts[2]
    if st:
        doc["zones"]["soils"] = st
    r = str(release)
    if r.lower().endswith((".geojson", ".json")):
        doc["release"]["polygons"] = r
    else:
        try:
            x, y = (float(v) for v in r.split(","))
        except ValueError:
            raise InputError("--release", r, "a GeoJSON file of polygons or a point 'x,y'") from None
        doc["release"]["points"] = [[x, y]]
    doc["release"].update(volume={"distribution": "normal", "mean": float(volume[0]), "sd": float(volume[1])},
                          density=float(density), fall_height=float(fall_height))
    if lines:
        doc["lines"] = str(lines)
    return doc


def _progress_bar(n):
    """A tqdm bar on a terminal (stderr), else None."""
    import sys
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm
    return tqdm(total=n, unit="boulder", desc="trajectories", file=sys.stderr)


def cmd_trajectories(args) -> int:
    from rockpipe.checks import check_range
    from .scenario import scenario_from_dict
    check_range("--n", args.n, 1, integer=True)
    check_range("--seed", args.seed, 0, integer=True)
    doc = scenario_for_files(args.terrain, args.zones, args.release, args.library, n=args.n, seed=args.seed,
                             lines=args.lines, soils=args.soil, volume=args.volume, density=args.density,
                             fall_height=args.fall_height, crs=args.crs)
    sc = scenario_from_dict(doc, Path.cwd())
    if args.workers is not None:
        sc.simulate_kwargs["workers"] = args.workers
    if getattr(args, "scheduler", None):
        sc.simulate_kwargs["scheduler"] = args.scheduler
    if getattr(args, "energy_cap", None) is not None:
        sc.simulate_kwargs["energy_cap"] = bool(args.energy_cap)
    result, man = run_loaded(sc, Path(args.out))
    return _print_summary(args, Path(args.out), man)


def run_scenario(scenario_path, out, *, boulders: int | None = None, seed: int | None = None,
                 workers: int | None = None, scheduler: str | None = None, energy_cap: bool | None = None):
    """Load, simulate and write; returns ``(result, manifest)``."""
    from .engine import simulate
    from .outputs import write_outputs
    from .scenario import load_scenario

    from rockpipe.checks import check_range

    if boulders is not None:
        check_range("--boulders", boulders, 1, integer=True)
    if seed is not None:
        check_range("--seed", seed, 0, integer=True)
    sc = load_scenario(scenario_path, overrides={"n_boulders": boulders, "seed": seed})
    if workers is not None:
        sc.simulate_kwargs["workers"] = workers
    if scheduler:
        sc.simulate_kwargs["scheduler"] = scheduler
    if energy_cap is not None:
        sc.simulate_kwargs["energy_cap"] = bool(energy_cap)
    return run_loaded(sc, out)


def run_loaded(sc, out):
    """Simulate a validated :class:`~rockpipe.trajectory.scenario.Scenario` and write ``out``."""
    from .engine import simulate
    from .outputs import write_outputs
    t0 = time.perf_counter()
    surf, zones, release, law, lines = sc.load()
    t1 = time.perf_counter()
    bar = _progress_bar(sc.n_boulders)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        try:
            result = simulate(surf, zones, release, law, sc.n_boulders, sc.seed, lines=[p for _, p in lines],
                              progress=bar.update if bar is not None else None, **sc.simulate_kwargs)
        finally:
            if bar is not None:
                bar.close()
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
    result, man = run_scenario(args.scenario, out, boulders=args.boulders, seed=args.seed, workers=args.workers,
                               scheduler=getattr(args, "scheduler", None),
                               energy_cap=getattr(args, "energy_cap", None))
    return _print_summary(args, out, man)


def _print_summary(args, out, man) -> int:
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
    if man.get("n_capped"):
        print(f"  energy cap: {man['n_capped']} bounces scaled down so that they create no energy")
    if man["n_clamped"]:
        print(f"  warning: {man['n_clamped']} impacts had R_b/R_m clamped to the bounce law's fitted range")
    print(f"  run folder {out.resolve()} (manifest.json, rasters/, stops, lines, trajectories.vtu, "
          f"contour.geojson, maps); outputs written in {t['write_outputs']:.1f} s")
    return 0

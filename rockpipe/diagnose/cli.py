"""``rockpipe diagnose impact | trajectory | benchmark``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``rockpipe diagnose`` on the main parser's subparsers."""
    p = subparsers.add_parser("diagnose", help="mismatch discovery: locate, name and model missing physics "
                                               "(docs/diagnose.md)")
    sub = p.add_subparsers(dest="diagnose_command", required=True)

    imp = sub.add_parser("impact", help="recorded impacts against the DEM model of the soil and boulder")
    imp.add_argument("--observed", required=True, help="impacts CSV: v_in, alpha_in, omega_in, vt_out, vn_out"
                                                       "[, omega_out, boulder_radius, id]")
    imp.add_argument("--setup", required=True, help="SETUP.toml ([soil], [boulder], [simulation])")
    imp.add_argument("--out", required=True, help="folder for report.json and report.html")
    imp.add_argument("--seed", type=int, default=0, help="root seed of the simulations (default 0)")
    imp.add_argument("--replicates", type=int, default=2, help="simulated impacts per recorded condition")
    imp.add_argument("--mechanisms", nargs="*", default=None, help="catalogue subset")
    imp.add_argument("--cache", default=None, help="cache folder of beds and impacts")
    imp.add_argument("--scatter-beds", type=int, default=None,
                     help="extra beds of the bed-to-bed variance, simulated once (default 12; 0: the replicates only)")
    imp.add_argument("--no-signature-tests", action="store_true",
                     help="no directional component per probe signature (saves a second baseline and the probes "
                          "at the start; default: on)")
    imp.add_argument("--calibrate", action="store_true",
                     help="fit the one mechanism of --mechanisms (e.g. porosity) even when nothing disagrees, "
                          "and report its estimate and 95 %% interval (report.json: calibration)")
    imp.add_argument("--quiet", action="store_true", help="no progress bar")
    imp.add_argument("--json", action="store_true", help="print report.json")
    imp.set_defaults(func=_cmd_impact)

    tr = sub.add_parser("trajectory", help="field recordings against the trajectory engine")
    tr.add_argument("--observed", required=True, help="CSV of stop points (x, y [m]) and/or line records "
                                                      "(line, height [m], energy [kJ][, speed [m/s]])")
    tr.add_argument("--scenario", required=True, help="scenario TOML of 'rockpipe trajectory run'")
    tr.add_argument("--out", required=True, help="folder for report.json and report.html")
    tr.add_argument("--seed", type=int, default=0, help="root seed of the simulations (default 0)")
    tr.add_argument("--boulders", type=int, default=None, help="boulders per simulation "
                                                               "(default max(scenario's, 2000))")
    tr.add_argument("--mechanisms", nargs="*", default=None, help="catalogue subset")
    tr.add_argument("--workers", type=int, default=None, help="threads of the compiled kernel (default: all; "
                                                              "the results do not depend on it)")
    tr.add_argument("--calibrate", nargs="?", const=True, default=False, metavar="LOCATION",
                    help="fit one candidate even when nothing disagrees and report its estimate and 95 %% interval "
                         "(report.json: calibration): the one candidate of --mechanisms, or the one at LOCATION "
                         "(e.g. --mechanisms zone_dissipation --calibrate 'zone 2')")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.add_argument("--json", action="store_true", help="print report.json")
    tr.set_defaults(func=_cmd_trajectory)

    bm = sub.add_parser("benchmark", help="blind benchmark: hidden mechanisms, null cases, an out-of-catalogue "
                                          "effect; prints the confusion matrix")
    bm.add_argument("--level", choices=["impact", "trajectory", "both"], default="trajectory")
    bm.add_argument("--cases", type=int, default=20, help="cases per level (default 20)")
    bm.add_argument("--seed", type=int, default=0, help="seed of the case draws (default 0)")
    bm.add_argument("--out", required=True, help="folder for the cases, benchmark.json and confusion.csv")
    bm.add_argument("--reports", action="store_true", help="also write each case's report")
    bm.add_argument("--quiet", action="store_true", help="no progress bar")
    bm.set_defaults(func=_cmd_benchmark)
    return p


def _check_seed(seed):
    from rockpipe.errors import InputError
    if seed < 0:
        raise InputError("--seed", seed, "an integer >= 0")


def _print(result, as_json: bool) -> int:
    from .report import summary_text
    if as_json:
        print(Path(result.report_json).read_text())
        return 0
    print(f"verdict: {result.verdict}")
    text = summary_text(result).replace("<b>", "").replace("</b>", "")
    print(text)
    print(f"report {result.report_html}")
    return 0


def _cmd_impact(args) -> int:
    from . import diagnose_impact
    _check_seed(args.seed)
    r = diagnose_impact(args.observed, args.setup, args.out, seed=args.seed, progress=not args.quiet,
                        mechanisms=args.mechanisms, replicates=args.replicates, cache_dir=args.cache,
                        scatter_beds=args.scatter_beds,
                        signature_tests=False if args.no_signature_tests else None, calibrate=args.calibrate)
    return _print(r, args.json)


def _cmd_trajectory(args) -> int:
    from . import diagnose_trajectory
    _check_seed(args.seed)
    r = diagnose_trajectory(args.observed, args.scenario, args.out, seed=args.seed, progress=not args.quiet,
                            n_boulders=args.boulders, mechanisms=args.mechanisms, workers=args.workers,
                            calibrate=args.calibrate)
    return _print(r, args.json)


def _cmd_benchmark(args) -> int:
    from .benchmark import format_confusion, run_benchmark
    _check_seed(args.seed)
    levels = ["impact", "trajectory"] if args.level == "both" else [args.level]
    ok = True
    for level in levels:
        summary = run_benchmark(level, args.cases, args.seed, Path(args.out) / level, reports=args.reports,
                                progress=not args.quiet)
        print(format_confusion(summary))
        print(json.dumps(summary["scores"], indent=2))
        ok = ok and summary["scores"]["targets_met"]
    return 0 if ok else 1

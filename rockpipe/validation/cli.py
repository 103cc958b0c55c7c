"""``rockpipe validate authume|chant_sura|tschamut|all --data-dir DIR --out DIR``.

Wire into :mod:`rockpipe.cli` with::

    from .validation.cli import add_parser as add_validation_parser
    add_validation_parser(sub)
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)

DATASETS = ("authume", "chant_sura", "tschamut")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``validate`` command to ``subparsers``."""
    p = subparsers.add_parser("validate", help="validate on the real field recordings (../shared/data): "
                                               "Authume, Chant Sura, Tschamut; writes report.html + metrics.json")
    p.add_argument("dataset", choices=DATASETS + ("all",), help="data set to validate on ('all': the three)")
    p.add_argument("--data-dir", default=None,
                   help="folder holding authume/, chant_sura_2020/, tschamut_2014/ (default: ../shared/data "
                        "beside the repository)")
    p.add_argument("--out", required=True, help="output folder (with 'all': one sub-folder per data set)")
    p.add_argument("--seed", type=int, default=0, help="random seed (0)")
    p.add_argument("--library", default=None, help="posterior library folder (default: the one in rockpipe/data, "
                                                   "else the synthetic default_test_law)")
    p.add_argument("--boulders", type=int, default=None,
                   help="Authume: total boulders (4000); Tschamut: boulders per release (200); "
                        "Chant Sura: draws per event (4000)")
    p.add_argument("--engine", default="auto", choices=("auto", "numba", "numpy"),
                   help="trajectory engine of rockpipe.trajectory.simulate (auto)")
    p.add_argument("--workers", type=int, default=None, help="threads of the compiled kernel (default: all)")
    p.add_argument("--diagnose", action="store_true",
                   help="also run the mismatch discovery (rockpipe.diagnose): trajectory level on the Authume and "
                        "Tschamut stops, impact level (DEM, an assumed soil) on the Chant Sura events; implies "
                        "--calibrate")
    p.add_argument("--calibrate", action="store_true",
                   help="also run the calibration step on a seeded half of the recordings, scored on the other "
                        "half (Authume: a zone's dissipation; Tschamut: the soil's R_b/R_m)")
    p.add_argument("--json", action="store_true", help="print the headline metrics as JSON")
    p.set_defaults(func=cmd_validate)
    return p


def headline(name: str, m: dict) -> dict:
    """The few numbers worth printing for a data set."""
    out = _headline(name, m)
    d = m.get("diagnosis")
    if d:
        out["diagnosis"] = {"verdict": d.get("verdict", d.get("status")),
                            "named": (d.get("mechanism") or {}).get("name"),
                            "where": (d.get("mechanism") or {}).get("location")}
    c = m.get("calibration")
    if c and c.get("status") == "run":
        key = "energy_distance_xy_m" if name == "authume" else "crps_mean_m"
        f = c.get("fit", {})
        what = (f"zone_dissipation factor, zone {f.get('zone')}" if name == "authume" else c.get("parameter"))
        out["calibration"] = {"parameter": what, "value": f.get("factor", f.get("estimate")), f"held_out_{key}": {
            "before": c["before"]["held_out"].get(key), "after": c["after"]["held_out"].get(key)}}
    return out


def _headline(name: str, m: dict) -> dict:
    if name == "authume":
        rp, rk = m["rockpipe_vs_observed"], m["rockable_all_shapes_vs_observed"]
        return {"energy_distance_xy_m": {"rockpipe": rp["energy_distance_xy_m"],
                                         "rockable": rk["energy_distance_xy_m"]},
                "runout_median_m": {"observed": m["observed"]["runout_median_m"], "rockpipe": rp["runout_median_m"],
                                    "rockable": rk["runout_median_m"]},
                "share_obs_inside_pass_frequency": {"1%": rp["share_obs_inside_pass_frequency_0.01"],
                                                    "5%": rp["share_obs_inside_pass_frequency_0.05"]}}
    if name == "chant_sura":
        return {law: {"energy_score_mps": m[law]["energy_score_mean_mps"],
                      "log_score_median": m[law]["log_score_median"],
                      "coverage_50": m[law]["coverage_0.5"]["all_components"],
                      "coverage_90": m[law]["coverage_0.9"]["all_components"]} for law in ("model", "classical")}
    return {k: m.get(k) for k in ("coverage_50", "coverage_90", "runout_mae_m", "runout_bias_m",
                                  "energy_distance_runout_m", "share_obs_inside_pass_frequency_0.01")}


def run_one(name: str, data_dir, out: Path, args) -> dict:
    """Run one validation with the command-line options."""
    kw = {"seed": args.seed, "library": args.library}
    if name == "authume":
        from .authume import validate_authume
        return validate_authume(data_dir, out, n_boulders=args.boulders or 4000, workers=args.workers,
                                engine=args.engine, diagnose=args.diagnose,
                                calibrate=bool(args.calibrate or args.diagnose), **kw)
    if name == "chant_sura":
        from .chant_sura import validate_chant_sura
        return validate_chant_sura(data_dir, out, n_draws=args.boulders or 4000, diagnose=args.diagnose, **kw)
    from .tschamut import validate_tschamut
    return validate_tschamut(data_dir, out, n_each=args.boulders or 200, workers=args.workers, engine=args.engine,
                             diagnose=args.diagnose, calibrate=bool(args.calibrate or args.diagnose), **kw)


def cmd_validate(args) -> int:
    from .common import default_data_dir

    data_dir = Path(args.data_dir) if args.data_dir else default_data_dir()
    names = DATASETS if args.dataset == "all" else (args.dataset,)
    summary = {}
    for name in names:
        out = Path(args.out) / name if args.dataset == "all" else Path(args.out)
        m = run_one(name, data_dir, out, args)
        summary[name] = {"report": str(out / "report.html"), "bounce_law": m["bounce_law"],
                         "elapsed_s": m["elapsed_s"], **headline(name, m)}
        if not args.json:
            print(f"{name}: {out / 'report.html'} ({m['elapsed_s']:.1f} s; law: {m['bounce_law']})")
            for k, v in headline(name, m).items():
                print(f"  {k}: {json.dumps(v)}")
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    return 0

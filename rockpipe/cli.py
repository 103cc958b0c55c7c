"""The ``rockpipe`` command line.

User errors (:class:`rockpipe.errors.RockpipeError`) are printed as one
clear message without a traceback, with exit code 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path

from . import __version__
from .errors import RockpipeError

log = logging.getLogger("rockpipe")


def _add_engine(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--engine", default=None,
                        help="'python' (in-process LAMMPS) or the path of an lmp executable; "
                             "default: $ROCKPIPE_LMP, then the in-process binding, then lmp on the PATH")


def _cmd_sample(args) -> int:
    from .dem.sample import generate_sample
    from .dem.settings import SampleSettings

    settings = SampleSettings(grain_shape=args.shape, generation_friction_deg=args.friction,
                              width_ratio=args.width_ratio, depth_ratio=args.depth_ratio, seed=args.seed)
    sample = generate_sample(settings, args.out, engine=args.engine, n_points=args.points)
    summary = {k: v for k, v in sample.to_dict().items() if k != "impact_points"}
    summary["n_impact_points"] = len(sample.impact_points)
    summary["folder"] = str(sample.folder)
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        print(f"sample written to {sample.folder}")
        print(f"  shape {settings.grain_shape}, generation friction {settings.generation_friction_deg} deg, "
              f"seed {settings.seed}")
        print(f"  porosity {sample.porosity:.4f}  grains {sample.n_grains}  discs {sample.n_discs}  "
              f"mass ratio {sample.mass_ratio:.2f}  depth {sample.depth:.3f} m  dt {sample.timestep:.3g} s")
    return 0


def _impact_settings(args):
    from .dem.settings import ImpactSettings

    return ImpactSettings(radius_ratio=args.radius_ratio, speed=args.speed, angle_deg=args.angle,
                          spin=args.spin, x=args.x, point=args.point)


def _cmd_impact(args) -> int:
    from .dem.impact import run_impact

    out = args.out or tempfile.mkdtemp(prefix="rockpipe-impact-")
    result = run_impact(args.sample, _impact_settings(args), out, engine=args.engine)
    if args.json:
        payload = result.to_dict()
        payload["folder"] = str(Path(out).resolve())
        print(json.dumps(payload, indent=2, sort_keys=True))
    else:
        print(f"impact at x = {result.x:.3f} m, R_b = {result.radius:.3f} m, status {result.status}")
        print("  V_in  = (%+.4f, %+.4f, %+.4f) m/s" % result.v_in)
        print("  V_re  = (%+.4f, %+.4f, %+.4f) m/s" % result.v_re)
        print(f"  contact {result.contact_duration * 1e3:.3f} ms, penetration {result.penetration * 1e3:.2f} mm, "
              f"{result.n_contact_phases} contact phase(s), up to {result.max_contacts} grains")
        print(f"  run folder {Path(out).resolve()}")
    return 0


def _cmd_verify(args) -> int:
    from .dem.verify import run_verification

    out = args.out or tempfile.mkdtemp(prefix="rockpipe-verify-")
    cases = run_verification(out, engine=args.engine)
    if args.json:
        print(json.dumps(cases, indent=2, sort_keys=True))
    else:
        for case in cases:
            flag = "ok  " if case["passed"] else "FAIL"
            errors = case["relative_error"]
            name = max(errors, key=lambda k: errors[k] / case["tolerance"][k]) if errors else None
            detail = (f"worst: {name} relative error {errors[name]:.2e} (tolerance {case['tolerance'][name]:g})"
                      if name else "")
            print(f"{flag} {case['case']:<36} {detail}")
    return 0 if all(c["passed"] for c in cases) else 1


def _cmd_campaign(args) -> int:
    from .campaign.run import report, run_campaign

    summary = run_campaign(args.config, args.out, workers=args.workers, progress=not args.quiet,
                           scheduler=args.scheduler)
    return report(summary)


def _cmd_calibrate(args) -> int:
    from .calibration import FIGURE_FILE, REPORT_FILE, calibrate

    result = calibrate(args.recordings, args.setup, args.out, workers=args.workers, progress=not args.quiet)
    out = Path(args.out)
    if args.json:
        print(json.dumps(result.to_dict(), indent=2, sort_keys=True, default=str))
        return 0
    print(f"{result.n_recordings} recordings, {len(result.conditions)} incident condition(s), "
          f"DKW band +/- {result.band_halfwidth:.3f} ({result.confidence:.0%})")
    print(f"  {'friction':>8} {'porosity':>8} {'impacts':>7} {'KS_x':>6} {'KS_y':>6} {'in band':>8}")
    for c in result.candidates:
        mark = " <- chosen" if c.friction_deg == result.chosen_friction_deg else ""
        print(f"  {c.friction_deg:8g} {c.porosity:8.4f} {c.n_impacts:7d} {c.ks_x:6.3f} {c.ks_y:6.3f} "
              f"{('x' if c.inside_x else '-') + ('y' if c.inside_y else '-'):>8}{mark}")
    print(f"chosen porosity {result.chosen_porosity:.4f} (generation friction {result.chosen_friction_deg:g} deg, "
          f"{'inside' if result.within_band else 'NOT inside'} the band for both components, "
          f"{'consistent' if result.consistent else 'NOT consistent'} by the two-sample KS test); "
          f"interpolated {result.interpolated_porosity:.4f}")
    print(f"report {out / REPORT_FILE}, figure {out / FIGURE_FILE} ({result.run_time:.0f} s)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rockpipe", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"rockpipe {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="show progress messages")
    sub = parser.add_subparsers(dest="command", required=True)

    from .demo import add_parser as add_demo_parser  # the main job (rockpipe/demo.py owns its options)
    add_demo_parser(sub)

    calib = sub.add_parser("calibrate", help="calibrate the soil porosity against impact recordings "
                                             "(paper 2.2-2.3, Figure 6)")
    calib.add_argument("recordings", help="recordings CSV: speed, angle_deg, vx_re, vy_re[, spin] "
                                          "(see docs/calibration.md)")
    calib.add_argument("--setup", required=True, help="experiment set-up and candidates (TOML)")
    calib.add_argument("--out", required=True, help="output folder (report.json, figure6.png, the "
                                                    "candidates' campaigns; an existing one is resumed)")
    calib.add_argument("--workers", type=int, default=None, help="worker processes (default: the set-up's, "
                                                                 "else one per core)")
    calib.add_argument("--quiet", action="store_true", help="no progress bar")
    calib.add_argument("--json", action="store_true", help="print the report as JSON")
    calib.set_defaults(func=_cmd_calibrate)

    dem = sub.add_parser("dem", help="2D DEM impact simulation").add_subparsers(dest="dem_command", required=True)

    sample = dem.add_parser("sample", help="generate a soil sample by gravity deposition")
    sample.add_argument("--out", required=True, help="sample folder to create")
    sample.add_argument("--shape", default="disc", choices=["disc", "clump"], help="grain shape")
    sample.add_argument("--friction", type=float, default=0.0,
                        help="generation friction angle [deg], the porosity control (default 0)")
    sample.add_argument("--width-ratio", type=float, default=150.0, help="sample width / R_m (default 150)")
    sample.add_argument("--depth-ratio", type=float, default=12.5, help="sample depth / R_m (default 12.5)")
    sample.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    sample.add_argument("--points", type=int, default=100, help="number of impact points (default 100)")
    sample.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_engine(sample)
    sample.set_defaults(func=_cmd_sample)

    impact = dem.add_parser("impact", help="one boulder impact on a sample")
    impact.add_argument("sample", help="sample folder")
    impact.add_argument("--speed", type=float, default=10.0, help="incident speed V_in [m/s]")
    impact.add_argument("--angle", type=float, default=30.0, help="incident angle alpha_in [deg], in [0, 90)")
    impact.add_argument("--spin", type=float, default=0.0, help="incident spin omega_in [rad/s]")
    impact.add_argument("--radius-ratio", type=float, default=1.0, help="R_b / R_m, in [0.5, 5]")
    impact.add_argument("--point", type=int, default=0, help="index of the sample's impact point")
    impact.add_argument("--x", type=float, default=None, help="impact abscissa [m] (overrides --point)")
    impact.add_argument("--out", default=None, help="run folder (default: a new temporary folder)")
    impact.add_argument("--json", action="store_true", help="print the result as JSON")
    _add_engine(impact)
    impact.set_defaults(func=_cmd_impact)

    campaign = dem.add_parser("campaign", help="run (or resume) an impact campaign from a TOML file")
    campaign.add_argument("config", help="campaign description (TOML, see docs/campaign.md)")
    campaign.add_argument("--out", required=True, help="campaign folder; an existing one is resumed")
    campaign.add_argument("--workers", type=int, default=None, help="worker processes (default: one per core)")
    campaign.add_argument("--scheduler", default=None, metavar="ADDRESS",
                          help="run the chunks on this Dask scheduler (e.g. tcp://host:8786) instead of a "
                               "local process pool; see docs/campaign.md")
    campaign.add_argument("--quiet", action="store_true", help="no progress bar")
    campaign.set_defaults(func=_cmd_campaign)

    verify = dem.add_parser("verify", help="check the engine against Hertz and Chung & Ooi")
    verify.add_argument("--out", default=None, help="folder for the verification runs")
    verify.add_argument("--json", action="store_true", help="print every case as JSON")
    _add_engine(verify)
    verify.set_defaults(func=_cmd_verify)

    from .trajectory.cli import add_parser as add_trajectory_parser
    add_trajectory_parser(sub)
    from .diagnose.cli import add_parser as add_diagnose_parser
    add_diagnose_parser(sub)
    from .validation.cli import add_parser as add_validation_parser
    add_validation_parser(sub)
    from .bouncing.cli import add_parser as add_fit_parser
    add_fit_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except RockpipeError as exc:
        print(f"rockpipe: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rockpipe: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into 'head' and the like
        sys.stderr.close()
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

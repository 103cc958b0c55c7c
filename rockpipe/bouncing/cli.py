"""``rockpipe fit`` and ``rockpipe fit-plots``.

::

    rockpipe fit DATABASE_DIR --out POSTERIOR.nc [--config-id ID] [--model M]
                 [--backend auto|pystan|cmdstanpy] [--chains --warmup --draws --seed] [--keep-failed]
    rockpipe fit --library CAMPAIGN_DIR --out LIBRARY_DIR [--plots DIR] [...]
    rockpipe fit-plots LIBRARY_DIR --out DIR [--config-ids ID ID]

Exit codes: 0 success; 1 a fit failed its sampler diagnostics (single fit:
the draws are written to ``POSTERIOR.failed.nc`` instead of ``--out``;
library: the entry is kept and marked ``diagnostics_ok: false``) -- with
``--keep-failed`` such a fit is written to ``--out`` / kept and the exit
code is 0; 2 bad input (missing column, NaN, too few points, unknown
config id...), printed as one line by the main CLI.

Wire into :mod:`rockpipe.cli` (in ``build_parser``) with::

    from .bouncing.cli import add_parser as add_fit_parser
    add_fit_parser(sub)
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from ..checks import check_range
from ..errors import InputError, RockpipeError


def add_parser(subparsers) -> tuple[argparse.ArgumentParser, argparse.ArgumentParser]:
    """Add the ``fit`` and ``fit-plots`` commands to ``subparsers``."""
    fit = subparsers.add_parser("fit", help="fit the stochastic bouncing model (Stan) to a campaign database, "
                                            "or every configuration of a campaign into a library")
    fit.add_argument("database", nargs="?", default=None, help="campaign folder (impact database) to fit")
    fit.add_argument("--library", default=None, metavar="CAMPAIGN_DIR",
                     help="fit every config_id of this campaign into the library folder --out (resumable)")
    fit.add_argument("--out", required=True, help="posterior netCDF file, or the library folder with --library")
    fit.add_argument("--config-id", default=None, help="configuration to fit when the database has several")
    fit.add_argument("--model", default="hierarchical", choices=["hierarchical", "hierarchical_impacts",
                                                                 "classical", "marginal"])
    fit.add_argument("--parametrization", default="auto", choices=["auto", "centred", "non_centred"])
    fit.add_argument("--backend", default="auto", choices=["auto", "pystan", "cmdstanpy"])
    fit.add_argument("--chains", type=int, default=4)
    fit.add_argument("--warmup", type=int, default=500)
    fit.add_argument("--draws", type=int, default=500, help="draws per chain")
    fit.add_argument("--seed", type=int, default=1)
    fit.add_argument("--adapt-delta", type=float, default=None,
                     help="NUTS target acceptance (default: 0.99 for the marginal model, else 0.9)")
    fit.add_argument("--max-rhat", type=float, default=1.01, help="R-hat threshold (default 1.01)")
    fit.add_argument("--min-ess", type=float, default=400, help="bulk/tail ESS threshold (default 400)")
    fit.add_argument("--keep-failed", action="store_true",
                     help="write/keep a fit that fails its diagnostics and exit 0")
    fit.add_argument("--force", action="store_true", help="--library: refit up-to-date entries")
    fit.add_argument("--plots", default=None, metavar="DIR", help="--library: also write Figures 7-9 there")
    fit.add_argument("--json", action="store_true", help="print the summary as JSON")
    fit.set_defaults(func=cmd_fit)

    plots = subparsers.add_parser("fit-plots", help="Figures 7-9 (coefficients of A) from a posterior library")
    plots.add_argument("library", help="library folder written by 'rockpipe fit --library'")
    plots.add_argument("--out", required=True, help="folder for figure7.png, figure8.png, figure9.png")
    plots.add_argument("--config-ids", nargs="+", default=None,
                       help="configurations of Figure 7 (default: two shapes at the closest R_b/R_m)")
    plots.set_defaults(func=cmd_fit_plots)
    return fit, plots


def _fit_kwargs(args) -> dict:
    for name in ("chains", "warmup", "draws"):
        check_range(f"--{name}", getattr(args, name), 1, integer=True)
    return dict(model=args.model, parametrization=args.parametrization, chains=args.chains, warmup=args.warmup,
                draws=args.draws, seed=args.seed, backend=args.backend, adapt_delta=args.adapt_delta,
                max_rhat=args.max_rhat, min_ess=args.min_ess)


def cmd_fit(args) -> int:
    if (args.database is None) == (args.library is None):
        raise InputError("fit", "DATABASE_DIR" if args.database else "nothing",
                         "either DATABASE_DIR or --library CAMPAIGN_DIR (not both)")
    if args.library is not None:
        return _fit_library(args)
    return _fit_one(args)


def _fit_one(args) -> int:
    from ..campaign.database import load_database
    from .fit import fit_bouncing_model, format_failure, save

    folder = Path(args.database)
    if not folder.is_dir():
        raise InputError("DATABASE_DIR", str(folder), "an existing campaign folder (with parts/*.parquet)")
    from .library import load_campaign_table
    table = load_campaign_table(folder)
    if not len(table):
        raise InputError("DATABASE_DIR", str(folder), "a campaign folder with impacts (parts/part-*.parquet)")
    out = Path(args.out)
    idata = fit_bouncing_model(table, config_id=args.config_id, on_failure="ignore", **_fit_kwargs(args))
    report = json.loads(idata.attrs["diagnostics"])
    ok = bool(report["ok"])
    target = out if ok or args.keep_failed else out.with_name(out.stem + ".failed" + (out.suffix or ".nc"))
    save(idata, target)
    summary = {"file": str(target), "config_id": idata.attrs["config_id"], "model": idata.attrs["model"],
               "parametrization": idata.attrs["parametrization"], "diagnostics_ok": ok,
               **{k: report.get(k) for k in ("rhat", "ess_bulk", "ess_tail", "divergences")},
               "failures": report["failures"], "sampling_seconds": idata.attrs.get("sampling_seconds")}
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(f"{'fit' if ok else 'FAILED fit'} of {summary['config_id'] or folder} written to {target}")
        print(f"  {idata.attrs['n_points']} points, {idata.attrs['n_impacts']} impacts, model {args.model} "
              f"({summary['parametrization']}), max R-hat {_num(report.get('rhat'))}, min ESS bulk "
              f"{_num(report.get('ess_bulk'), '.0f')}, divergences {report.get('divergences')}")
    if not ok:
        print(format_failure(report, idata.attrs["parametrization"] if args.model == "hierarchical" else None),
              file=sys.stderr)
        if not args.keep_failed:
            print(f"rockpipe: fit failed its diagnostics; draws kept in {target} (use --keep-failed to accept)",
                  file=sys.stderr)
            return 1
    return 0


def _num(value, fmt: str = ".3f") -> str:
    return "n/a" if value is None else format(value, fmt)


def _fit_library(args) -> int:
    from .library import fit_library

    if args.config_id is not None:
        raise InputError("--config-id", args.config_id, "no --config-id with --library (every config is fitted)")
    quiet = args.json
    lib = fit_library(args.library, args.out, force=args.force,
                      progress=None if quiet else (lambda m: print(m, flush=True)), **_fit_kwargs(args))
    failed = [c for c in lib.index if c in lib.fitted + lib.skipped and not lib.index[c]["diagnostics_ok"]]
    plots = None
    if args.plots:
        from .plots import library_plots
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            plots = {k: str(v) for k, v in library_plots(lib, args.plots).items()}
    summary = {"library": str(lib.folder), "fitted": lib.fitted, "skipped": lib.skipped, "errors": lib.errors,
               "failed_diagnostics": failed, "plots": plots}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"library {lib.folder}: {len(lib.fitted)} fitted, {len(lib.skipped)} up to date, "
              f"{len(failed)} failed diagnostics, {len(lib.errors)} not fitted")
        if plots:
            print(f"  figures in {args.plots}")
    for cid, msg in lib.errors.items():
        print(f"rockpipe: {cid}: {msg}", file=sys.stderr)
    if lib.errors:
        return 2
    if failed and not args.keep_failed:
        print(f"rockpipe: {len(failed)} configuration(s) failed their diagnostics: {', '.join(failed)} "
              "(kept in the library, marked diagnostics_ok false; --keep-failed to accept)", file=sys.stderr)
        return 1
    return 0


def cmd_fit_plots(args) -> int:
    from .library import PosteriorLibrary
    from .plots import library_plots

    lib = PosteriorLibrary.load(args.library)
    if args.config_ids:
        for cid in args.config_ids:
            if cid not in lib.index:
                raise InputError("--config-ids", cid, f"one of {lib.config_ids}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        paths = library_plots(lib, args.out, args.config_ids)
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (same error handling as :func:`rockpipe.cli.main`)."""
    parser = argparse.ArgumentParser(prog="rockpipe")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except RockpipeError as exc:
        print(f"rockpipe: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""Benchmark of the three Stan programs of the hierarchical bouncing model.

Simulates an impact database from known parameters (default 100 points x 150
impacts = 15,000 impacts) and fits it, in the same run, with

* ``impacts``  -- hierarchical_impacts.stan   (per-impact likelihood, centred)
* ``suffstat`` -- hierarchical_suffstat.stan  (sufficient statistics, centred)
* ``marginal`` -- hierarchical_marginal.stan  (A_p integrated out analytically)

each with the same NUTS settings (default 4 chains x (500 warmup + 500
draws)). Prints, per program: build and sampling wall time, min ESS_bulk over
the 9 entries of M_a and the 45 distinct entries of Sigma_a, max R-hat over
the same, divergences, ESS/s, and the ratios against the per-impact program
(or against ``suffstat`` with ``--skip-per-impact``). Target: sampling <= 20 s
with ESS_bulk >= 400 on every M_a and Sigma_a entry.

Usage::

    .venv/bin/python benchmarks/bench_fit.py                     # full (the per-impact fit is slow)
    .venv/bin/python benchmarks/bench_fit.py --skip-per-impact   # suffstat vs marginal
    .venv/bin/python benchmarks/bench_fit.py --quick             # 30 x 50 impacts, 4 x (300+300)
    .venv/bin/python benchmarks/bench_fit.py --backend cmdstanpy # CmdStan ($CMDSTAN)
    .venv/bin/python benchmarks/bench_fit.py --json out.json

httpstan caches a fit made with the same data, seed and settings (a repeat
would report ~0 s of sampling), so the NUTS seed defaults to a fresh one per
run (printed); the simulated table is fixed by ``--data-seed``.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np

PROGRAMS = {"impacts": "hierarchical_impacts", "suffstat": "hierarchical_suffstat",
            "marginal": "hierarchical_marginal"}
MODEL_OF = {"impacts": "hierarchical_impacts", "suffstat": "hierarchical", "marginal": "marginal"}


def measure(name, table, args, seed):
    import arviz as az
    from rockpipe.bouncing import fit_bouncing_model

    kw = dict(chains=args.chains, warmup=args.warmup, draws=args.draws, seed=seed, backend=args.backend,
              on_failure="ignore")
    if name == "suffstat":
        kw["parametrization"] = "centred"
    t0 = time.perf_counter()
    idata = fit_bouncing_model(table, model=MODEL_OF[name], **kw)
    total = time.perf_counter() - t0
    post = idata.posterior
    with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
        warnings.simplefilter("ignore")
        ess = az.ess(idata, var_names=["M_a", "Sigma_a"], method="bulk")
        rhat = az.rhat(idata, var_names=["M_a", "Sigma_a"])
    tril = np.tril_indices(9)
    ess_vals = np.concatenate([ess["M_a"].values, ess["Sigma_a"].values[tril]])
    rhat_vals = np.concatenate([rhat["M_a"].values, rhat["Sigma_a"].values[tril]])
    sample_s = float(idata.attrs["sampling_seconds"])
    diag = json.loads(idata.attrs["diagnostics"])
    return {"program": PROGRAMS[name], "build_s": float(idata.attrs["build_seconds"]), "sample_s": sample_s,
            "total_s": total, "min_ess_bulk": float(ess_vals.min()),
            "min_ess_bulk_M_a": float(ess["M_a"].values.min()),
            "min_ess_bulk_Sigma_a": float(ess["Sigma_a"].values[tril].min()),
            "max_rhat": float(rhat_vals.max()), "divergences": int(diag.get("divergences", 0)),
            "treedepth_saturation": diag.get("treedepth_saturation"),
            "mean_tree_depth": float(idata.sample_stats["tree_depth"].mean()),
            "ess_per_s": float(ess_vals.min() / sample_s) if sample_s > 0 else float("nan"),
            "M_a_mean": post["M_a"].mean(("chain", "draw")).values.tolist()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--impacts", type=int, default=150, help="impacts per point")
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--draws", type=int, default=500)
    ap.add_argument("--quick", action="store_true", help="30 points x 50 impacts, 4 chains x (300+300)")
    ap.add_argument("--skip-per-impact", action="store_true", help="do not fit the slow per-impact program")
    ap.add_argument("--only", choices=sorted(PROGRAMS), action="append", help="fit only these programs")
    ap.add_argument("--backend", default="pystan", choices=("pystan", "cmdstanpy", "auto"))
    ap.add_argument("--seed", type=int, default=None, help="NUTS seed (default: fresh, printed)")
    ap.add_argument("--data-seed", type=int, default=2024)
    ap.add_argument("--json", help="write the results there")
    args = ap.parse_args(argv)
    if args.quick:
        args.points, args.impacts, args.warmup, args.draws = 30, 50, 300, 300
    seed = args.seed if args.seed is not None else int(time.time()) % 2_000_000_000

    from rockpipe.bouncing.simulate import simulate_table
    table, truth = simulate_table(args.points, args.impacts, seed=args.data_seed)
    names = args.only or [n for n in ("impacts", "suffstat", "marginal")
                          if not (n == "impacts" and args.skip_per_impact)]
    print(f"database: {args.points} points x {args.impacts} impacts = {len(table)} impacts; "
          f"{args.chains} chains x ({args.warmup} + {args.draws}); backend {args.backend}; NUTS seed {seed}",
          flush=True)
    results = {}
    for name in names:
        print(f"fitting {name} ({PROGRAMS[name]}.stan) ...", flush=True)
        results[name] = r = measure(name, table, args, seed)
        print(f"  build {r['build_s']:.1f} s, sampling {r['sample_s']:.1f} s, min ESS_bulk {r['min_ess_bulk']:.0f} "
              f"(M_a {r['min_ess_bulk_M_a']:.0f}, Sigma_a {r['min_ess_bulk_Sigma_a']:.0f}), "
              f"ESS/s {r['ess_per_s']:.1f}, max R-hat {r['max_rhat']:.3f}, divergences {r['divergences']}, "
              f"mean tree depth {r['mean_tree_depth']:.1f}", flush=True)
    ref = "impacts" if "impacts" in results else names[0]
    print()
    print(f"{'program':<10} {'sample_s':>9} {'minESS':>7} {'ESS/s':>8} {'time ratio':>11} {'ESS/s ratio':>12}  "
          f"target (<=20 s, ESS>=400)")
    for name, r in results.items():
        tr = results[ref]["sample_s"] / r["sample_s"]
        er = r["ess_per_s"] / results[ref]["ess_per_s"]
        ok = r["sample_s"] <= 20 and r["min_ess_bulk"] >= 400
        r["speedup_vs_" + ref] = tr
        r["ess_per_s_ratio_vs_" + ref] = er
        print(f"{name:<10} {r['sample_s']:>9.1f} {r['min_ess_bulk']:>7.0f} {r['ess_per_s']:>8.1f} "
              f"{tr:>10.1f}x {er:>11.1f}x  {'met' if ok else 'NOT met'}")
    print(f"(ratios: {ref} time / program time, program ESS/s / {ref} ESS/s)")
    err = {n: float(np.abs(np.asarray(r["M_a_mean"]) - truth["M_a"]).max()) for n, r in results.items()}
    print("max |posterior mean M_a - true M_a|: " + ", ".join(f"{n} {e:.3f}" for n, e in err.items()))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"settings": {**vars(args), "seed": seed, "n_impacts": len(table)}, "results": results},
                      fh, indent=2)
    return results


if __name__ == "__main__":
    main()

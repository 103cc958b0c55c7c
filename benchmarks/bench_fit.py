"""Benchmark of the hierarchical bouncing model: marginal vs per-impact likelihood.

Simulates an impact database from known parameters (default 100 points x
150 impacts = 15,000 impacts) and fits it, in the same run, with

* ``impacts``  -- hierarchical_impacts.stan   (per-impact likelihood, centred)
* ``suffstat`` -- hierarchical_suffstat.stan  (sufficient statistics, centred; ``--with-suffstat``)
* ``marginal`` -- hierarchical_marginal.stan  (A_p integrated out analytically)

Prints, per program: build and sampling wall time (compilation excluded
from sampling; for the marginal program the numpy draws of A_p after NUTS
are counted as sampling), min ESS_bulk and max R-hat over the 9 entries of M_a and the
45 distinct entries of Sigma_a, divergences, ESS/s, and the ESS/s ratio
against the per-impact program. The per-impact program is slow (one
gradient took 5.8-6.4 ms against 0.13-0.18 ms for the marginal program, at
load ~4-6), so it runs shorter (``--ref-warmup``, ``--ref-draws``): the
comparison is by ESS per second of sampling. Its per-impact ``log_lik`` is
switched off (``impact_log_lik=False``): it is not part of the sampling.
From Stan's random inits its first warmup iterations are far slower still
(not one chain had reached iteration 100 of 300 after 15 min at load ~9),
so it is started from draws of the marginal fit (``warm_start``, one per
chain): that favours the per-impact program, i.e. the ratio printed is a
lower bound of the gain. Measured (load 3.9-5.7, 2 cores shared): marginal
2 x (200 + 1000) 1.7 s, min ESS_bulk 1,440; per-impact 2 x (150 + 150)
598.8 s, min ESS_bulk 135; ESS/s ratio 3,852x; a second run (load
2.4-4.4, ``--with-suffstat``): 2.0 s / 1,902 against 422.2 s / 133, 3,052x
(docs/bouncing.md).

Target (issue 4): marginal sampling <= 20 s with ESS_bulk >= 400 on every
M_a and Sigma_a entry, R-hat < 1.01 and no divergences.

Design of the simulated table (``--design``): ``grid`` (default) gives every
point the same Table-2 grid of incident conditions, as an impact campaign
does (150 impacts = the full grid); ``random`` draws each impact's
condition at random (every point then has its own S_xx, and the marginal
program factorises one 9x9 matrix per point instead of one in all).

The machine is shared: the load (``uptime``) is printed before and after
each fit; compare programs only within one run.

Usage::

    .venv/bin/python benchmarks/bench_fit.py                      # campaign design, with per-impact
    .venv/bin/python benchmarks/bench_fit.py --design random
    .venv/bin/python benchmarks/bench_fit.py --skip-per-impact    # marginal only
    .venv/bin/python benchmarks/bench_fit.py --quick              # 30 x 50 impacts
    .venv/bin/python benchmarks/bench_fit.py --backend cmdstanpy  # CmdStan ($CMDSTAN)
    .venv/bin/python benchmarks/bench_fit.py --json out.json

httpstan caches a fit made with the same data, seed and settings (a repeat
would report ~0 s of sampling), so the NUTS seed defaults to a fresh one per
run (printed); the simulated table is fixed by ``--data-seed``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings

import numpy as np

PROGRAMS = {"impacts": "hierarchical_impacts", "suffstat": "hierarchical_suffstat",
            "marginal": "hierarchical_marginal"}
MODEL_OF = {"impacts": "hierarchical_impacts", "suffstat": "hierarchical", "marginal": "marginal"}


def load() -> str:
    """1-, 5- and 15-minute load averages, and the number of cores."""
    one, five, fifteen = os.getloadavg()
    return f"load {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def warm_start(idata, chains: int) -> list[dict]:
    """Initial values for the centred programs: one posterior draw per chain of an earlier fit."""
    post = idata.posterior
    flat = {k: post[k].values.reshape(-1, *post[k].shape[2:]) for k in ("M_a", "tau_a", "Omega_a", "sigma", "Omega", "A")}
    n = len(flat["M_a"])
    picks = [int(round((i + 0.5) * n / chains)) for i in range(chains)]
    return [{"M_a": flat["M_a"][j], "tau_a": flat["tau_a"][j], "L_a": np.linalg.cholesky(flat["Omega_a"][j]),
             "sigma": flat["sigma"][j], "L_e": np.linalg.cholesky(flat["Omega"][j]),
             "a": flat["A"][j].reshape(len(flat["A"][j]), 9)} for j in picks]


def measure(name, table, settings, seed, backend, init=None):
    import arviz as az
    from rockpipe.bouncing import fit_bouncing_model

    kw = dict(chains=settings["chains"], warmup=settings["warmup"], draws=settings["draws"], seed=seed,
              backend=backend, adapt_delta=settings["adapt_delta"], on_failure="ignore", init=init)
    if name == "suffstat":
        kw["parametrization"] = "centred"
    if name == "impacts":
        kw["impact_log_lik"] = False     # the 15,000 per-impact log_lik per draw are not timed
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
    # the marginal model draws A_p in numpy after sampling: counted with the sampling
    a_draw_s = float(idata.attrs.get("A_draw_seconds", 0.0))
    sample_s = float(idata.attrs["sampling_seconds"]) + a_draw_s
    diag = json.loads(idata.attrs["diagnostics"])
    return {"program": PROGRAMS[name], **settings, "build_s": float(idata.attrs["build_seconds"]),
            "sample_s": sample_s, "nuts_s": sample_s - a_draw_s, "A_draw_s": a_draw_s, "total_s": total, "min_ess_bulk": float(ess_vals.min()),
            "min_ess_bulk_M_a": float(ess["M_a"].values.min()),
            "min_ess_bulk_Sigma_a": float(ess["Sigma_a"].values[tril].min()),
            "max_rhat": float(rhat_vals.max()), "divergences": int(diag.get("divergences", 0)),
            "treedepth_saturation": diag.get("treedepth_saturation"),
            "mean_tree_depth": float(idata.sample_stats["tree_depth"].mean()),
            "ess_per_s": float(ess_vals.min() / sample_s) if sample_s > 0 else float("nan"),
            "M_a_mean": post["M_a"].mean(("chain", "draw")).values.tolist(), "init": idata.attrs["init"],
            "_idata": idata}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--impacts", type=int, default=150, help="impacts per point")
    ap.add_argument("--design", default="grid", choices=("grid", "random"),
                    help="incident conditions: the campaign grid at every point, or random")
    ap.add_argument("--chains", type=int, default=2, help="marginal (and suffstat) program")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--draws", type=int, default=1000)
    ap.add_argument("--adapt-delta", type=float, default=0.8)
    ap.add_argument("--ref-chains", type=int, default=2, help="per-impact program")
    ap.add_argument("--ref-warmup", type=int, default=150)
    ap.add_argument("--ref-draws", type=int, default=150)
    ap.add_argument("--quick", action="store_true", help="30 points x 50 impacts")
    ap.add_argument("--skip-per-impact", action="store_true", help="do not fit the slow per-impact program")
    ap.add_argument("--with-suffstat", action="store_true", help="also fit the centred sufficient-statistics program")
    ap.add_argument("--backend", default="pystan", choices=("pystan", "cmdstanpy", "auto"))
    ap.add_argument("--seed", type=int, default=None, help="NUTS seed (default: fresh, printed)")
    ap.add_argument("--data-seed", type=int, default=2024)
    ap.add_argument("--json", help="write the results there")
    args = ap.parse_args(argv)
    if args.quick:
        args.points, args.impacts = 30, 50
    seed = args.seed if args.seed is not None else int(time.time()) % 2_000_000_000

    from rockpipe.bouncing.simulate import simulate_table
    table, truth = simulate_table(args.points, args.impacts, seed=args.data_seed, design=args.design)
    # marginal first: its draws warm-start the per-impact (and suffstat) fits
    names = ["marginal"] + (["suffstat"] if args.with_suffstat else []) + \
        (["impacts"] if not args.skip_per_impact else [])
    main_settings = {"chains": args.chains, "warmup": args.warmup, "draws": args.draws,
                     "adapt_delta": args.adapt_delta}
    ref_settings = {"chains": args.ref_chains, "warmup": args.ref_warmup, "draws": args.ref_draws,
                    "adapt_delta": args.adapt_delta}
    print(f"database: {args.points} points x {args.impacts} impacts = {len(table)} impacts, design {args.design}; "
          f"backend {args.backend}; NUTS seed {seed}", flush=True)
    results = {}
    for name in names:
        st = ref_settings if name == "impacts" else main_settings
        print(f"fitting {name} ({PROGRAMS[name]}.stan), {st['chains']} chains x ({st['warmup']} + {st['draws']}), "
              f"adapt_delta {st['adapt_delta']}; {load()} ...", flush=True)
        init = warm_start(results["marginal"]["_idata"], st["chains"]) if name != "marginal" else None
        results[name] = r = measure(name, table, st, seed, args.backend, init)
        r["load_after"] = load()
        print(f"  build {r['build_s']:.1f} s, sampling {r['sample_s']:.1f} s (NUTS {r['nuts_s']:.1f} s + "
              f"A_p draws {r['A_draw_s']:.1f} s), min ESS_bulk {r['min_ess_bulk']:.0f} "
              f"(M_a {r['min_ess_bulk_M_a']:.0f}, Sigma_a {r['min_ess_bulk_Sigma_a']:.0f}), "
              f"ESS/s {r['ess_per_s']:.2f}, max R-hat {r['max_rhat']:.4f}, divergences {r['divergences']}, "
              f"mean tree depth {r['mean_tree_depth']:.2f}; after: {r['load_after']}", flush=True)
    for r in results.values():
        del r["_idata"]
    ref = "impacts" if "impacts" in results else names[0]
    print()
    print(f"{'program':<10} {'runs':>14} {'sample_s':>9} {'minESS':>7} {'maxRhat':>8} {'div':>4} {'ESS/s':>8} "
          f"{'ESS/s ratio':>12}  target (<=20 s, ESS>=400, R-hat<1.01, 0 div)")
    for name, r in results.items():
        er = r["ess_per_s"] / results[ref]["ess_per_s"]
        ok = r["sample_s"] <= 20 and r["min_ess_bulk"] >= 400 and r["max_rhat"] < 1.01 and r["divergences"] == 0
        r["ess_per_s_ratio_vs_" + ref] = er
        r["target_met"] = bool(ok)
        runs = f"{r['chains']}x({r['warmup']}+{r['draws']})"
        print(f"{name:<10} {runs:>14} {r['sample_s']:>9.1f} {r['min_ess_bulk']:>7.0f} {r['max_rhat']:>8.4f} "
              f"{r['divergences']:>4d} {r['ess_per_s']:>8.2f} {er:>11.1f}x  "
              f"{('met' if ok else 'NOT met') if name != 'impacts' else '-'}")
    print(f"(ESS/s ratio: program ESS/s / {ref} ESS/s, min ESS_bulk over M_a and Sigma_a per second of sampling;"
          f" init: " + ", ".join(f"{n} {r['init']}" for n, r in results.items()) + ")")
    err = {n: float(np.abs(np.asarray(r["M_a_mean"]) - truth["M_a"]).max()) for n, r in results.items()}
    print("max |posterior mean M_a - true M_a|: " + ", ".join(f"{n} {e:.3f}" for n, e in err.items()))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"settings": {**vars(args), "seed": seed, "n_impacts": len(table)}, "results": results},
                      fh, indent=2)
    return results


if __name__ == "__main__":
    main()

"""The blind benchmark: recordings generated with one hidden mechanism, diagnosed without telling.

:func:`run_benchmark` draws ``cases`` cases from ``seed``:

* trajectory level (the synthetic slope of :mod:`.synthetic`): a null case (no mechanism),
  ``zone_dissipation`` in a random zone with a random factor, ``forest`` and ``terrain_roughness``
  in a random band along the slope (random start and length, so it never matches a candidate band
  exactly) with a random magnitude (roughness: another random-field realisation than the
  candidates'), and an out-of-catalogue side slope (the terrain tilted sideways by 2-5 deg);
* impact level (:func:`rockpipe.diagnose.impact_sim.simulate_impacts`, the DEM): a null case, one of
  the five mechanisms with a random magnitude, and an out-of-catalogue boulder 2-3 times denser
  than described.

The recordings of a case use their own seeds (never the diagnosis's). The diagnosis sees only the
recordings and the described set-up; it keeps its root seed across cases, so its baseline,
signature and grid simulations are computed once per set-up and reused (the cache of the level).

Scores: share of effect cases with the right mechanism at the right location (trajectory: the
named zone, or the named band overlapping the hidden area most), share of null cases found
"consistent", share of out-of-catalogue cases reported "unexplained" (or consistent when the
effect is too weak to be located), and whether the fit improved (deviance and PSIS-LOO) in every
correctly named case. Targets: >= 90 %, >= 95 %, all.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from rockpipe.errors import InputError

log = logging.getLogger(__name__)

#: Observed boulders (trajectory) per case.
N_OBSERVED = 300
#: Simulated boulders per diagnosis simulation.
N_SIMULATED = 3000
#: Case kinds and their draw weights at the trajectory level.
TRAJECTORY_KINDS = {"null": 0.25, "zone_dissipation": 0.25, "forest": 0.15, "terrain_roughness": 0.2,
                    "side_slope": 0.15}
IMPACT_KINDS = {"null": 0.25, "contact_damping": 0.13, "rolling_resistance": 0.13, "porosity": 0.13,
                "grain_shape": 0.13, "soil_depth": 0.13, "dense_boulder": 0.1}
OUT_OF_CATALOGUE = ("side_slope", "dense_boulder")


def _kinds(weights: dict, n: int, rng, available) -> list[str]:
    """``n`` case kinds: one of each available kind first (so every kind is present), then weighted draws."""
    names = [k for k in weights if k in available]
    p = np.array([weights[k] for k in names])
    p = p / p.sum()
    first = list(names)[:n]
    rest = list(rng.choice(names, n - len(first), p=p)) if n > len(first) else []
    out = first + [str(k) for k in rest]
    rng.shuffle(out)
    return out


def overlap(a: tuple, b: tuple) -> float:
    """Length of the overlap of two intervals [m]."""
    return max(0.0, min(a[1], b[1]) - max(a[0], b[0]))


def trajectory_cases(n: int, seed: int, level) -> list[dict]:
    """Draw the hidden truth of ``n`` trajectory cases (kind, location, magnitude, seeds)."""
    rng = np.random.default_rng(seed)
    avail = set(level.available) | {"null", "side_slope"}
    kinds = _kinds(TRAJECTORY_KINDS, n, rng, avail)
    s_end = level.bands[-1][1]
    cases = []
    for i, kind in enumerate(kinds):
        c = {"case": i, "kind": kind, "obs_seed": int(1_000_000 + 1000 * seed + i), "location": None,
             "value": None}
        if kind == "zone_dissipation":
            c["zone"] = int(rng.choice(level.zones.ids))
            c["location"] = f"zone {c['zone']}"
            c["value"] = float(rng.uniform(0.15, 0.6))
        elif kind in ("forest", "terrain_roughness"):
            length = float(rng.uniform(0.25, 0.4) * s_end)
            a = float(rng.uniform(0.0, s_end - length))
            c["area"] = (round(a, 1), round(a + length, 1))
            c["location"] = f"s {a:.0f}-{a + length:.0f} m"
            c["value"] = float(rng.uniform(300, 1200) if kind == "forest" else rng.uniform(0.4, 1.2))
            c["roughness_seed"] = int(rng.integers(0, 2**31))
        elif kind == "side_slope":
            c["value"] = float(rng.uniform(2.0, 5.0)) * float(rng.choice([-1, 1]))
            c["location"] = "everywhere"
        cases.append(c)
    return cases


def trajectory_observations(case: dict, gen):
    """Simulate the recordings of a case with the generator level ``gen`` (its own boulder count)."""
    from .name import Candidate
    from .trajectory import TRAJECTORY_MECHANISMS, band_polygon
    kind = case["kind"]
    if kind == "null":
        return gen.simulate(None, None, case["obs_seed"])
    if kind == "side_slope":
        return gen.simulate(None, None, case["obs_seed"], extra={"tilt_deg": case["value"]})
    info = TRAJECTORY_MECHANISMS[kind]
    spec = {"zone": case["zone"]} if kind == "zone_dissipation" else \
        {"polygon": band_polygon(gen._origin, gen._axis, *case["area"])}
    cand = Candidate(kind, case["location"], info.parameter, info.units, info.baseline, info.allowed, (),
                     info.doc, spec)
    return gen.simulate(cand, case["value"], case["obs_seed"],
                        extra={"roughness_seed": case.get("roughness_seed", 1)})


def _trajectory_correct(case: dict, result, bands) -> bool:
    if case["kind"] in ("null",):
        return result.verdict == "consistent"
    if case["kind"] in OUT_OF_CATALOGUE:
        return result.verdict in ("unexplained", "consistent")
    if result.verdict != "missing_physics" or result.mechanism["name"] != case["kind"]:
        return False
    if case["kind"] == "zone_dissipation":
        return result.mechanism["location"] == case["location"]
    best = max(bands, key=lambda b: overlap(b, case["area"]))
    return result.mechanism["location"] == f"band {best[0]:.0f}-{best[1]:.0f} m"


def _predicted_label(result) -> str:
    if result.verdict == "missing_physics":
        return result.mechanism["name"]
    return result.verdict


def run_benchmark(level: str, cases: int, seed: int, out, *, reports: bool = False, progress: bool = True,
                  scenario=None) -> dict:
    """Run the blind benchmark of one level; writes ``benchmark.json`` and ``confusion.csv`` into ``out``.

    Returns
    -------
    dict
        cases (truth, verdict, named mechanism and location, parameter estimate, correctness,
        fit improvement), confusion (nested dict true kind -> predicted label -> count), scores.
    """
    if level not in ("trajectory", "impact"):
        raise InputError("level", level, "'trajectory', 'impact' or 'both'")
    if not isinstance(cases, int) or cases < 1:
        raise InputError("cases", cases, "an integer >= 1")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = (_run_trajectory if level == "trajectory" else _run_impact)(cases, seed, out, reports, progress,
                                                                      scenario)
    summary = summarize(rows, level, seed)
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    (out / "benchmark.json").write_text(json.dumps(summary, indent=2, default=str))
    confusion_frame(summary).to_csv(out / "confusion.csv")
    return summary


def _bar(total, enabled, desc):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="case")


def _run_trajectory(n, seed, out, reports, progress, scenario):
    from .core import Diagnosis
    from .report import write_report
    from .synthetic import write_synthetic_scenario
    from .trajectory import TrajectoryLevel
    path = scenario or write_synthetic_scenario(out / "scenario")
    lv = TrajectoryLevel(path, n_boulders=N_SIMULATED)
    gen = TrajectoryLevel(path, n_boulders=N_OBSERVED)
    lv.simulate(None, None, 0)
    # the generator shares the geometry of the slope (axis, bands) to place hidden areas, nothing else
    gen._axis, gen.l_ref, gen.pass_distances, gen.bands = lv._axis, lv.l_ref, lv.pass_distances, lv.bands
    specs = trajectory_cases(n, seed, lv)
    rows = []
    bar = _bar(n, progress, "benchmark trajectory")
    for c in specs:
        t = time.perf_counter()
        obs = trajectory_observations(c, gen)
        result, samples = Diagnosis(lv, seed=0).run(obs)
        if reports:
            write_report(result, samples, lv, out / f"case_{c['case']:03d}")
        rows.append(_row(c, result, _trajectory_correct(c, result, lv.bands), time.perf_counter() - t))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return rows


def _row(c, result, correct, seconds):
    named = result.mechanism or {}
    return {**{k: v for k, v in c.items() if k not in ("roughness_seed",)},
            "verdict": result.verdict, "named": named.get("name"), "named_location": named.get("location"),
            "estimate": result.parameters.get("estimate"), "low": result.parameters.get("low"),
            "high": result.parameters.get("high"), "predicted": _predicted_label(result), "correct": bool(correct),
            "n_mismatch": len(result.mismatch), "chi2_before": result.fit_before.get("chi2"),
            "chi2_after": result.fit_after.get("chi2"),
            "elpd_diff": (result.fit_after.get("loo") or {}).get("elpd_diff"),
            "dse": (result.fit_after.get("loo") or {}).get("dse"),
            "fit_improved": bool(result.fit_after.get("improved", False)), "seconds": round(seconds, 1)}


def impact_conditions(rng, n: int) -> pd.DataFrame:
    """Incident conditions of an impact case: angles 20-80 deg, speeds 4-12 m/s, no spin."""
    return pd.DataFrame({"v_in": rng.uniform(4.0, 12.0, n).round(2),
                         "alpha_in": rng.choice([25.0, 45.0, 65.0, 85.0], n),
                         "omega_in": np.zeros(n)})


def _run_impact(n, seed, out, reports, progress, setup=None, simulator=None, n_obs: int = 24):
    import dataclasses

    from .core import Diagnosis
    from .impact import ImpactLevel
    from .name import Candidate
    from .report import write_report
    if simulator is None:
        from .impact_sim import IMPACT_MECHANISMS, ImpactSetup, simulate_impacts
        simulator = simulate_impacts
        setup = setup or ImpactSetup()
        names = list(IMPACT_MECHANISMS)
    else:
        names = list(simulator.mechanisms)
    rng = np.random.default_rng(seed)
    kinds = _kinds(IMPACT_KINDS, n, rng, set(names) | {"null", "dense_boulder"})
    conds = impact_conditions(np.random.default_rng(seed + 1), n_obs)
    cache = out / "cache"
    rows = []
    bar = _bar(n, progress, "benchmark impact")
    level = None
    for i, kind in enumerate(kinds):
        t = time.perf_counter()
        c = {"case": i, "kind": kind, "obs_seed": int(1_000_000 + 1000 * seed + i), "location": "everywhere",
             "value": None}
        truth = setup
        if kind == "dense_boulder":
            c["value"] = float(rng.uniform(2.0, 3.0))
            truth = dataclasses.replace(setup, boulder=dataclasses.replace(
                setup.boulder, density=setup.boulder.density * c["value"]))
        elif kind != "null":
            spec = setup.mechanism_spec(kind)
            lo, hi = spec.allowed
            far = lo if abs(lo - spec.baseline) > abs(hi - spec.baseline) else hi
            c["value"] = float(spec.baseline + rng.uniform(0.4, 0.9) * (far - spec.baseline))
            truth = setup.with_mechanism(kind, c["value"])
        obs = simulator(truth, conds, seed=c["obs_seed"], cache_dir=cache, progress=False)
        if "status" in obs:
            obs = obs[obs["status"] == "ok"]
        obs = obs.reset_index(drop=True)
        if level is None:
            level = ImpactLevel(obs, setup, simulator=simulator, cache_dir=cache)
        else:  # same conditions: keep the level (and its cached simulations), swap the recordings
            level.observed = obs
        result, samples = Diagnosis(level, seed=0).run(level.observed)
        if reports:
            write_report(result, samples, level, out / f"case_{i:03d}")
        if kind == "null":
            correct = result.verdict == "consistent"
        elif kind in OUT_OF_CATALOGUE:
            correct = result.verdict in ("unexplained", "consistent")
        else:
            correct = result.verdict == "missing_physics" and result.mechanism["name"] == kind
        rows.append(_row(c, result, correct, time.perf_counter() - t))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return rows


def summarize(rows: list[dict], level: str, seed: int) -> dict:
    """Confusion matrix and scores of benchmark rows."""
    df = pd.DataFrame(rows)
    confusion = pd.crosstab(df["kind"], df["predicted"]).to_dict(orient="index") if len(df) else {}
    eff = df[~df["kind"].isin(("null",) + OUT_OF_CATALOGUE)]
    nul = df[df["kind"] == "null"]
    ooc = df[df["kind"].isin(OUT_OF_CATALOGUE)]
    right = eff[eff["correct"]]
    scores = {
        "effect_cases": int(len(eff)), "effect_correct": int(eff["correct"].sum()),
        "effect_correct_rate": float(eff["correct"].mean()) if len(eff) else None,
        "null_cases": int(len(nul)), "null_consistent": int(nul["correct"].sum()),
        "null_consistent_rate": float(nul["correct"].mean()) if len(nul) else None,
        "out_of_catalogue_cases": int(len(ooc)),
        "out_of_catalogue_unexplained": int((ooc["verdict"] == "unexplained").sum()) if len(ooc) else 0,
        "out_of_catalogue_not_named": int(ooc["correct"].sum()) if len(ooc) else 0,
        "fit_improved_in_correct": int(right["fit_improved"].sum()),
        "fit_improved_all_correct": bool(right["fit_improved"].all()) if len(right) else None,
        "air_drag_named": int((df["named"] == "air_drag").sum()),
    }
    scores["targets_met"] = bool((scores["effect_correct_rate"] or 0) >= 0.9
                                 and (scores["null_consistent_rate"] if scores["null_consistent_rate"] is not None
                                      else 1.0) >= 0.95
                                 and scores["fit_improved_all_correct"] is not False
                                 and (not len(ooc) or scores["out_of_catalogue_not_named"] == len(ooc)))
    return {"level": level, "seed": seed, "cases": rows, "confusion": confusion, "scores": scores}


def confusion_frame(summary: dict) -> pd.DataFrame:
    """The confusion matrix as a DataFrame (rows: hidden kind, columns: diagnosis)."""
    return pd.DataFrame(summary["confusion"]).T.fillna(0).astype(int) if summary["confusion"] else pd.DataFrame()


def format_confusion(summary: dict) -> str:
    """Printable confusion matrix with the scores' headline."""
    cf = confusion_frame(summary)
    s = summary["scores"]
    lines = [f"blind benchmark, {summary['level']} level, seed {summary['seed']}: {len(summary['cases'])} cases",
             "rows: hidden mechanism; columns: diagnosis", cf.to_string() if len(cf) else "(no cases)",
             f"right mechanism and location: {s['effect_correct']}/{s['effect_cases']}; null consistent: "
             f"{s['null_consistent']}/{s['null_cases']}; out of catalogue not named: "
             f"{s['out_of_catalogue_not_named']}/{s['out_of_catalogue_cases']} (unexplained "
             f"{s['out_of_catalogue_unexplained']}); fit improved in {s['fit_improved_in_correct']} correctly "
             f"named case(s); air_drag named {s['air_drag_named']} time(s); targets met: {s['targets_met']}"]
    return "\n".join(lines)

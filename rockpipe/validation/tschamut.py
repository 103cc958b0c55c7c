"""Tschamut 2014: the calibration split's releases on the proxy terrain, runout and stop points.

Data: Volkwein, A., Gerber, W. (2018), EnviDat doi 10.16904/envidat.34
(ODbL with DbCL), processed by rust_rockfall; see ``../shared/data/README.md``.
``terrain.asc`` is a 5 m proxy (trend plane + IDW residuals of the LPS
ground heights), not an official DEM: runout errors of a few metres are
within its uncertainty.

Each of the 18 calibration releases is its own run of ``n_each`` boulders:
the recorded release point, initial velocity, mass and equivalent radius
(volume 4/3 pi r^3, density mass / volume so the mass is the recorded one),
the centre starting at its recorded height (fall height = recorded z -
proxy terrain z, about one radius). One soil everywhere: R_m from the rule
R_b/R_m = :data:`RB_RM` for the median block (no grain survey in the data).
Runout = horizontal distance from the release point to the stop point [m],
as ``observed_runout_m`` in the file.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from rockpipe.errors import InputError
from rockpipe.trajectory import Release, Zones

from . import loaders, metrics
from .common import CITATIONS, choose_law, dataset_dir, pick_shape, soil_for_ratio
from .report import Report, write_report
from .sim import run_point_releases

log = logging.getLogger(__name__)

#: Target R_b/R_m of the median block (a mid-range soil).
RB_RM = 2.0


def runout(stop_xy, release_xy) -> np.ndarray:
    """Horizontal distance from release to stop [m]."""
    d = np.asarray(stop_xy, float)[..., :2] - np.asarray(release_xy, float)[..., :2]
    return np.hypot(d[..., 0], d[..., 1])


#: Seed offsets of the calibration step: the split uses seed + SPLIT, its fit simulations seed + FIT.
CALIBRATION_SPLIT_SEED_OFFSET, CALIBRATION_FIT_SEED_OFFSET = 700, 300
#: R_b/R_m values of the median block evaluated by the calibration step (clamped to the law's fitted range).
CALIBRATION_RB_RM_GRID = (1.0, 1.5, 2.0, 3.0, 4.0, 5.0)
#: Boulders per release in the calibration's fit simulations.
CALIBRATION_EACH = 60


def crps(samples, y: float) -> float:
    """Continuous ranked probability score ``E|X - y| - 0.5 E|X - X'|`` of ``y`` under ``samples`` [their unit]."""
    x = np.sort(np.asarray(samples, float))
    m = len(x)
    # E|X - X'| over all ordered pairs from the sorted sample: 2 sum_i (2 i - m + 1) x_i / m^2
    pair = 2.0 * np.sum((2.0 * np.arange(m) - m + 1.0) * x) / m ** 2
    return float(np.mean(np.abs(x - y)) - 0.5 * pair)


def runout_scores(sim_runout, group, ok, obs_runout, idx) -> dict:
    """Per-release runout scores pooled over releases ``idx``: coverage, error, CRPS [m].

    ``group`` maps each simulated boulder to its release; releases without a finished boulder are skipped.
    """
    rows = []
    for k in idx:
        r = sim_runout[(group == k) & ok]
        if len(r) == 0:
            continue
        y = float(obs_runout[k])
        rows.append((bool(metrics.interval_coverage(r[:, None], [y], 0.5)[0]),
                     bool(metrics.interval_coverage(r[:, None], [y], 0.9)[0]), float(np.median(r) - y), crps(r, y)))
    if not rows:
        return {"n_scored": 0}
    c50, c90, err, sc = (np.array(c, float) for c in zip(*rows))
    return {"n_scored": len(rows), "coverage_50": float(c50.mean()), "coverage_90": float(c90.mean()),
            "runout_mae_m": float(np.abs(err).mean()), "runout_bias_m": float(err.mean()),
            "crps_mean_m": float(sc.mean())}


def calibrate_tschamut(terrain, choice, shape: str, releases, rel, obs_runout, rb_median: float, sim_before, *,
                       seed: int, n_each: int, workers=None, engine: str = "auto", n_fit_each: int = CALIBRATION_EACH,
                       grid=CALIBRATION_RB_RM_GRID) -> dict:
    """Calibration step: fit the soil's R_b/R_m (of the median block) on half of the calibration runs.

    The 18 runs are split within each block (when every block has two runs or more; seed +
    :data:`CALIBRATION_SPLIT_SEED_OFFSET`; the split's
    holdout ids have no deposition point in the data, so the held-out half comes from the calibration split).
    Objective: the mean CRPS of the observed runouts of the fitting runs [m] (``n_fit_each`` boulders per run,
    seed + :data:`CALIBRATION_FIT_SEED_OFFSET` for every value); then the calibrated soil is run like the
    headline run (same seeds, ``n_each``) and both halves are scored before and after.
    ``sim_before``: (runout, group, ok) of the headline run.
    """
    from . import calibration
    split_seed = seed + CALIBRATION_SPLIT_SEED_OFFSET
    blocks = rel["block_id"].to_numpy()
    _, counts = np.unique(blocks, return_counts=True)
    fit, held = calibration.split_indices(len(rel), split_seed, groups=blocks if counts.min() >= 2 else None)
    lo, hi = choice.rb_rm_range(shape)
    values = sorted({float(np.clip(g, lo, hi)) for g in grid})

    def run(ratio, idx, s, n):
        zones = Zones.uniform(soil_for_ratio(choice, shape, rb_median, ratio))
        return run_point_releases(terrain, zones, choice.law, [releases[i] for i in idx], n, s, workers=workers,
                                  engine=engine)

    def objective(ratio):
        r = run(ratio, fit, seed + CALIBRATION_FIT_SEED_OFFSET, n_fit_each)
        sc = runout_scores(runout(r.stops, r.release), r.group, r.ended(), np.asarray(obs_runout)[fit],
                           range(len(fit)))
        return sc.get("crps_mean_m", float("inf"))

    est, at, vals, n_sims = calibration.grid_fit(objective, values, lo, hi)
    after = run(est, range(len(releases)), seed, n_each)
    after_s = (runout(after.stops, after.release), after.group, after.ended())
    before, after_sc = {}, {}
    for name, idx in (("fitting", fit), ("held_out", held), ("all", np.arange(len(rel)))):
        before[name] = runout_scores(*sim_before, obs_runout, idx)
        after_sc[name] = runout_scores(*after_s, obs_runout, idx)
    ids = rel["trajectory_id"].to_numpy()
    fitted_on = (f"R_b/R_m {est:.2f} of the median block (one soil, R_m {rb_median / est:.3f} m) fitted on {len(fit)} "
                 f"of the 18 calibration runs ({', '.join(ids[fit])}; split within blocks with seed {split_seed}); "
                 f"scored on the other {len(held)} ({', '.join(ids[held])})")
    improved = after_sc["held_out"].get("crps_mean_m", np.inf) < before["held_out"].get("crps_mean_m", np.inf)
    return {"status": "run", "parameter": "rb_rm of the median block", "split_seed": split_seed,
            "fitting_runs": ids[fit].tolist(), "held_out_runs": ids[held].tolist(),
            "fit": {"grid": values, "objective": vals, "estimate": est, "objective_at_estimate": at,
                    "seed": seed + CALIBRATION_FIT_SEED_OFFSET, "n_simulations": n_sims,
                    "boulders_per_run": int(n_fit_each)},
            "objective": "mean CRPS of the observed runouts of the fitting runs [m]",
            "before": before, "after": after_sc, "after_end_reasons": after.reason_counts(),
            "held_out_improved": bool(improved), "fitted_on": fitted_on}


def validate_tschamut(data_dir, out_dir, *, n_each: int = 200, seed: int = 0, library=None,
                      workers: int | None = None, engine: str = "auto", diagnose: bool = False,
                      calibrate: bool | None = None) -> dict:
    """Simulate the calibration split's releases and compare runouts and stop points.

    With ``calibrate`` (default: as ``diagnose``), also the calibration step (:func:`calibrate_tschamut`).
    Writes ``report.html`` and ``metrics.json`` into ``out_dir``; returns the metrics.
    """
    t_start = time.perf_counter()
    root = dataset_dir(data_dir, "tschamut")
    rel = loaders.read_tschamut_releases(root / "calibration_release_points.csv")
    dep = loaders.read_tschamut_deposition(root / "calibration_observed_deposition.csv")
    terrain = loaders.read_tschamut_terrain(root / "terrain.asc")
    missing = sorted(set(rel["trajectory_id"]) - set(dep["trajectory_id"]))
    if missing:
        raise InputError("tschamut deposition trajectory_id", missing, "a deposition row for every release")
    dep = dep.set_index("trajectory_id").loc[rel["trajectory_id"]].reset_index()   # same order as the releases
    choice = choose_law(library)
    shape = pick_shape(choice, "disc")
    soil = soil_for_ratio(choice, shape, float(rel["radius_m"].median()), RB_RM)
    zones = Zones.uniform(soil)
    ground = terrain.height_at(rel["x_m"].to_numpy(), rel["y_m"].to_numpy())
    fall = np.maximum(rel["z_m"].to_numpy() - ground, 0.0)
    releases = []
    for k, row in rel.iterrows():
        vol = 4.0 / 3.0 * np.pi * row.radius_m ** 3
        releases.append(Release(points=np.array([[row.x_m, row.y_m]]), volume=("fixed", vol),
                                density=row.mass_kg / vol, velocity=(row.vx_mps, row.vy_mps, row.vz_mps),
                                fall_height=float(fall[k])))
    run = run_point_releases(terrain, zones, choice.law, releases, n_each, seed, workers=workers, engine=engine)
    rel_xy = rel[["x_m", "y_m"]].to_numpy()
    obs_xy = dep[["x_m", "y_m"]].to_numpy()
    obs_run = runout(obs_xy, rel_xy)
    # every boulder counts, those that left the terrain at their exit point (their runout is at least that)
    ok = run.ended()
    sim_run = runout(run.stops, run.release)
    per, samples = [], []
    for k, tid in enumerate(rel["trajectory_id"]):
        sel = (run.group == k) & ok
        r = sim_run[sel]
        st = run.stops[sel, :2]
        if len(r) == 0:
            per.append({"trajectory_id": tid, "block_id": int(rel.block_id[k]), "observed_runout_m": obs_run[k],
                        "n_stopped": 0})
            continue
        med = np.median(st, axis=0)
        samples.append(r)
        per.append({"trajectory_id": tid, "block_id": int(rel.block_id[k]), "mass_kg": float(rel.mass_kg[k]),
                    "observed_runout_m": float(obs_run[k]), "file_runout_m": float(dep.observed_runout_m[k]),
                    "sim_runout_p5_m": float(np.percentile(r, 5)), "sim_runout_median_m": float(np.median(r)),
                    "sim_runout_p95_m": float(np.percentile(r, 95)),
                    "runout_error_m": float(np.median(r) - obs_run[k]),
                    "pit": float(np.mean(r < obs_run[k])),
                    "in_50": bool(metrics.interval_coverage(r[:, None], [obs_run[k]], 0.5)[0]),
                    "in_90": bool(metrics.interval_coverage(r[:, None], [obs_run[k]], 0.9)[0]),
                    "stop_to_median_stop_m": float(np.hypot(*(obs_xy[k] - med))),
                    "stop_to_nearest_sim_stop_m": float(np.min(np.hypot(*(st - obs_xy[k]).T))),
                    "share_sim_within_10m": float(np.mean(np.hypot(*(st - obs_xy[k]).T) <= 10.0)),
                    "n_stopped": int(sel.sum())})
    scored = [p for p in per if p.get("n_stopped", 0) > 0]
    pooled = np.concatenate(samples) if samples else np.zeros(0)
    result = {
        "dataset": "tschamut", "split": "calibration (split.yaml)", "citation": CITATIONS["tschamut"],
        "bounce_law": choice.source, "seed": seed, "seeds": run.seeds, "n_each": n_each,
        "n_releases": int(len(rel)), "n_boulders": int(len(run.reason)), "end_reasons": run.reason_counts(),
        "share_left_terrain": float(np.mean(np.isin(run.reason, ("left_terrain", "hole")))),
        "n_clamped": run.n_clamped,
        "soil": {"grain_shape": shape, "R_m_m": soil.mean_radius, "rb_rm_median_block": soil.extra["rb_rm_target"]},
        "fitted_on_these_data": ("nothing: the calibration split is only simulated and compared here; no soil "
                                 "parameter is fitted on it"),
        "observed_runout_median_m": float(np.median(obs_run)),
        "sim_runout_median_m": float(np.median(pooled)) if len(pooled) else float("nan"),
        "per_release": per,
    }
    if scored:
        # releases whose boulders all stop within a metre: the engine does not set a boulder at rest in motion
        result["n_releases_stopped_at_release"] = int(sum(p["sim_runout_p95_m"] < 1.0 for p in scored))
        result.update({
            "coverage_50": float(np.mean([p["in_50"] for p in scored])),
            "coverage_90": float(np.mean([p["in_90"] for p in scored])),
            "runout_mae_m": float(np.mean([abs(p["runout_error_m"]) for p in scored])),
            "runout_bias_m": float(np.mean([p["runout_error_m"] for p in scored])),
            "stop_to_median_stop_median_m": float(np.median([p["stop_to_median_stop_m"] for p in scored])),
            "energy_distance_runout_m": metrics.energy_distance(pooled, obs_run),
            "ks_runout": metrics.ks_statistic(pooled, obs_run),
            "energy_distance_stops_xy_m": metrics.energy_distance(run.stops[ok, :2], obs_xy),
            "share_obs_inside_pass_frequency_0.01": metrics.share_inside_frequency(run.pass_frequency, obs_xy, 0.01),
            "share_obs_inside_pass_frequency_0.05": metrics.share_inside_frequency(run.pass_frequency, obs_xy, 0.05),
        })
    if diagnose:
        from . import diagnosis
        speeds = np.linalg.norm(rel[["vx_mps", "vy_mps", "vz_mps"]].to_numpy(), axis=1)
        vols = 4.0 / 3.0 * np.pi * rel["radius_m"].to_numpy() ** 3
        sr = diagnosis.scenario_release(rel_xy, vols, float(np.mean(fall)), float(np.sum(rel.mass_kg) / np.sum(vols)),
                                        velocity_sd=float(np.sqrt(np.mean(speeds ** 2) / 3)))
        result["diagnosis"] = diagnosis.run(Path(out_dir) / "diagnosis", root / "terrain.asc", None, {1: soil}, sr,
                                            choice, obs_xy, seed=seed)
        if result["diagnosis"].get("status") == "run":
            result["fitted_on_these_data"] = ("main comparison: nothing; mismatch discovery on "
                                              "the 18 calibration deposition points: " + result["diagnosis"]["fitted"])
    if diagnose if calibrate is None else calibrate:
        cal = calibrate_tschamut(terrain, choice, shape, releases, rel, obs_run, float(rel["radius_m"].median()),
                                 (sim_run, run.group, ok), seed=seed, n_each=n_each, workers=workers, engine=engine)
        result["calibration"] = cal
        head = result["fitted_on_these_data"]
        head = ("headline comparison: nothing; " + head[len("main comparison: nothing; "):]
                if head.startswith("main comparison: nothing; ") else "headline comparison: " + head)
        result["fitted_on_these_data"] = head + "; calibration step: " + cal["fitted_on"]
    result["elapsed_s"] = time.perf_counter() - t_start
    write_report(out_dir, _report(result, terrain, run, ok, rel_xy, obs_xy, obs_run, pooled), result)
    return result


def _report(res, terrain, run, ok, rel_xy, obs_xy, obs_run, pooled) -> Report:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rep = Report("rockpipe validation: Tschamut 2014, calibration split", [CITATIONS["tschamut"]])
    rep.text("Set-up",
             f"Bounce law: {res['bounce_law']}. Soil everywhere: {res['soil']}. {res['n_releases']} releases x "
             f"{res['n_each']} boulders (seeds {res['seeds'][0]}..{res['seeds'][-1]}), recorded release point, "
             "velocity, mass and radius. End reasons: " + str(res["end_reasons"]) + "; boulders that left the "
             f"terrain ({res['share_left_terrain']:.1%}) are compared at their exit point (a lower bound of their "
             "runout).",
             f"Fitting: {res['fitted_on_these_data']}.",
             "The terrain is a 5 m proxy (not an official DEM): runout errors of a few metres are within its "
             "uncertainty.")
    keys = ("n_releases_stopped_at_release", "coverage_50", "coverage_90", "runout_mae_m", "runout_bias_m",
            "stop_to_median_stop_median_m",
            "energy_distance_runout_m", "ks_runout", "energy_distance_stops_xy_m",
            "share_obs_inside_pass_frequency_0.01", "share_obs_inside_pass_frequency_0.05",
            "observed_runout_median_m", "sim_runout_median_m")
    rep.table("Summary", [{"metric": k, "value": res.get(k, float("nan"))} for k in keys])
    rep.table("Per release", res["per_release"])
    if "diagnosis" in res:
        from .authume import _diagnosis_text
        rep.text("Mismatch discovery (rockpipe.diagnose) on the observed deposition points",
                 *_diagnosis_text(res["diagnosis"]))
    if "calibration" in res:
        cal = res["calibration"]
        f = cal["fit"]
        rep.text("Calibration step (not the headline: the summary above is uncalibrated)",
                 f"Fitted: {cal['fitted_on']}. Objective: {cal['objective']}, {f['boulders_per_run']} boulders per "
                 f"run, seed {f['seed']} for every value (common random numbers), grid {f['grid']} then a parabolic "
                 "step; the calibrated soil is then run like the headline run (same seeds and boulders). The "
                 "held-out runs enter no choice of the step.",
                 f"Held-out mean CRPS: {cal['before']['held_out'].get('crps_mean_m', float('nan')):.2f} m before, "
                 f"{cal['after']['held_out'].get('crps_mean_m', float('nan')):.2f} m after -> "
                 f"{'improved' if cal['held_out_improved'] else 'not improved'}.")
        rep.table("Objective on the fitting runs [m]", [{"R_b/R_m": g, "mean CRPS [m]": v}
                                                        for g, v in zip(f["grid"], f["objective"])])
        rep.table("Scores before / after the calibration, per part of the runs",
                  [{"runs": part, "model": f"{when} calibration", **cal[when][part]}
                   for part in ("fitting", "held_out", "all") for when in ("before", "after")])

    fig, ax = plt.subplots(figsize=(8, 8))
    s = terrain.dem_spec
    xc, yc = s.centres()
    z = terrain.vertices[:, 2].reshape(s.nrows, s.ncols)
    ax.contour(xc, yc, z, levels=20, colors="0.7", linewidths=0.6)
    pf = run.pass_frequency
    px, py = pf.spec.centres()
    ax.contour(px, py, pf.data, levels=[0.01, 0.05], colors=["red", "darkred"])
    ax.scatter(*run.stops[ok, :2][::3].T, s=2, alpha=0.3, c="tab:blue", label="rockpipe stops")
    ax.scatter(*rel_xy.T, marker="^", c="m", label="releases")
    ax.scatter(*obs_xy.T, marker="x", c="k", s=30, label="observed deposition")
    ax.set_aspect("equal")
    ax.set_xlabel("x (LPS) [m]")
    ax.set_ylabel("y (LPS) [m]")
    ax.legend(fontsize=8)
    ax.set_title("Proxy terrain, 1 % / 5 % pass-frequency limits (red)")
    rep.figure("Map", fig)

    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    for v, name in ((pooled, "rockpipe (pooled)"), (obs_run, "observed")):
        x, p = metrics.ecdf(v)
        axs[0].step(x, p, where="post", label=name, color="k" if name == "observed" else None)
    axs[0].set_xlabel("runout [m]")
    axs[0].set_ylabel("CDF")
    axs[0].legend()
    pr = [p for p in res["per_release"] if p.get("n_stopped", 0) > 0]
    o = np.array([p["observed_runout_m"] for p in pr])
    m = np.array([p["sim_runout_median_m"] for p in pr])
    lo = np.array([p["sim_runout_p5_m"] for p in pr])
    hi = np.array([p["sim_runout_p95_m"] for p in pr])
    axs[1].errorbar(o, m, yerr=[m - lo, hi - m], fmt="o", ms=4)
    lim = [0, max(o.max(), hi.max()) * 1.05] if len(o) else [0, 1]
    axs[1].plot(lim, lim, "k:")
    axs[1].set_xlabel("observed runout [m]")
    axs[1].set_ylabel("simulated runout, median and 5-95 % [m]")
    rep.figure("Runout CDF and per-release predictions", fig)
    return rep

"""Chant Sura: predictive distribution of each contact event's outgoing velocity.

Data: EnviDat doi 10.16904/envidat.174 (WSL), processed by rust_rockfall;
the events are flight-segment boundaries of reconstructed trajectories
(proxies, not instrumented impacts), see ``../shared/data/README.md``.

For each event, in the local terrain frame of the 5 cm crop (the
least-squares plane over the boulder's footprint, :func:`.loaders.plane_normal`):
the recorded incoming velocity (and the spin at the end of the incoming
segment, when the trajectory file has it) goes through the bounce law
exactly as the trajectory engine applies it at an impact
(:func:`rockpipe.trajectory.bounce.reflect` with the deviation of the
reflected plane, minimum hop ``vn_min``), ``n_draws`` times. The draws are
scored against the recorded outgoing velocity, expressed in the incident
frame (t: incident tangential direction, n: terrain normal, w = t x n):

* coverage of the central 50 % and 90 % intervals of v_t, v_n, v_w and the speed;
* log score: log density of the recorded 3D outgoing velocity under a
  Gaussian KDE of the draws (higher is better; [log (s/m)^3]).

Baseline: :class:`rockpipe.trajectory.ClassicalBounceLaw` (R_n 0.35 +- 0.05,
R_t 0.8 +- 0.05), same frame, same deviation. Soil: R_m from the rule
R_b/R_m = :data:`RB_RM` (clamped to the fitted range); the score at the
two ends of the fitted range is reported too (sensitivity).

With ``diagnose``, the impact-level mismatch discovery runs on the scored
events (:func:`diagnose_events`): DEM impacts on an assumed soil (the
recordings describe none), each assumption listed in the metrics.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import pandas as pd

from rockpipe.checks import check_range
from rockpipe.errors import InputError
from rockpipe.trajectory import ClassicalBounceLaw, reflect, sample_deviation
from rockpipe.trajectory.bounce import incident_frame

from . import loaders, metrics
from .common import CITATIONS, choose_law, dataset_dir, pick_shape
from .report import Report, write_report

log = logging.getLogger(__name__)

#: Target R_b/R_m of the Chant Sura soil (no grain survey in the data: a mid-range value).
RB_RM = 2.0
#: Minimum reflected normal velocity [m/s] (the engine's default).
VN_MIN = 0.05
COMPONENTS = ("v_t", "v_n", "v_w", "speed")
#: Fewest recorded impacts :func:`rockpipe.diagnose.diagnose_impact` accepts.
MIN_IMPACT_EVENTS = 10


def incoming_spin(events: pd.DataFrame, trajectories: pd.DataFrame | None) -> np.ndarray:
    """Angular velocity [rad/s] at the last sample of each event's incoming segment (zeros where unknown/NaN)."""
    out = np.zeros((len(events), 3))
    if trajectories is None:
        return out
    cols = ["omega_x_radps", "omega_y_radps", "omega_z_radps"]
    last = trajectories.sort_values("time_s").groupby("trajectory_id").tail(1).set_index("trajectory_id")
    for k, tid in enumerate(events["trajectory_id"]):
        if tid in last.index:
            out[k] = last.loc[tid, cols].to_numpy(float)
    # some reconstructions carry no spin (NaN): treat it as unknown, i.e. zero, as the engine starts boulders
    return np.where(np.isfinite(out), out, 0.0)


def local_components(v, t, n) -> np.ndarray:
    """(v.t, v.n, v.w, abs(v)) [m/s] of velocities ``v`` (..., 3) in the frame (t, n, w = t x n)."""
    w = np.cross(t, n)
    v = np.asarray(v, float)
    return np.stack([v @ t, v @ n, v @ w, np.linalg.norm(v, axis=-1)], axis=-1)


def predict_outgoing(law, v_in, omega_in, normal, radius: float, shape: str, rb_rm: float,
                     n_draws: int, rng: np.random.Generator) -> np.ndarray:
    """``n_draws`` outgoing velocities [m/s] (n_draws, 3) for one impact, as the engine draws them.

    One epistemic parameter set per draw (as one per trajectory in the
    engine), one operator A per draw, one deviation angle per draw.
    """
    m = int(n_draws)
    v = np.broadcast_to(np.asarray(v_in, float), (m, 3)).copy()
    om = np.broadcast_to(np.asarray(omega_in, float), (m, 3)).copy()
    nrm = np.broadcast_to(np.asarray(normal, float), (m, 3)).copy()
    params = law.draw_parameters(rng, m)
    A = law.draw_A(params, np.full(m, shape, dtype=object), np.full(m, rb_rm), rng)
    delta = sample_deviation(m, rng)
    v_re, *_ = reflect(v, om, nrm, A, np.full(m, radius), delta, rng, vn_min=VN_MIN,
                       energy_cap=True)  # as the trajectory engine's default
    return v_re


def score_law(law, events, normals, spins, shape: str, rb_rm_of, n_draws: int, seed: int) -> dict:
    """Coverage and log scores of one law over all events (``rb_rm_of(radius)`` gives R_b/R_m)."""
    rng = np.random.default_rng(seed)
    vin = events[["incoming_vx_mps", "incoming_vy_mps", "incoming_vz_mps"]].to_numpy(float)
    vout = events[["outgoing_vx_mps", "outgoing_vy_mps", "outgoing_vz_mps"]].to_numpy(float)
    draws, obs = [], []
    for k in range(len(events)):
        r = float(events["radius_m"].iloc[k])
        pred = predict_outgoing(law, vin[k], spins[k], normals[k], r, shape, rb_rm_of(r), n_draws, rng)
        t, _, _ = incident_frame(vin[k][None], normals[k][None])
        draws.append(local_components(pred, t[0], normals[k]))
        obs.append(local_components(vout[k], t[0], normals[k]))
    S = np.stack(draws, axis=1)                                 # (m, n_events, 4)
    O = np.stack(obs)                                           # (n_events, 4)
    out = {"seed": seed, "n_draws": int(n_draws)}
    for width in (0.5, 0.9):
        cov = metrics.interval_coverage(S, O, width)
        out[f"coverage_{width:g}"] = {c: float(cov[:, j].mean()) for j, c in enumerate(COMPONENTS)}
        out[f"coverage_{width:g}"]["all_components"] = float(cov[:, :3].mean())
    ls = metrics.kde_log_score(S[..., :3], O[:, :3])
    out["log_score_mean"] = float(np.mean(ls))
    out["log_score_median"] = float(np.median(ls))
    out["log_score_per_event"] = ls.tolist()
    es = metrics.energy_score(S[..., :3], O[:, :3])
    out["energy_score_mean_mps"] = float(np.mean(es))
    out["energy_score_per_event"] = es.tolist()
    out["log_score_speed_mean"] = float(np.mean(metrics.kde_log_score(S[..., 3:], O[:, 3:])))
    out["pit"] = {c: metrics.pit(S[..., j], O[:, j]).tolist() for j, c in enumerate(COMPONENTS)}
    out["predicted_mean"] = S.mean(0).tolist()
    out["_draws"], out["_obs"] = S, O
    return out


def _public(scores: dict) -> dict:
    """The scores without the raw draws (kept under ``_`` keys for the figures)."""
    return {k: v for k, v in scores.items() if not k.startswith("_")}


def validate_chant_sura(data_dir, out_dir, *, n_draws: int = 4000, seed: int = 0, library=None,
                        events_file: str = "observed_contact_events_extended.csv",
                        trajectories_file: str = "observed_trajectories_contact_extended.csv",
                        crop_file: str = "terrain_rf16_contact_extended.asc", diagnose: bool = False,
                        impact_replicates: int = 2, impact_mechanisms=None, cache_dir=None,
                        impact_simulator=None) -> dict:
    """Score the bouncing model and the classical baseline on the Chant Sura contact events.

    With ``diagnose``, also run the impact-level mismatch discovery (:func:`diagnose_events`: DEM impacts
    on an assumed soil, ``impact_replicates`` per event, ``impact_mechanisms`` default
    :data:`.diagnosis.PAIRED_IMPACT_MECHANISMS`, beds and impacts cached in ``cache_dir``, default
    ``$ROCKPIPE_CACHE`` or ``~/.cache/rockpipe``; ``impact_simulator`` a stand-in for tests).
    Writes ``report.html`` and ``metrics.json`` into ``out_dir``; returns the metrics.
    """
    t_start = time.perf_counter()
    check_range("n_draws", n_draws, 20, 1_000_000, integer=True, note="draws per event")
    root = dataset_dir(data_dir, "chant_sura")
    events = loaders.read_contact_events(root / events_file)
    traj_path = root / trajectories_file
    traj = loaders.read_trajectories(traj_path) if traj_path.is_file() else None
    dem = loaders.read_crop(root / crop_file)
    normals, ncells = [], []
    for x, y, r in events[["x_m", "y_m", "radius_m"]].itertuples(index=False):
        nrm, k = loaders.plane_normal(dem, x, y, r)
        normals.append(nrm)
        ncells.append(k)
    normals = np.array(normals)
    spins = incoming_spin(events, traj)
    vin_all = events[["incoming_vx_mps", "incoming_vy_mps", "incoming_vz_mps"]].to_numpy(float)
    # an event whose incoming velocity does not point into the local plane is no impact in that frame
    # (the proxy boundary or the 5 cm plane disagree): it cannot be scored, it is listed instead
    into = np.einsum("ij,ij->i", vin_all, normals) < 0
    excluded = events.loc[~into, "event_id"].tolist()
    events, normals, spins, ncells = (events[into].reset_index(drop=True), normals[into], spins[into],
                                      [c for c, k in zip(ncells, into) if k])
    if len(events) == 0:
        raise InputError("contact events", events_file, "at least one event moving into the local terrain plane")
    choice = choose_law(library)
    shape = pick_shape(choice, "disc")
    lo, hi = choice.rb_rm_range(shape)
    rb_main = float(np.clip(RB_RM, lo, hi))

    model = score_law(choice.law, events, normals, spins, shape, lambda r: rb_main, n_draws, seed)
    classical = score_law(ClassicalBounceLaw(), events, normals, spins, shape, lambda r: rb_main, n_draws, seed)
    sens = {}
    for r in sorted({lo, hi}):
        s = score_law(choice.law, events, normals, spins, shape, lambda _r, r=r: r, n_draws, seed)
        sens[f"{r:g}"] = {"log_score_mean": s["log_score_mean"], "energy_score_mean_mps": s["energy_score_mean_mps"],
                          "coverage_0.9": s["coverage_0.9"]["all_components"]}

    vin = events[["incoming_vx_mps", "incoming_vy_mps", "incoming_vz_mps"]].to_numpy(float)
    t_in, vt_in, vn_in = incident_frame(vin, normals)
    O = model["_obs"]
    rows = []
    for k in range(len(events)):
        rows.append({"event": events["event_id"].iloc[k], "slope_deg": float(np.degrees(np.arccos(normals[k, 2]))),
                     "DEM cells": ncells[k], "v_t in": float(vt_in[k]), "v_n in": float(vn_in[k]),
                     "v_t out": float(O[k, 0]), "v_n out": float(O[k, 1]), "v_w out": float(O[k, 2]),
                     "apparent R_t": float(O[k, 0] / vt_in[k]) if vt_in[k] > 0 else float("nan"),
                     "apparent R_n": float(-O[k, 1] / vn_in[k]) if vn_in[k] < 0 else float("nan"),
                     "log score model": model["log_score_per_event"][k],
                     "log score classical": classical["log_score_per_event"][k],
                     "energy score model": model["energy_score_per_event"][k],
                     "energy score classical": classical["energy_score_per_event"][k]})
    result = {
        "dataset": "chant_sura", "citation": CITATIONS["chant_sura"], "bounce_law": choice.source,
        "events_file": events_file, "n_events": int(len(events)), "excluded_events": excluded,
        "grain_shape": shape, "rb_rm": rb_main,
        "fitted_on_these_data": "nothing: no parameter is fitted on the Chant Sura events",
        "spin_from_trajectories": traj is not None, "vn_min_mps": VN_MIN,
        "model": _public(model), "classical": _public(classical), "model_rb_rm_sensitivity": sens,
        "events": rows,
        "diagnosis": {"status": "not run (pass --diagnose): the impact-level discovery "
                                "(rockpipe.diagnose.diagnose_impact) re-simulates the events with the DEM of an "
                                "assumed soil (these recordings describe none)"},
        "winner_log_score": "model" if model["log_score_mean"] > classical["log_score_mean"] else "classical",
        "winner_energy_score": "model" if model["energy_score_mean_mps"] < classical["energy_score_mean_mps"]
        else "classical",
    }
    if diagnose:
        from pathlib import Path
        result["diagnosis"] = diagnose_events(Path(out_dir) / "diagnosis", events, normals, spins, rb_main,
                                              excluded, seed=seed, replicates=impact_replicates,
                                              mechanisms=impact_mechanisms, cache_dir=cache_dir,
                                              simulator=impact_simulator)
        if result["diagnosis"].get("status") == "run":
            result["fitted_on_these_data"] = ("bounce-law scores: nothing; impact-level mismatch discovery on the "
                                              f"{len(events)} scored contact events: " + result["diagnosis"]["fitted"])
    result["elapsed_s"] = time.perf_counter() - t_start
    write_report(out_dir, _report(result, model, classical, events, dem), result)
    return result


def diagnose_events(folder, events, normals, spins, rb_rm: float, excluded, *, seed: int = 0, replicates: int = 2,
                    mechanisms=None, cache_dir=None, simulator=None) -> dict:
    """Impact-level mismatch discovery (:func:`rockpipe.diagnose.diagnose_impact`) on the scored events.

    The recordings describe no soil, so the set-up is assumed and every assumption is listed in the
    summary (``assumptions``): the shipped library's soil (:data:`.diagnosis.DEFAULT_IMPACT_SOIL`),
    R_m = median event radius / ``rb_rm`` (the ratio the bounce-law scores use), the boulder density
    implied by the events' mass and radius, the incident conditions in the local frame of the 5 cm crop.
    """
    from . import diagnosis

    if len(events) < MIN_IMPACT_EVENTS:
        return {"status": f"not run: {len(events)} scored events, the impact-level discovery needs at least "
                          f"{MIN_IMPACT_EVENTS}"}
    vin = events[["incoming_vx_mps", "incoming_vy_mps", "incoming_vz_mps"]].to_numpy(float)
    vout = events[["outgoing_vx_mps", "outgoing_vy_mps", "outgoing_vz_mps"]].to_numpy(float)
    radius = events["radius_m"].to_numpy(float)
    obs = diagnosis.impact_observations(events["event_id"], vin, vout, normals, spins, radius)
    rb = float(np.median(radius))
    density = float(np.median(events["mass_kg"].to_numpy(float) / (4.0 / 3.0 * np.pi * radius ** 3)))
    setup = diagnosis.impact_setup(rb, rb_rm, density)
    mech = diagnosis.PAIRED_IMPACT_MECHANISMS if mechanisms is None else tuple(mechanisms)
    soil = setup["soil"]
    assumptions = [
        "Soil: the recordings describe none (README and metadata_contact*.json: a 5 cm UAS terrain crop, no grain "
        "size, porosity, depth or shape survey), so the shipped posterior library's soil is assumed: dense 2D discs "
        f"deposited without friction, m_max/m_min {soil['mass_ratio']:g}, depth {soil['depth_ratio']:g} R_m, "
        f"{soil['density']:g} kg/m^3, E {soil['young_modulus']:.3g} Pa (G 40 GPa), nu {soil['poisson']:g}, "
        f"contact friction {soil['friction']:g} deg, elastic Hertz-Mindlin contacts.",
        f"Grain size: R_m = R_b / {rb_rm:g} = {soil['mean_radius']:.3f} m, R_b = {rb:.3f} m the median equivalent "
        f"radius of the scored events and R_b/R_m = {rb_rm:g} the ratio the bounce-law scores use; each event keeps "
        f"its own radius (R_b/R_m {radius.min() / soil['mean_radius']:.2f}-{radius.max() / soil['mean_radius']:.2f}).",
        f"Boulder: a 2D disc of the equivalent-sphere radius, density {density:.0f} kg/m^3 (the events' mass / "
        "sphere volume; block_metadata.csv: radius inferred with 2670 kg/m^3); the real EOTA shapes are not modelled.",
        "Incident conditions in the local frame of the 5 cm crop (least-squares plane over the boulder's footprint): "
        "v_in = incoming speed, alpha_in = its angle from the plane, omega_in = the spin at the last sample of the "
        "incoming segment about n x t (positive rolling forward; NaN -> 0). Recorded responses: vt_out, vn_out "
        "in the incident frame; the out-of-plane v_w (not simulated by the 2D DEM) and omega_out (missing for "
        "some events) are not compared.",
        f"Excluded: {list(excluded) or 'none'} (incoming velocity not pointing into the local plane).",
        f"DEM: bed {setup['simulation']['width_ratio']:g} R_m wide (docs/dem.md: 150 R_m for production statistics), "
        f"{setup['simulation']['points']} impact points, {replicates} replicates per event, every simulation on one "
        f"bed (seed {seed}; diagnosis.OneBedSimulator: paired, but bed-to-bed scatter is left out); "
        "mechanisms simulated: "
        f"{', '.join(mech)}" + ("" if set(mech) >= {"porosity", "grain_shape"} else
                                "; porosity and grain_shape left out (each value regenerates a bed, about a minute "
                                "each: too slow for the validation's budget)") + ".",
        "The events are segment-boundary proxies of reconstructed trajectories, not instrumented impacts, and "
        f"{len(obs)} are few: only large, pooled mismatches can be located.",
    ]
    return diagnosis.run_impact(folder, obs, setup, seed=seed, replicates=replicates, mechanisms=mech,
                                cache_dir=cache_dir, assumptions=assumptions, simulator=simulator)


def _diagnosis_section(rep, d: dict) -> None:
    """Report section of the impact-level diagnosis."""
    if d.get("status") != "run":
        rep.text("Mismatch discovery (impact level)", str(d.get("status")))
        return
    named = (f"Named: {d['mechanism']['name']} ({d['parameters'].get('name')} = {d['parameters'].get('estimate'):.3g}, "
             f"95 % [{d['parameters'].get('low'):.3g}, {d['parameters'].get('high'):.3g}])"
             if d.get("mechanism") else "Named: nothing")
    rep.text("Mismatch discovery (impact level: DEM re-simulation of the events on an assumed soil)",
             f"Verdict: {d['verdict']}. {named}. Deviance {d['chi2_before']} before, {d['chi2_after']} after "
             f"(significant components {d['n_significant_before']} -> {d['n_significant_after']}); seed {d['seed']}, "
             f"{d['replicates']} DEM impacts per event; {d['elapsed_s']:.0f} s. Full report: {d['report_html']}.",
             d["note"] + ".", *[f"Assumption: {a}" for a in d["assumptions"]])
    if d.get("baseline_vs_recorded"):
        rep.table("Recorded events against the DEM baseline (pooled over the events)", d["baseline_vs_recorded"])
    if d["mismatch"]:
        rep.table("Located mismatches (impact level)", d["mismatch"])
    if d["candidates_modelled"]:
        rep.table("Modelled candidates (impact level)",
                  [{"mechanism": c["mechanism"], **c["estimate"], "chi2_fitted": c["chi2_fitted"],
                    "explains": c["explains"]} for c in d["candidates_modelled"]])


def _report(res, model, classical, events, dem) -> Report:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rep = Report("rockpipe validation: Chant Sura contact events", [CITATIONS["chant_sura"]])
    rep.text("Set-up",
             f"{res['n_events']} contact events scored ({res['events_file']}); these are segment-boundary proxies of "
             "reconstructed trajectories, not instrumented impacts: treat the scores as indicative. Excluded (the "
             f"incoming velocity does not point into the local 5 cm plane): {res['excluded_events'] or 'none'}.",
             "Log score: log density of the recorded 3D outgoing velocity under a Gaussian KDE of the draws "
             "(higher is better); it punishes a miss quadratically, so one far-off event dominates the mean; the "
             "median and the energy score (multivariate CRPS, lower is better, m/s) are more robust.",
             f"Bounce law: {res['bounce_law']}; grain shape {res['grain_shape']}, R_b/R_m = {res['rb_rm']:g} for "
             "every event (no grain survey in the data). Baseline: ClassicalBounceLaw R_n 0.35 +- 0.05, "
             "R_t 0.8 +- 0.05. Both with the engine's deviation of the reflected plane and v_n,min = "
             f"{res['vn_min_mps']} m/s; {model['n_draws']} draws per event, seed {model['seed']}.",
             f"Fitting: {res['fitted_on_these_data']}.",
             f"Mismatch discovery: {res['diagnosis'].get('verdict', res['diagnosis']['status'])} (section below).")
    rows = []
    for name, s in (("bouncing model", model), ("classical R_n/R_t", classical)):
        rows.append({"law": name, "log score (3D, mean)": s["log_score_mean"],
                     "log score (3D, median)": s["log_score_median"],
                     "energy score (3D, mean) [m/s]": s["energy_score_mean_mps"],
                     "log score (speed, mean)": s["log_score_speed_mean"],
                     **{f"50% cov {c}": s["coverage_0.5"][c] for c in ("v_t", "v_n", "v_w", "speed")},
                     **{f"90% cov {c}": s["coverage_0.9"][c] for c in ("v_t", "v_n", "v_w", "speed")}})
    rep.table("Scores (coverage: share of events inside the central interval; nominal 0.5 / 0.9)", rows)
    rep.table("Bouncing model, sensitivity to R_b/R_m (ends of the fitted range)",
              [{"R_b/R_m": k, **v} for k, v in res["model_rb_rm_sensitivity"].items()])
    rep.table("Events (incident frame; velocities in m/s)", res["events"])
    _diagnosis_section(rep, res["diagnosis"])

    S, C, O = model["_draws"], classical["_draws"], model["_obs"]
    n = len(O)
    fig, axs = plt.subplots(1, 3, figsize=(13, 4))
    for j, ax in enumerate(axs):
        for k in range(n):
            for arr, col, dx in ((S, "tab:blue", -0.15), (C, "tab:orange", 0.15)):
                q = np.quantile(arr[:, k, j], [0.05, 0.25, 0.5, 0.75, 0.95])
                ax.plot([k + dx] * 2, q[[0, 4]], color=col, lw=1)
                ax.plot([k + dx] * 2, q[[1, 3]], color=col, lw=4)
            ax.plot(k, O[k, j], "kx")
        ax.set_xticks(range(n))
        ax.set_xticklabels([e.replace("_impact_", ":") for e in events["event_id"]], rotation=90, fontsize=7)
        ax.set_ylabel(f"{COMPONENTS[j]} out [m/s]")
    axs[0].set_title("blue: bouncing model, orange: classical; x: recorded (50 % / 90 % intervals)", fontsize=9)
    rep.figure("Predictive intervals of the outgoing velocity per event", fig)

    fig, ax = plt.subplots(figsize=(6, 6))
    s = dem.spec
    ax.imshow(dem.data, origin="lower", extent=(s.x0, s.x0 + s.ncols * s.dx, s.y0, s.y0 + s.nrows * s.dy),
              cmap="terrain")
    ax.scatter(events["x_m"], events["y_m"], c="k", s=15)
    ax.set_title("5 cm terrain crop (EPSG:2056) and contact events")
    ax.set_xlabel("E [m]")
    ax.set_ylabel("N [m]")
    rep.figure("Map", fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    for arr, name in ((S, "bouncing model"), (C, "classical")):
        x, p = metrics.ecdf(metrics.pit(arr[..., 3], O[:, 3]))
        ax.step(x, p, where="post", label=name)
    ax.plot([0, 1], [0, 1], "k:")
    ax.set_xlabel("PIT of the recorded outgoing speed")
    ax.set_ylabel("CDF")
    ax.legend()
    rep.figure("Calibration of the speed (PIT CDF; the diagonal is calibrated)", fig)
    return rep

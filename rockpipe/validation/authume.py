"""Authume profile P1: simulated stop points against the 41 measured ones and against Rockable.

Data: Garcia, Villard, Richefeu, Daudon (2022), Engineering Geology 310,
106855; Bourrier et al. (2021), Landslides 18, 639-654 (data set
"AuthumeQuarryRockfalls_Data-in-Brief"), see ``../shared/data/README.md``.

Set-up (all of it from the files, nothing fitted on the recorded stops):

* terrain: the three STL zones merged (:func:`.loaders.read_authume_terrain`);
* releases: the four P1 drop positions, each its own run, the centre
  starting at the recorded drop height (fall height = drop z - terrain z);
* boulder sizes: volume = recorded mass / density (2650 kg/m^3, the
  paper's rock density), drawn uniformly among the 41 recorded boulders;
  equivalent-sphere radius. The bounding boxes give the implied bulk
  density mass / (L1 L2 L3), reported as a check;
* soils, one per zone, by the rule of :data:`ZONE_RULE`: the mean grain
  radius R_m of a zone puts the median boulder at a target R_b/R_m
  (clamped to the law's fitted range): rocky slope (coarse scree,
  block-sized rocks) 1, hard surface 2, vegetated slope (fine soil) 5.

Comparison frame: horizontal axis from the mean release point to the mean
measured stop point ("profile"); runout = distance along it from the mean
release point [m], lateral = signed offset perpendicular to it [m].
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rockpipe.checks import check_range
from rockpipe.trajectory import Zones

from . import loaders, metrics
from .common import CITATIONS, choose_law, dataset_dir, pick_shape, soil_for_ratio
from .report import Report, write_report
from .sim import RecordedSizesRelease, run_point_releases, sphere_radius

log = logging.getLogger(__name__)

#: Zone id -> (preferred grain shape, target R_b/R_m of the median boulder, reason).
ZONE_RULE = {
    1: ("disc", 5.0, "vegetated slope: fine soil, the fine end of the fitted range"),
    2: ("disc", 2.0, "hard surface: no loose layer; a mid-range, dense soil"),
    3: ("clump", 1.0, "rocky slope: scree of block-sized angular rocks, the coarse end"),
}
DENSITY = 2650.0


@dataclass
class ProfileFrame:
    """Horizontal profile axis: origin [m] and unit direction [-]."""

    origin: np.ndarray
    direction: np.ndarray

    def project(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """(runout along the axis [m], lateral offset to its left [m]) of points (n, 2+)."""
        d = np.asarray(xy, float)[:, :2] - self.origin
        u = self.direction
        return d @ u, d[:, 1] * u[0] - d[:, 0] * u[1]


def profile_frame(release_xy, stop_xy) -> ProfileFrame:
    """Axis from the mean release point to the mean measured stop point."""
    o = np.mean(np.asarray(release_xy, float)[:, :2], axis=0)
    d = np.mean(np.asarray(stop_xy, float)[:, :2], axis=0) - o
    return ProfileFrame(o, d / np.linalg.norm(d))


def stop_metrics(sim_xy, obs_xy, frame: ProfileFrame) -> dict:
    """Runout / lateral CDF distances and quantile-envelope shares of ``obs`` under ``sim``."""
    rs, ls = frame.project(sim_xy)
    ro, lo = frame.project(obs_xy)
    out = {
        "n_sim": int(len(rs)),
        "runout_median_m": float(np.median(rs)), "runout_p90_m": float(np.percentile(rs, 90)),
        "lateral_sd_m": float(np.std(ls)),
        "energy_distance_runout_m": metrics.energy_distance(rs, ro),
        "energy_distance_lateral_m": metrics.energy_distance(ls, lo),
        "energy_distance_xy_m": metrics.energy_distance(np.column_stack([rs, ls]), np.column_stack([ro, lo])),
        "ks_runout": metrics.ks_statistic(rs, ro), "ks_lateral": metrics.ks_statistic(ls, lo),
    }
    for q in (0.01, 0.05):
        out[f"share_obs_runout_in_q{q:g}"] = metrics.share_inside_quantiles(rs, ro, q)
        out[f"share_obs_lateral_in_q{q:g}"] = metrics.share_inside_quantiles(ls, lo, q)
    return out


def _zones(terrain: loaders.AuthumeTerrain, choice, rb_median: float) -> tuple[Zones, list]:
    soils, rows = {}, []
    for zid, (shape, ratio, why) in ZONE_RULE.items():
        s = pick_shape(choice, shape)
        soils[zid] = soil_for_ratio(choice, s, rb_median, ratio)
        colour, name = loaders.AUTHUME_ZONES[zid]
        rows.append({"zone": zid, "file": f"DTM_{colour}_zone.stl", "substratum": name, "grain_shape": s,
                     "R_b/R_m (median boulder)": soils[zid].extra["rb_rm_target"],
                     "R_m [m]": soils[zid].mean_radius, "triangles": int((terrain.triangle_zone == zid).sum()),
                     "rule": why})
    return Zones(terrain.zone_raster, soils, default=1), rows


def validate_authume(data_dir, out_dir, *, n_boulders: int = 4000, seed: int = 0, library=None,
                     workers: int | None = None, engine: str = "auto", diagnose: bool = False,
                     calibrate: bool | None = None) -> dict:
    """Run the Authume P1 validation and write ``report.html`` and ``metrics.json`` into ``out_dir``.

    Parameters
    ----------
    data_dir : path
        Folder holding ``authume/`` (``../shared/data``).
    out_dir : path
        Output folder.
    n_boulders : int
        Total simulated boulders (split evenly over the four drop positions).
    seed : int
        Seed of the first drop position's run (the k-th uses seed + k).
    library : path, optional
        Posterior library (default: see :func:`.common.choose_law`).
    diagnose : bool
        Also run the mismatch discovery on the measured stops (:mod:`.diagnosis`, ``OUT/diagnosis/``).
    calibrate : bool, optional
        Also run the calibration step (:func:`calibrate_authume`: a zone's dissipation fitted on a
        seeded half of the measured stops, scored on the other half); default: as ``diagnose``.

    Returns
    -------
    dict
        The metrics written to ``metrics.json``.
    """
    import time
    t_start = time.perf_counter()
    check_range("n_boulders", n_boulders, 1, 10_000_000, integer=True)
    root = dataset_dir(data_dir, "authume")
    terrain = loaders.read_authume_terrain(root / "Geometries" / "STL")
    obs = loaders.read_authume_endpoints(root / "EXP_endpoints" / "Endpoints_P1.txt")
    drops = loaders.read_authume_positions(root / "Drop_conditions" / "positions_P1.xyz")
    rockable = loaders.read_rockable_endpoints(root / "rockable_simulated_endpoints.csv", "P1")
    choice = choose_law(library)

    volumes = obs["mass"].to_numpy() / DENSITY
    rb_median = float(np.median(sphere_radius(volumes)))
    zones, zone_rows = _zones(terrain, choice, rb_median)
    ground = terrain.surface.height_at(drops[:, 0], drops[:, 1])
    fall = drops[:, 2] - ground
    releases = [RecordedSizesRelease(points=p[None, :2], density=DENSITY, fall_height=float(max(h, 0.0)),
                                     recorded_volumes=tuple(volumes)) for p, h in zip(drops, fall)]
    n_each = max(1, int(np.ceil(n_boulders / len(releases))))
    run = run_point_releases(terrain.surface, zones, choice.law, releases, n_each, seed, workers=workers, engine=engine)
    # every boulder counts, those that left the terrain at their exit point (their runout is at least that)
    ok = run.ended()
    sim_xy = run.stops[ok, :2]
    obs_xy = obs[["x", "y"]].to_numpy()
    frame = profile_frame(drops, obs_xy)
    rk_all = rockable[["x", "y"]].to_numpy()
    rk_sp3a = rockable.loc[rockable["shape"] == "SP3A", ["x", "y"]].to_numpy()

    m_rp = stop_metrics(sim_xy, obs_xy, frame)
    for lv in (0.01, 0.05):
        m_rp[f"share_obs_inside_pass_frequency_{lv:g}"] = metrics.share_inside_frequency(run.pass_frequency,
                                                                                        obs_xy, lv)
    m_rk = stop_metrics(rk_all, obs_xy, frame)
    m_rk3 = stop_metrics(rk_sp3a, obs_xy, frame)
    by_shape = {sh: stop_metrics(g[["x", "y"]].to_numpy(), obs_xy, frame) for sh, g in rockable.groupby("shape")}
    ro, lo = frame.project(obs_xy)
    rs, ls = frame.project(sim_xy)
    rr, lr = frame.project(rk_all)
    z_off = obs["z"].to_numpy() - terrain.surface.height_at(obs["x"].to_numpy(), obs["y"].to_numpy())
    result = {
        "dataset": "authume", "profile": "P1", "citation": CITATIONS["authume"],
        "bounce_law": choice.source, "seed": seed, "seeds": run.seeds, "n_boulders": int(len(run.reason)),
        "fitted_on_these_data": "nothing: soil parameters come from the zone rule, the law from its source",
        "settings": {k: v for k, v in run.settings.items() if k not in ("deviation_classes",)},
        "zones": zone_rows, "density_kg_m3": DENSITY, "median_boulder_radius_m": rb_median,
        "bbox_bulk_density_median_kg_m3": float(np.median(obs["mass"] / (obs.L1 * obs.L2 * obs.L3))),
        "drop_positions": drops.tolist(), "fall_heights_m": fall.tolist(),
        "profile_frame": {"origin": frame.origin.tolist(), "direction": frame.direction.tolist()},
        "end_reasons": run.reason_counts(), "n_clamped": run.n_clamped,
        "share_left_terrain": float(np.mean(np.isin(run.reason, ("left_terrain", "hole")))),
        "observed": {"n": int(len(obs)), "runout_median_m": float(np.median(ro)),
                     "runout_p90_m": float(np.percentile(ro, 90)), "lateral_sd_m": float(np.std(lo)),
                     "z_above_terrain_median_m": float(np.nanmedian(z_off))},
        "rockpipe_vs_observed": m_rp, "rockable_all_shapes_vs_observed": m_rk, "rockable_SP3A_vs_observed": m_rk3,
        "rockable_by_shape_vs_observed": by_shape,
        "rockpipe_vs_rockable_energy_distance_xy_m": metrics.energy_distance(np.column_stack([rs, ls]),
                                                                             np.column_stack([rr, lr])),
    }
    result["comparison"] = compare_with_peer(m_rp, m_rk, result["observed"],
                                             synthetic_law=choice.source.startswith("default_test_law"))
    if diagnose:
        result["diagnosis"] = _diagnose(Path(out_dir) / "diagnosis", terrain, zones, drops, fall, volumes, choice,
                                        obs_xy, seed)
        if result["diagnosis"].get("status") == "run":
            result["fitted_on_these_data"] = ("main comparison: nothing; mismatch discovery on "
                                              "the 41 measured P1 stop points: " + result["diagnosis"]["fitted"])
    if diagnose if calibrate is None else calibrate:
        cal = calibrate_authume(terrain, zones, choice, releases, obs_xy, frame, sim_xy, seed=seed, n_each=n_each,
                                pass_frequency_before=run.pass_frequency, workers=workers, engine=engine)
        cal["diagnosis_estimate"] = _diagnosis_zone_estimate(result.get("diagnosis"))
        if cal.get("status") == "run":      # the peer on the same halves (it is not calibrated on them)
            cal["rockable_all_shapes"] = {
                part: {k: v for k, v in stop_metrics(rk_all, obs_xy[np.asarray(rows, int)], frame).items()
                       if k in CALIBRATION_SCORES}
                for part, rows in (("fitting", cal["fitting_rows"]), ("held_out", cal["held_out_rows"]),
                                   ("all", range(len(obs_xy))))}
        result["calibration"] = cal
        if cal.get("status") == "run":
            head = result["fitted_on_these_data"]
            head = ("headline comparison: nothing; " + head[len("main comparison: nothing; "):]
                    if head.startswith("main comparison: nothing; ") else "headline comparison: " + head)
            result["fitted_on_these_data"] = head + "; calibration step: " + cal["fitted_on"]
    result["elapsed_s"] = time.perf_counter() - t_start
    report = _report(result, terrain, run, sim_xy, obs_xy, rockable, frame, drops)
    write_report(out_dir, report, result)
    return result


#: Seed offsets of the calibration step: the split uses seed + SPLIT, its fit simulations seed + FIT.
CALIBRATION_SPLIT_SEED_OFFSET, CALIBRATION_FIT_SEED_OFFSET = 700, 300
#: Boulders per fit simulation (all drops together): 20 measured stops carry far less information.
CALIBRATION_BOULDERS = 1000
#: Scores reported before / after the calibration (keys of :func:`stop_metrics`).
CALIBRATION_SCORES = ("energy_distance_xy_m", "energy_distance_runout_m", "energy_distance_lateral_m",
                      "ks_runout", "runout_median_m", "share_obs_runout_in_q0.05", "share_obs_lateral_in_q0.05")


def calibrate_authume(terrain, zones, choice, releases, obs_xy, frame, sim_xy_before, *, seed: int, n_each: int,
                      pass_frequency_before=None,
                      workers=None, engine: str = "auto", zone_ids=(1, 2, 3),
                      n_fit_boulders: int = CALIBRATION_BOULDERS,
                      grid=None) -> dict:
    """Calibration step: fit one zone's ``zone_dissipation`` factor on half the measured stops.

    The split draws half of the measured stops (seed + :data:`CALIBRATION_SPLIT_SEED_OFFSET`); the
    factor of every candidate zone is fitted on that half only (:func:`.calibration.fit_zone_dissipation`,
    objective: 2D energy distance of the stop points [m], ``n_fit_boulders`` per simulation, all with
    seed + :data:`CALIBRATION_FIT_SEED_OFFSET`); the calibrated model is then run like the headline run
    (same seeds, ``n_each`` per drop, so before/after are paired) and scored on both halves.

    Returns
    -------
    dict
        ``status``, the split (indices, seed), the fit (zone, factor, grid objective), ``before`` and
        ``after`` scores per part (``fitting``, ``held_out``, ``all``) and ``fitted_on`` in words.
    """
    from rockpipe.trajectory.extensions import Extensions, ZoneDissipation

    from . import calibration
    if engine == "numpy":
        return {"status": "not run: zone dissipation (rockpipe.trajectory.extensions) needs the numba engine"}
    obs_xy = np.asarray(obs_xy, float)
    split_seed = seed + CALIBRATION_SPLIT_SEED_OFFSET
    fit, held = calibration.split_indices(len(obs_xy), split_seed)
    n_fit_each = max(1, int(np.ceil(n_fit_boulders / len(releases))))

    def run(zone, factor, s, n):
        ext = (None if zone is None or factor <= 0 else
               Extensions(zone_dissipation=(ZoneDissipation(int(zone), float(factor)),)))
        return run_point_releases(terrain.surface, zones, choice.law, releases, n, s, workers=workers, engine=engine,
                                  extensions=ext)

    def objective(zone, factor, s):
        r = run(zone, factor, s, n_fit_each)
        return metrics.energy_distance(r.stops[r.ended(), :2], obs_xy[fit])

    fitres = calibration.fit_zone_dissipation(objective, [z for z in zone_ids if z in zones.ids],
                                              seed + CALIBRATION_FIT_SEED_OFFSET,
                                              calibration.FACTOR_GRID if grid is None else grid)
    after_run = run(fitres.zone, fitres.factor, seed, n_each)
    sim_after = after_run.stops[after_run.ended(), :2]
    parts = {"fitting": fit, "held_out": held, "all": np.arange(len(obs_xy))}
    before, after = {}, {}
    for name, idx in parts.items():
        for store, sim, pf in ((before, sim_xy_before, pass_frequency_before),
                               (after, sim_after, after_run.pass_frequency)):
            m = stop_metrics(sim, obs_xy[idx], frame)
            store[name] = {k: m[k] for k in CALIBRATION_SCORES}
            store[name]["observed_runout_median_m"] = float(np.median(frame.project(obs_xy[idx])[0]))
            if pf is not None:
                store[name]["share_obs_inside_pass_frequency_0.05"] = metrics.share_inside_frequency(pf, obs_xy[idx],
                                                                                                     0.05)
    zone_name = loaders.AUTHUME_ZONES[fitres.zone][1]
    fitted_on = (f"zone_dissipation factor {fitres.factor:.3f} of zone {fitres.zone} ({zone_name}) "
                 f"fitted on {len(fit)} of the {len(obs_xy)} measured P1 stop points (rows {fit.tolist()} of "
                 "Endpoints_P1.txt, "
                 f"0-based, drawn with seed {split_seed}); scored on the other {len(held)}")
    better = after["held_out"]["energy_distance_xy_m"] < before["held_out"]["energy_distance_xy_m"]
    # a zone whose dissipation changes nothing was never hit by a simulated boulder of the fit
    inert = [int(z) for z, v in fitres.objective.items() if np.allclose(v, v[0], rtol=0, atol=1e-12)]
    return {"status": "run", "mechanism": "zone_dissipation", "split_seed": split_seed,
            "fitting_rows": fit.tolist(), "held_out_rows": held.tolist(), "fit": fitres.to_dict(),
            "n_fit_boulders": int(n_fit_each * len(releases)), "after_seeds": after_run.seeds,
            "after_end_reasons": after_run.reason_counts(), "before": before, "after": after,
            "held_out_improved": bool(better), "fitted_on": fitted_on, "zones_without_effect": inert,
            "objective": "2D energy distance between the simulated stops and the fitting half [m]"}


def _diagnosis_zone_estimate(d) -> dict | None:
    """The diagnosis's own zone_dissipation estimate (all 41 stops), for comparison with the calibration."""
    if not d or d.get("status") != "run":
        return None
    for c in d.get("candidates_modelled", []):
        if c.get("mechanism") == "zone_dissipation" and c.get("estimate"):
            return {"location": c["location"], **c["estimate"], "fitted_on": "all 41 measured stops (diagnosis)"}
    return None


def _diagnose(folder: Path, terrain, zones, drops, fall, volumes, choice, obs_xy, seed: int) -> dict:
    """Write the set-up as scenario files and run the mismatch discovery on the measured stops."""
    import meshio

    from rockpipe.trajectory import write_esri_ascii

    from . import diagnosis
    folder.mkdir(parents=True, exist_ok=True)
    s = terrain.surface
    mesh_path = folder / "authume_terrain_zup.vtu"
    meshio.write(mesh_path, meshio.Mesh(s.vertices, [("triangle", s.triangles)]))
    zr_path = folder / "authume_zones.asc"
    write_esri_ascii(zr_path, terrain.zone_raster)
    soils = dict(zip(zones.ids.tolist(), zones.soils))
    rel = diagnosis.scenario_release(drops, volumes, float(np.mean(fall)), DENSITY)
    return diagnosis.run(folder, mesh_path, zr_path, soils, rel, choice, obs_xy, seed=seed, default_zone=1)


def compare_with_peer(m_rp: dict, m_rk: dict, observed: dict, synthetic_law: bool = False) -> list[str]:
    """Plain sentences: where rockpipe is closer to the measured stops than Rockable, and where not."""
    out = []
    for key, what in (("energy_distance_runout_m", "runout distribution (energy distance)"),
                      ("energy_distance_lateral_m", "lateral spread (energy distance)"),
                      ("energy_distance_xy_m", "stop-point distribution in the plane (energy distance)")):
        a, b = m_rp[key], m_rk[key]
        out.append(f"{what}: rockpipe {a:.2f} m, Rockable {b:.2f} m -> "
                   f"{'rockpipe closer' if a < b else 'Rockable closer'}")
    for key, what in (("share_obs_runout_in_q0.01", "measured runouts inside the simulated 1-99 % range"),
                      ("share_obs_lateral_in_q0.01", "measured lateral offsets inside the simulated 1-99 % range")):
        out.append(f"{what}: rockpipe {m_rp[key]:.0%}, Rockable {m_rk[key]:.0%}")
    out += why_sentences(m_rp, m_rk, observed, synthetic_law)
    for name, m in (("rockpipe", m_rp), ("Rockable", m_rk)):
        d = m["runout_median_m"] - observed["runout_median_m"]
        out.append(f"{name} median runout {m['runout_median_m']:.1f} m vs measured {observed['runout_median_m']:.1f} m "
                   f"({'too short' if d < 0 else 'too long'} by {abs(d):.1f} m); lateral sd {m['lateral_sd_m']:.1f} m "
                   f"vs measured {observed['lateral_sd_m']:.1f} m")
    return out


def why_sentences(m_rp: dict, m_rk: dict, observed: dict, synthetic_law: bool = False) -> list[str]:
    """Likely reasons for the differences, chosen by the signs of the errors (hypotheses, not proofs)."""
    out = []
    d_rp = m_rp["runout_median_m"] - observed["runout_median_m"]
    d_rk = m_rk["runout_median_m"] - observed["runout_median_m"]
    if d_rk < 0 and abs(d_rk) > abs(d_rp):
        out.append("Why (hypothesis): Rockable models the real angular shapes, which lose energy by tipping and "
                   "stop on the upper vegetated slope and the first bench; rockpipe's boulders are spheres whose "
                   "contacts below 1 m/s normal speed roll with a friction coefficient (mu_roll), which keeps them "
                   "going past the bench where many measured blocks stopped.")
    if d_rp > 0:
        out.append("rockpipe overshoots the median: nothing is calibrated on this site -- the rolling friction, and "
                   "soils chosen by zone name from a law fitted to dense granular beds, not to the hard quarry "
                   "floor (Gray zone)" + ("; with the synthetic law every zone even bounces alike." if synthetic_law
                                          else "."))
    e_rp = abs(m_rp["lateral_sd_m"] - observed["lateral_sd_m"])
    e_rk = abs(m_rk["lateral_sd_m"] - observed["lateral_sd_m"])
    closer = "closer to" if e_rp < e_rk else "further from"
    out.append("Lateral spread: rockpipe's deviation of the reflected plane (Dorren classes, up to 55 deg) "
               f"spreads the stops ({m_rp['lateral_sd_m']:.1f} m sd) {closer} the measured "
               f"{observed['lateral_sd_m']:.1f} m than Rockable's 4 shapes x 4 drops x 64 orientations "
               f"({m_rk['lateral_sd_m']:.1f} m).")
    return out


def _diagnosis_text(d: dict) -> list[str]:
    """Sentences of a diagnosis summary (shared by the reports)."""
    if d.get("status") != "run":
        return [str(d.get("status"))]
    out = [f"Verdict: {d['verdict']} (seed {d['seed']}, {d['n_boulders_per_simulation']} boulders per simulation; "
           f"{d['note']}). Full report: {d['report_html']}."]
    out += [f"Mismatch: {m['quantity']} at {m['where']} (effect size {m['effect_size']:.2f})" for m in d["mismatch"]]
    if d.get("mechanism"):
        out.append(f"Named: {d['mechanism'].get('name')} at {d['mechanism'].get('location')}; "
                   f"parameters {d.get('parameters')}")
    for c in d.get("candidates_modelled", []):
        e = c["estimate"]
        out.append(f"Modelled: {c['mechanism']} @ {c['location']}: {e['estimate']:.3g} [{e['low']:.3g}, "
                   f"{e['high']:.3g}], deviance {d.get('chi2_before')} -> {c['chi2_fitted']} with "
                   f"{c['n_significant_after']} significant components left ("
                   f"{'explains' if c['explains'] else 'does not explain'} the mismatch)")
    return out


def _calibration_section(rep, cal: dict) -> None:
    """Report section of the calibration step (fitted on half the stops, scored on the other half)."""
    if cal.get("status") != "run":
        rep.text("Calibration step", str(cal.get("status")))
        return
    f = cal["fit"]
    d = cal.get("diagnosis_estimate")
    rep.text("Calibration step (not the headline: the comparison with Rockable above is uncalibrated)",
             f"Fitted: {cal['fitted_on']}. Objective: {cal['objective']}, {cal['n_fit_boulders']} boulders per fit "
             f"simulation, all with seed {f['seed']} (common random numbers), grid {f['grid']} per zone then a "
             "parabolic step; the calibrated model is run like the headline run (same seeds and boulders) and "
             "scored on both halves. The held-out stops enter no choice of the step.",
             f"Held-out 2D energy distance: {cal['before']['held_out']['energy_distance_xy_m']:.2f} m before, "
             f"{cal['after']['held_out']['energy_distance_xy_m']:.2f} m after -> "
             f"{'improved' if cal['held_out_improved'] else 'not improved'}."
             + (f" Zones where the factor changed nothing (no simulated impact there): {cal['zones_without_effect']}."
                if cal.get("zones_without_effect") else ""),
             "The mismatch discovery's own zone_dissipation estimate (fitted on all 41 stops): "
             + (f"{d['location']}: {d['estimate']:.3f} [{d['low']:.3f}, {d['high']:.3f}]" if d else "none"))
    rep.table("Objective on the fitting half [m] per zone and factor",
              [{"zone": z, **{f"factor {g:g}": v for g, v in zip(f["grid"], vals)}}
               for z, vals in f["objective"].items()])
    rows = []
    for part in ("fitting", "held_out", "all"):
        for when in ("before", "after"):
            rows.append({"stops": part, "model": f"rockpipe {when} calibration", **cal[when][part]})
        if "rockable_all_shapes" in cal:
            rows.append({"stops": part, "model": "Rockable, 4 shapes (not calibrated)",
                         **cal["rockable_all_shapes"][part]})
    rep.table("Scores before / after the calibration, per part of the measured stops", rows)


def _report(res, terrain, run, sim_xy, obs_xy, rockable, frame, drops) -> Report:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rep = Report("rockpipe validation: Authume quarry, profile P1", [CITATIONS["authume"]])
    rep.text("Set-up",
             f"Bounce law: {res['bounce_law']}. Fitting: {res['fitted_on_these_data']}. The zone soils come "
             "from the documented rule below and the law from its source.",
             f"{res['n_boulders']} boulders, {len(drops)} drop positions (one run each, seeds {res['seeds']}), "
             f"fall heights {', '.join(f'{h:.2f}' for h in res['fall_heights_m'])} m above the STL terrain. "
             f"Sizes drawn among the 41 recorded masses (density {DENSITY:g} kg/m^3, equivalent sphere, median "
             f"radius {res['median_boulder_radius_m']:.3f} m); the bounding boxes imply a median bulk density "
             f"{res['bbox_bulk_density_median_kg_m3']:.0f} kg/m^3 (mass / L1 L2 L3).",
             "Coordinates: the files use y as vertical (Rockable convention); rockpipe uses (x, -z, y). The measured "
             f"stop points lie a median {res['observed']['z_above_terrain_median_m']:.2f} m above the STL surface "
             "(Rockable's about a boulder radius), so only their horizontal position is compared.",
             f"End reasons: {res['end_reasons']} ('hole': fell through an inner gap of the STL; 'left_terrain': "
             "left across its outer border); boulders that left the terrain are compared at their exit point (a lower bound of "
             f"their runout): {res['share_left_terrain']:.1%}. Impacts clamped to the law's fitted R_b/R_m range: "
             f"{res['n_clamped']}.")
    rep.table("Zone soils (rule: R_m puts the median boulder at the target R_b/R_m)", res["zones"])
    rows = []
    for name, key in (("rockpipe", "rockpipe_vs_observed"),
                      ("Rockable, all 4 shapes", "rockable_all_shapes_vs_observed"),
                      ("Rockable, SP3A (the tested shape)", "rockable_SP3A_vs_observed")):
        rows.append({"prediction": name, **res[key]})
    for sh, m in res["rockable_by_shape_vs_observed"].items():
        if sh != "SP3A":
            rows.append({"prediction": f"Rockable, {sh}", **m})
    rows.append({"prediction": "measured", "n_sim": res["observed"]["n"],
                 "runout_median_m": res["observed"]["runout_median_m"],
                 "runout_p90_m": res["observed"]["runout_p90_m"], "lateral_sd_m": res["observed"]["lateral_sd_m"]})
    rep.table("Stop points against the 41 measured ones (runout and lateral offset in the profile frame)", rows)
    rep.text("rockpipe against the Rockable peer", *res["comparison"])
    if "diagnosis" in res:
        rep.text("Mismatch discovery (rockpipe.diagnose) on the measured stops", *_diagnosis_text(res["diagnosis"]))
    if "calibration" in res:
        _calibration_section(rep, res["calibration"])

    fig, ax = plt.subplots(figsize=(10, 7))
    s = terrain.surface
    ax.tricontour(s.vertices[:, 0], s.vertices[:, 1], s.triangles, s.vertices[:, 2], levels=25, colors="0.75",
                  linewidths=0.5)
    zr = terrain.zone_raster
    ext = (zr.spec.x0, zr.spec.x0 + zr.spec.ncols * zr.spec.dx, zr.spec.y0, zr.spec.y0 + zr.spec.nrows * zr.spec.dy)
    ax.imshow(zr.data, origin="lower", extent=ext, cmap=matplotlib.colors.ListedColormap(["#9ecae1", "#bdbdbd",
                                                                                           "#fc9272"]),
              vmin=0.5, vmax=3.5, alpha=0.35)
    pf = run.pass_frequency
    xc, yc = pf.spec.centres()
    ax.contour(xc, yc, pf.data, levels=[0.01, 0.05], colors=["red", "darkred"], linewidths=[1.2, 1.8])
    ax.scatter(*sim_xy[:2000].T, s=2, c="tab:blue", alpha=0.3, label="rockpipe stops")
    ax.scatter(rockable.x, rockable.y, s=4, c="tab:green", alpha=0.4, label="Rockable stops (P1)")
    ax.scatter(*obs_xy.T, s=25, c="k", marker="x", label="measured stops (41)")
    ax.scatter(drops[:, 0], drops[:, 1], s=40, c="m", marker="^", label="drop positions")
    ax.plot(*np.column_stack([frame.origin, frame.origin + 70 * frame.direction]), "k--", lw=0.8)
    pts = np.vstack([obs_xy, drops[:, :2], rockable[["x", "y"]].to_numpy(), sim_xy])
    lo, hi = np.percentile(pts, 0.5, axis=0) - 8, np.percentile(pts, 99.5, axis=0) + 8
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y = -z_file [m]")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("Zones (blue vegetated, grey hard, red rocky), 1 % / 5 % pass-frequency limits (red)")
    rep.figure("Map", fig)

    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    ro, lo = frame.project(obs_xy)
    rs, ls = frame.project(sim_xy)
    rr, lr = frame.project(rockable[["x", "y"]].to_numpy())
    r3, l3 = frame.project(rockable.loc[rockable["shape"] == "SP3A", ["x", "y"]].to_numpy())
    for ax, (a, b, c, d, lab) in zip(axs, ((rs, rr, r3, ro, "runout along the profile [m]"),
                                           (ls, lr, l3, lo, "lateral offset [m]"))):
        for v, name, st in ((a, "rockpipe", "-"), (b, "Rockable (4 shapes)", "-"), (c, "Rockable SP3A", ":"),
                            (d, "measured", "-")):
            x, p = metrics.ecdf(v)
            ax.step(x, p, st, where="post", label=name, lw=2 if name == "measured" else 1.2,
                    color={"measured": "k"}.get(name))
        ax.set_xlabel(lab)
        ax.set_ylabel("CDF")
        ax.legend(fontsize=8)
    rep.figure("CDFs of the stop points", fig)
    return rep

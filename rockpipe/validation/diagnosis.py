"""Mismatch discovery (issue 6, :func:`rockpipe.diagnose.diagnose_trajectory`) on the real stop points.

The diagnosis takes a trajectory scenario; this module writes the
validation's set-up as one (terrain file, zone raster, soils, bounce law)
into ``OUT/diagnosis/`` and runs it against the observed stop points. Its
release is the scenario kind (one fall height and one volume distribution
for all points), so it approximates the validation's per-drop runs: the
mean fall height, and a lognormal with the recorded volumes' mean and sd.

Authume and Tschamut are diagnosed at the trajectory level (stop points,
:func:`run`). Chant Sura at the impact level (:func:`run_impact`):
:func:`rockpipe.diagnose.diagnose_impact` re-simulates the contact events with
the DEM of a soil, and the recordings describe none, so the set-up is an
assumed one (:data:`DEFAULT_IMPACT_SOIL`, :func:`impact_setup`) whose every
assumption goes into the metrics; the events are put in the impact schema by
:func:`impact_observations`, and all simulations run on one bed
(:class:`OneBedSimulator`).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from rockpipe.trajectory import Release

log = logging.getLogger(__name__)


def available() -> bool:
    """Whether the mismatch discovery (:mod:`rockpipe.diagnose`) is installed."""
    try:
        from rockpipe.diagnose import diagnose_trajectory  # noqa: F401
    except ImportError:
        return False
    return True


def bounce_spec(choice) -> dict:
    """The ``[bounce]`` table of a scenario for the validation's law (library path or matrix nodes)."""
    if choice.source.startswith("posterior library "):
        return {"law": "library", "library": choice.source[len("posterior library "):]}
    nodes = []
    law = choice.law
    for shape in law.shapes:
        for r, M, L, _, _ in law._shapes[shape][1]:   # the posterior-mean node (the synthetic law has one draw)
            S = (L @ np.swapaxes(L, -1, -2)).mean(0)
            nodes.append({"grain_shape": shape, "rb_rm": float(r), "M_a": M.mean(0).tolist(), "Sigma_a": S.tolist()})
    return {"law": "matrix", "nodes": nodes}


def scenario_release(points_xy, volumes, fall_height: float, density: float, velocity=(0.0, 0.0, 0.0),
                     velocity_sd: float = 0.0) -> Release:
    """A scenario release: the points, a lognormal of the recorded volumes [m^3], one fall height [m]."""
    v = np.asarray(volumes, float)
    sd = float(v.std())
    volume = ("lognormal", float(v.mean()), sd) if sd > 0 else ("fixed", float(v.mean()))
    return Release(points=np.asarray(points_xy, float)[:, :2], volume=volume, density=float(density),
                   velocity=tuple(float(c) for c in velocity), velocity_sd=float(velocity_sd),
                   fall_height=float(fall_height))


def fitted_statement(mechanism, parameters) -> str:
    """What the diagnosis fitted on the observed stops (for the reports' fitting statement)."""
    if not mechanism:
        return "no mechanism named, so no parameter fitted"
    p = parameters or {}
    return (f"the diagnosis fitted {p.get('name')} = {p.get('estimate')} {p.get('units', '')} of "
            f"{mechanism.get('name')} at {mechanism.get('location')} on the observed stop points")


def modelled(candidates) -> list[dict]:
    """The candidates the diagnosis fitted: mechanism, location, estimate (with 95 % interval), deviance after."""
    out = []
    for c in candidates:
        e = c.get("estimate")
        if e:
            out.append({"mechanism": c.get("mechanism"), "location": c.get("location"),
                        "estimate": {k: e.get(k) for k in ("estimate", "low", "high", "at_edge")},
                        "chi2_fitted": c.get("chi2_fitted"), "n_significant_after": c.get("n_significant_after"),
                        "explains": c.get("explains")})
    return out


def run(out_dir, terrain_path, zones_raster_path, soils: dict, release: Release, choice, stops_xy,
        *, seed: int = 0, n_boulders: int = 2000, default_zone=None) -> dict:
    """Run :func:`rockpipe.diagnose.diagnose_trajectory` and return a summary for ``metrics.json``.

    Returns
    -------
    dict
        verdict, mismatches (quantity, where, effect size), named mechanism and fitted parameter,
        the report paths; ``{"status": "not installed"}`` without :mod:`rockpipe.diagnose`.
    """
    if not available():
        return {"status": "not run: rockpipe.diagnose is not installed"}
    from rockpipe.diagnose import diagnose_trajectory
    from rockpipe.trajectory.scenario import Scenario

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = Scenario(terrain_path=Path(terrain_path), zones_raster=None if zones_raster_path is None else
                  Path(zones_raster_path), soils=soils, zones_default=default_zone, release=release,
                  bounce=bounce_spec(choice), n_boulders=n_boulders, seed=seed)
    obs = pd.DataFrame({"x": np.asarray(stops_xy)[:, 0], "y": np.asarray(stops_xy)[:, 1]})
    res = diagnose_trajectory(obs, sc, out, seed=seed, progress=False, n_boulders=n_boulders)
    return {"status": "run", "verdict": res.verdict, "seed": seed, "n_boulders_per_simulation": n_boulders,
            "mismatch": [{k: m.get(k) for k in ("quantity", "where", "effect_size")} for m in res.mismatch],
            "mechanism": res.mechanism, "parameters": res.parameters,
            "candidates": [{k: c.get(k) for k in ("rank", "mechanism", "location", "share_explained")}
                           for c in res.candidates[:5]],
            "candidates_modelled": modelled(res.candidates),
            "chi2_before": (getattr(res, "fit_before", None) or {}).get("chi2"),
            "chi2_after": (getattr(res, "fit_after", None) or {}).get("chi2"),
            "report_html": str(res.report_html), "report_json": str(res.report_json),
            "fitted": fitted_statement(res.mechanism, res.parameters),
            "note": "scenario release approximates the validation's runs (mean fall height, lognormal volumes)"}


# -- impact level (Chant Sura) --------------------------------------------------------------------------------
#: The soil assumed where the recordings describe none: the soil of the shipped posterior library's beds
#: (``disc_dense_seed1``, docs/library.md; the paper's Table 1): dense 2D discs deposited without friction,
#: G = 40 GPa (E = 2 G (1 + nu)), nu 0.25, phi 30 deg, 2650 kg/m^3, m_max / m_min 10, depth 12.5 R_m,
#: elastic Hertz-Mindlin contacts (no restitution). R_m comes from the boulder (see :func:`impact_setup`).
DEFAULT_IMPACT_SOIL = {"grain_shape": "disc", "generation_friction": 0.0, "depth_ratio": 12.5, "mass_ratio": 10.0,
                       "density": 2650.0, "young_modulus": 1.0e11, "poisson": 0.25, "friction": 30.0}
#: Mechanisms simulated by default on real data: those that run on the baseline's own bed (paired, one bed
#: for the whole diagnosis). ``porosity`` and ``grain_shape`` regenerate a bed for every value (about a
#: minute each, clumps more), too slow for the validation's budget; pass them explicitly to include them.
PAIRED_IMPACT_MECHANISMS = ("contact_damping", "rolling_resistance", "soil_depth")


def impact_observations(ids, v_in, v_out, normals, omega_in, radius) -> pd.DataFrame:
    """Recorded contact events in the impact schema of :mod:`rockpipe.diagnose.impact`.

    Parameters
    ----------
    ids : sequence of str
        Event identifiers.
    v_in, v_out : array_like (n, 3)
        Incoming and outgoing velocities [m/s] (world frame).
    normals : array_like (n, 3)
        Upward unit normals of the local terrain plane [-].
    omega_in : array_like (n, 3)
        Incoming angular velocity [rad/s] (world frame).
    radius : array_like (n,)
        Boulder equivalent radius [m].

    Returns
    -------
    DataFrame
        ``id, v_in`` [m/s], ``alpha_in`` [deg from the local plane], ``omega_in`` [rad/s, positive rolling
        forward: the component along n x t], ``vt_out``, ``vn_out`` [m/s, along t and n of the incident frame],
        ``vw_out`` [m/s, out of the incident plane: not simulated by the 2D DEM, kept for the record],
        ``boulder_radius`` [m].
    """
    from rockpipe.trajectory.bounce import incident_frame

    v_in = np.asarray(v_in, float)
    v_out = np.asarray(v_out, float)
    n = np.asarray(normals, float)
    t, _, vn = incident_frame(v_in, n)
    speed = np.linalg.norm(v_in, axis=1)
    roll_axis = np.cross(n, t)            # a ball rolling along t spins about n x t
    return pd.DataFrame({
        "id": list(ids), "v_in": speed, "alpha_in": np.degrees(np.arcsin(np.clip(-vn / speed, -1.0, 1.0))),
        "omega_in": np.einsum("ij,ij->i", np.asarray(omega_in, float), roll_axis),
        "vt_out": np.einsum("ij,ij->i", v_out, t), "vn_out": np.einsum("ij,ij->i", v_out, n),
        "vw_out": np.einsum("ij,ij->i", v_out, np.cross(t, n)), "boulder_radius": np.asarray(radius, float)})


def impact_setup(boulder_radius: float, rb_rm: float, boulder_density: float, *, width_ratio: float = 60.0,
                 points: int = 40, setup_seed: int = 1) -> dict:
    """``SETUP.toml`` mapping of the assumed soil (:data:`DEFAULT_IMPACT_SOIL`) for a boulder.

    Parameters
    ----------
    boulder_radius : float
        Boulder radius R_b [m] of the set-up (events may carry their own).
    rb_rm : float
        Stated R_b / R_m [-]: R_m = boulder_radius / rb_rm [m].
    boulder_density : float
        [kg/m^3].
    width_ratio, points, setup_seed
        ``[simulation]`` of the set-up: bed width / R_m [-], impact points per bed, set-up seed.
    """
    return {"soil": {"mean_radius": float(boulder_radius) / float(rb_rm), **DEFAULT_IMPACT_SOIL},
            "boulder": {"radius": float(boulder_radius), "density": float(boulder_density)},
            "simulation": {"width_ratio": float(width_ratio), "seed": int(setup_seed), "points": int(points)}}


def write_setup_toml(path, setup: dict, header: str = "") -> Path:
    """Write a flat two-level mapping (sections of scalars) as TOML."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace('"', '\\"') + '"'
        return repr(v)

    lines = [f"# {h}" for h in header.splitlines()]
    for section, items in setup.items():
        lines += ["", f"[{section}]"] + [f"{k} = {val(v)}" for k, v in items.items()]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


class OneBedSimulator:
    """:func:`rockpipe.diagnose.impact_sim.simulate_impacts` with every call on the bed and impact points of one seed.

    The diagnosis gives each candidate's probes and fit their own seeds, and the DEM layer makes a new bed for
    every seed (about a minute each on 2 cores): about a dozen beds for three mechanisms. On one bed the whole
    diagnosis needs a single one, and every simulation is paired with the baseline (common random numbers: the
    shifts carry no bed-to-bed noise). The price: the scatter between beds is not in the predictive, and the
    diagnosis's re-simulation at the estimate ("fresh seed") reuses the same bed and points. Mechanisms that
    change the bed itself (porosity, grain_shape) still get one bed per value.
    """

    def __init__(self, seed: int):
        from rockpipe.diagnose.impact_sim import IMPACT_MECHANISMS
        self.seed = int(seed)
        self.mechanisms = tuple(IMPACT_MECHANISMS)
        self.first = None      # the first simulation of a diagnosis is its baseline

    def __call__(self, setup, conditions, *, seed=0, cache_dir=None, progress=False):
        from rockpipe.diagnose.impact_sim import simulate_impacts
        out = simulate_impacts(setup, conditions, seed=self.seed, cache_dir=cache_dir, progress=progress)
        if self.first is None:
            self.first = out
        return out


def pooled_comparison(observed: pd.DataFrame, simulated: pd.DataFrame, n_components: int = 3) -> list[dict]:
    """Recorded against simulated mean and sd of vt_out, vn_out [m/s] and e_n [-], with the Welch z [-].

    ``detectable_offset``: the smallest mean offset (in the quantity's unit) the discovery could locate
    with these counts, when it is the only mismatch among ``n_components``: its evidence
    ``2 p_z`` (two-sided normal p, Bonferroni with KS) must reach the Benjamini-Hochberg level
    FDR / n_components, i.e. ``|z| >= Phi^-1(1 - FDR / (4 n_components))`` (3.14 for 3 components).
    """
    from scipy import stats

    from rockpipe.diagnose.locate import FDR
    z_crit = float(stats.norm.isf(FDR / (4.0 * max(int(n_components), 1))))
    out = []
    sim = simulated[simulated["status"] == "ok"] if "status" in simulated else simulated
    for q in ("vt_out", "vn_out", "e_n"):
        if q == "e_n":
            o, x = (d["vn_out"].to_numpy(float) / (d["v_in"].to_numpy(float) * np.sin(np.radians(d["alpha_in"])))
                    for d in (observed, sim))
        else:
            o, x = observed[q].to_numpy(float), sim[q].to_numpy(float)
        se = np.sqrt(o.var(ddof=1) / len(o) + x.var(ddof=1) / len(x))
        out.append({"quantity": q, "mean_recorded": float(o.mean()), "sd_recorded": float(o.std(ddof=1)),
                    "mean_simulated": float(x.mean()), "sd_simulated": float(x.std(ddof=1)),
                    "welch_z": float((o.mean() - x.mean()) / se) if se > 0 else float("nan"),
                    "detectable_offset": float(z_crit * se), "z_critical": z_crit,
                    "n_recorded": int(len(o)), "n_simulated": int(len(x))})
    return out


def run_impact(out_dir, observed: pd.DataFrame, setup: dict, *, seed: int = 0, replicates: int = 2,
               mechanisms=PAIRED_IMPACT_MECHANISMS, cache_dir=None, top_candidates: int = 2, refine: int = 2,
               assumptions=(), simulator=None) -> dict:
    """Run :func:`rockpipe.diagnose.diagnose_impact` on recorded contact events; summary for ``metrics.json``.

    ``observed`` (:func:`impact_observations`) and ``setup`` (:func:`impact_setup`) are written into
    ``out_dir`` as ``observed.csv`` and ``SETUP.toml`` (``rockpipe diagnose impact`` reruns it, with its own
    bed per seed). The DEM runs through :class:`OneBedSimulator` (one bed, seed ``seed``) unless ``simulator``
    is given (a stand-in of the same signature, e.g. in tests).
    ``top_candidates`` and ``refine`` are those of :class:`rockpipe.diagnose.core.Diagnosis` (kept small: every
    simulation is ``replicates`` DEM impacts per event).
    """
    if not available():
        return {"status": "not run: rockpipe.diagnose is not installed"}
    import time

    from rockpipe.diagnose import diagnose_impact

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cols = ["id", "v_in", "alpha_in", "omega_in", "vt_out", "vn_out", "boulder_radius"]
    observed[cols].to_csv(out / "observed.csv", index=False)
    setup_path = write_setup_toml(out / "SETUP.toml", setup, "Assumed set-up of the Chant Sura impact diagnosis "
                                  "(rockpipe.validation.diagnosis.impact_setup); see metrics.json "
                                  "diagnosis.assumptions")
    from rockpipe.diagnose.impact_sim import ImpactSetup
    t0 = time.perf_counter()
    sim = OneBedSimulator(seed) if simulator is None else simulator
    res = diagnose_impact(observed[cols], ImpactSetup.from_dict(setup), out, seed=seed, progress=False,
                          mechanisms=list(mechanisms), replicates=int(replicates), cache_dir=cache_dir,
                          top_candidates=int(top_candidates), refine=int(refine), simulator=sim)
    fb, fa = res.fit_before or {}, res.fit_after or {}
    return {"status": "run", "level": "impact", "verdict": res.verdict, "seed": seed, "replicates": int(replicates),
            "n_events": int(len(observed)), "mechanisms_simulated": list(mechanisms),
            "simulator": (f"OneBedSimulator: every simulation on the bed and impact points of seed {seed}"
                          if simulator is None else getattr(simulator, "__name__", type(simulator).__name__)),
            "top_candidates": int(top_candidates), "refine": int(refine), "setup": setup,
            "setup_toml": str(setup_path), "observed_csv": str(out / "observed.csv"),
            "assumptions": list(assumptions),
            "mismatch": [{k: m.get(k) for k in ("quantity", "where", "units", "effect_size", "mean_observed",
                                                "mean_simulated")} for m in res.mismatch],
            "mechanism": res.mechanism, "parameters": res.parameters,
            "candidates": [{k: c.get(k) for k in ("rank", "mechanism", "location", "share_explained")}
                           for c in res.candidates[:5]],
            "candidates_modelled": modelled(res.candidates),
            "baseline_vs_recorded": (pooled_comparison(observed, sim.first, fb.get("n_components") or 3)
                                     if getattr(sim, "first", None) is not None else []),
            "chi2_before": fb.get("chi2"), "chi2_after": fa.get("chi2"),
            "n_significant_before": fb.get("n_significant"), "n_significant_after": fa.get("n_significant"),
            "elapsed_s": time.perf_counter() - t0,
            "report_html": str(res.report_html), "report_json": str(res.report_json),
            "fitted": fitted_statement(res.mechanism, res.parameters).replace("observed stop points",
                                                                               "recorded contact events"),
            "note": (f"{len(observed)} segment-boundary proxy events are few: components need at least 8 recorded "
                     "values, so only the pooled ('all') strata can be checked, and a mismatch must be large to be "
                     "located")}

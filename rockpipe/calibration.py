"""Calibration of the soil porosity against impact recordings (paper 2.2-2.3).

The 2D porosity of the numerical soil is the DEM's only calibration
parameter: there is no simple relation between the 3D porosity of a real
soil and the 2D porosity of the numerical one. The calibration therefore

1. reads the recorded impacts (:func:`read_recordings`: incident speed and
   angle, reflected tangential and normal velocities) and the set-up of the
   experiment (:func:`load_setup`: boulder radius, grading, grain shape,
   candidate generation frictions, sample width, seeds);
2. generates, for every candidate generation friction, one soil sample per
   seed (their measured porosities average to the candidate's porosity)
   and runs, on every impact point of every sample, the recorded incident
   conditions (:func:`simulate_candidates`, through the campaign runner);
3. compares the empirical CDFs of V_x^re and V_y^re of each candidate with
   those of the recordings, inside a DKW confidence band around the
   recordings' ECDF (:func:`score_candidate`);
4. picks the porosity that fits both components (:func:`choose`) and plots
   the comparison, the paper's Figure 6 (:func:`plot_comparison`).

Selection rule
--------------
For each candidate and component c in {x, y}, ``D_c`` is the two-sample
Kolmogorov-Smirnov distance sup abs(F_sim - F_rec) between the candidate's
ECDF (conditions weighted as in the recordings) and the recordings' ECDF.
The candidate's ECDF lies inside the recordings' band of half-width
``eps = sqrt(ln(2 / (1 - confidence)) / (2 n))`` (Dvoretzky-Kiefer-
Wolfowitz, ``n`` recordings) iff ``D_c <= eps``. The score of a candidate
is ``max(D_x, D_y)``: the worse of the two components, so that the chosen
porosity fits *both*. The candidate with the smallest score is chosen; it
is flagged ``within_band`` when both its components lie inside the band
(the paper's acceptance criterion). When the best candidate has a
neighbour in porosity on either side, a parabola through the three scores
gives an interpolated porosity (reported, not used to choose).
"""

from __future__ import annotations

import json
import logging
import math
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .checks import check_each, check_range
from .dem.sample import MIN_POINT_SPACING, WALL_MARGIN
from .dem.settings import GRAIN_SHAPES, RB_RATIO_RANGE
from .errors import InputError

log = logging.getLogger(__name__)

#: Required recording columns and their units.
RECORDING_COLUMNS = {"speed": "m/s", "angle_deg": "deg", "vx_re": "m/s", "vy_re": "m/s"}
#: Optional recording columns: unit and default.
OPTIONAL_COLUMNS = {"spin": ("rad/s", 0.0)}
#: Fewest recordings a calibration accepts.
MIN_RECORDINGS = 5
#: Measured porosity of 60 R_m disc beds against generation friction [deg]
#: (used only to map a requested porosity to a generation friction).
FRICTION_POROSITY = ((0.0, 0.166), (30.0, 0.200), (60.0, 0.207))
POROSITY_RANGE_NOTE = ("the range the generation friction reaches on disc beds; give "
                       "candidates.generation_friction_deg otherwise")

REPORT_FILE = "report.json"
FIGURE_FILE = "figure6.png"


# -- statistics (no engine) -----------------------------------------------------
def ecdf(values, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF: sorted distinct values and F at each (right-continuous).

    ``weights`` (non-negative, not all zero) give a weighted ECDF.
    """
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        raise ValueError("ecdf of an empty sample")
    w = np.ones_like(x) if weights is None else np.asarray(weights, dtype=float)
    order = np.argsort(x, kind="stable")
    x, w = x[order], w[order]
    cum = np.cumsum(w) / np.sum(w)
    last = np.r_[x[1:] != x[:-1], True]  # keep the last of equal values
    return x[last], cum[last]


def ecdf_at(values, points, weights=None) -> np.ndarray:
    """The (weighted) ECDF of ``values`` evaluated at ``points``."""
    xs, fs = ecdf(values, weights)
    idx = np.searchsorted(xs, np.asarray(points, dtype=float), side="right")
    return np.where(idx > 0, fs[np.maximum(idx - 1, 0)], 0.0)


def dkw_halfwidth(n: int, confidence: float = 0.95) -> float:
    """Half-width of the DKW band of an ECDF of ``n`` values.

    P(sup abs(F_n - F) > eps) <= 2 exp(-2 n eps^2) = 1 - confidence.
    """
    check_range("n", n, 1, integer=True)
    check_range("confidence", confidence, 0.0, 1.0, low_open=True, high_open=True)
    return math.sqrt(math.log(2.0 / (1.0 - confidence)) / (2.0 * n))


def dkw_band(values, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, F, lower, upper) of the ECDF of ``values`` and its DKW band."""
    xs, fs = ecdf(values)
    eps = dkw_halfwidth(len(np.asarray(values)), confidence)
    return xs, fs, np.clip(fs - eps, 0.0, 1.0), np.clip(fs + eps, 0.0, 1.0)


def ks_distance(a, b, weights_a=None, weights_b=None) -> float:
    """Two-sample Kolmogorov-Smirnov distance sup abs(F_a - F_b) (weighted ECDFs)."""
    grid = np.union1d(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    return float(np.max(np.abs(ecdf_at(a, grid, weights_a) - ecdf_at(b, grid, weights_b))))


def effective_size(weights) -> float:
    """Kish's effective sample size (sum w)^2 / sum w^2."""
    w = np.asarray(weights, dtype=float)
    return float(np.sum(w) ** 2 / np.sum(w * w))


def ks_pvalue(distance: float, n: float, m: float) -> float:
    """Asymptotic two-sample KS p-value for sizes ``n`` and ``m``."""
    from scipy.special import kolmogorov

    ne = n * m / (n + m)
    return float(kolmogorov(distance * math.sqrt(ne)))


# -- input --------------------------------------------------------------------
def _finite_column(table: pd.DataFrame, name: str, low: float, high: float, allowed: str,
                   low_open=False, high_open=False) -> np.ndarray:
    values = pd.to_numeric(table[name], errors="coerce").to_numpy(dtype=float)
    for i, (raw, v) in enumerate(zip(table[name], values)):
        try:
            check_range(name, float(v), low, high, low_open=low_open, high_open=high_open)
        except InputError:
            # report the cell as the file has it (text that is not a number was coerced to NaN)
            raise InputError(f"recordings column '{name}' (row {i + 1})", raw, allowed) from None
    return values


def validate_recordings(table: pd.DataFrame) -> pd.DataFrame:
    """Check a recordings table; return it typed with the optional columns filled."""
    missing = [c for c in RECORDING_COLUMNS if c not in table.columns]
    if missing:
        raise InputError("recordings columns", sorted(map(str, table.columns)),
                         f"the column(s) {', '.join(missing)} (required: "
                         + ", ".join(f"{c} [{u}]" for c, u in RECORDING_COLUMNS.items())
                         + "; optional: spin [rad/s], default 0)")
    if len(table) < MIN_RECORDINGS:
        raise InputError("recordings rows", len(table), f"at least {MIN_RECORDINGS} recorded impacts")
    out = pd.DataFrame({
        "speed": _finite_column(table, "speed", 0.0, 200.0, "a speed in (0, 200] m/s", low_open=True),
        "angle_deg": _finite_column(table, "angle_deg", 0.0, 90.0, "an angle in [0, 90) deg", high_open=True),
        "vx_re": _finite_column(table, "vx_re", -1e3, 1e3, "a finite velocity in [-1000, 1000] m/s"),
        "vy_re": _finite_column(table, "vy_re", -1e3, 1e3, "a finite velocity in [-1000, 1000] m/s"),
    })
    if "spin" in table.columns:
        out["spin"] = _finite_column(table, "spin", -1000.0, 1000.0, "a spin in [-1000, 1000] rad/s")
    else:
        out["spin"] = OPTIONAL_COLUMNS["spin"][1]
    return out


def read_recordings(path: str | Path) -> pd.DataFrame:
    """Read and validate a recordings CSV (see :data:`RECORDING_COLUMNS`)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("recordings", str(path), "an existing CSV file")
    try:
        table = pd.read_csv(path, comment="#", skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError("recordings", str(path), f"a readable CSV file ({exc})") from None
    table.columns = [str(c).strip() for c in table.columns]
    return validate_recordings(table)


@dataclass(frozen=True)
class CalibrationSetup:
    """The experiment's set-up and the calibration's choices (SI, degrees).

    Attributes
    ----------
    boulder_radius : float
        Equivalent radius of the impacting rock R_b [m].
    mean_radius : float
        Mean equivalent radius of the soil grains R_m [m] (grading).
    mass_ratio : float
        m_max / m_min of the grains (grading) [-].
    grain_shape : {"disc", "clump"}
    aspect_ratio_range : tuple of float
        Range of the grains' length/width ratio (clumps only) [-].
    width_ratio : float
        Width of the soil sample / R_m [-] (``width`` in metres).
    depth_ratio : float
        Sample depth H / R_m [-].
    frictions_deg : tuple of float
        Candidate generation frictions [deg] (the porosity control).
    seeds : tuple of int
        One sample per seed and candidate.
    impact_points : int
        Impact points per sample: impacts per condition = points x seeds.
    confidence : float
        Level of the DKW band on the recordings' ECDF.
    speed_step, angle_step : float
        Recorded speeds / angles are rounded to these steps to form the
        incident conditions that are simulated [m/s], [deg].
    contact_friction_deg : float
        Local friction angle phi during the impacts [deg].
    workers : int or None
        Worker processes (None: one per core).
    impact : dict
        Further ImpactSettings fields (gap, max_time, free_flight, ...).
    """

    boulder_radius: float
    mean_radius: float
    frictions_deg: tuple[float, ...]
    mass_ratio: float = 10.0
    grain_shape: str = "disc"
    aspect_ratio_range: tuple[float, float] = (1.0, 4.0)
    width_ratio: float = 40.0
    depth_ratio: float = 12.5
    seeds: tuple[int, ...] = (1, 2)
    impact_points: int = 30
    confidence: float = 0.95
    speed_step: float = 0.5
    angle_step: float = 5.0
    contact_friction_deg: float = 30.0
    workers: int | None = None
    impact: dict = field(default_factory=dict)

    @property
    def radius_ratio(self) -> float:
        return self.boulder_radius / self.mean_radius

    @property
    def width(self) -> float:
        return self.width_ratio * self.mean_radius

    def sample_settings(self, friction_deg: float) -> dict:
        """``[samples.settings]`` of the campaign of one candidate."""
        return {"grain_shape": self.grain_shape, "mean_radius": self.mean_radius,
                "mass_ratio": self.mass_ratio, "depth_ratio": self.depth_ratio,
                "width_ratio": self.width_ratio, "generation_friction_deg": float(friction_deg),
                "aspect_ratio_range": list(self.aspect_ratio_range)}

    def to_dict(self) -> dict:
        data = asdict(self)
        data["frictions_deg"] = list(self.frictions_deg)
        data["seeds"] = list(self.seeds)
        data["aspect_ratio_range"] = list(self.aspect_ratio_range)
        data["radius_ratio"] = self.radius_ratio
        data["width"] = self.width
        return data


_SETUP_KEYS = {
    "boulder": ("radius",),
    "soil": ("mean_radius", "mass_ratio", "grain_shape", "aspect_ratio_range", "width", "width_ratio",
             "depth_ratio"),
    "candidates": ("generation_friction_deg", "porosity"),
    "simulation": ("seeds", "impact_points", "confidence", "speed_step", "angle_step", "workers"),
    "contact": ("friction_deg",),
    "impact": ("gap", "max_time", "free_flight", "output_every", "timestep_scale"),
}


def _num(table: dict, key: str, dotted: str, default, low, high, *, required=False, **range_kw) -> float:
    """``table[key]`` as a float in [low, high] (``range_kw``: see check_range), or ``default`` if absent."""
    if key not in table:
        if required:
            raise InputError(dotted, None, "a value (the key is required)")
        return default
    return float(check_range(dotted, table[key], low, high, **range_kw))


def friction_for_porosity(porosity: float) -> float:
    """Generation friction [deg] giving ``porosity`` on disc beds (:data:`FRICTION_POROSITY`)."""
    frictions, porosities = zip(*FRICTION_POROSITY)
    check_range("candidates.porosity", porosity, porosities[0], porosities[-1], note=POROSITY_RANGE_NOTE)
    return float(np.interp(porosity, porosities, frictions))


def setup_from_dict(data: dict) -> CalibrationSetup:
    """Validate a parsed set-up TOML; every error names its dotted key."""
    for section, value in data.items():
        if section not in _SETUP_KEYS:
            raise InputError(section, value, f"a known section ({', '.join(_SETUP_KEYS)})")
        if not isinstance(value, dict):
            raise InputError(section, value, "a table")
        for key in value:
            if key not in _SETUP_KEYS[section]:
                raise InputError(f"{section}.{key}", value[key], f"a known key ({', '.join(_SETUP_KEYS[section])})")
    boulder, soil = data.get("boulder", {}), data.get("soil", {})
    cands, sim = data.get("candidates", {}), data.get("simulation", {})
    radius = _num(boulder, "radius", "boulder.radius", None, 0.0, 100.0, low_open=True, required=True, unit="m")
    r_m = _num(soil, "mean_radius", "soil.mean_radius", None, 0.0, 100.0, low_open=True, required=True, unit="m")
    low, high = RB_RATIO_RANGE
    if not low <= radius / r_m <= high:
        raise InputError("boulder.radius", radius, f"R_b/R_m in [{low}, {high}], i.e. a radius in "
                         f"[{low * r_m:g}, {high * r_m:g}] m for soil.mean_radius = {r_m:g} m")
    mass_ratio = _num(soil, "mass_ratio", "soil.mass_ratio", 10.0, 1.0, 100.0)
    shape = soil.get("grain_shape", "disc")
    if shape not in GRAIN_SHAPES:
        raise InputError("soil.grain_shape", shape, f"one of {GRAIN_SHAPES}")
    aspect = check_each("soil.aspect_ratio_range", soil.get("aspect_ratio_range", [1.0, 4.0]), 1.0, 10.0,
                        length=2, note="L/w")
    check_range("soil.aspect_ratio_range[1]", aspect[1], aspect[0], 10.0, note="at least soil.aspect_ratio_range[0]")
    if "width" in soil and "width_ratio" in soil:
        raise InputError("soil", sorted(soil), "only one of 'width' [m] and 'width_ratio' [R_m]")
    if "width" in soil:
        width_ratio = _num(soil, "width", "soil.width", None, 10.0 * r_m, 2000.0 * r_m, unit="m",
                           note=f"10 to 2000 times soil.mean_radius = {r_m:g} m") / r_m
    else:
        width_ratio = _num(soil, "width_ratio", "soil.width_ratio", 40.0, 10.0, 2000.0)
    width = width_ratio * r_m
    depth_ratio = _num(soil, "depth_ratio", "soil.depth_ratio", 12.5, 2.0, 100.0)

    if ("generation_friction_deg" in cands) == ("porosity" in cands):
        raise InputError("candidates", sorted(cands), "exactly one of 'generation_friction_deg' or 'porosity'")
    key = "generation_friction_deg" if "generation_friction_deg" in cands else "porosity"
    values = cands[key]
    if key == "generation_friction_deg":
        frictions = [float(v) for v in check_each(f"candidates.{key}", values, 0.0, 90.0, high_open=True,
                                                  unit="deg", min_length=2)]
    else:
        _, porosities = zip(*FRICTION_POROSITY)
        frictions = [round(friction_for_porosity(float(v)), 6)
                     for v in check_each(f"candidates.{key}", values, porosities[0], porosities[-1], min_length=2,
                                         note=POROSITY_RANGE_NOTE)]
    if len(set(frictions)) != len(frictions):
        raise InputError(f"candidates.{key}", values, "distinct candidates")

    seeds = check_each("simulation.seeds", sim.get("seeds", [1, 2]), 0, integer=True)
    if len(set(seeds)) != len(seeds):
        raise InputError("simulation.seeds", seeds, "a non-empty list of distinct integers >= 0")
    points = sim.get("impact_points", 30)
    usable = (1 - 2 * WALL_MARGIN) * width
    most = int(usable / MIN_POINT_SPACING) + 1
    check_range("simulation.impact_points", points, 1, most, integer=True,
                note=f"on a {width:g} m wide sample, points at least {MIN_POINT_SPACING} m apart")
    confidence = _num(sim, "confidence", "simulation.confidence", 0.95, 0.0, 1.0, low_open=True, high_open=True)
    speed_step = _num(sim, "speed_step", "simulation.speed_step", 0.5, 0.0, 100.0, low_open=True, unit="m/s")
    angle_step = _num(sim, "angle_step", "simulation.angle_step", 5.0, 0.0, 45.0, low_open=True, unit="deg")
    workers = check_range("simulation.workers", sim.get("workers", 0), 0, integer=True, note="0: one per core")
    phi = _num(data.get("contact", {}), "friction_deg", "contact.friction_deg", 30.0, 0.0, 90.0, high_open=True,
               unit="deg")
    impact = dict(data.get("impact", {}))
    if impact:
        from .dem.settings import ImpactSettings

        try:
            ImpactSettings(**impact).validate()
        except InputError as exc:
            raise InputError(f"impact.{exc.parameter}", exc.value, exc.allowed) from None
    return CalibrationSetup(boulder_radius=radius, mean_radius=r_m, frictions_deg=tuple(frictions),
                            mass_ratio=mass_ratio, grain_shape=shape, aspect_ratio_range=tuple(map(float, aspect)),
                            width_ratio=width_ratio, depth_ratio=depth_ratio, seeds=tuple(seeds), impact_points=points,
                            confidence=confidence, speed_step=speed_step, angle_step=angle_step,
                            contact_friction_deg=phi, workers=workers or None, impact=impact)


def load_setup(source: str | Path, *, text: bool = False) -> CalibrationSetup:
    """Read a set-up TOML file (or a TOML string with ``text=True``)."""
    if text:
        raw = str(source)
    else:
        path = Path(source)
        if not path.is_file():
            raise InputError("setup", str(path), "an existing TOML file")
        raw = path.read_text()
    try:
        data = tomllib.loads(raw)
    except tomllib.TOMLDecodeError as exc:
        raise InputError("setup", "<text>" if text else str(source), f"valid TOML ({exc})") from None
    return setup_from_dict(data)


# -- conditions and simulations -----------------------------------------------------
def conditions(recordings: pd.DataFrame, speed_step: float = 0.5, angle_step: float = 5.0) -> pd.DataFrame:
    """Recorded incident conditions, rounded to the steps, with their share.

    Columns: speed, angle_deg, spin, n (recordings), share (n / total).
    """
    rounded = pd.DataFrame({
        "speed": _round(recordings["speed"], speed_step),
        "angle_deg": np.minimum(_round(recordings["angle_deg"], angle_step), 89.0),
        "spin": recordings["spin"].astype(float).round(6),
    })
    rounded["speed"] = rounded["speed"].where(rounded["speed"] > 0, speed_step)
    table = rounded.groupby(["speed", "angle_deg", "spin"]).size().rename("n").reset_index()
    table["share"] = table["n"] / table["n"].sum()
    return table


def _round(values, step: float) -> np.ndarray:
    return np.round(np.round(np.asarray(values, dtype=float) / step) * step, 9)


def condition_weights(simulated: pd.DataFrame, conds: pd.DataFrame) -> np.ndarray:
    """Per-row weights giving each condition its recorded share.

    ``simulated`` has columns V, alpha, omega (a campaign database); rows
    of conditions not recorded get weight 0.
    """
    key = list(zip(simulated["V"].round(9), simulated["alpha"].round(9), simulated["omega"].round(6)))
    counts = pd.Series(key).value_counts()
    share = {(float(r.speed), float(r.angle_deg), float(r.spin)): float(r.share) for r in conds.itertuples()}
    return np.array([share.get(k, 0.0) / counts[k] for k in key], dtype=float)


def _generate_one(task: tuple) -> str:
    from .dem.sample import Sample, generate_sample
    from .dem.settings import SampleSettings

    settings_dict, folder, n_points = task
    settings = SampleSettings.from_dict(settings_dict)
    try:
        if Sample.load(folder).settings == settings:
            return folder
    except Exception:  # missing or incomplete: generate it
        pass
    generate_sample(settings, folder, n_points=n_points)
    return folder


def generate_samples(tasks: list[tuple], workers: int | None = None) -> None:
    """Generate samples in parallel: ``tasks`` are (SampleSettings, folder, n_points).

    Folders already holding a sample with the same settings are kept, so
    a campaign pointed at them (``samples/seed<N>``) reuses them.
    """
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    jobs = [(s.to_dict(), str(f), int(n)) for s, f, n in tasks]
    n_workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
    if n_workers == 1:
        for job in jobs:
            _generate_one(job)
        return
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        for _ in pool.map(_generate_one, jobs):
            pass


def candidate_folder(out_dir: str | Path, friction: float) -> Path:
    return Path(out_dir) / "candidates" / f"friction_{friction:g}"


def simulate_candidates(setup: CalibrationSetup, conds: pd.DataFrame, out_dir: str | Path, *,
                        workers: int | None = None, progress: bool = False) -> dict[float, dict]:
    """Run the recorded conditions on every candidate's samples.

    Returns ``{friction: {"table": ok rows, "porosities": {seed: porosity},
    "folder": campaign folder, "n_failed": int}}``.
    """
    from .campaign.config import CampaignConfig
    from .campaign.database import load_database, read_metadata
    from .campaign.run import run_campaign

    out_dir = Path(out_dir)
    results = {}
    speeds = sorted(set(conds["speed"].astype(float)))
    angles = sorted(set(conds["angle_deg"].astype(float)))
    spins = sorted(set(conds["spin"].astype(float)))
    configs = {}
    for friction in setup.frictions_deg:
        configs[friction] = CampaignConfig.from_dict({
            "campaign": {"chunk_size": max(1, setup.impact_points // 2), "n_points": 0},
            "samples": {"seeds": list(setup.seeds), "impact_points": setup.impact_points,
                        "settings": setup.sample_settings(friction)},
            "grid": {"radius_ratios": [setup.radius_ratio], "speed": speeds, "angle_deg": angles, "spin": spins},
            "impact": dict(setup.impact),
            "contact": {"friction_deg": setup.contact_friction_deg},
        })
    # every bed of every candidate first, in parallel; the campaigns reuse them
    from .campaign.run import SAMPLES_DIR

    generate_samples([(spec.settings, candidate_folder(out_dir, f) / SAMPLES_DIR / spec.sample_id,
                       spec.impact_points) for f, c in configs.items() for spec in c.samples],
                     workers=workers or setup.workers)
    for friction, config in configs.items():
        folder = candidate_folder(out_dir, friction)
        log.info("candidate friction %g deg: campaign in %s", friction, folder)
        run_campaign(config, folder, workers=workers or setup.workers, progress=progress)
        table = load_database(folder)
        meta = read_metadata(folder)["samples"]
        recorded = set(zip(conds["speed"], conds["angle_deg"], conds["spin"]))
        keep = [k in recorded for k in zip(table["V"].round(9), table["alpha"].round(9), table["omega"].round(6))]
        table = table[np.asarray(keep, dtype=bool)]
        ok = table[table["status"] == "ok"].reset_index(drop=True)
        results[float(friction)] = {
            "table": ok, "folder": str(folder), "n_failed": int(len(table) - len(ok)),
            "porosities": {int(m["seed"]): float(m["porosity"]) for m in meta.values()},
        }
    return results


# -- scores and choice --------------------------------------------------------------
@dataclass
class CandidateScore:
    """How one candidate's reflected velocities compare with the recordings."""

    friction_deg: float
    porosity: float
    porosities: dict
    n_impacts: int
    n_failed: int
    ks_x: float
    ks_y: float
    inside_x: bool
    inside_y: bool
    p_x: float
    p_y: float
    mean_vx: float
    mean_vy: float
    folder: str | None = None

    @property
    def score(self) -> float:
        return max(self.ks_x, self.ks_y)

    @property
    def within_band(self) -> bool:
        return self.inside_x and self.inside_y

    def consistent(self, confidence: float = 0.95) -> bool:
        """Neither component rejected by the two-sample KS test at level 1 - confidence.

        Unlike the band check this allows for the simulations' own noise.
        """
        return min(self.p_x, self.p_y) >= 1.0 - confidence

    def to_dict(self) -> dict:
        data = asdict(self)
        data["porosities"] = {str(k): v for k, v in self.porosities.items()}
        data["score"] = self.score
        data["within_band"] = self.within_band
        return data


def score_candidate(recordings: pd.DataFrame, simulated: pd.DataFrame, weights=None, *,
                    friction_deg: float = math.nan, porosities: dict | None = None,
                    confidence: float = 0.95, n_failed: int = 0, folder: str | None = None) -> CandidateScore:
    """Compare one candidate's ``vx_re``/``vy_re`` with the recordings'.

    ``weights`` (per simulated row; default equal) reweight the simulated
    conditions to the recorded shares (see :func:`condition_weights`).
    """
    if len(simulated) == 0:
        raise InputError(f"candidate {friction_deg:g} deg", 0, "at least one successful simulated impact")
    w = np.ones(len(simulated)) if weights is None else np.asarray(weights, dtype=float)
    keep = w > 0
    sim, w = simulated[keep], w[keep]
    n = len(recordings)
    m = effective_size(w)
    eps = dkw_halfwidth(n, confidence)
    d = {c: ks_distance(sim[f"v{c}_re"], recordings[f"v{c}_re"], weights_a=w) for c in ("x", "y")}
    porosities = dict(porosities or {})
    porosity = float(np.mean(list(porosities.values()))) if porosities else math.nan
    return CandidateScore(
        friction_deg=float(friction_deg), porosity=porosity, porosities=porosities, n_impacts=int(len(sim)),
        n_failed=int(n_failed), ks_x=d["x"], ks_y=d["y"], inside_x=bool(d["x"] <= eps),
        inside_y=bool(d["y"] <= eps), p_x=ks_pvalue(d["x"], n, m), p_y=ks_pvalue(d["y"], n, m),
        mean_vx=float(np.average(sim["vx_re"], weights=w)), mean_vy=float(np.average(sim["vy_re"], weights=w)),
        folder=folder)


def parabola_vertex(x, y, low: float = -math.inf, high: float = math.inf, *, best: int | None = None) -> float:
    """Abscissa of the minimum of the parabola through the best point of ``(x, y)`` and its two neighbours in x.

    The parabolic step of a grid search (Brent's successive parabolic interpolation, one step): the
    exact parabola through the best point and its neighbours on either side in ``x``, its vertex when
    it is convex, clipped to the neighbours' span and to [``low``, ``high``]. When the best point is
    at an end of the range, when the three abscissae are not finite and distinct, or when the
    parabola is not convex (``a <= 0``), the best point's abscissa itself (clipped to [``low``, ``high``]).

    Serves both the porosity calibration (:func:`choose`: the best candidate is named by ``best``, no
    bounds) and the zone-dissipation step of :mod:`rockpipe.validation.calibration` (best = lowest
    ``y``, bounds of the factor).

    Parameters
    ----------
    x : sequence of float
        Abscissae [unit of the parameter], in any order.
    y : sequence of float
        Objective at ``x`` (lower is better) [unit of the objective].
    low, high : float
        Bounds of the result [unit of ``x``]; infinite for none.
    best : int, optional
        Index (into ``x`` as given) of the point to interpolate around. Default: the lowest ``y``,
        ties broken by the smaller ``x`` (the first in ``x`` order).

    Returns
    -------
    float
        The interpolated abscissa [unit of ``x``].

    Examples
    --------
    >>> parabola_vertex([0.0, 1.0, 2.0], [1.0, 0.0, 1.0])
    1.0
    >>> parabola_vertex([0.0, 1.0, 2.0, 3.0], [9.0, 4.0, 1.0, 0.0])    # best at the end: its abscissa
    3.0
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if x.ndim != 1 or x.shape != y.shape or not len(x):
        raise ValueError(f"x and y must be 1D of the same non-zero length, got shapes {x.shape} and {y.shape}")
    # a stable sort keeps equal abscissae in the caller's order, so ``best`` and the default tie-break are
    # well defined; NaN abscissae sort last
    order = np.argsort(x, kind="stable")
    i = int(np.argmin(y[order])) if best is None else int(np.flatnonzero(order == best)[0])
    x, y = x[order], y[order]
    if 0 < i < len(x) - 1:
        (x0, x1, x2), (y0, y1, y2) = x[i - 1:i + 2], y[i - 1:i + 2]
        if np.isfinite([x0, x1, x2]).all() and x0 < x1 < x2:
            den = (x0 - x1) * (x0 - x2) * (x1 - x2)
            a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
            b = (x2 ** 2 * (y0 - y1) + x1 ** 2 * (y2 - y0) + x0 ** 2 * (y1 - y2)) / den
            if a > 0:
                return float(np.clip(-b / (2 * a), max(low, x0), min(high, x2)))
    return float(np.clip(x[i], low, high))


def choose(scores: list[CandidateScore]) -> tuple[CandidateScore, float]:
    """The best candidate (smallest max(D_x, D_y)) and an interpolated porosity.

    The best candidate is the one with the smallest score, ties broken by the smaller generation
    friction. The interpolation (:func:`parabola_vertex` around that candidate) fits a parabola
    through the score of the best candidate and of its two neighbours in porosity; when the best is
    at an end of the range, its neighbours' porosities are not finite and distinct, or the parabola
    is not convex, the best candidate's porosity is returned.
    """
    if not scores:
        raise ValueError("no candidates to choose from")
    best = min(scores, key=lambda s: (s.score, s.friction_deg))
    return best, parabola_vertex([s.porosity for s in scores], [s.score for s in scores],
                                 best=scores.index(best))


@dataclass
class CalibrationResult:
    """Outcome of a calibration; :meth:`to_dict` is the JSON report."""

    candidates: list[CandidateScore]
    chosen_friction_deg: float
    chosen_porosity: float
    interpolated_porosity: float
    within_band: bool
    consistent: bool
    band_halfwidth: float
    confidence: float
    n_recordings: int
    conditions: list[dict]
    seeds: list[int]
    setup: dict
    run_time: float = 0.0
    rule: str = ("score = max(KS_x, KS_y); the candidate with the smallest score is chosen; within_band: "
                 "both simulated ECDFs inside the DKW band of the recordings; consistent: neither component "
                 "rejected by the two-sample KS test at level 1 - confidence")

    def to_dict(self) -> dict:
        data = asdict(self)
        data["candidates"] = [{**c.to_dict(), "consistent": c.consistent(self.confidence)} for c in self.candidates]
        return data

    def write_json(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True, default=_jsonable))
        return path


def _jsonable(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def evaluate(recordings: pd.DataFrame, simulations: dict[float, dict], conds: pd.DataFrame,
             confidence: float = 0.95) -> list[CandidateScore]:
    """Score every simulated candidate (the output of :func:`simulate_candidates`)."""
    scores = []
    for friction, sim in simulations.items():
        table = sim["table"]
        scores.append(score_candidate(recordings, table, condition_weights(table, conds) if len(table) else None,
                                      friction_deg=friction, porosities=sim["porosities"],
                                      confidence=confidence, n_failed=sim.get("n_failed", 0),
                                      folder=sim.get("folder")))
    return scores


# -- figure -------------------------------------------------------------------
def plot_comparison(recordings: pd.DataFrame, simulations: dict[float, dict], conds: pd.DataFrame,
                    scores: list[CandidateScore], path: str | Path, confidence: float = 0.95,
                    chosen: float | None = None) -> Path:
    """ECDFs of V_x^re and V_y^re: recordings with their band, every candidate (Figure 6)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_friction = {s.friction_deg: s for s in scores}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    colors = plt.cm.viridis(np.linspace(0.0, 0.9, max(1, len(simulations))))
    for ax, comp, label in zip(axes, ("vx_re", "vy_re"), ("$V_x^{re}$ [m/s]", "$V_y^{re}$ [m/s]")):
        xs, fs, lo, hi = dkw_band(recordings[comp], confidence)
        ax.fill_between(xs, lo, hi, step="post", color="0.8", label=f"recordings {confidence:.0%} DKW band")
        ax.step(xs, fs, where="post", color="k", lw=2, label=f"recordings (n = {len(recordings)})")
        for color, (friction, sim) in zip(colors, sorted(simulations.items())):
            table = sim["table"]
            if not len(table):
                continue
            w = condition_weights(table, conds)
            sx, sf = ecdf(table[comp][w > 0], w[w > 0])
            s = by_friction.get(friction)
            text = f"n = {s.porosity:.3f} ({friction:g} deg)" if s else f"{friction:g} deg"
            if s is not None:
                text += f", KS {s.ks_x if comp == 'vx_re' else s.ks_y:.2f}"
            if chosen is not None and friction == chosen:
                text += " *"
            ax.step(sx, sf, where="post", color=color, lw=1.5 if friction == chosen else 1.0, label=text)
        ax.set_xlabel(label)
        ax.set_ylabel("cumulative distribution")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    axes[0].set_title("tangential component")
    axes[1].set_title("normal component")
    fig.suptitle("Reflected velocities: recordings vs DEM samples of varying porosity (n: 2D porosity)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# -- the whole calibration -----------------------------------------------------------
def calibrate(recordings: pd.DataFrame | str | Path, setup: CalibrationSetup | str | Path, out_dir: str | Path,
              *, workers: int | None = None, progress: bool = False, plot: bool = True) -> CalibrationResult:
    """Run the calibration; writes ``report.json`` and ``figure6.png`` into ``out_dir``.

    Resumable: the candidates' campaigns live in ``out_dir/candidates/`` and
    impacts already run are not run again.
    """
    start = time.perf_counter()
    recordings = (validate_recordings(recordings) if isinstance(recordings, pd.DataFrame)
                  else read_recordings(recordings))
    setup = setup if isinstance(setup, CalibrationSetup) else load_setup(setup)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    conds = conditions(recordings, setup.speed_step, setup.angle_step)
    simulations = simulate_candidates(setup, conds, out_dir, workers=workers, progress=progress)
    scores = evaluate(recordings, simulations, conds, setup.confidence)
    best, interpolated = choose(scores)
    result = CalibrationResult(
        candidates=sorted(scores, key=lambda s: s.porosity), chosen_friction_deg=best.friction_deg,
        chosen_porosity=best.porosity, interpolated_porosity=interpolated, within_band=best.within_band,
        consistent=best.consistent(setup.confidence),
        band_halfwidth=dkw_halfwidth(len(recordings), setup.confidence), confidence=setup.confidence,
        n_recordings=int(len(recordings)), conditions=conds.to_dict(orient="records"), seeds=list(setup.seeds),
        setup=setup.to_dict())
    if plot:
        plot_comparison(recordings, simulations, conds, scores, out_dir / FIGURE_FILE, setup.confidence,
                        chosen=best.friction_deg)
    result.run_time = time.perf_counter() - start
    result.write_json(out_dir / REPORT_FILE)
    return result


def recordings_from_database(table: pd.DataFrame) -> pd.DataFrame:
    """A campaign database's ``ok`` impacts as a recordings table (test recordings)."""
    ok = table[table["status"] == "ok"]
    return pd.DataFrame({"speed": ok["V"].to_numpy(float), "angle_deg": ok["alpha"].to_numpy(float),
                         "vx_re": ok["vx_re"].to_numpy(float), "vy_re": ok["vy_re"].to_numpy(float),
                         "spin": ok["omega"].to_numpy(float)})


__all__ = ["CalibrationResult", "CalibrationSetup", "CandidateScore", "RECORDING_COLUMNS", "calibrate",
           "choose", "conditions", "condition_weights", "dkw_band", "dkw_halfwidth", "ecdf", "ecdf_at",
           "evaluate", "friction_for_porosity", "ks_distance", "ks_pvalue", "load_setup", "plot_comparison",
           "read_recordings", "recordings_from_database", "score_candidate", "setup_from_dict",
           "simulate_candidates", "validate_recordings"]

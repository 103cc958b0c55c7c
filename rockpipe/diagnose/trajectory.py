"""Trajectory level: field recordings against the trajectory engine on the described scenario.

Observations (:func:`read_trajectory_observations`): stop points ``x, y``
[m] and/or evaluation-line records ``line, height`` [m], ``energy`` [kJ],
optional ``speed`` [m/s] and optional crossing point ``x, y`` [m]. The scenario is a ``rockpipe trajectory run``
TOML file (:func:`rockpipe.trajectory.scenario.load_scenario`).

Quantities (stratum in brackets): runout ``s`` and lateral position ``l``
of the stop points along/across the mean downslope direction from the
release (all), the lateral spread ``|l - l_ref|`` (all), the dispersions
``|s - median s|`` and ``|l - median l|`` about the sample's own medians
(all; robust to a shift of the whole sample, such as one roughness
realisation makes), the fraction of
boulders passing beyond distance ``d`` along the slope (five distances:
the baseline's 10-90 % runout quantiles), the fraction stopping in each
zone, and per evaluation line: H^max [m], its dispersion ``|H - median H|``,
Ec^max [kJ], speed [m/s], the fraction of boulders crossing it and, where the
crossing points are recorded, their lateral position ``l`` and its dispersion.

Mechanisms (:data:`TRAJECTORY_MECHANISMS`): ``zone_dissipation`` (per
zone), ``forest`` and ``terrain_roughness`` (per band along the slope), and
``air_drag`` (everywhere, the null control). They are simulated with the
engine extensions of :mod:`rockpipe.trajectory.extensions` when that module
is installed; without it, ``zone_dissipation`` (matrix bounce laws: the
zone's operator scaled by ``1 - factor``) and ``terrain_roughness`` (DEM
terrains: a Gaussian random field added to the DEM) fall back to the
implementations here, and ``forest`` / ``air_drag`` are left out of the
catalogue (logged, and listed in the report's set-up).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from rockpipe.errors import InputError

from .locate import Component, read_observed_table
from .name import Candidate

log = logging.getLogger(__name__)

#: Runout quantiles of the baseline at which the pass-beyond fractions are tested [%].
PASS_QUANTILES = (10, 30, 50, 70, 90)
#: Length of the candidate bands along the slope for the area-located mechanisms (fraction of the
#: baseline's 97 % runout) and the step between their starts: overlapping bands, so an area that
#: straddles the border of two adjacent bands still has a candidate centred on it.
BAND_LENGTH = 1.0 / 3.0
BAND_STEP = 1.0 / 6.0
#: Correlation length of the roughness random field [m].
ROUGHNESS_CORRELATION = 6.0
#: Seed of the roughness realisation of the candidates (the field is one realisation of the mechanism).
ROUGHNESS_SEED = 12345
#: Random-field realisations averaged in a roughness candidate's simulation (the boulders are shared
#: between them): the realisation effect is modelled by the span of their deviations, so more
#: realisations span more of the patterns a new one can make (docs/diagnose.md).
ROUGHNESS_REALISATIONS = 16
#: First random-field seed of the goodness-of-fit recording sets of a roughness candidate
#: (:meth:`TrajectoryLevel.replicate_observations`; none of the ensemble's own fields).
GOF_ROUGHNESS_SEED = 777_000
#: Seed of the bootstrap weights of the PSIS-LOO draws (:func:`rockpipe.diagnose.fit.kde_log_likelihood`).
LOO_SEED = 0
#: Recording resolution (standard deviation of a Gaussian recording error) added to the predictive kernels
#: of the PSIS-LOO scores (:func:`rockpipe.diagnose.fit.kde_log_likelihood`): stop points (s, l) [m], and
#: passing height [m] and log(1 + E / 1 kJ) [-] at a line. The stratified checks of positions on the ground
#: and of passing heights use the first of each (:func:`rockpipe.diagnose.locate.at_resolution`).
STOP_RESOLUTION = (0.5, 0.5)
LINE_RESOLUTION = (0.1, 0.05)
#: Distances along the slope at which the pass-beyond fractions are tested, besides the quantiles
#: (fractions of the baseline's 97 % runout).
PASS_FRACTIONS = (0.15, 0.3, 0.45, 0.6, 0.75)


@dataclass(frozen=True)
class MechanismInfo:
    """Catalogue entry of a trajectory-level mechanism."""

    name: str
    parameter: str
    units: str
    baseline: float
    allowed: tuple
    probes: tuple
    grid: tuple
    located_by: str          # "zone", "band" or "everywhere"
    doc: str


TRAJECTORY_MECHANISMS = {
    "zone_dissipation": MechanismInfo(
        "zone_dissipation", "factor", "-", 0.0, (0.0, 0.95), (0.15, 0.45),
        (0.05, 0.15, 0.3, 0.5, 0.75), "zone",
        "a zone absorbs more energy than its bounce law says (cohesive fine soil, vegetation): the reflected "
        "velocity of every impact in it is reduced by the factor; fewer boulders pass beyond the zone, "
        "lower energies and heights at lines after it"),
    "forest": MechanismInfo(
        "forest", "stem_density", "stems/ha", 0.0, (0.0, 3000.0), (250.0, 800.0),
        (80.0, 250.0, 500.0, 900.0, 1500.0), "band",
        "tree impacts in an area remove a share of the kinetic energy of the part of the path below the tree "
        "height: runout shortened beyond the stand, energies drop in it, passing heights barely change"),
    "terrain_roughness": MechanismInfo(
        "terrain_roughness", "amplitude", "m", 0.0, (0.0, 3.0), (0.3, 0.9),
        (0.15, 0.35, 0.6, 0.9, 1.4), "band",
        "an area rougher than the DEM (blocks, ruts): random impact normals widen the lateral spread and "
        "scatter heights; more energy lost in oblique impacts"),
    "air_drag": MechanismInfo(
        "air_drag", "drag_coefficient", "-", 0.0, (0.0, 2.0), (0.5, 1.5),
        (0.1, 0.5, 1.0, 1.5, 2.0), "everywhere",
        "quadratic air drag in flight: for boulders (0.1-5 m^3) a loss of well under 1 % of the speed per "
        "flight, the null control (it should not be named where absent)"),
}


@dataclass
class TrajectorySample:
    """Observed or simulated trajectory-level data.

    Attributes
    ----------
    stops : pandas.DataFrame
        Stop points: x, y [m] (empty when not observed), and the boulder's release (number of the
        scenario's release point or polygon, from 1; no column when not recorded).
    lines : pandas.DataFrame
        Line records: line (name), height [m], energy [kJ], speed [m/s], x, y [m] of the (first)
        crossing point (NaN, or no column, when not measured), and release as for the stops.
    n_released : int
        Boulders released (the number of stop points when observed).
    parts : tuple of TrajectorySample
        The per-realisation samples of an ensemble simulation (terrain roughness), else empty.
    """

    stops: pd.DataFrame
    lines: pd.DataFrame
    n_released: int
    parts: tuple = ()

    def column(self, table: str, col: str) -> np.ndarray:
        """Column ``col`` of ``stops`` or ``lines`` as an array (cached: a sample is never mutated).

        The line readers below take a few columns of every sample up to 15 times each (3 lines, each
        for all boulders and per release); a DataFrame column lookup and conversion per call was
        about 6 % of a roughness diagnosis (py-spy, session 10).
        """
        cache = self.__dict__.setdefault("_columns", {})
        if (table, col) not in cache:
            values = getattr(self, table)[col]
            cache[(table, col)] = values.to_numpy() if col == "line" else values.to_numpy(float)
        return cache[(table, col)]

    def _on_line(self, name: str) -> np.ndarray:
        """Mask of the records of line ``name`` in ``lines`` (cached)."""
        cache = self.__dict__.setdefault("_on_line_masks", {})
        if name not in cache:
            cache[name] = self.column("lines", "line") == name
        return cache[name]

    def line_arrays(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(height [m], energy [kJ], speed [m/s]) of the records of line ``name`` (cached)."""
        cache = self.__dict__.setdefault("_by_line", {})
        if name not in cache:
            here = self._on_line(name)
            # column arrays, not a row-masked DataFrame copy (as in line_crossings)
            cache[name] = tuple(self.column("lines", col)[here] for col in ("height", "energy", "speed"))
        return cache[name]

    def line_crossings(self, name: str, release: int | None = None) -> np.ndarray:
        """(n, 2) recorded crossing points x, y [m] of line ``name`` (the records that have one; cached),
        of the boulders from release ``release`` only when given."""
        cache = self.__dict__.setdefault("_crossings", {})
        if (name, release) not in cache:
            if {"x", "y"} <= set(self.lines.columns):
                here = self._on_line(name)
                if release is not None:
                    here = here & (self.release_of("lines") == release)
                # column arrays, not ``.loc[mask, cols]``: that copy was 80 % of the features' time
                xy = np.column_stack([self.column("lines", "x")[here], self.column("lines", "y")[here]])
                cache[(name, release)] = xy[np.isfinite(xy).all(1)]
            else:
                cache[(name, release)] = np.zeros((0, 2))
        return cache[(name, release)]

    @property
    def has_crossings(self) -> bool:
        """Are crossing points recorded for the line records?"""
        return len(self.lines) > 0 and {"x", "y"} <= set(self.lines.columns) and \
            bool(np.isfinite(self.lines["x"].to_numpy(float)).any())

    @property
    def has_stops(self) -> bool:
        return len(self.stops) > 0

    @property
    def releases(self) -> list[int]:
        """Release numbers the records carry (sorted; empty when they do not say where a boulder started)."""
        if "_releases" not in self.__dict__:
            vals = [df["release"].to_numpy(float) for df in (self.stops, self.lines) if "release" in df.columns]
            v = np.concatenate(vals) if vals else np.zeros(0)
            self.__dict__["_releases"] = [int(r) for r in np.unique(v[np.isfinite(v)])]
        return list(self.__dict__["_releases"])

    @property
    def has_releases(self) -> bool:
        """Do the records say which of several release points each boulder started from?"""
        return len(self.releases) > 1

    def release_of(self, table: str) -> np.ndarray:
        """Release number per row of ``stops`` or ``lines`` (NaN where not recorded)."""
        df = getattr(self, table)
        return self.column(table, "release") if "release" in df.columns else np.full(len(df), np.nan)

    @property
    def has_speed(self) -> bool:
        return len(self.lines) > 0 and bool(np.isfinite(self.lines["speed"]).any())


def read_trajectory_observations(source, line_names=None, n_releases=None) -> TrajectorySample:
    """Observed field recordings from a CSV path or a DataFrame (schema in docs/diagnose.md).

    A row with a ``line`` value is a line record (``height`` [m], ``energy`` [kJ], optional
    ``speed`` [m/s], optional ``x``, ``y`` [m]: where the boulder crossed the line, e.g. from the
    images of a camera along it); a row without one is a stop point (``x``, ``y`` [m]). An optional
    ``release`` column says where each boulder started: the number of the scenario's release point
    (or polygon), from 1 to ``n_releases``; a row may leave it empty (not known).
    """
    df = read_observed_table(source)
    release = None
    if "release" in df.columns:
        raw = df["release"]
        empty = raw.isna() | (raw.astype(str).str.strip() == "")
        release = pd.to_numeric(raw.where(~empty), errors="coerce").to_numpy(float)
        top = int(n_releases) if n_releases is not None else None
        ok = empty.to_numpy() | (np.isfinite(release) & (release == np.round(release)) & (release >= 1)
                                 & (release <= (top if top is not None else np.inf)))
        if not ok.all():
            row = int(np.nonzero(~ok)[0][0])
            allowed = f"an integer 1 to {top} (the scenario's release points, in order)" if top is not None \
                else "an integer from 1 (the scenario's release points, in order)"
            raise InputError("observed release", f"{raw.iloc[row]!r} (row {row})", allowed + ", or empty")
        df = df.assign(release=release)
    if "line" not in df.columns and not {"x", "y"} <= set(df.columns):
        raise InputError("observed columns", list(df.columns), "stop points (x, y [m]) and/or line records "
                                                               "(line, height [m], energy [kJ])")
    is_line = df["line"].notna() & (df["line"].astype(str).str.strip() != "") if "line" in df else \
        pd.Series(False, index=df.index)
    stops = df[~is_line]
    stops_out = pd.DataFrame({"x": [], "y": []})
    if len(stops):
        for c in ("x", "y"):
            if c not in stops:
                raise InputError(f"observed column '{c}'", "missing", "x and y [m] for the stop-point rows")
        xy = stops[["x", "y"]].apply(pd.to_numeric, errors="coerce")
        bad = ~np.isfinite(xy.to_numpy()).all(1)
        if bad.any():
            raise InputError("observed x, y", f"row {int(np.nonzero(bad)[0][0])}", "finite coordinates [m]")
        stops_out = xy.reset_index(drop=True).astype(float)
        if release is not None:
            stops_out["release"] = stops["release"].to_numpy(float)
    recs = df[is_line]
    lines_out = pd.DataFrame({"line": pd.Series([], dtype=object), "height": [], "energy": [], "speed": [],
                              "x": [], "y": []})
    if len(recs):
        for c in ("height", "energy"):
            if c not in recs:
                raise InputError(f"observed column '{c}'", "missing", "height [m] and energy [kJ] for line rows")
        h = pd.to_numeric(recs["height"], errors="coerce").to_numpy(float)
        e = pd.to_numeric(recs["energy"], errors="coerce").to_numpy(float)
        sp = pd.to_numeric(recs["speed"], errors="coerce").to_numpy(float) if "speed" in recs else \
            np.full(len(recs), np.nan)
        if not (np.isfinite(h) & (h >= 0)).all():
            raise InputError("observed height", "a negative or missing value", "heights >= 0 m")
        if not (np.isfinite(e) & (e >= 0)).all():
            raise InputError("observed energy", "a negative or missing value", "energies >= 0 kJ")
        cross = {c: pd.to_numeric(recs[c], errors="coerce").to_numpy(float) if c in recs else
                 np.full(len(recs), np.nan) for c in ("x", "y")}
        half = np.isfinite(cross["x"]) != np.isfinite(cross["y"])
        if half.any():
            raise InputError("observed line crossing x, y", f"row {int(np.nonzero(half)[0][0])} of the line records "
                             "with one of them", "both x and y [m] of the crossing point, or neither")
        names = recs["line"].astype(str).str.strip().to_numpy()
        if line_names is not None:
            unknown = sorted(set(names) - set(line_names))
            if unknown:
                raise InputError("observed line", unknown, f"names of the scenario's lines {list(line_names)}")
        lines_out = pd.DataFrame({"line": names, "height": h, "energy": e, "speed": sp, **cross})
        if release is not None:
            lines_out["release"] = recs["release"].to_numpy(float)
    return TrajectorySample(stops_out, lines_out, n_released=len(stops_out))


def _extensions_module():
    try:
        from rockpipe.trajectory import extensions
        return extensions
    except ImportError:
        return None


def _engine_takes_extensions() -> bool:
    import inspect

    from rockpipe.trajectory.engine import simulate
    return "extensions" in inspect.signature(simulate).parameters


def band_polygon(origin, u, s0: float, s1: float, half_width: float = 1e4) -> tuple:
    """Rectangle ``s0 <= s <= s1`` along the unit direction ``u`` from ``origin``, across the slope [m]."""
    v = np.array([-u[1], u[0]])
    o = np.asarray(origin, float)
    corners = [o + s0 * u - half_width * v, o + s1 * u - half_width * v, o + s1 * u + half_width * v,
               o + s0 * u + half_width * v]
    return tuple((float(p[0]), float(p[1])) for p in corners)


def gaussian_random_field(shape, cell: float, correlation_length: float, seed: int) -> np.ndarray:
    """Unit-variance Gaussian random field on a grid (white noise smoothed by a Gaussian kernel) [-].

    Parameters
    ----------
    shape : (nrows, ncols)
    cell : float
        Cell size [m].
    correlation_length : float
        Standard deviation of the smoothing kernel [m].
    seed : int
    """
    from scipy.ndimage import gaussian_filter
    noise = np.random.default_rng(seed).standard_normal(shape)
    f = gaussian_filter(noise, sigma=max(correlation_length / cell, 0.5), mode="reflect")
    sd = f.std()
    return f / sd if sd > 0 else f


def roughened_dem(dem, amplitude: float, correlation_length: float, seed: int, polygon=None):
    """DEM heights plus ``amplitude`` [m] times a unit Gaussian random field, only inside ``polygon``."""
    from matplotlib.path import Path as MPath

    from rockpipe.trajectory.grid import Raster
    spec = dem.spec
    f = gaussian_random_field(dem.data.shape, spec.dx, correlation_length, seed)
    if polygon is not None:
        xc, yc = spec.centres()
        X, Y = np.meshgrid(xc, yc)
        inside = MPath(np.asarray(polygon)).contains_points(np.column_stack([X.ravel(), Y.ravel()]))
        f = f * inside.reshape(f.shape)
    return Raster(dem.data + amplitude * f, spec, crs=dem.crs)


def dissipative_zone_law(law, zones, zone: int, factor: float):
    """Fallback zone dissipation for a matrix law: the zone's operator ``A`` scaled by ``1 - factor``.

    Returns a new (law, zones) pair: the zone gets its own grain-shape key whose nodes hold
    ``(1 - factor) M_a`` and ``(1 - factor)^2 Sigma_a`` (so every reflected velocity in it is
    ``(1 - factor)`` times the baseline's for the same draw).
    """
    from rockpipe.trajectory.bounce import MatrixBounceLaw
    from rockpipe.trajectory.zones import SoilParams, Zones
    if not isinstance(law, MatrixBounceLaw):
        raise InputError("bounce.law", type(law).__name__, "'matrix' or 'library' for zone_dissipation without "
                                                           "rockpipe.trajectory.extensions")
    nodes = {}
    for shape, (_, items) in law._shapes.items():
        for r, M, L, _, _ in items:
            nodes[(shape, r)] = (M, L @ L.transpose(0, 2, 1))
    soils = dict(zip(zones.ids.tolist(), zones.soils))
    if zone not in soils:
        raise InputError("zone", zone, f"one of the scenario's zones {sorted(soils)}")
    s = soils[zone]
    key = f"{s.grain_shape}~dissipative"
    k = 1.0 - factor
    for (shape, r), (M, S) in list(nodes.items()):
        if shape == s.grain_shape:
            nodes[(key, r)] = (k * M, k * k * S)
    soils[zone] = SoilParams(s.mean_radius, key, dict(s.extra))
    return MatrixBounceLaw(nodes), Zones(zones.raster, soils, default=zones.default)


class TrajectoryLevel:
    """Simulator of the trajectory level for :class:`rockpipe.diagnose.core.Diagnosis`.

    Parameters
    ----------
    scenario : Scenario or str or Path
        A loaded scenario or its TOML path.
    n_boulders : int
        Boulders per simulation (default: the scenario's ``simulation.n_boulders``, at least 2000).
    mechanisms : sequence of str, optional
        Catalogue subset (default: every available mechanism).
    workers : int or None
        Threads of the compiled engine (default 1; None: every core). The samples do not depend on it.
    """

    name = "trajectory"
    #: Also grid-fit the best location of every mechanism, not only the leading candidates
    #: (:meth:`rockpipe.diagnose.core.Diagnosis._to_model`; cheap here, about 16 simulations each).
    model_each_mechanism = True
    #: ... its two best-ranked bands (a band offset from the hidden area ranks above the one overlapping
    #: it most often enough to matter) and every zone (few, and a zone's pass fractions saturate, so
    #: the linear ranking can put the right one last; docs/diagnose_runs.md).
    locations_per_mechanism = {"zone_dissipation": None, "*": 2}
    #: No PSIS-LOO ties here (:data:`rockpipe.diagnose.core.TIE_SE` for the impact level): the deviance
    #: tie-break came in while the line-record predictive had its broad-component spike (fixed in
    #: 477dcc0); with the fix, on the re-run cases of seeds 7717 and 8861 (development), the PSIS-LOO
    #: leader was right where the tie-break named a wrong candidate 3 times (a forest 13.9 nats ahead,
    #: SE 7.5, lost to zone 2 on deviance 18.4 against 19.8; a band 210 nats ahead lost on 144.5
    #: against 150.2; a forest 3.7 ahead lost to zone 1) and wrong where it was right once (docs/diagnose_runs.md)
    loo_tie_se = 0.0

    def __init__(self, scenario, n_boulders: int | None = None, mechanisms=None, workers: int | None = 1):
        from rockpipe.trajectory.scenario import Scenario, load_scenario
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        sc = self.scenario
        self.surf, self.zones, self.release, self.law, lines = sc.load()
        self.line_names = [n for n, _ in lines]
        self.line_points = [p for _, p in lines]
        self.n_boulders = int(n_boulders if n_boulders is not None else max(sc.n_boulders, 2000))
        if self.n_boulders < 50:
            raise InputError("n_boulders", self.n_boulders, ">= 50 simulated boulders")
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer))
                                    or workers < 1):
            raise InputError("workers", workers, "an integer >= 1 (threads of the compiled kernel) or None (all)")
        self.workers = workers
        self.dem = None
        if sc.terrain_path.suffix.lower() in (".asc", ".tif", ".tiff"):
            from rockpipe.trajectory.io import read_raster
            self.dem = read_raster(sc.terrain_path, crs=sc.terrain_crs, name="terrain.path")
        self.ext = _extensions_module() if _engine_takes_extensions() else None
        self.available, self.unavailable = self._available(mechanisms)
        self._cache: dict = {}
        self._origin = self._release_origin()
        self._axis = None

    # -- catalogue -----------------------------------------------------------------------
    def _available(self, wanted):
        names = list(TRAJECTORY_MECHANISMS) if wanted is None else list(wanted)
        for n in names:
            if n not in TRAJECTORY_MECHANISMS:
                raise InputError("mechanism", n, f"one of {list(TRAJECTORY_MECHANISMS)}")
        from rockpipe.trajectory.bounce import MatrixBounceLaw
        ok, missing = [], {}
        for n in names:
            if self.ext is not None:
                ok.append(n)
            elif n == "zone_dissipation" and isinstance(self.law, MatrixBounceLaw):
                ok.append(n)
            elif n == "terrain_roughness" and self.dem is not None:
                ok.append(n)
            else:
                missing[n] = "needs rockpipe.trajectory.extensions (engine extensions not installed)"
        for n, why in missing.items():
            log.warning("mechanism %s left out of the catalogue: %s", n, why)
        return ok, missing

    def _release_origin(self) -> np.ndarray:
        r = self.release
        if r.polygons:
            return np.mean(np.concatenate([np.asarray(p, float) for p in r.polygons]), axis=0)
        return np.mean(np.atleast_2d(np.asarray(r.points, float)), axis=0)

    def candidates(self) -> list[Candidate]:
        out = []
        self._ensure_axis()
        for name in self.available:
            info = TRAJECTORY_MECHANISMS[name]
            if info.located_by == "zone":
                locs = [(f"zone {z}", {"zone": int(z)}) for z in self.zones.ids.tolist()]
            elif info.located_by == "band":
                locs = [(f"band {a:.0f}-{b:.0f} m", {"band": (a, b), "polygon": band_polygon(self._origin,
                                                                                              self._axis, a, b)})
                        for a, b in self.bands]
            else:
                locs = [("everywhere", {})]
            for loc, spec in locs:
                out.append(Candidate(name, loc, info.parameter, info.units, info.baseline, info.allowed,
                                     info.probes, info.doc, spec))
        return out

    def grid(self, candidate: Candidate) -> np.ndarray:
        return np.asarray(TRAJECTORY_MECHANISMS[candidate.mechanism].grid, float)

    def location_steps(self, candidate: Candidate) -> tuple:
        """Step sizes [m] of the band search (:meth:`neighbours`, used by the diagnosis only when no
        candidate explains the mismatch): a half and a quarter of the step between candidate bands.
        Forest bands only: a roughness ensemble's realisations already absorb an offset band (and
        each of its trial fits costs 16 random fields)."""
        if candidate.mechanism != "forest" or "band" not in candidate.spec:
            return ()
        step = BAND_STEP * self._s_end
        return (0.5 * step, 0.25 * step)

    def neighbours(self, candidate: Candidate, step: float) -> list[Candidate]:
        """The candidate's mechanism on bands moved or resized by ``step`` [m] (start, end or both).

        Bands stay within [0, the last candidate band's end] and at least half a candidate band long.
        """
        if "band" not in candidate.spec:
            return []
        a, b = candidate.spec["band"]
        hi, shortest = self.bands[-1][1], 0.5 * BAND_LENGTH * self._s_end
        out = []
        for da, db in ((-step, 0.0), (step, 0.0), (0.0, -step), (0.0, step), (-step, -step), (step, step)):
            a2, b2 = round(max(0.0, a + da), 1), round(min(hi, b + db), 1)
            if b2 - a2 < shortest or (a2, b2) == (a, b):
                continue
            out.append(replace(candidate, location=f"band {a2:g}-{b2:g} m",
                               spec={"band": (a2, b2), "polygon": band_polygon(self._origin, self._axis, a2, b2)}))
        return out

    def describe(self) -> dict:
        return {"scenario": str(self.scenario.source_path) if self.scenario.source_path else None,
                "n_boulders_simulated": self.n_boulders, "lines": self.line_names,
                "zones": self.zones.ids.tolist(), "mechanisms": self.available,
                "mechanisms_unavailable": self.unavailable,
                "extensions": self.ext is not None,
                "downslope_direction": None if self._axis is None else [round(float(v), 5) for v in self._axis],
                "release_origin": [float(v) for v in self._origin],
                "bands": [list(b) for b in getattr(self, "bands", [])],
                "roughness_realisations": ROUGHNESS_REALISATIONS, "loo_bootstrap_seed": LOO_SEED,
                "goodness_of_fit_roughness_seed": GOF_ROUGHNESS_SEED}

    # -- simulation ------------------------------------------------------------------------
    def simulate_fitted(self, candidate: Candidate | None, value: float | None, seed: int) -> TrajectorySample:
        """The PSIS-LOO predictive at a candidate's estimate (:meth:`rockpipe.diagnose.core.Diagnosis._model`;
        its checks, deviance and goodness-of-fit test use :meth:`simulate`, like the grid).

        A roughness ensemble gets ``n_boulders`` boulders per realisation, not per ensemble: its
        PSIS-LOO predictive is a mixture of per-realisation densities, and with a sixteenth of the
        baseline's boulders each of them was a coarser kernel estimate than the baseline's, a
        penalty of tens of nats on 300 recordings that had nothing to do with the fit. Other
        candidates are simulated as on the grid.
        """
        if _is_ensemble(candidate):
            return self.simulate(candidate, value, seed, per_realisation=self.n_boulders)
        return self.simulate(candidate, value, seed)

    def simulate(self, candidate: Candidate | None, value: float | None, seed: int,
                 extra: dict | None = None, per_realisation: int | None = None) -> TrajectorySample:
        """Simulate the scenario (with one mechanism switched on) and return its sample (cached).

        ``per_realisation``: boulders on each random field of a roughness ensemble (default: the
        ``n_boulders`` shared between the :data:`ROUGHNESS_REALISATIONS` fields).
        """
        key = (None if candidate is None else candidate.label, None if value is None else round(float(value), 9),
               int(seed), None if extra is None else repr(sorted(extra.items())), per_realisation)
        if key in self._cache:
            return self._cache[key]
        extra = extra or {}
        if _is_ensemble(candidate) and "roughness_seed" not in extra:
            # the candidate is the ensemble over random-field realisations (the recordings' own
            # realisation is unknown): the boulders are shared between ROUGHNESS_REALISATIONS fields
            parts = [self._sample(self._run(candidate, value, seed * ROUGHNESS_REALISATIONS + k,
                                            {"roughness_seed": ROUGHNESS_SEED + k},
                                            n=per_realisation or self.n_boulders // ROUGHNESS_REALISATIONS))
                     for k in range(ROUGHNESS_REALISATIONS)]
            sample = TrajectorySample(pd.concat([p.stops for p in parts], ignore_index=True),
                                      pd.concat([p.lines for p in parts], ignore_index=True),
                                      sum(p.n_released for p in parts), parts=tuple(parts))
        else:
            sample = self._sample(self._run(candidate, value, seed, extra))
        self._cache[key] = sample
        if candidate is None and not extra and self._axis is None:
            self._set_axis(sample)
        return sample

    def _run(self, cand, value, seed, extra, n=None):
        from rockpipe.trajectory.engine import simulate
        from rockpipe.trajectory.terrain import surface_from_dem
        surf, zones, law, kwargs = self.surf, self.zones, self.law, dict(self.scenario.simulate_kwargs)
        kwargs.pop("workers", None)
        kwargs.update(record_paths=0, record_impacts=0)     # only the end points and line records are used
        ext_kw = {}
        dem = self.dem
        if "tilt_deg" in extra:                       # out-of-catalogue effect of the blind benchmark
            dem = tilted_dem(dem, extra["tilt_deg"], self._axis)
            surf = surface_from_dem(dem)
        if cand is not None and value is not None and value != cand.baseline:
            name, spec = cand.mechanism, cand.spec
            E = self.ext
            if name == "zone_dissipation":
                if E is not None:
                    ext_kw["extensions"] = E.Extensions(zone_dissipation=(E.ZoneDissipation(spec["zone"], value),))
                else:
                    law, zones = dissipative_zone_law(law, zones, spec["zone"], value)
            elif name == "terrain_roughness":
                seed_r = extra.get("roughness_seed", ROUGHNESS_SEED)
                if E is not None and dem is self.dem:
                    surf = E.roughen_terrain(surf, value, ROUGHNESS_CORRELATION, seed_r, polygon=spec["polygon"])
                else:
                    surf = surface_from_dem(roughened_dem(dem, value, ROUGHNESS_CORRELATION, seed_r,
                                                          spec["polygon"]))
            elif name == "forest":
                ext_kw["extensions"] = E.Extensions(forests=(E.Forest(spec["polygon"], value),))
            elif name == "air_drag":
                ext_kw["extensions"] = E.Extensions(air_drag=E.AirDrag(value))
        import warnings
        with warnings.catch_warnings():
            # R_b/R_m clamping of the law is the scenario's business, reported by `trajectory run`, not here
            warnings.simplefilter("ignore", RuntimeWarning)
            return simulate(surf, zones, self.release, law, n or self.n_boulders, seed, lines=self.line_points,
                            workers=self.workers, **kwargs, **ext_kw)

    def _sample(self, res) -> TrajectorySample:
        stopped = res.reason == 1
        release = self.release_numbers(res.release_position[:, :2])
        stops = pd.DataFrame({"x": res.stop_position[stopped, 0], "y": res.stop_position[stopped, 1],
                              "release": release[stopped]})
        rows = []
        for k, name in enumerate(self.line_names):
            c = res.line_crossed[:, k]
            e = res.line_ecmax[c, k]
            m = res.mass[c]
            rows.append(pd.DataFrame({"line": name, "height": res.line_hmax[c, k], "energy": e / 1e3,
                                      "speed": np.sqrt(2 * e / m), "x": res.line_first_xy[c, k, 0],
                                      "y": res.line_first_xy[c, k, 1], "release": release[c]}))
        lines = pd.concat(rows, ignore_index=True) if rows else \
            pd.DataFrame({"line": [], "height": [], "energy": [], "speed": [], "x": [], "y": [], "release": []})
        return TrajectorySample(stops, lines, n_released=int(stopped.sum()))

    @property
    def n_releases(self) -> int:
        """Release points (or polygons) of the scenario."""
        r = self.release
        return len(r.polygons) if r.polygons else len(np.atleast_2d(np.asarray(r.points, float)))

    def release_numbers(self, xy) -> np.ndarray:
        """Number (from 1) of the release point nearest to, or the release polygon holding, each start point ``xy`` [m]."""
        xy = np.atleast_2d(np.asarray(xy, float))
        r = self.release
        if r.polygons:
            from matplotlib.path import Path as MPath
            out = np.zeros(len(xy))
            for k, poly in reversed(list(enumerate(r.polygons))):   # the first polygon holding it wins
                out[MPath(np.asarray(poly, float)).contains_points(xy, radius=1e-9)] = k + 1
            return out
        pts = np.atleast_2d(np.asarray(r.points, float))
        return 1.0 + np.argmin(((xy[:, None, :] - pts[None]) ** 2).sum(-1), axis=1)

    # -- components and features --------------------------------------------------------------
    def _ensure_axis(self):
        if self._axis is None:
            self.simulate(None, None, 0)

    def _set_axis(self, base: TrajectorySample):
        xy = base.stops[["x", "y"]].to_numpy()
        d = xy.mean(0) - self._origin if len(xy) else np.array([1.0, 0.0])
        nrm = np.hypot(*d)
        self._axis = d / nrm if nrm > 0 else np.array([1.0, 0.0])
        s, l = self._sl(xy)
        self.l_ref = float(np.median(l)) if len(l) else 0.0
        s_end = float(np.percentile(s, 97)) if len(s) else 100.0
        d = [float(np.round(f * s_end, 1)) for f in PASS_FRACTIONS]
        d += [float(np.round(np.percentile(s, q), 1)) for q in PASS_QUANTILES] if len(s) else []
        self.pass_distances = sorted(set(d))
        self._s_end = s_end
        length, step = BAND_LENGTH * s_end, BAND_STEP * s_end
        starts = np.arange(0.0, s_end - length + 1e-6 * s_end, step)
        self.bands = [(float(round(a)), float(round(a + length))) for a in starts]

    def _sl(self, xy):
        u = self._axis
        v = np.array([-u[1], u[0]])
        rel = np.asarray(xy, float) - self._origin
        return rel @ u, rel @ v

    def components(self, observed: TrajectorySample, baseline: TrajectorySample) -> list[Component]:
        self._ensure_axis()
        comps = []
        # recordings that say where each boulder started get the cloud of each release as well: a
        # sideways tilt moves every release's cloud alike, a rough field under each its own way
        releases = observed.releases if observed.has_releases else []
        # positions on the ground and passing heights are checked at their recording resolution
        # (locate.at_resolution): a point release stops its boulders within centimetres
        at = STOP_RESOLUTION[0]
        at_h = LINE_RESOLUTION[0]
        if observed.has_stops:
            comps += [Component("runout", "all", position=0.0, resolution=at),
                      Component("lateral", "all", position=0.0, resolution=at),
                      Component("lateral_spread", "all", position=0.0, resolution=at),
                      Component("runout_dispersion", "all", position=0.0, shape_test=False, resolution=at),
                      Component("lateral_dispersion", "all", position=0.0, shape_test=False, resolution=at)]
            comps += [Component("pass_beyond", f"s > {d:g} m", binary=True, position=d) for d in self.pass_distances]
            if len(self.zones.ids) > 1:
                comps += [Component("stops_in_zone", f"zone {z}", binary=True, position=float(z))
                          for z in self.zones.ids.tolist()]
            for r in releases:
                comps += [Component("runout", f"release {r}", position=0.0, resolution=at),
                          Component("lateral", f"release {r}", position=0.0, resolution=at),
                          Component("lateral_dispersion", f"release {r}", position=0.0, shape_test=False,
                                    resolution=at)]
        if len(observed.lines):
            for k, name in enumerate(self.line_names):
                pos = float(self._sl(np.asarray(self.line_points[k], float).mean(0)[None])[0][0])
                comps += [Component("H_max", f"line {name}", position=pos, resolution=at_h),
                          Component("H_dispersion", f"line {name}", position=pos, shape_test=False,
                                    resolution=at_h),
                          Component("Ec_max", f"line {name}", position=pos)]
                if observed.has_speed:
                    comps.append(Component("speed", f"line {name}", position=pos))
                if observed.has_stops:
                    comps.append(Component("crossed", f"line {name}", binary=True, position=pos))
                if observed.has_crossings:
                    # where the cloud crosses each line: a sideways bias grows along the whole slope,
                    # a rough band deflects and widens the cloud only from the band on
                    comps += [Component("crossing_lateral", f"line {name}", position=pos, resolution=at),
                              Component("crossing_dispersion", f"line {name}", position=pos, shape_test=False,
                                        resolution=at)]
                    comps += [Component("crossing_lateral", f"line {name}, release {r}", position=pos,
                                        resolution=at) for r in releases]
        return comps

    #: Add the common-shift test of the per-release clouds to an ensemble's goodness of fit
    #: (:meth:`rockpipe.diagnose.core.Diagnosis._goodness_of_fit`). On since session 9, when the test became
    #: scale-free (a t-ratio of the per-release lateral z): offline on nine development fits it gave
    #: the five side slopes fitted as roughness p 0.0125 (the smallest of 79 sets) and the four right
    #: roughness bands p 0.34-0.45, including the one fitted low that session 8's version rejected.
    common_shift_gof = True

    def common_shift_groups(self, components: list[Component]) -> dict:
        """``{name: [indices]}`` of the per-release lateral strata of the stop points.

        The goodness-of-fit test of an ensemble checks whether the recordings move these clouds
        together (:func:`rockpipe.diagnose.locate.common_shift_test`): one roughness field under the
        releases moves each its own way, a sideways tilt all of them alike (session 9, development
        fits of the four release clouds: side slopes fitted as roughness moved them by z of 20 to 50
        in size, all of one sign, t-ratio 9-16; right roughness bands by mixed signs, t-ratio 0.7-0.9).
        """
        lateral = [k for k, c in enumerate(components) if c.quantity == "lateral" and c.where.startswith("release ")]
        return {"lateral by release": lateral} if len(lateral) >= 2 else {}

    def features(self, sample: TrajectorySample) -> dict:
        """``{component key: per-boulder values}`` of a sample (cached on the sample, which is never mutated).

        An ensemble's features are its parts' features concatenated (the pooled sample is the parts
        concatenated in order), so each realisation's dispersions are about its own medians: the
        pooled medians would put the realisations' shifts back into them.
        """
        self._ensure_axis()
        cache = sample.__dict__.setdefault("_features", {})
        if id(self) in cache:
            return cache[id(self)]
        if sample.parts:
            pf = [self.features(p) for p in sample.parts]
            f = {key: np.concatenate([q.get(key, np.zeros(0)) for q in pf]) for key in dict.fromkeys(
                k for q in pf for k in q)}
            cache[id(self)] = f
            return f
        f = {}
        xy = sample.stops[["x", "y"]].to_numpy()
        if len(xy):
            s, l = self._sl(xy)
            f[("runout", "all")] = s
            f[("lateral", "all")] = l
            f[("lateral_spread", "all")] = np.abs(l - self.l_ref)
            f[("runout_dispersion", "all")] = _dispersion(s)
            f[("lateral_dispersion", "all")] = _dispersion(l)
            for d in self.pass_distances:
                f[("pass_beyond", f"s > {d:g} m")] = (s > d).astype(float)
            if len(self.zones.ids) > 1:
                z = self.zones.ids[self.zones.zone_index(xy[:, 0], xy[:, 1])]
                for zid in self.zones.ids.tolist():
                    f[("stops_in_zone", f"zone {zid}")] = (z == zid).astype(float)
            if "release" in sample.stops.columns and self.n_releases > 1:
                rel = sample.release_of("stops")
                for r in range(1, self.n_releases + 1):
                    here = rel == r
                    f[("runout", f"release {r}")] = s[here]
                    f[("lateral", f"release {r}")] = l[here]
                    f[("lateral_dispersion", f"release {r}")] = _dispersion(l[here])
        n = max(sample.n_released, 1)
        for name in self.line_names:
            h, e, sp = sample.line_arrays(name)
            f[("H_max", f"line {name}")] = h
            f[("H_dispersion", f"line {name}")] = _dispersion(h)
            f[("Ec_max", f"line {name}")] = e
            f[("speed", f"line {name}")] = sp
            c = min(len(h), n)
            f[("crossed", f"line {name}")] = np.r_[np.ones(c), np.zeros(n - c)] if len(xy) else np.zeros(0)
            cx = sample.line_crossings(name)
            lc = self._sl(cx)[1] if len(cx) else np.zeros(0)
            f[("crossing_lateral", f"line {name}")] = lc
            f[("crossing_dispersion", f"line {name}")] = _dispersion(lc)
            if "release" in sample.lines.columns and self.n_releases > 1:
                for r in range(1, self.n_releases + 1):
                    cr = sample.line_crossings(name, r)
                    f[("crossing_lateral", f"line {name}, release {r}")] = self._sl(cr)[1] if len(cr) else np.zeros(0)
        cache[id(self)] = f
        return f

    def _stop_points(self, sample: TrajectorySample, release=None, recordings: bool = False) -> np.ndarray:
        """(n, 2) stop points in (s, l) [m]: all (``release`` None), those of release ``release``, or
        for ``release`` 0 the recordings without one (``recordings``) against every simulated point."""
        xy = sample.stops[["x", "y"]].to_numpy()
        if release == 0:
            if recordings:
                xy = xy[~np.isfinite(sample.release_of("stops"))]
        elif release is not None:
            xy = xy[sample.release_of("stops") == release]
        return np.column_stack(self._sl(xy))

    def marginals(self, sample: TrajectorySample) -> dict:
        f = self.features(sample)
        out = {}
        if ("runout", "all") in f:
            out["runout [m]"] = f[("runout", "all")]
            out["lateral [m]"] = f[("lateral", "all")]
        for name in self.line_names:
            h, e, _ = sample.line_arrays(name)
            if len(h):
                out[f"H_max {name} [m]"] = h
                out[f"Ec_max {name} [kJ]"] = e
            cx = sample.line_crossings(name)
            if len(cx):
                out[f"crossing l {name} [m]"] = self._sl(cx)[1]
        return out

    def log_likelihood(self, observed: TrajectorySample, sample: TrajectorySample, draws: int) -> np.ndarray:
        """Pointwise log density of every observation (stop points in (s, l); line records in (H, log Ec)).

        Draws: bootstrap weightings of the simulated sample (:func:`rockpipe.diagnose.fit.kde_log_likelihood`).

        Every kernel carries the recording resolution (:data:`STOP_RESOLUTION`,
        :data:`LINE_RESOLUTION`): rolling boulders pass a line at heights within millimetres of
        each other in a simulation, and without it the sharpness of that spike, not the fit,
        decided the score (one roughness case, line L60: the baseline scored 198 nats above the
        fitted model without it, 219 below it with it).

        An ensemble over random fields predicts one unknown realisation, whose effect is shared by
        all the recordings (stop points and line records of the same boulders), not i.i.d. scatter:
        the predictive of recording ``i`` is the exact leave-one-out mixture over the realisations
        (:func:`ensemble_loo_density`), each realisation's density moved by its leave-one-out shift
        towards the recordings (:func:`realisation_shifts`), repeated over the draws. Scoring the recordings against the
        pooled mixture instead treats one realisation's recordings as draws from all realisations
        at once, and importance-sampling the realisations as PSIS draws is dominated by the worst
        of them (tried: -162 and -1723 nats on a correctly fitted roughness case).
        """
        ensemble = len(sample.parts) >= 2
        blocks = []
        if observed.has_stops:
            # recordings that say where each boulder started: the density of its stop point given its
            # release (several release points make a multi-modal cloud whose modes the release labels);
            # group 0 holds the recordings without a release, scored against the whole cloud
            groups = [None]
            if observed.has_releases:
                groups = observed.releases + ([0] if (~np.isfinite(observed.release_of("stops"))).any() else [])
            sims = sample.parts if ensemble else (sample,)
            for r in groups:
                blocks.append((self._stop_points(observed, r, recordings=True),
                               [self._stop_points(p, r) for p in sims], STOP_RESOLUTION))
        for name in self.line_names:
            ro = observed.lines[observed.lines["line"] == name]
            if not len(ro):
                continue

            def he(df):
                rs = df[df["line"] == name]
                return np.column_stack([rs["height"].to_numpy(float), np.log1p(rs["energy"].to_numpy(float))])
            blocks.append((he(observed.lines), [he(p.lines) for p in (sample.parts if ensemble else (sample,))],
                           LINE_RESOLUTION))
        if not blocks:
            return np.zeros((draws, 0))
        if ensemble:
            L = np.concatenate([realisation_log_densities(obs, sims, res, shift=True) for obs, sims, res in blocks],
                               axis=1)
            return np.tile(ensemble_loo_density(L), (draws, 1))
        return np.concatenate([_block_log_likelihood(obs, sims, draws, LOO_SEED + b, res)
                               for b, (obs, sims, res) in enumerate(blocks)], axis=1)

    def replicate_observations(self, observed: TrajectorySample, candidate: Candidate | None, value,
                               n_sets: int, seed: int) -> list[TrajectorySample]:
        """``n_sets`` recording sets simulated like ``observed`` with the candidate at ``value``.

        As many boulders as were recorded, the same kinds of records (stop points, line records,
        speeds); a roughness candidate draws each set on a new random-field realisation (seeds
        :data:`GOF_ROUGHNESS_SEED` + j), since the recordings' own realisation is not one of the
        ensemble's. Not cached (about 0.04 s per set of 300 boulders).
        """
        n = observed.n_released if observed.has_stops else int(observed.lines["line"].value_counts().max())
        rough = _is_ensemble(candidate)
        out = []
        for j in range(int(n_sets)):
            extra = {"roughness_seed": GOF_ROUGHNESS_SEED + j} if rough else {}
            s = self._sample(self._run(candidate, value, int(seed) + j, extra, n=max(n, 1)))
            stops = s.stops if observed.has_stops else s.stops.iloc[:0]
            lines = s.lines if len(observed.lines) else s.lines.iloc[:0]
            if len(lines) and not observed.has_speed:
                lines = lines.assign(speed=np.nan)
            if len(lines) and not observed.has_crossings:
                lines = lines.assign(x=np.nan, y=np.nan)
            if not observed.has_releases:
                stops, lines = stops.drop(columns="release", errors="ignore"), lines.drop(columns="release", errors="ignore")
            out.append(TrajectorySample(stops.reset_index(drop=True), lines.reset_index(drop=True),
                                        s.n_released if observed.has_stops else 0))
        return out

    def resample(self, observed: TrajectorySample, rng) -> TrajectorySample:
        """Bootstrap resample: stop points and line records, each with replacement (an ensemble: per part)."""
        if observed.parts:
            parts = tuple(self.resample(p, rng) for p in observed.parts)
            return TrajectorySample(pd.concat([p.stops for p in parts], ignore_index=True),
                                    pd.concat([p.lines for p in parts], ignore_index=True),
                                    sum(p.n_released for p in parts), parts=parts)
        st, li = observed.stops, observed.lines
        st = st.iloc[rng.integers(0, len(st), len(st))].reset_index(drop=True) if len(st) else st
        li = li.iloc[rng.integers(0, len(li), len(li))].reset_index(drop=True) if len(li) else li
        return TrajectorySample(st, li, observed.n_released)

    def sl(self, xy):
        """Distance along (s) and across (l) the slope [m] of points ``xy``."""
        self._ensure_axis()
        return self._sl(xy)


def _is_ensemble(candidate: Candidate | None) -> bool:
    """Whether the candidate is simulated as an ensemble over random-field realisations (terrain roughness)."""
    return candidate is not None and candidate.mechanism == "terrain_roughness"


def _block_log_likelihood(obs: np.ndarray, sims: list, draws: int, seed: int, resolution=None) -> np.ndarray:
    """Pointwise log predictive density (draws, n_obs) of one block of recordings under one sample:
    bootstrap draws of its KDE (:func:`rockpipe.diagnose.fit.kde_log_likelihood`)."""
    from .fit import kde_log_likelihood
    sims = [s for s in sims if len(s)]
    return kde_log_likelihood(obs, np.concatenate(sims) if sims else np.zeros((0, obs.shape[1])), draws,
                              seed=seed, resolution=resolution)


def realisation_log_densities(obs: np.ndarray, sims: list, resolution=None, shift: bool = False) -> np.ndarray:
    """Log density (realisations, n_obs) of each recording under each realisation's KDE.

    A realisation without any record in this block gets the broad component only
    (:func:`rockpipe.diagnose.fit.kde_log_likelihood` with an empty sample).

    ``shift``: each realisation's KDE is moved by the recordings' leave-one-out mean shift from it
    (:func:`realisation_shifts`), the random effect of a realisation the ensemble does not hold.
    """
    from .fit import kde_log_likelihood
    k = obs.shape[1]
    d = realisation_shifts(obs, sims) if shift else np.zeros((len(sims),) + obs.shape)
    return np.array([kde_log_likelihood(obs - d[r], s if len(s) else np.zeros((0, k)), 1, bootstrap=False,
                                        resolution=resolution)[0] for r, s in enumerate(sims)])


def realisation_shifts(obs: np.ndarray, sims: list) -> np.ndarray:
    """Leave-one-out shift (realisations, n_obs, k) of each realisation towards the recordings [units].

    A random field of the recordings' own amplitude displaces the whole cloud of their values (a
    gully or a mound deflects most boulders alike) by an amount that differs from one realisation
    to the next, and sixteen realisations hold few of the displacements a new one can make. The
    ensemble's realisations are each taken as a pattern plus a random mean shift: for recording
    ``i`` and realisation ``r`` the shift is the empirical-Bayes estimate from the *other* recordings,
    ``d = k (mean(y_-i) - mu_r)`` with ``k = tau^2 / (tau^2 + s_obs^2 + s_mc^2)`` per dimension:
    ``tau^2`` the between-realisation variance of the means beyond their Monte Carlo error
    ``s_mc^2``, ``s_obs^2`` the sampling variance of the recordings' mean. ``k`` is 0 where the
    realisations agree (no freedom where the ensemble has none) and the estimate never uses
    recording ``i``, so the score stays a leave-one-out predictive.
    """
    n, k = obs.shape
    out = np.zeros((len(sims), n, k))
    # non-finite simulated rows (kde_log_likelihood drops them too) must not make every shift NaN
    sims = [np.asarray(s, float).reshape(-1, k) for s in sims]
    sims = [s[np.isfinite(s).all(1)] for s in sims]
    ok = [j for j, s in enumerate(sims) if len(s) >= 2]
    if n < 3 or len(ok) < 3:
        return out
    mu = np.array([sims[j].mean(0) for j in ok])
    mc = np.mean([sims[j].var(0, ddof=1) / len(sims[j]) for j in ok], axis=0)
    tau2 = np.maximum(mu.var(0, ddof=1) - mc, 0.0)
    s_obs = obs.var(0, ddof=1) / (n - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        gain = np.where(tau2 > 0, tau2 / (tau2 + s_obs + mc), 0.0)
    loo_mean = (obs.sum(0)[None, :] - obs) / (n - 1)
    for r, j in enumerate(ok):
        out[j] = gain * (loo_mean - mu[r])
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def ensemble_loo_density(L: np.ndarray) -> np.ndarray:
    """Exact leave-one-out log predictive density [log 1/units] of every recording under an ensemble.

    The recordings come from one unknown realisation ``r`` of the ensemble (uniform prior), so the
    predictive of recording ``i`` given the others is ``p(y_i | y_-i) = sum_r w_r p_r(y_i)`` with
    ``w_r ~ prod_{j != i} p_r(y_j)``. With finitely many realisations the sum is exact: no
    importance sampling is needed.

    Parameters
    ----------
    L : ndarray (realisations, n_obs)
        ``log p_r(y_i)``.

    Examples
    --------
    >>> import numpy as np
    >>> L = np.log([[0.5, 0.5, 0.5], [0.1, 0.1, 0.1]])
    >>> np.round(np.exp(ensemble_loo_density(L)), 3)     # the first realisation predicts the others
    array([0.485, 0.485, 0.485])
    """
    from scipy.special import logsumexp
    lw = L.sum(1)[:, None] - L
    lw = lw - logsumexp(lw, axis=0)
    return logsumexp(lw + L, axis=0)


def _dispersion(a: np.ndarray) -> np.ndarray:
    """Absolute deviations from the sample's own median [unit of ``a``] (empty stays empty)."""
    a = np.asarray(a, float)
    return np.abs(a - np.median(a)) if len(a) else a


def tilted_dem(dem, tilt_deg: float, axis):
    """DEM tilted sideways by ``tilt_deg`` [deg] across the downslope ``axis`` (a side-slope bias).

    Out of the catalogue on purpose: the blind benchmark uses it to check that a mismatch no
    catalogued mechanism produces is reported as unexplained.
    """
    from rockpipe.trajectory.grid import Raster
    if dem is None:
        raise InputError("terrain.path", "a mesh", "a DEM for the side-slope benchmark effect")
    xc, yc = dem.spec.centres()
    X, Y = np.meshgrid(xc, yc)
    v = np.array([-axis[1], axis[0]])
    across = X * v[0] + Y * v[1]
    return Raster(dem.data + np.tan(np.radians(tilt_deg)) * (across - across.mean()), dem.spec, crs=dem.crs)

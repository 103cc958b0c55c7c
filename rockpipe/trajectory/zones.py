"""Soil zones and release definitions."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rockpipe.errors import InputError

from .grid import Raster
from .terrain import TriSurface


@dataclass(frozen=True)
class SoilParams:
    """Soil of a zone.

    Parameters
    ----------
    mean_radius : float
        Mean grain radius R_m [m].
    grain_shape : str
        Grain shape key of the bounce law (``"disc"``, ``"clump"``, ...).
    extra : dict
        Any other per-zone value (kept, not used by the engine).
    """

    mean_radius: float
    grain_shape: str = "disc"
    extra: dict = field(default_factory=dict)


class Zones:
    """Map from points to soils: a raster of zone ids plus a table of soils.

    Parameters
    ----------
    raster : Raster or None
        Zone ids per cell (NaN = none); ``None`` for a single zone.
    soils : dict
        ``{zone_id: SoilParams}``.
    default : int, optional
        Zone used outside the raster or on NaN/unknown ids; default the smallest id.
    """

    def __init__(self, raster: Raster | None, soils: dict, default: int | None = None):
        if not soils:
            raise InputError("soils", soils, "at least one zone")
        self.raster = raster
        self.ids = np.array(sorted(soils), dtype=np.int64)
        self.soils = [soils[k] for k in self.ids]
        self.default = int(self.ids[0] if default is None else default)
        if self.default not in soils:
            raise InputError("default zone", default, f"one of {list(self.ids)}")
        self.default_index = int(np.searchsorted(self.ids, self.default))
        #: R_m per zone index [m] and grain shape per zone index.
        self.mean_radius = np.array([s.mean_radius for s in self.soils], float)
        self.grain_shape = np.array([s.grain_shape for s in self.soils], dtype=object)
        if raster is not None:
            vals = raster.data[np.isfinite(raster.data)].astype(np.int64)
            unknown = np.setdiff1d(np.unique(vals), self.ids)
            if unknown.size:
                raise InputError("zone ids of the raster", unknown.tolist(), f"ids in the soil table {list(self.ids)}")

    @classmethod
    def uniform(cls, soil: SoilParams) -> "Zones":
        """A single zone everywhere."""
        return cls(None, {0: soil})

    def zone_index(self, x, y) -> np.ndarray:
        """Index into the soil table (not the id) of the zone at points ``(x, y)`` [m]."""
        x = np.asarray(x, float)
        if self.raster is None:
            return np.full(x.shape, self.default_index, dtype=np.int64)
        v = self.raster.sample(x, y, fill=np.nan)
        ok = np.isfinite(v)
        idx = np.full(x.shape, self.default_index, dtype=np.int64)
        idx[ok] = np.searchsorted(self.ids, v[ok].astype(np.int64))
        return idx


@dataclass
class Release:
    """Where and how boulders start.

    Parameters
    ----------
    points : ndarray, shape (k, 2), optional
        Release points (x, y) [m]; each boulder picks one uniformly.
    polygons : list of ndarray (m_i, 2), optional
        Release areas (x, y) [m]; boulders start uniformly inside their union
        (area-weighted), instead of ``points``.
    volume : tuple
        Boulder volume distribution [m^3]: ``("fixed", V)``,
        ``("normal", mean, sd)`` (truncated at ``volume_min``),
        ``("lognormal", mean, sd)`` (of the volume itself), ``("uniform", lo, hi)``.
    density : float
        Rock density [kg/m^3].
    velocity : array_like, shape (3,)
        Initial velocity [m/s].
    velocity_sd : float
        Standard deviation of an isotropic Gaussian perturbation of the initial velocity [m/s].
    fall_height : float
        Free-fall height: the centre starts this far above the terrain [m].
    volume_min : float
        Lower bound of the volume [m^3].
    """

    points: np.ndarray | None = None
    polygons: list | None = None
    volume: tuple = ("fixed", 1.0)
    density: float = 2650.0
    velocity: tuple = (0.0, 0.0, 0.0)
    velocity_sd: float = 0.0
    fall_height: float = 0.0
    volume_min: float = 1e-3

    def sample_volumes(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Volumes [m^3] of ``n`` boulders."""
        kind, *p = self.volume
        if kind == "fixed":
            v = np.full(n, float(p[0]))
        elif kind == "normal":
            v = rng.normal(p[0], p[1], n)
            bad = v < self.volume_min
            while bad.any():                                    # truncated normal by rejection
                v[bad] = rng.normal(p[0], p[1], bad.sum())
                bad = v < self.volume_min
        elif kind == "lognormal":
            s2 = np.log(1 + (p[1] / p[0]) ** 2)
            v = rng.lognormal(np.log(p[0]) - 0.5 * s2, np.sqrt(s2), n)
        elif kind == "uniform":
            v = rng.uniform(p[0], p[1], n)
        else:
            raise InputError("release volume", self.volume, "fixed, normal, lognormal or uniform")
        return np.maximum(v, self.volume_min)

    def sample_xy(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Release points (x, y) [m] of ``n`` boulders."""
        if self.polygons:
            from matplotlib.path import Path as MPath
            polys = [np.asarray(p, float) for p in self.polygons]
            areas = np.array([0.5 * abs(np.dot(p[:, 0], np.roll(p[:, 1], 1)) - np.dot(p[:, 1], np.roll(p[:, 0], 1)))
                              for p in polys])
            which = rng.choice(len(polys), n, p=areas / areas.sum())
            out = np.empty((n, 2))
            for k, poly in enumerate(polys):
                idx = np.nonzero(which == k)[0]
                path = MPath(poly)
                lo, hi = poly.min(0), poly.max(0)
                got = 0
                while got < idx.size:
                    cand = rng.uniform(lo, hi, (2 * (idx.size - got) + 8, 2))
                    cand = cand[path.contains_points(cand)][: idx.size - got]
                    out[idx[got:got + len(cand)]] = cand
                    got += len(cand)
            return out
        if self.points is None:
            raise InputError("release", "no points and no polygons", "points or polygons")
        pts = np.atleast_2d(np.asarray(self.points, float))
        return pts[rng.integers(0, len(pts), n)]

    def initial_state(self, surf: TriSurface, n: int, rng: np.random.Generator):
        """Positions [m], velocities [m/s], radii [m] and masses [kg] of ``n`` boulders.

        The centre starts ``fall_height`` (+1 mm) above the terrain; a release
        point off the terrain gets NaN elevation (``simulate`` refuses it with an
        :class:`~rockpipe.errors.InputError` naming the release parameter and the terrain's extent).
        """
        xy = self.sample_xy(n, rng)
        vol = self.sample_volumes(n, rng)
        radius = (3.0 * vol / (4.0 * np.pi)) ** (1.0 / 3.0)
        z = surf.height_at(xy[:, 0], xy[:, 1]) + self.fall_height + 1e-3
        p = np.column_stack([xy, z])
        v = np.broadcast_to(np.asarray(self.velocity, float), (n, 3)).copy()
        if self.velocity_sd > 0:
            v += rng.normal(0.0, self.velocity_sd, (n, 3))
        return p, v, radius, self.density * vol

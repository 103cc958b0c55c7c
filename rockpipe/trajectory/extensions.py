"""Optional physics of the trajectory engine: air drag, forests, extra zone dissipation, rough terrain.

Used by the mismatch discovery (``rockpipe.diagnose``) to simulate candidate mechanisms, and by
scenarios through an ``[extensions]`` table (docs/trajectory.md). Everything is off by default:
``simulate(..., extensions=None)`` (or an empty :class:`Extensions`) gives the same bytes as
before, and costs nothing.

* :class:`AirDrag` -- quadratic drag in flight, ``F = 0.5 rho_air C_d pi R_b^2 |v| v``, applied as a
  per-flight correction: the flight stays the drag-free parabola (closed-form intersection kept) and the
  drag work along it, ``m k int |v|^3 dt`` (``k = 0.5 rho_air C_d pi R_b^2 / m`` [1/m], closed-form
  integral), is taken from the kinetic energy at its end (speed factor ``sqrt(1 - 2 k int|v|^3 dt /
  |v_end|^2)``, direction kept). Against the exact drag ODE (C_d = 1, 30 deg launch, flights of 2-3.5 s):
  speed loss 0.76 % vs 0.68 % (0.1 m^3, 10 m/s), 3.0 % vs 3.3 % (0.1 m^3, 25 m/s), 0.21 % vs 0.18 %
  (5 m^3, 10 m/s), 0.86 % vs 0.89 % (5 m^3, 25 m/s); what is left out is the shortening of the path, a
  landing-point shift of 0.03-0.1 m for 20 m flights and 0.5-1.8 m for 85 m flights.
* :class:`Forest` -- stems hit inside a polygon along the part of the path below ``tree_height``
  above the ground (flight and rolling): rate per metre of horizontal path
  ``stem_density / 1e4 * (mean_dbh + 2 R_b)``; distances between hits are exponential (a Poisson
  process), drawn from the boulder's own random stream; each hit removes ``energy_loss`` of the
  kinetic energy (velocity and spin scaled by ``sqrt(1 - energy_loss)``, direction kept).
* :class:`ZoneDissipation` -- in zone ``zone``, a fraction ``factor`` of the reflected generalized
  velocity ``(v_t, v_n, R_b omega)`` is removed at each impact (rolling onsets included), and while
  rolling the speed decays as ``(1 - factor)^t`` (a fraction ``factor`` per second of rolling).
* :func:`roughen_terrain` -- heights perturbed by a Gaussian random field.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from rockpipe.checks import check_range
from rockpipe.errors import InputError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AirDrag:
    """Quadratic air drag in flight, ``F = 0.5 rho_air C_d pi R_b^2 |v| v``.

    Parameters
    ----------
    drag_coefficient : float
        C_d [-], in (0, 2].
    air_density : float
        rho_air [kg/m^3], in (0, 2].
    """

    drag_coefficient: float
    air_density: float = 1.225

    def __post_init__(self):
        check_range("air_drag.drag_coefficient", self.drag_coefficient, 0, 2, low_open=True)
        check_range("air_drag.air_density", self.air_density, 0, 2, low_open=True, unit="kg/m^3")


@dataclass(frozen=True)
class Forest:
    """Tree impacts inside a polygon, for the part of a path below ``tree_height`` above ground.

    Parameters
    ----------
    polygon : tuple of (x, y)
        Stand outline [m] (closed implicitly), at least 3 points.
    stem_density : float
        Stems per hectare [1/ha], in (0, 1e5].
    mean_dbh : float
        Mean stem diameter [m], in (0, 5].
    tree_height : float
        Height above ground below which the path meets stems [m], in (0, 100].
    energy_loss : float
        Fraction of the kinetic energy lost per tree hit [-], in [0, 1].
    """

    polygon: tuple
    stem_density: float
    mean_dbh: float = 0.3
    tree_height: float = 15.0
    energy_loss: float = 0.5

    def __post_init__(self):
        try:
            poly = np.asarray(self.polygon, float)
        except (TypeError, ValueError):
            raise InputError("forest.polygon", self.polygon, "a sequence of (x, y) points [m]") from None
        if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
            raise InputError("forest.polygon", self.polygon, "at least 3 finite (x, y) points [m]")
        object.__setattr__(self, "polygon", tuple(map(tuple, poly.tolist())))
        check_range("forest.stem_density", self.stem_density, 0, 100_000, low_open=True, unit="stems/ha")
        check_range("forest.mean_dbh", self.mean_dbh, 0, 5, low_open=True, unit="m")
        check_range("forest.tree_height", self.tree_height, 0, 100, low_open=True, unit="m")
        check_range("forest.energy_loss", self.energy_loss, 0, 1)

    def hit_rate(self, radius):
        """Expected tree hits per metre of horizontal path [1/m] for boulders of radius ``radius`` [m]."""
        return self.stem_density / 1e4 * (self.mean_dbh + 2.0 * np.asarray(radius, float))


@dataclass(frozen=True)
class ZoneDissipation:
    """A zone that absorbs more energy than its bounce law says.

    Parameters
    ----------
    zone : int
        Zone id of the Zones raster/polygons.
    factor : float
        Fraction of the reflected velocity removed at each impact in the zone, and of the speed per
        second of rolling there [-], in [0, 1).
    """

    zone: int
    factor: float

    def __post_init__(self):
        z = self.zone
        if isinstance(z, bool) or not isinstance(z, (int, np.integer, float)) or not float(z).is_integer():
            raise InputError("zone_dissipation.zone", z, "an integer zone id")
        object.__setattr__(self, "zone", int(z))
        check_range("zone_dissipation.factor", self.factor, 0, 1, high_open=True)


@dataclass(frozen=True)
class Extensions:
    """The optional mechanisms of a run (all off by default).

    Parameters
    ----------
    air_drag : AirDrag, optional
    forests : tuple of Forest
    zone_dissipation : tuple of ZoneDissipation
        At most one per zone.
    """

    air_drag: AirDrag | None = None
    forests: tuple = ()
    zone_dissipation: tuple = ()

    def __post_init__(self):
        if self.air_drag is not None and not isinstance(self.air_drag, AirDrag):
            raise InputError("extensions.air_drag", self.air_drag, "an AirDrag or None")
        object.__setattr__(self, "forests", tuple(self.forests))
        object.__setattr__(self, "zone_dissipation", tuple(self.zone_dissipation))
        for f in self.forests:
            if not isinstance(f, Forest):
                raise InputError("extensions.forests", f, "Forest objects")
        zs = []
        for z in self.zone_dissipation:
            if not isinstance(z, ZoneDissipation):
                raise InputError("extensions.zone_dissipation", z, "ZoneDissipation objects")
            zs.append(int(z.zone))
        if len(set(zs)) != len(zs):
            raise InputError("extensions.zone_dissipation", zs, "at most one entry per zone")

    @property
    def active(self) -> bool:
        """Whether any mechanism is on."""
        return self.air_drag is not None or bool(self.forests) or any(z.factor > 0 for z in self.zone_dissipation)

    def to_dict(self) -> dict:
        """Plain JSON-able description (for the run manifest)."""
        return {"air_drag": None if self.air_drag is None else vars(self.air_drag).copy(),
                "forests": [dict(vars(f), polygon=[list(p) for p in f.polygon]) for f in self.forests],
                "zone_dissipation": [vars(z).copy() for z in self.zone_dissipation]}


def forest_index(forests, spec) -> np.ndarray:
    """Forest index per cell of grid ``spec`` (flat ``j * ncols + i``; -1 none): cell centre in the polygon.

    Later forests win on overlaps.
    """
    from .io import rasterise_polygons
    polys = [(np.asarray(f.polygon, float), []) for f in forests]
    r = rasterise_polygons(polys, np.arange(len(forests), dtype=float), spec).reshape(-1)
    out = np.full(r.shape, -1, np.int64)
    ok = np.isfinite(r)
    out[ok] = r[ok].astype(np.int64)
    return out


def gaussian_random_field(shape, spacing: float, correlation_length: float, rng) -> np.ndarray:
    """Zero-mean, unit-variance Gaussian random field on a regular grid.

    White noise filtered by a Gaussian kernel of standard deviation ``correlation_length / sqrt(2)``
    cells' worth, so that the covariance is ``exp(-r^2 / (2 l^2))`` with ``l = correlation_length``;
    scaled to unit variance exactly (the filter's sum of squared weights).

    Parameters
    ----------
    shape : tuple of int
        (nrows, ncols).
    spacing : float
        Grid spacing [m].
    correlation_length : float
        l [m].
    rng : numpy.random.Generator
    """
    from scipy.ndimage import gaussian_filter
    sig = correlation_length / math.sqrt(2.0) / spacing
    w = rng.standard_normal(shape)
    f = gaussian_filter(w, sig, mode="wrap")
    delta = np.zeros((int(8 * sig) + 3,) * 2)
    delta[delta.shape[0] // 2, delta.shape[1] // 2] = 1.0
    norm = math.sqrt((gaussian_filter(delta, sig, mode="constant") ** 2).sum())
    return f / norm


def roughen_terrain(terrain, amplitude: float, correlation_length: float, seed: int, polygon=None):
    """A copy of ``terrain`` with heights perturbed by a Gaussian random field.

    Parameters
    ----------
    terrain : Raster or TriSurface
        A DEM raster, or a triangulated surface (from a DEM or a mesh).
    amplitude : float
        Standard deviation of the perturbation [m], in [0, 100].
    correlation_length : float
        Correlation length l of the Gaussian covariance ``exp(-r^2 / (2 l^2))`` [m], > 0.
    seed : int
        Seed of the field (same seed, same terrain).
    polygon : sequence of (x, y), optional
        Perturb only the points (cell centres, vertices) inside it [m].

    Returns
    -------
    Raster or TriSurface
        Same kind, same grid / triangles / buckets, new heights [m].
    """
    from .grid import Raster
    from .terrain import TriSurface
    check_range("amplitude", amplitude, 0, 100, unit="m")
    check_range("correlation_length", correlation_length, 0, 100_000, low_open=True, unit="m")
    check_range("seed", seed, 0, integer=True)
    if isinstance(terrain, Raster):
        xc, yc = terrain.spec.centres()
        X, Y = np.meshgrid(xc, yc)
        x, y = X.ravel(), Y.ravel()
    elif isinstance(terrain, TriSurface):
        x, y = terrain.vertices[:, 0], terrain.vertices[:, 1]
    else:
        raise InputError("terrain", type(terrain).__name__, "a Raster or a TriSurface")
    rng = np.random.default_rng(int(seed))
    # field on a regular grid over the points' bounding box, interpolated (bilinear) at the points
    h = correlation_length / 4.0
    if len(x):
        span = max(np.ptp(x), np.ptp(y))
        h = max(h, span / 2000.0)                   # bounded memory for a very fine field
    pad = 4.0 * correlation_length
    x0, y0 = float(np.min(x)) - pad, float(np.min(y)) - pad
    nx = int(math.ceil((np.ptp(x) + 2 * pad) / h)) + 2
    ny = int(math.ceil((np.ptp(y) + 2 * pad) / h)) + 2
    field_ = gaussian_random_field((ny, nx), h, correlation_length, rng)
    from scipy.interpolate import RegularGridInterpolator
    interp = RegularGridInterpolator((y0 + h * np.arange(ny), x0 + h * np.arange(nx)), field_)
    dz = amplitude * interp(np.column_stack([y, x]))
    if polygon is not None:
        from matplotlib.path import Path as MPath
        poly = np.asarray(polygon, float)
        if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
            raise InputError("polygon", polygon, "at least 3 (x, y) points [m]")
        dz = np.where(MPath(poly).contains_points(np.column_stack([x, y])), dz, 0.0)
    if isinstance(terrain, Raster):
        data = terrain.data + dz.reshape(terrain.data.shape)      # NaN (nodata) stays NaN
        return Raster(data, terrain.spec, crs=terrain.crs)
    v = terrain.vertices.copy()
    v[:, 2] = v[:, 2] + dz
    return TriSurface(v, terrain.triangles.copy(), terrain.buckets, terrain.table.copy(), crs=terrain.crs,
                      dem_spec=terrain.dem_spec)


def from_mapping(d: dict, prefix: str = "extensions") -> Extensions:
    """:class:`Extensions` from a scenario's ``[extensions]`` table (errors name the dotted key)."""
    if not isinstance(d, dict):
        raise InputError(prefix, d, "a table with air_drag, forests, zone_dissipation")
    unknown = set(d) - {"air_drag", "forests", "zone_dissipation"}
    if unknown:
        raise InputError(f"{prefix}.{sorted(unknown)[0]}", d[sorted(unknown)[0]],
                         "one of the keys air_drag, forests, zone_dissipation")

    def build(cls, t, where, keys):
        if not isinstance(t, dict):
            raise InputError(where, t, f"a table with {', '.join(keys)}")
        bad = set(t) - set(keys)
        if bad:
            k = sorted(bad)[0]
            raise InputError(f"{where}.{k}", t[k], f"one of the keys {', '.join(keys)}")
        try:
            return cls(**t)
        except InputError as exc:
            raise InputError(f"{where}.{exc.parameter.split('.')[-1]}", exc.value, exc.allowed) from None
        except TypeError as exc:
            raise InputError(where, t, f"the keys {', '.join(keys)} ({exc})") from None

    drag = None
    if "air_drag" in d:
        drag = build(AirDrag, d["air_drag"], f"{prefix}.air_drag", ("drag_coefficient", "air_density"))
    forests = []
    for k, t in enumerate(d.get("forests", [])):
        forests.append(build(Forest, t, f"{prefix}.forests[{k}]",
                             ("polygon", "stem_density", "mean_dbh", "tree_height", "energy_loss")))
    zd = []
    for k, t in enumerate(d.get("zone_dissipation", [])):
        zd.append(build(ZoneDissipation, t, f"{prefix}.zone_dissipation[{k}]", ("zone", "factor")))
    try:
        return Extensions(drag, tuple(forests), tuple(zd))
    except InputError as exc:
        raise InputError(f"{prefix}.{exc.parameter.split('.')[-1]}", exc.value, exc.allowed) from None


__all__ = ["AirDrag", "Extensions", "Forest", "ZoneDissipation", "forest_index", "from_mapping",
           "gaussian_random_field", "roughen_terrain"]

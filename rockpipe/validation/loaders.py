"""Readers of the real field recordings in ``../shared/data`` (see its README).

One small function per file format; each checks the columns it needs and
raises :class:`~rockpipe.errors.InputError` naming the file, the missing
columns and what is expected. Units are SI as published: positions [m],
velocities [m/s], masses [kg], radii and sizes [m].

Authume (Garcia et al. 2022; Bourrier et al. 2021)
--------------------------------------------------
The published files use **y as the vertical axis** (the convention of the
DEM code Rockable that produced them: the release points sit at the top,
y = 211.7 m, and the stop points near y = 160-175 m). rockpipe's terrain is
a height field over (x, y) with z up, so every Authume coordinate is mapped
``(x, y, z)_file -> (x, -z, y)`` (:func:`authume_to_local`, a rotation: the
frame stays right-handed). In that frame the STL terrain is a height field
(the xy area of its triangles is 95 % of the convex hull; the rest is the
near-vertical quarry faces).

Chant Sura (EnviDat doi 10.16904/envidat.174) and Tschamut (EnviDat doi 10.16904/envidat.34)
--------------------------------------------------------------------------------------------
Already z-up: Chant Sura in CH1903+ / LV95 (EPSG:2056), Tschamut in local
LPS coordinates (elevations shifted by -1600 m).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from rockpipe.checks import check_each, check_range
from rockpipe.errors import InputError
from rockpipe.trajectory import Raster, TriSurface, read_raster, surface_from_dem, surface_from_mesh
from rockpipe.trajectory.grid import GridSpec

log = logging.getLogger(__name__)

#: Authume zone files, their zone id and substratum (README: Blue / Gray / Red).
AUTHUME_ZONES = {1: ("Blue", "vegetated slope"), 2: ("Gray", "hard surface"), 3: ("Red", "rocky slope")}
#: Columns of ``Endpoints_P1.txt`` (space separated, no header).
AUTHUME_ENDPOINT_COLUMNS = ("x", "y", "z", "mass", "L1", "L2", "L3")
ROCKABLE_COLUMNS = ("profile", "shape", "drop_position", "orientation", "x_stop", "y_stop", "z_stop",
                    "speed_end", "speed_max", "t_end")
CONTACT_COLUMNS = ("event_id", "trajectory_id", "x_m", "y_m", "z_m", "incoming_vx_mps", "incoming_vy_mps",
                   "incoming_vz_mps", "outgoing_vx_mps", "outgoing_vy_mps", "outgoing_vz_mps", "mass_kg", "radius_m")
TRAJECTORY_COLUMNS = ("trajectory_id", "time_s", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps",
                      "omega_x_radps", "omega_y_radps", "omega_z_radps")
TSCHAMUT_RELEASE_COLUMNS = ("trajectory_id", "x_m", "y_m", "z_m", "ground_z_m", "vx_mps", "vy_mps", "vz_mps",
                            "block_id", "mass_kg", "radius_m")
TSCHAMUT_DEPOSITION_COLUMNS = ("trajectory_id", "x_m", "y_m", "z_m", "release_x_m", "release_y_m",
                               "observed_runout_m", "block_id", "mass_kg", "radius_m")


def require_file(path: str | Path, name: str) -> Path:
    """``path`` as a Path, or an InputError naming the data file ``name``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(name, str(path), "an existing file (see ../shared/data/README.md)")
    return path


def read_table(path: str | Path, name: str, columns) -> pd.DataFrame:
    """A CSV file with at least ``columns``; a clear error lists the missing ones."""
    path = require_file(path, name)
    try:
        df = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(name, str(path), f"a CSV file with columns {list(columns)} ({exc})") from None
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise InputError(f"{name} columns", sorted(df.columns), f"columns including {missing} (missing)")
    if df.empty:
        raise InputError(name, str(path), "at least one data row")
    num = [c for c in columns if c not in ("event_id", "trajectory_id", "profile", "shape")]
    bad = [c for c in num if not pd.api.types.is_numeric_dtype(df[c])]
    if bad:
        raise InputError(f"{name} columns", bad, "numeric values")
    return df


def read_numeric_columns(path: str | Path, name: str, columns) -> np.ndarray:
    """A whitespace-separated numeric file without header with exactly ``len(columns)`` columns."""
    path = require_file(path, name)
    try:
        a = np.loadtxt(path, ndmin=2)
    except ValueError as exc:
        raise InputError(name, str(path), f"numbers only, columns {list(columns)} ({exc})") from None
    if a.shape[1] != len(columns) or a.shape[0] == 0:
        raise InputError(f"{name} columns", a.shape[1], f"{len(columns)} columns: {' '.join(columns)}")
    return a


# --------------------------------------------------------------------------- Authume
def authume_to_local(p) -> np.ndarray:
    """Authume file coordinates (y up) to rockpipe's z-up frame: ``(x, y, z) -> (x, -z, y)`` [m]."""
    p = np.atleast_2d(np.asarray(p, float))
    return np.column_stack([p[:, 0], -p[:, 2], p[:, 1]])


@dataclass
class AuthumeTerrain:
    """The three Authume STL zones merged into one terrain.

    Attributes
    ----------
    surface : TriSurface
        Merged height field (z-up frame of :func:`authume_to_local`) [m].
    triangle_zone : ndarray of int
        Zone id (:data:`AUTHUME_ZONES`) of each triangle of ``surface``.
    zone_raster : Raster
        Zone id at the centre of each cell of a grid of ``zone_cell`` [m]
        (NaN where no triangle), for :class:`rockpipe.trajectory.Zones`.
    """

    surface: TriSurface
    triangle_zone: np.ndarray
    zone_raster: Raster


def read_stl_triangles(path: str | Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) [m] and triangles (m, 3) of an STL file (meshio), file coordinates."""
    import warnings

    import meshio

    path = require_file(path, name)
    try:
        with warnings.catch_warnings():          # meshio's binary-size probe overflows on ASCII files
            warnings.simplefilter("ignore", RuntimeWarning)
            m = meshio.read(path, file_format="stl")
    except Exception as exc:  # meshio raises several types
        raise InputError(name, str(path), f"an STL file meshio can read ({type(exc).__name__}: {exc})") from None
    tris = [np.asarray(c.data, np.int64) for c in m.cells if c.type == "triangle"]
    if not tris or len(m.points) == 0:
        raise InputError(name, str(path), "an STL surface with triangles")
    return np.asarray(m.points, float), np.concatenate(tris)


def read_authume_terrain(stl_dir: str | Path, zone_cell: float = 0.5) -> AuthumeTerrain:
    """Merge ``DTM_{Blue,Gray,Red}_zone.stl`` into one terrain with a zone per triangle.

    Parameters
    ----------
    stl_dir : str or Path
        Folder ``authume/Geometries/STL``.
    zone_cell : float
        Cell size of the zone raster [m] (the TIN is about 0.5 m).
    """
    check_range("zone_cell", zone_cell, 0.0, low_open=True, unit="m")
    verts, tris, zone = [], [], []
    off = 0
    for zid, (colour, _) in AUTHUME_ZONES.items():
        v, t = read_stl_triangles(Path(stl_dir) / f"DTM_{colour}_zone.stl", f"authume {colour} zone STL")
        verts.append(authume_to_local(v))
        tris.append(t + off)
        zone.append(np.full(len(t), zid))
        off += len(v)
    v = np.concatenate(verts)
    t = np.concatenate(tris)
    zone = np.concatenate(zone)
    # the zones share their border vertices: merge duplicates (mm precision) so the surface is continuous
    uniq, inv = np.unique(np.round(v, 3), axis=0, return_inverse=True)
    t = inv.reshape(-1)[t]
    surf = surface_from_mesh(uniq, t)
    tz = _zone_of_triangles(surf.triangles, t, zone, len(uniq))
    lo, hi = uniq[:, :2].min(0), uniq[:, :2].max(0)
    spec = GridSpec(float(lo[0]), float(lo[1]), zone_cell, zone_cell,
                    int(np.ceil((hi[0] - lo[0]) / zone_cell)), int(np.ceil((hi[1] - lo[1]) / zone_cell)))
    xc, yc = spec.centres()
    X, Y = np.meshgrid(xc, yc)
    tri = surf.locate(X, Y)
    data = np.where(tri >= 0, tz[np.maximum(tri, 0)], np.nan).astype(float)
    log.info("Authume terrain: %d triangles, zones %s", surf.n_triangles,
             {k: int((tz == k).sum()) for k in AUTHUME_ZONES})
    return AuthumeTerrain(surf, tz, Raster(data, spec))


def _zone_of_triangles(kept, triangles, zone, n_vertices: int) -> np.ndarray:
    """Zone of each triangle the surface kept (it drops near-vertical ones), matched by its vertex triple."""
    def key(t):
        s = np.sort(np.asarray(t, np.int64), axis=1)
        return (s[:, 0] * n_vertices + s[:, 1]) * n_vertices + s[:, 2]
    k_all, k_kept = key(triangles), key(kept)
    order = np.argsort(k_all, kind="stable")
    pos = np.clip(np.searchsorted(k_all[order], k_kept), 0, len(order) - 1)
    found = k_all[order][pos] == k_kept
    if not found.all():
        raise InputError("authume terrain", f"{(~found).sum()} triangles without a zone", "every triangle in a zone")
    return zone[order][pos]


def read_authume_endpoints(path: str | Path) -> pd.DataFrame:
    """Measured stop points (``Endpoints_P1.txt``) in the z-up frame.

    Returns
    -------
    DataFrame
        x, y, z [m] (local z-up frame), mass [kg], L1 >= L2 >= L3 [m] (bounding box).
    """
    a = read_numeric_columns(path, "authume endpoints", AUTHUME_ENDPOINT_COLUMNS)
    p = authume_to_local(a[:, :3])
    df = pd.DataFrame({"x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "mass": a[:, 3],
                       "L1": a[:, 4], "L2": a[:, 5], "L3": a[:, 6]})
    # item i of the error is the i-th data line of the file (from 0)
    for col, unit in (("mass", "kg"), ("L1", "m"), ("L2", "m"), ("L3", "m")):
        check_each(f"authume endpoints {col}", df[col].to_numpy(), 0.0, low_open=True, unit=unit)
    if not ((df.L1 >= df.L2) & (df.L2 >= df.L3)).all():
        raise InputError("authume endpoints L1, L2, L3", "unsorted bounding box", "L1 >= L2 >= L3 [m]")
    return df


def read_authume_positions(path: str | Path) -> np.ndarray:
    """Release positions (``positions_P*.xyz``) in the z-up frame, shape (k, 3) [m]."""
    return authume_to_local(read_numeric_columns(path, "authume drop positions", ("x", "y", "z")))


def read_authume_orientations(path: str | Path) -> np.ndarray:
    """Initial orientations (q0 q1 q2 q3), unit quaternions, shape (64, 4) [-]."""
    path = require_file(path, "authume orientations")
    df = pd.read_csv(path, sep=r"\s+")
    if list(df.columns) != ["q0", "q1", "q2", "q3"]:
        raise InputError("authume orientations columns", list(df.columns), "q0 q1 q2 q3")
    q = df.to_numpy(float)
    if not np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6):
        raise InputError("authume orientations", "non-unit quaternions", "unit quaternions")
    return q


def read_rockable_endpoints(path: str | Path, profile: str | None = "P1") -> pd.DataFrame:
    """Rockable's simulated stop points, z-up frame (columns x, y, z [m] added).

    Parameters
    ----------
    profile : str, optional
        Keep one profile (``"P1"`` or ``"P2"``); None keeps both.
    """
    df = read_table(path, "rockable endpoints", ROCKABLE_COLUMNS)
    if profile is not None:
        if profile not in set(df["profile"]):
            raise InputError("profile", profile, f"one of {sorted(set(df['profile']))}")
        df = df[df["profile"] == profile].reset_index(drop=True)
    p = authume_to_local(df[["x_stop", "y_stop", "z_stop"]].to_numpy(float))
    return df.assign(x=p[:, 0], y=p[:, 1], z=p[:, 2])


# --------------------------------------------------------------------------- Chant Sura
def read_contact_events(path: str | Path) -> pd.DataFrame:
    """Contact events (``observed_contact_events*.csv``): position [m], in/out velocity [m/s], mass [kg], radius [m]."""
    df = read_table(path, "chant sura contact events", CONTACT_COLUMNS)
    for col, unit in (("mass_kg", "kg"), ("radius_m", "m")):     # item i: the i-th data row (from 0)
        check_each(f"chant sura contact events {col}", df[col].to_numpy(), 0.0, low_open=True, unit=unit)
    return df


def read_trajectories(path: str | Path) -> pd.DataFrame:
    """Reconstructed trajectories (``observed_trajectories*.csv``), time [s], SI units."""
    return read_table(path, "chant sura trajectories", TRAJECTORY_COLUMNS)


def read_crop(path: str | Path, crs: str = "EPSG:2056") -> Raster:
    """The 5 cm ESRI ASCII terrain crop (CH1903+ / LV95), NODATA -> NaN."""
    require_file(path, "chant sura terrain crop")
    return read_raster(path, crs=crs, name="chant sura terrain crop")


def plane_normal(dem: Raster, x: float, y: float, radius: float) -> tuple[np.ndarray, int]:
    """Upward unit normal of the least-squares plane of the DEM cells within ``radius`` of (x, y).

    The local terrain frame of an impact: fitting over the boulder's
    footprint (its radius [m]) rather than one 5 cm cell avoids taking the
    normal of a single pebble.

    Returns
    -------
    normal : ndarray (3,)
        Upward unit normal [-].
    n_cells : int
        Number of DEM cells used.
    """
    xc, yc = dem.spec.centres()
    X, Y = np.meshgrid(xc, yc)
    sel = (np.hypot(X - x, Y - y) <= radius) & np.isfinite(dem.data)
    if sel.sum() < 3:
        raise InputError("contact position", (x, y), "a point with >= 3 valid DEM cells within the boulder radius")
    A = np.column_stack([X[sel] - x, Y[sel] - y, np.ones(sel.sum())])
    (a, b, _), *_ = np.linalg.lstsq(A, dem.data[sel], rcond=None)
    n = np.array([-a, -b, 1.0])
    return n / np.linalg.norm(n), int(sel.sum())


# --------------------------------------------------------------------------- Tschamut
def read_tschamut_releases(path: str | Path) -> pd.DataFrame:
    """Release points (``calibration_release_points.csv``): position [m], velocity [m/s], mass [kg], radius [m]."""
    return read_table(path, "tschamut release points", TSCHAMUT_RELEASE_COLUMNS)


def read_tschamut_deposition(path: str | Path) -> pd.DataFrame:
    """Observed deposition points (``calibration_observed_deposition.csv``) and horizontal runout [m]."""
    return read_table(path, "tschamut deposition", TSCHAMUT_DEPOSITION_COLUMNS)


def read_tschamut_terrain(path: str | Path) -> TriSurface:
    """The 5 m proxy terrain (ESRI ASCII, local LPS coordinates) as a triangulated surface."""
    require_file(path, "tschamut terrain")
    return surface_from_dem(read_raster(path, name="tschamut terrain"))

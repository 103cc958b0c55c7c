"""Exact ballistic flight and its first intersection with a :class:`TriSurface`.

Between impacts the boulder centre follows the parabola
``p(t) = p0 + v0 t - (g/2) t^2 e_z``. Its xy projection is a straight
line, so the buckets it crosses are enumerated exactly by a 2D grid walk
(Amanatides-Woo DDA, boundary times recomputed from the integer index to
avoid drift). In each bucket, each listed triangle ``z = a x + b y + c``
gives the quadratic ``-(g/2) t^2 + B t + C = 0`` with
``B = v0z - a v0x - b v0y`` and ``C = z0 - a x0 - b y0 - c``; its larger
root is the downward crossing. A root counts when it lies in the bucket's
time interval and its point lies in the triangle. The first bucket with a
valid root gives the first impact; no time step is involved, so thin
ridges cannot be tunnelled through.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .terrain import TriSurface

#: Gravitational acceleration [m/s^2].
G = 9.81
#: Time tolerance of the bucket interval test [s].
T_TOL = 1e-9
#: Depth below the lowest vertex at which a flight is declared off the terrain [m].
FLOOR_MARGIN = 1.0


def position(p0, v0, t, g: float = G) -> np.ndarray:
    """Position on the parabola [m] at flight time ``t`` [s] (``p0`` [m], ``v0`` [m/s] shape (..., 3))."""
    t = np.asarray(t, float)[..., None]
    p = p0 + v0 * t
    p[..., 2] -= 0.5 * g * t[..., 0] ** 2
    return p


def velocity(v0, t, g: float = G) -> np.ndarray:
    """Velocity [m/s] at flight time ``t`` [s]."""
    v = np.array(v0, float, copy=True)
    v[..., 2] -= g * np.asarray(t, float)
    return v


def downward_root(B, C, g: float = G) -> np.ndarray:
    """Larger root [s] of ``-(g/2) t^2 + B t + C = 0`` (NaN if none), numerically stable.

    Parameters
    ----------
    B : array_like
        Vertical velocity relative to the plane [m/s].
    C : array_like
        Height above the plane at t = 0 [m].
    """
    B = np.asarray(B, float)
    C = np.asarray(C, float)
    D = B * B + 2.0 * g * C
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.sqrt(D)
        t = np.where(B >= 0, (B + s) / g, 2.0 * C / (s - B))
    return np.where(D >= 0, t, np.nan)


def floor_time(p0, v0, z_floor: float, g: float = G) -> np.ndarray:
    """Time [s] at which the parabola reaches elevation ``z_floor`` [m] going down."""
    return downward_root(v0[..., 2], p0[..., 2] - z_floor, g)


@dataclass
class Walk:
    """Grid-walk state of a batch of flights (all arrays of length n).

    Attributes
    ----------
    i, j : ndarray of int
        Current bucket [-].
    ta : ndarray
        Flight time at which the current bucket is entered [s].
    t_floor : ndarray
        Flight time at which the parabola passes below the terrain floor [s].
    """

    i: np.ndarray
    j: np.ndarray
    ta: np.ndarray
    t_floor: np.ndarray


def start_walk(surf: TriSurface, p0, v0, g: float = G) -> tuple[Walk, np.ndarray]:
    """Initial walk state of flights starting at ``p0`` [m] with ``v0`` [m/s].

    Returns
    -------
    Walk
    on_grid : ndarray of bool
        False where the start point is outside the bucket grid.
    """
    i, j, on = surf.buckets.index(p0[:, 0], p0[:, 1])
    t_floor = floor_time(p0, v0, surf.z_min - FLOOR_MARGIN, g)
    t_floor = np.where(np.isfinite(t_floor), t_floor, 0.0)
    return Walk(i, j, np.zeros(len(p0)), t_floor), on


def exit_times(surf: TriSurface, walk: Walk, p0, v0) -> np.ndarray:
    """Flight time [s] at which each flight leaves its current bucket (or its floor time)."""
    b = surf.buckets
    vx, vy = v0[:, 0], v0[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(vx > 0, (b.x0 + (walk.i + 1) * b.dx - p0[:, 0]) / vx,
                      np.where(vx < 0, (b.x0 + walk.i * b.dx - p0[:, 0]) / vx, np.inf))
        ty = np.where(vy > 0, (b.y0 + (walk.j + 1) * b.dy - p0[:, 1]) / vy,
                      np.where(vy < 0, (b.y0 + walk.j * b.dy - p0[:, 1]) / vy, np.inf))
    return tx, ty


def bucket_hits(surf: TriSurface, walk: Walk, p0, v0, tb, g: float = G):
    """First valid triangle root of each flight inside its current bucket.

    Parameters
    ----------
    surf : TriSurface
    walk : Walk
    p0, v0 : ndarray, shape (n, 3)
        Launch position [m] and velocity [m/s].
    tb : ndarray
        Exit time of the current bucket [s].

    Returns
    -------
    t_hit : ndarray
        Impact time [s], ``inf`` if no impact in this bucket.
    tri : ndarray of int
        Impacted triangle, -1 if none.
    """
    bk = walk.j * surf.buckets.ncols + walk.i
    tris = surf.table[bk]                                        # (n, K)
    pl = surf._plane_s[tris]                                     # (n, K, 3)
    x0, y0, z0 = p0[:, 0:1], p0[:, 1:2], p0[:, 2:3]
    vx, vy, vz = v0[:, 0:1], v0[:, 1:2], v0[:, 2:3]
    B = vz - pl[..., 0] * vx - pl[..., 1] * vy
    C = z0 - pl[..., 0] * x0 - pl[..., 1] * y0 - pl[..., 2]
    t = downward_root(B, C, g)
    ok = (tris >= 0) & (t >= walk.ta[:, None] - T_TOL) & (t <= tb[:, None] + T_TOL) & (t >= 0)
    ok &= surf.inside(tris, x0 + vx * np.nan_to_num(t), y0 + vy * np.nan_to_num(t))
    t = np.where(ok, t, np.inf)
    k = np.argmin(t, axis=1)
    t_hit = t[np.arange(len(t)), k]
    tri = np.where(np.isfinite(t_hit), tris[np.arange(len(t)), k], -1)
    return t_hit, tri


def first_impact(surf: TriSurface, p0, v0, g: float = G, max_steps: int = 1_000_000):
    """First intersection of ballistic flights with the surface (vectorised over flights).

    Parameters
    ----------
    surf : TriSurface
        Terrain.
    p0 : array_like, shape (n, 3) or (3,)
        Launch positions [m] (above the surface).
    v0 : array_like, shape (n, 3) or (3,)
        Launch velocities [m/s].
    g : float
        Gravity [m/s^2].
    max_steps : int
        Safety limit on the number of buckets walked.

    Returns
    -------
    t : ndarray
        Impact time [s]; NaN when the flight leaves the terrain.
    tri : ndarray of int
        Impacted triangle; -1 when the flight leaves the terrain.
    """
    p0 = np.atleast_2d(np.asarray(p0, float))
    v0 = np.atleast_2d(np.asarray(v0, float))
    n = len(p0)
    walk, on = start_walk(surf, p0, v0, g)
    t_out = np.full(n, np.nan)
    tri_out = np.full(n, -1, dtype=np.int64)
    active = np.nonzero(on)[0]
    steps = 0
    while active.size and steps < max_steps:
        steps += 1
        sub = Walk(walk.i[active], walk.j[active], walk.ta[active], walk.t_floor[active])
        t_hit, tri, done_left, _ = walk_one_step(surf, sub, p0[active], v0[active], g)
        hit = np.isfinite(t_hit)
        t_out[active[hit]] = t_hit[hit]
        tri_out[active[hit]] = tri[hit]
        walk.i[active], walk.j[active], walk.ta[active] = sub.i, sub.j, sub.ta
        active = active[~hit & ~done_left]
    return t_out, tri_out


def walk_one_step(surf: TriSurface, walk: Walk, p0, v0, g: float = G):
    """Test the current bucket of each flight, then advance those that did not hit.

    The ``walk`` arrays are updated in place for flights that move on.

    Returns
    -------
    t_hit : ndarray
        Impact time in the bucket [s] (``inf`` if none).
    tri : ndarray of int
        Impacted triangle (-1 if none).
    left : ndarray of bool
        Flights that left the grid or passed below the terrain floor.
    segment : tuple of ndarray
        ``(bucket, ta, te)``: the bucket tested and the flight-time interval
        [s] spent in it (``te`` = impact time when there is one).
    """
    tx, ty = exit_times(surf, walk, p0, v0)
    tb = np.minimum(np.minimum(tx, ty), walk.t_floor)
    t_hit, tri = bucket_hits(surf, walk, p0, v0, tb, g)
    segment = (walk.j * surf.buckets.ncols + walk.i, walk.ta.copy(), np.minimum(tb, t_hit))
    move = ~np.isfinite(t_hit)
    below = move & (walk.t_floor <= np.minimum(tx, ty))
    move &= ~below
    sx = move & (tx <= ty)
    sy = move & ~(tx <= ty)
    walk.i = walk.i + np.where(sx, np.sign(v0[:, 0]).astype(np.int64), 0)
    walk.j = walk.j + np.where(sy, np.sign(v0[:, 1]).astype(np.int64), 0)
    walk.ta = np.where(sx, tx, np.where(sy, ty, walk.ta))
    b = surf.buckets
    off = move & ((walk.i < 0) | (walk.i >= b.ncols) | (walk.j < 0) | (walk.j >= b.nrows))
    return t_hit, tri, below | off, segment

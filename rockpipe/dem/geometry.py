"""Geometry of 2D grain assemblies: clumps, surface profile, porosity.

Pure array functions, lengths in metres.
"""

from __future__ import annotations

import math

import numpy as np


def clump_discs(equivalent_radius: float, aspect_ratio: float) -> tuple[np.ndarray, float]:
    """Discs of a nearly rectangular clump, in the clump's own frame.

    The clump is a rectangle of length L and width w with rounded ends,
    L/w = ``aspect_ratio``, drawn as a row of overlapping discs of
    diameter w whose centres are at most w/2 apart along the long axis
    (paper Figure 1), scaled so that the union of its discs has the area
    pi R_eq^2 of a disc of the equivalent radius.

    Returns
    -------
    discs : ndarray, shape (n, 3)
        (x, y, r) of each disc [m], centred on the clump's centre, long
        axis along x.
    area : float
        Area of the union of the discs [m^2], used to give the clump the
        mass rho * area.

    Examples
    --------
    >>> discs, area = clump_discs(0.3, 1.0)
    >>> discs.shape, round(area / (math.pi * 0.3**2), 3)
    ((1, 3), 1.0)
    """
    width = math.sqrt(math.pi * equivalent_radius ** 2 / aspect_ratio)
    length = aspect_ratio * width
    span = length - width  # distance between the first and last centres
    n = 1 if span <= 1e-12 else int(math.ceil(span / (0.5 * width))) + 1
    xs = np.linspace(-span / 2.0, span / 2.0, n) if n > 1 else np.zeros(1)
    r = width / 2.0
    discs = np.column_stack([xs, np.zeros(n), np.full(n, r)])
    area = math.pi * r * r
    if n > 1:
        # Union area, exactly: n discs minus the n-1 lenses shared by neighbours.
        d = span / (n - 1)
        lens = 2 * r * r * math.acos(d / (2 * r)) - 0.5 * d * math.sqrt(4 * r * r - d * d)
        area = n * math.pi * r * r - (n - 1) * lens
    target = math.pi * equivalent_radius ** 2
    discs *= math.sqrt(target / area)  # the scallops would otherwise make it light
    return discs, target


def surface_height(x, atoms_x, atoms_y, atoms_r):
    """Height of the top of the grains above ``x`` [m]; -inf where none.

    Examples
    --------
    >>> float(surface_height(0.0, np.array([0.0]), np.array([1.0]), np.array([0.5])))
    1.5
    """
    x = np.atleast_1d(np.asarray(x, dtype=float))
    dx = x[:, None] - np.asarray(atoms_x)[None, :]
    r = np.asarray(atoms_r)[None, :]
    inside = np.abs(dx) < r
    tops = np.where(inside, np.asarray(atoms_y)[None, :] + np.sqrt(np.clip(r * r - dx * dx, 0, None)), -np.inf)
    out = tops.max(axis=1)
    return out if out.size > 1 else out[0]


def area_fraction(atoms_x, atoms_y, atoms_r, window, resolution):
    """Fraction of ``window`` = (x0, x1, y0, y1) covered by discs.

    Computed on a regular raster of cell size ``resolution`` [m], cell
    centres tested against every disc that overlaps their bounding box;
    overlapping discs (clumps) are counted once.
    """
    x0, x1, y0, y1 = window
    nx = max(1, int(round((x1 - x0) / resolution)))
    ny = max(1, int(round((y1 - y0) / resolution)))
    xs = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx
    ys = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny
    covered = np.zeros((ny, nx), dtype=bool)
    for cx, cy, r in zip(atoms_x, atoms_y, atoms_r):
        i0, i1 = np.searchsorted(xs, [cx - r, cx + r])
        j0, j1 = np.searchsorted(ys, [cy - r, cy + r])
        if i0 >= i1 or j0 >= j1:
            continue
        gx, gy = np.meshgrid(xs[i0:i1] - cx, ys[j0:j1] - cy)
        covered[j0:j1, i0:i1] |= gx * gx + gy * gy <= r * r
    return float(covered.mean())


def porosity_2d(atoms_x, atoms_y, atoms_r, window, resolution):
    """2D porosity of ``window``: 1 - covered area fraction [-]."""
    return 1.0 - area_fraction(atoms_x, atoms_y, atoms_r, window, resolution)


def first_contact_distance(origin, direction, atoms_x, atoms_y, atoms_r, radius):
    """Distance along a ray at which a disc of ``radius`` first touches a grain.

    The boulder's centre moves from ``origin`` along the unit vector
    ``direction``; it touches grain i when its centre is at distance
    r_i + radius from the grain's centre (ray against inflated circles).
    Returns ``inf`` when the path touches nothing.
    """
    ox, oy = origin
    ux, uy = direction
    px = np.asarray(atoms_x) - ox
    py = np.asarray(atoms_y) - oy
    reach = np.asarray(atoms_r) + radius
    b = px * ux + py * uy
    c = px * px + py * py - reach * reach
    disc = b * b - c
    hit = disc >= 0
    t = np.where(hit, b - np.sqrt(np.where(hit, disc, 0.0)), np.inf)
    t = np.where(t >= 0, t, np.where(c < 0, 0.0, np.inf))  # c < 0: already overlapping
    return float(t.min()) if t.size else math.inf

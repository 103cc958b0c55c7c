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


def plate_inertia(discs_x, discs_y, discs_r, density, thickness=1.0, cells=400):
    """Mass, centre and inertia tensor of a plate shaped as a union of discs.

    The clump is a slab of uniform ``density`` [kg/m^3] and ``thickness``
    [m] whose outline is the union of the discs, integrated on a raster of
    ``cells`` cells along its longer side (overlaps counted once). This is
    the inertia a 2D clump should have; LAMMPS' rigid bodies would
    otherwise sum 2/5 m r^2 per constituent sphere (measured: -8.6 % on a
    three-disc clump).

    Returns
    -------
    mass : float
        [kg]
    centre : tuple of float
        (x, y) [m].
    inertia : tuple of float
        (Ixx, Iyy, Izz, Ixy, Ixz, Iyz) about the centre [kg m^2], with
        LAMMPS' sign convention for products (Ixy = -sum m x y).

    Examples
    --------
    >>> m, c, i = plate_inertia([0.0], [0.0], [0.3], 2650.0)
    >>> round(i[2] / (0.5 * m * 0.3 ** 2), 3)   # a disc: m r^2 / 2
    1.0
    """
    x = np.asarray(discs_x, dtype=float)
    y = np.asarray(discs_y, dtype=float)
    r = np.asarray(discs_r, dtype=float)
    x0, x1 = float((x - r).min()), float((x + r).max())
    y0, y1 = float((y - r).min()), float((y + r).max())
    h = max(x1 - x0, y1 - y0) / cells
    xs = x0 + (np.arange(int(np.ceil((x1 - x0) / h))) + 0.5) * h
    ys = y0 + (np.arange(int(np.ceil((y1 - y0) / h))) + 0.5) * h
    gx, gy = np.meshgrid(xs, ys)
    inside = np.zeros(gx.shape, dtype=bool)
    for cx, cy, cr in zip(x, y, r):
        inside |= (gx - cx) ** 2 + (gy - cy) ** 2 <= cr * cr
    px, py = gx[inside], gy[inside]
    cell_mass = density * thickness * h * h
    mass = cell_mass * px.size
    cx, cy = float(px.mean()), float(py.mean())
    dx, dy = px - cx, py - cy
    slab = mass * thickness ** 2 / 12.0  # the z extent of the slab, for Ixx and Iyy
    sxx, syy, sxy = (float(np.sum(dy * dy)) * cell_mass, float(np.sum(dx * dx)) * cell_mass,
                     float(np.sum(dx * dy)) * cell_mass)
    return mass, (cx, cy), (sxx + slab, syy + slab, sxx + syy, -sxy, 0.0, 0.0)

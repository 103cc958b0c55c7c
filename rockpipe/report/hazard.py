"""Hazard numbers of a trajectory run, as a hazard engineer reads them (pure functions on arrays).

* :func:`line_statistics` -- reach probability and H^max / Ec^max statistics at an evaluation line;
* :func:`table2_comparison` -- those statistics against the paper's Table 2 (section 4.3, EL1);
* :func:`pass_frequency_limit` -- how far from the release the ``level`` (1 %) pass-frequency zone reaches.
"""

from __future__ import annotations

import numpy as np

from ..checks import check_range
from ..errors import InputError

#: Reference paper, section 4.3, Table 2: H^max [m] and Ec^max [kJ] at EL1 (mean, standard deviation).
PAPER_EL1 = {
    "experiments": {"H_mean": 1.4, "H_sd": 1.1, "Ec_mean": 205.0, "Ec_sd": 169.0},
    "paper simulations": {"H_mean": 1.4, "H_sd": 1.0, "Ec_mean": 213.0, "Ec_sd": 152.0},
}
PERCENTILES = (50, 95, 99)


def _describe(a: np.ndarray, prefix: str) -> dict:
    a = a[np.isfinite(a)]
    out = {f"{prefix}_mean": None, f"{prefix}_sd": None, **{f"{prefix}_p{q}": None for q in PERCENTILES},
           f"{prefix}_max": None}
    if a.size:
        out.update({f"{prefix}_mean": float(a.mean()), f"{prefix}_sd": float(a.std(ddof=1)) if a.size > 1 else 0.0,
                    **{f"{prefix}_p{q}": float(v) for q, v in zip(PERCENTILES, np.percentile(a, PERCENTILES))},
                    f"{prefix}_max": float(a.max())})
    return out


def line_statistics(crossed, h_max, ec_max) -> dict:
    """Reach probability and maxima statistics at one evaluation line.

    Parameters
    ----------
    crossed : array_like of bool, shape (n,)
        Whether each boulder crossed the line.
    h_max : array_like, shape (n,)
        Maximum passing height of the centre at the line [m] (NaN when not crossed).
    ec_max : array_like, shape (n,)
        Maximum translational kinetic energy at the line [J] (NaN when not crossed).

    Returns
    -------
    dict
        ``n_boulders``, ``n_crossed``, ``reach_probability`` [-]; ``H_mean, H_sd, H_p50, H_p95, H_p99,
        H_max`` [m] and the same for ``Ec`` in [kJ] over the crossings (sd with ddof=1; None when
        nobody crossed).
    """
    crossed = np.asarray(crossed, bool)
    h, e = np.asarray(h_max, float), np.asarray(ec_max, float)
    if crossed.ndim != 1 or h.shape != crossed.shape or e.shape != crossed.shape:
        raise InputError("line arrays", (crossed.shape, h.shape, e.shape), "three 1-D arrays of one length")
    n = len(crossed)
    return {"n_boulders": int(n), "n_crossed": int(crossed.sum()),
            "reach_probability": float(crossed.mean()) if n else 0.0,
            **_describe(h[crossed], "H"), **_describe(e[crossed] / 1e3, "Ec")}


def table2_comparison(stats: dict, reference: dict | None = None) -> list[dict]:
    """Rows (quantity, statistic, this run, reference values, ratio to the experiments) for H^max and Ec^max.

    ``stats`` is a :func:`line_statistics` result; ``reference`` defaults to :data:`PAPER_EL1`.
    """
    reference = PAPER_EL1 if reference is None else reference
    rows = []
    for qty, unit, key in (("H^max", "m", "H"), ("Ec^max", "kJ", "Ec")):
        for stat, label in (("mean", "mean"), ("sd", "standard deviation")):
            ours = stats.get(f"{key}_{stat}")
            row = {"quantity": qty, "unit": unit, "statistic": label, "this_run": ours}
            for name, ref in reference.items():
                row[name] = ref[f"{key}_{stat}"]
            exp = reference.get("experiments", {}).get(f"{key}_{stat}")
            row["ratio_to_experiments"] = (ours / exp) if (ours is not None and exp) else None
            rows.append(row)
    return rows


def pass_frequency_limit(frequency, xc, yc, origin, level: float = 0.01) -> dict:
    """Farthest reach of the ``level`` pass-frequency zone from ``origin``.

    Parameters
    ----------
    frequency : array_like, shape (nrows, ncols)
        Pass frequency per cell [-] (rows south to north; NaN = 0).
    xc, yc : array_like
        Cell-centre coordinates [m] of the columns and rows.
    origin : (x, y)
        Release point (or centroid of the release positions) [m].
    level : float
        Pass-frequency level [-], in (0, 1).

    Returns
    -------
    dict
        ``level``, ``n_cells`` (cells at or above it), ``distance`` (largest horizontal distance of
        such a cell centre from ``origin`` [m]), ``x``, ``y`` of that cell [m], ``area`` [m^2],
        ``at_grid_edge`` (that cell is on the outer ring of the grid: the zone may go on beyond the
        modelled area) (None values when no cell reaches the level).
    """
    check_range("level", level, 0.0, 1.0, low_open=True, high_open=True, note="a pass frequency")
    f = np.nan_to_num(np.asarray(frequency, float), nan=0.0)
    xc, yc = np.asarray(xc, float), np.asarray(yc, float)
    if f.shape != (len(yc), len(xc)):
        raise InputError("frequency", f.shape, f"shape (len(yc), len(xc)) = ({len(yc)}, {len(xc)})")
    X, Y = np.meshgrid(xc, yc)
    inside = f >= level
    out = {"level": float(level), "n_cells": int(inside.sum()), "distance": None, "x": None, "y": None, "area": None,
           "at_grid_edge": None}
    if inside.any():
        d = np.where(inside, np.hypot(X - origin[0], Y - origin[1]), -np.inf)
        j, i = np.unravel_index(int(np.argmax(d)), d.shape)
        dx = float(np.diff(xc).mean()) if len(xc) > 1 else 0.0
        dy = float(np.diff(yc).mean()) if len(yc) > 1 else 0.0
        out.update(distance=float(d[j, i]), x=float(X[j, i]), y=float(Y[j, i]), area=float(inside.sum() * dx * dy),
                   at_grid_edge=bool(j in (0, f.shape[0] - 1) or i in (0, f.shape[1] - 1)))
    return out


def distance_to_polyline(point, polyline) -> float:
    """Shortest horizontal distance [m] from ``point`` (x, y) to a polyline (m, 2) [m]."""
    p = np.asarray(point, float)
    q = np.asarray(polyline, float)
    if q.ndim != 2 or q.shape[1] != 2 or len(q) < 2:
        raise InputError("polyline", q.shape, "at least 2 (x, y) vertices")
    a, b = q[:-1], q[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300), 0, 1)
    return float(np.min(np.hypot(*(a + t[:, None] * ab - p).T)))

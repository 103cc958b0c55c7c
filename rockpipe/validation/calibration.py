"""Calibration step: one zone's extra dissipation fitted on part of the recordings, scored on the rest.

Issue 7 allows a calibration step on the real recordings provided the
report says which data were used for fitting. The step here fits the
parameter the trajectory-level mismatch discovery works with,
``zone_dissipation`` (:class:`rockpipe.trajectory.extensions.ZoneDissipation`:
a fraction ``factor`` of the reflected velocity removed at every impact in
the zone and of the speed per second of rolling there), on a seeded half
of the measured stop points, and leaves the other half untouched for
scoring:

* :func:`split_indices` draws the fitting and held-out halves from a
  recorded seed;
* :func:`fit_zone_dissipation` evaluates the objective (the energy distance
  between the simulated stops and the fitting half [m]) on a grid of
  factors for each candidate zone, with one seed for every simulation
  (common random numbers, so the objective is smooth in the factor), and
  takes the vertex of the parabola through the best grid value and its
  neighbours.

The held-out half never enters any choice of the step (zone, factor, grid).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import numpy as np

from rockpipe.calibration import parabola_vertex
from rockpipe.checks import check_each, check_range
from rockpipe.errors import InputError

log = logging.getLogger(__name__)

#: Factors evaluated per zone [-] (0 = the uncalibrated model; ZoneDissipation allows [0, 1)).
FACTOR_GRID = (0.0, 0.15, 0.3, 0.45, 0.6, 0.75)


def split_indices(n: int, seed: int, fraction: float = 0.5, groups=None) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of ``n`` recordings into a fitting part and a held-out part.

    Parameters
    ----------
    n : int
        Number of recordings [-], at least 2.
    seed : int
        Seed of the permutation (record it: same seed, same split).
    fraction : float
        Share of the recordings used for fitting [-], in (0, 1); at least one recording on each side.
    groups : array_like (n,), optional
        Split within each group (e.g. the block of each run), so every group is on both sides when it has
        two recordings or more.

    Returns
    -------
    fit, held : ndarray of int
        Sorted indices of the fitting and the held-out recordings.
    """
    check_range("recordings to split", n, 2, integer=True)
    check_range("fit fraction", fraction, 0.0, 1.0, low_open=True, high_open=True)
    rng = np.random.default_rng(int(seed))
    if groups is None:
        perm = rng.permutation(int(n))
        k = int(np.clip(round(fraction * n), 1, n - 1))
        return np.sort(perm[:k]), np.sort(perm[k:])
    groups = np.asarray(groups)
    if groups.shape != (n,):
        raise InputError("split groups", groups.shape, f"one group label per recording ({n})")
    fit, held = [], []
    for g in sorted(set(groups.tolist())):
        idx = rng.permutation(np.nonzero(groups == g)[0])
        k = int(round(fraction * len(idx))) if len(idx) < 2 else int(np.clip(round(fraction * len(idx)), 1,
                                                                             len(idx) - 1))
        fit += idx[:k].tolist()
        held += idx[k:].tolist()
    if not fit or not held:
        raise InputError("split groups", sorted(set(groups.tolist())), "groups leaving recordings on both sides")
    return np.sort(fit), np.sort(held)


def grid_fit(objective_of: Callable[[float], float], grid: Sequence[float], low: float, high: float,
             known: dict | None = None) -> tuple[float, float, list, int]:
    """Minimise a 1D objective: its values on ``grid``, then the parabolic step of
    :func:`rockpipe.calibration.parabola_vertex` (around the lowest grid value, ties to the smaller value,
    clipped to [``low``, ``high``]).

    Parameters
    ----------
    objective_of : callable
        ``objective_of(value) -> float`` (lower is better); call it with a fixed seed inside (common
        random numbers), so the objective is smooth in the value.
    grid : sequence of float
        Values evaluated, sorted or not.
    low, high : float
        Allowed range of the estimate.
    known : dict, optional
        Objective values already computed (value -> objective), not re-evaluated.

    Returns
    -------
    estimate, objective_at_estimate, values_on_grid, n_evaluations
    """
    grid = sorted(float(g) for g in grid)
    known = dict(known or {})
    n = 0
    vals = []
    for g in grid:
        if g not in known:
            known[g] = float(objective_of(g))
            n += 1
        vals.append(known[g])
    est = parabola_vertex(grid, vals, low, high)
    if est not in known:
        known[est] = float(objective_of(est))
        n += 1
    at = known[est]
    # the vertex of three noisy points may be worse than the best evaluated value: keep the better one
    i = int(np.argmin(vals))
    if at > vals[i]:
        est, at = grid[i], vals[i]
    return float(est), float(at), vals, n


@dataclass
class ZoneCalibration:
    """Result of :func:`fit_zone_dissipation`.

    Attributes
    ----------
    zone : int
        Zone whose factor was fitted (the candidate with the lowest objective).
    factor : float
        Fitted ``zone_dissipation`` factor [-].
    objective_at_factor : float
        Objective of a simulation at ``factor`` with the fit's seed [m].
    grid : list of float
        Factors evaluated [-].
    objective : dict
        Zone -> objective at each grid factor [m] (energy distance to the fitting data).
    seed : int
        Seed of every simulation of the fit (common random numbers).
    n_simulations : int
        Simulations run.
    """

    zone: int
    factor: float
    objective_at_factor: float
    grid: list
    objective: dict = field(default_factory=dict)
    seed: int = 0
    n_simulations: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def fit_zone_dissipation(objective_of: Callable[[int | None, float, int], float], zones: Sequence[int], seed: int,
                         grid: Sequence[float] = FACTOR_GRID) -> ZoneCalibration:
    """Fit one zone's dissipation factor by grid search and a parabolic step.

    Parameters
    ----------
    objective_of : callable
        ``objective_of(zone, factor, seed) -> float``: simulate with ``ZoneDissipation(zone, factor)``
        (``zone`` None or ``factor`` 0: the uncalibrated model) and return the misfit to the fitting
        data (lower is better).
    zones : sequence of int
        Candidate zones.
    seed : int
        Seed of every simulation (common random numbers).
    grid : sequence of float
        Factors [-] in [0, 1), including 0.

    Returns
    -------
    ZoneCalibration
    """
    if not zones:
        raise InputError("calibration zones", list(zones), "at least one zone id")
    grid = sorted(float(g) for g in check_each("calibration factor grid", grid, 0.0, 1.0, high_open=True,
                                               min_length=3))
    if grid[0] != 0.0:
        raise InputError("calibration factor grid", grid, "at least 3 factors in [0, 1), one of them 0 (the "
                         "uncalibrated model)")
    base = float(objective_of(None, 0.0, seed))
    n = 1
    table, fits = {}, {}
    for z in zones:
        est, at, vals, k = grid_fit(lambda f, z=int(z): objective_of(z, f, seed), grid, 0.0, grid[-1], {0.0: base})
        n += k
        table[int(z)], fits[int(z)] = vals, (est, at)
        log.info("calibration zone %s: %s -> %.3f", z, np.round(vals, 3).tolist(), est)
    best = min(fits, key=lambda z: fits[z][1])
    factor, at = fits[best]
    return ZoneCalibration(best, float(factor), float(at), grid, {str(k): v for k, v in table.items()}, int(seed), n)

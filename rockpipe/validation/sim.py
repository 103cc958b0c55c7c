"""Running the trajectory engine for a validation: recorded boulder sizes, point releases, pooled outputs."""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass

import numpy as np

from rockpipe.checks import check_each, check_range
from rockpipe.errors import InputError
from rockpipe.trajectory import Raster, Release, simulate

log = logging.getLogger(__name__)


def sphere_radius(volume) -> np.ndarray:
    """Radius of the sphere of the given volume [m] (volume [m^3])."""
    return (3.0 * np.asarray(volume, float) / (4.0 * np.pi)) ** (1.0 / 3.0)


@dataclass
class RecordedSizesRelease(Release):
    """A :class:`~rockpipe.trajectory.Release` whose boulder volumes are drawn from recorded ones.

    ``recorded_volumes`` [m^3]: each boulder takes one of them uniformly at
    random (a bootstrap of the recorded size distribution) from the run's
    seeded generator, so the same seed gives the same sizes.
    """

    recorded_volumes: tuple = ()

    def sample_volumes(self, n: int, rng: np.random.Generator) -> np.ndarray:
        v = np.asarray(check_each("recorded_volumes", self.recorded_volumes, 0.0, low_open=True, unit="m^3"), float)
        return v[rng.integers(0, len(v), n)]


@dataclass
class PooledRun:
    """Several point-release runs on one terrain, pooled.

    Attributes
    ----------
    stops : ndarray (n, 3)
        End positions of every boulder [m] (NaN when none).
    reason : ndarray of str (n,)
        End reason of every boulder.
    release : ndarray (n, 3)
        Release positions [m].
    group : ndarray of int (n,)
        Index of the release (run) of each boulder.
    radius, mass : ndarray (n,)
        Boulder radius [m] and mass [kg].
    pass_frequency : Raster
        Share of all boulders that crossed each cell [-].
    seeds : list of int
        Seed of each run (seed + run index).
    settings : dict
        ``simulate`` settings of the first run.
    n_clamped : int
        Impacts whose R_b/R_m was clamped to the fitted range.
    """

    stops: np.ndarray
    reason: np.ndarray
    release: np.ndarray
    group: np.ndarray
    radius: np.ndarray
    mass: np.ndarray
    pass_frequency: Raster
    seeds: list
    settings: dict
    n_clamped: int

    def stopped(self) -> np.ndarray:
        return self.reason == "stopped"

    def ended(self) -> np.ndarray:
        """Boulders with a finite end point: stopped, or left the terrain (at their exit point: a lower
        bound of their runout), fell through a hole or hit a step limit; not an invalid start."""
        return (self.reason != "invalid_start") & np.all(np.isfinite(self.stops[:, :2]), axis=1)

    def reason_counts(self) -> dict:
        names, counts = np.unique(self.reason, return_counts=True)
        return dict(zip(names.tolist(), counts.tolist()))


def run_point_releases(terrain, zones, law, releases: list, n_each: int, seed: int, **kwargs) -> PooledRun:
    """Simulate ``n_each`` boulders from each release and pool them.

    Parameters
    ----------
    terrain : TriSurface
    zones : Zones
    law : BounceLaw
    releases : list of Release
        One per point (each with its own fall height, velocity, volumes).
    n_each : int
        Boulders per release.
    seed : int
        Run ``k`` uses ``seed + k`` (recorded in :attr:`PooledRun.seeds`).
    **kwargs
        Passed to :func:`rockpipe.trajectory.simulate`.
    """
    check_range("boulders per release", n_each, 1, integer=True)
    if not releases:
        raise InputError("releases", releases, "at least one Release")
    stops, reason, rel, group, rad, mass, seeds = [], [], [], [], [], [], []
    count = None
    settings, clamped = {}, 0
    for k, r in enumerate(releases):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)     # clamping is counted and reported instead
            res = simulate(terrain, zones, r, law, n_each, seed + k, record_paths=0, record_impacts=0, **kwargs)
        seeds.append(seed + k)
        clamped += int(res.n_clamped)
        settings = settings or dict(res.settings)
        stops.append(res.stop_position)
        reason.append(res.reason_names().astype(str))
        rel.append(res.release_position)
        group.append(np.full(res.n_boulders, k))
        rad.append(res.radius)
        mass.append(res.mass)
        count = res.pass_count.astype(float) if count is None else count + res.pass_count
        grid = res.cell_grid
        log.info("release %d: %s", k, res.reason_counts())
    n = sum(len(g) for g in group)
    return PooledRun(np.concatenate(stops), np.concatenate(reason), np.concatenate(rel), np.concatenate(group),
                     np.concatenate(rad), np.concatenate(mass), Raster(count / n, grid), seeds, settings, clamped)

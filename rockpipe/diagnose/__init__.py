"""Mismatch discovery (issue 6): locate where simulation and recordings differ, name the physics left out,
model it and show the fit improve.

* :func:`diagnose_trajectory` -- field recordings against the trajectory engine (:mod:`.trajectory`).
* :func:`diagnose_impact` -- recorded impacts against the DEM (:mod:`.impact`, :mod:`.impact_sim`).
* :class:`DiagnosisResult` -- the fields of ``report.json``.
* :mod:`.locate`, :mod:`.name`, :mod:`.fit` -- the method; :mod:`.report` -- the report;
  :mod:`.benchmark` -- the blind benchmark; :mod:`.cli` -- ``rockpipe diagnose``.

See docs/diagnose.md.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from rockpipe.errors import InputError

from .core import Diagnosis, DiagnosisResult

log = logging.getLogger(__name__)

__all__ = ["DiagnosisResult", "Diagnosis", "diagnose_impact", "diagnose_trajectory"]


def _progress(enabled: bool, what: str):
    if not enabled:
        return None, None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return None, None
    bar = tqdm(desc=f"diagnose {what}: simulations", unit="sim")

    def step(n, label):
        bar.set_postfix_str(label[:40])
        bar.update(1)
    return step, bar


def diagnose_trajectory(observed, scenario, out_dir, *, seed: int = 0, progress: bool = True,
                        n_boulders: int | None = None, mechanisms=None, level=None, workers: int | None = 1,
                        **options) -> DiagnosisResult:
    """Diagnose field recordings against the trajectory engine and write the report.

    Parameters
    ----------
    observed : DataFrame or path
        Stop points ``x, y`` [m] and/or line records ``line, height`` [m], ``energy`` [kJ],
        optional ``speed`` [m/s] (docs/diagnose.md).
    scenario : Scenario or path
        The ``rockpipe trajectory run`` scenario (terrain, zones, release, bounce law, lines).
    out_dir : path
        Receives ``report.json`` and ``report.html``.
    seed : int
        Root seed of every simulation (recorded in the report).
    progress : bool
        Progress bar over the simulations.
    n_boulders : int, optional
        Boulders per simulation (default max(scenario's n_boulders, 2000)).
    mechanisms : sequence of str, optional
        Catalogue subset.
    level : TrajectoryLevel, optional
        A level built before (reuses its cached simulations; ``scenario`` is then ignored).
    workers : int or None
        Threads of the compiled trajectory kernel (default 1; None: every core). The results do not
        depend on it: each boulder has its own random stream.
    **options
        ``top_candidates``, ``refine``, ``bootstrap``, ``calibrate`` of :class:`~rockpipe.diagnose.core.Diagnosis`.

    Returns
    -------
    DiagnosisResult
    """
    from .report import write_report
    from .trajectory import TrajectoryLevel, read_trajectory_observations
    lv = level or TrajectoryLevel(scenario, n_boulders=n_boulders, mechanisms=mechanisms, workers=workers)
    obs = observed if hasattr(observed, "stops") else read_trajectory_observations(observed, lv.line_names, lv.n_releases)
    step, bar = _progress(progress, "trajectory")
    try:
        result, samples = Diagnosis(lv, seed=seed, progress=step, **options).run(obs)
    finally:
        if bar is not None:
            bar.close()
    return write_report(result, samples, lv, Path(out_dir))


def diagnose_impact(observed, setup, out_dir, *, seed: int = 0, progress: bool = True, simulator=None,
                    mechanisms=None, replicates: int = 2, cache_dir=None, grid_points: int = 5,
                    bed_seed: int = 0, observed_beds: int | None = None, scatter_beds: int | None = None,
                    signature_tests: bool | None = None, **options) -> DiagnosisResult:
    """Diagnose recorded impacts against the DEM model of the described soil and boulder; write the report.

    Parameters
    ----------
    observed : DataFrame or path
        Recorded impacts (``v_in, alpha_in, omega_in, vt_out, vn_out`` [+ ``omega_out``,
        ``boulder_radius``, ``id``]; docs/diagnose.md).
    setup : ImpactSetup or path
        ``SETUP.toml`` of :mod:`rockpipe.diagnose.impact_sim`.
    out_dir : path
        Receives ``report.json`` and ``report.html``.
    seed : int
        Root seed (beds and impact points of every simulation derive from it).
    progress : bool
        Progress bar over the simulations.
    simulator : callable, optional
        Stand-in for :func:`rockpipe.diagnose.impact_sim.simulate_impacts` (same signature; its
        ``mechanisms`` attribute lists the mechanism names it implements).
    mechanisms : sequence of str, optional
        Catalogue subset.
    replicates : int
        Simulated impacts per recorded condition.
    cache_dir : path, optional
        Cache of beds and impacts (passed to the simulator).
    grid_points : int
        Parameter values simulated per modelled candidate.
    bed_seed : int
        First bed seed of the replicates (replicate r runs on the bed of seed ``bed_seed + r``).
    observed_beds : int, optional
        Beds the recordings are spread over (default: their ``bed`` column, else 1); see
        :meth:`rockpipe.diagnose.impact.ImpactLevel.bed_variance`.
    scatter_beds : int, optional
        Beds of the described set-up simulated once, besides the replicates, to estimate the bed-to-bed
        variance of the component means (default :attr:`rockpipe.diagnose.impact.ImpactLevel.scatter_beds`,
        12; each costs one bed generation: on the 20 R_m beds of the benchmark 2 s for discs and 32 s for clumps on
        average, LAMMPS time of 150 and 12 beds of impact run 10; 0: the replicates only).
    signature_tests : bool, optional
        One directional component per probe signature (default
        :attr:`rockpipe.diagnose.impact.ImpactLevel.signature_tests`, on); they cost a second baseline and
        the probes' simulations at the start of every diagnosis, even a consistent one.
    **options
        ``top_candidates``, ``refine``, ``bootstrap``, ``calibrate`` of :class:`~rockpipe.diagnose.core.Diagnosis`.
    """
    from .impact import ImpactLevel, read_impact_observations
    from .report import write_report
    obs = read_impact_observations(observed)
    lv = ImpactLevel(obs, setup, simulator=simulator, mechanisms=mechanisms, replicates=replicates,
                     cache_dir=cache_dir, grid_points=grid_points, bed_seed=bed_seed, observed_beds=observed_beds,
                     scatter_beds=scatter_beds)
    if signature_tests is not None:
        if not isinstance(signature_tests, (bool, np.bool_)):
            raise InputError("signature_tests", signature_tests, "true or false")
        lv.signature_tests = bool(signature_tests)
    step, bar = _progress(progress, "impact")
    try:
        result, samples = Diagnosis(lv, seed=seed, progress=step, **options).run(lv.observed)
    finally:
        if bar is not None:
            bar.close()
    return write_report(result, samples, lv, Path(out_dir))

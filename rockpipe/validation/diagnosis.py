"""Mismatch discovery (issue 6, :func:`rockpipe.diagnose.diagnose_trajectory`) on the real stop points.

The diagnosis takes a trajectory scenario; this module writes the
validation's set-up as one (terrain file, zone raster, soils, bounce law)
into ``OUT/diagnosis/`` and runs it against the observed stop points. Its
release is the scenario kind (one fall height and one volume distribution
for all points), so it approximates the validation's per-drop runs: the
mean fall height, and a lognormal with the recorded volumes' mean and sd.

Authume and Tschamut are diagnosed (stop points). Chant Sura is not: its
level would be :func:`rockpipe.diagnose.diagnose_impact`, which re-simulates
the impacts with the DEM of a described soil, and the recordings describe no
soil (no grain survey); that is left out and said so in the metrics.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from rockpipe.trajectory import Release

log = logging.getLogger(__name__)


def available() -> bool:
    """Whether the mismatch discovery (:mod:`rockpipe.diagnose`) is installed."""
    try:
        from rockpipe.diagnose import diagnose_trajectory  # noqa: F401
    except ImportError:
        return False
    return True


def bounce_spec(choice) -> dict:
    """The ``[bounce]`` table of a scenario for the validation's law (library path or matrix nodes)."""
    if choice.source.startswith("posterior library "):
        return {"law": "library", "library": choice.source[len("posterior library "):]}
    nodes = []
    law = choice.law
    for shape in law.shapes:
        for r, M, L, _, _ in law._shapes[shape][1]:   # the posterior-mean node (the synthetic law has one draw)
            S = (L @ np.swapaxes(L, -1, -2)).mean(0)
            nodes.append({"grain_shape": shape, "rb_rm": float(r), "M_a": M.mean(0).tolist(), "Sigma_a": S.tolist()})
    return {"law": "matrix", "nodes": nodes}


def scenario_release(points_xy, volumes, fall_height: float, density: float, velocity=(0.0, 0.0, 0.0),
                     velocity_sd: float = 0.0) -> Release:
    """A scenario release: the points, a lognormal of the recorded volumes [m^3], one fall height [m]."""
    v = np.asarray(volumes, float)
    sd = float(v.std())
    volume = ("lognormal", float(v.mean()), sd) if sd > 0 else ("fixed", float(v.mean()))
    return Release(points=np.asarray(points_xy, float)[:, :2], volume=volume, density=float(density),
                   velocity=tuple(float(c) for c in velocity), velocity_sd=float(velocity_sd),
                   fall_height=float(fall_height))


def fitted_statement(mechanism, parameters) -> str:
    """What the diagnosis fitted on the observed stops (for the reports' fitting statement)."""
    if not mechanism:
        return "no mechanism named, so no parameter fitted"
    p = parameters or {}
    return (f"the diagnosis fitted {p.get('name')} = {p.get('estimate')} {p.get('units', '')} of "
            f"{mechanism.get('name')} at {mechanism.get('location')} on the observed stop points")


def run(out_dir, terrain_path, zones_raster_path, soils: dict, release: Release, choice, stops_xy,
        *, seed: int = 0, n_boulders: int = 2000, default_zone=None) -> dict:
    """Run :func:`rockpipe.diagnose.diagnose_trajectory` and return a summary for ``metrics.json``.

    Returns
    -------
    dict
        verdict, mismatches (quantity, where, effect size), named mechanism and fitted parameter,
        the report paths; ``{"status": "not installed"}`` without :mod:`rockpipe.diagnose`.
    """
    if not available():
        return {"status": "not run: rockpipe.diagnose is not installed"}
    from rockpipe.diagnose import diagnose_trajectory
    from rockpipe.trajectory.scenario import Scenario

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = Scenario(terrain_path=Path(terrain_path), zones_raster=None if zones_raster_path is None else
                  Path(zones_raster_path), soils=soils, zones_default=default_zone, release=release,
                  bounce=bounce_spec(choice), n_boulders=n_boulders, seed=seed)
    obs = pd.DataFrame({"x": np.asarray(stops_xy)[:, 0], "y": np.asarray(stops_xy)[:, 1]})
    res = diagnose_trajectory(obs, sc, out, seed=seed, progress=False, n_boulders=n_boulders)
    return {"status": "run", "verdict": res.verdict, "seed": seed, "n_boulders_per_simulation": n_boulders,
            "mismatch": [{k: m.get(k) for k in ("quantity", "where", "effect_size")} for m in res.mismatch],
            "mechanism": res.mechanism, "parameters": res.parameters,
            "candidates": [{k: c.get(k) for k in ("rank", "mechanism", "location", "share_explained")}
                           for c in res.candidates[:5]],
            "report_html": str(res.report_html), "report_json": str(res.report_json),
            "fitted": fitted_statement(res.mechanism, res.parameters),
            "note": "scenario release approximates the validation's runs (mean fall height, lognormal volumes)"}

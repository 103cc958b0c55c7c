"""The main job: for now the DEM stage, end to end on embedded defaults.

Builds a small disc bed by gravity deposition, runs a handful of impacts
over a slice of the paper's Table 2 grid and writes the table of incident
and reflected generalized velocities (``impacts.csv``) with a JSON summary.
"""

from __future__ import annotations

import itertools
import json
import logging
import time
from pathlib import Path

import pandas as pd

from . import __version__
from .dem.impact import run_impact
from .dem.sample import generate_sample
from .dem.settings import ImpactSettings, SampleSettings
from .engine import find_engine

log = logging.getLogger(__name__)

#: Units of the columns of ``impacts.csv``.
COLUMN_UNITS = {
    "point": "-", "x": "m", "V": "m/s", "alpha": "deg", "omega": "rad/s",
    "vx_in": "m/s", "vy_in": "m/s", "Rw_in": "m/s", "vx_re": "m/s", "vy_re": "m/s", "Rw_re": "m/s",
    "contact_ms": "ms", "penetration_mm": "mm", "phases": "-", "status": "-",
}


def impact_table(results) -> pd.DataFrame:
    """One row per impact, columns as in :data:`COLUMN_UNITS`."""
    rows = []
    for point, r in results:
        rows.append({"point": point, "x": r.x, "V": r.speed, "alpha": r.angle_deg, "omega": r.spin,
                     "vx_in": r.v_in[0], "vy_in": r.v_in[1], "Rw_in": r.v_in[2],
                     "vx_re": r.v_re[0], "vy_re": r.v_re[1], "Rw_re": r.v_re[2],
                     "contact_ms": r.contact_duration * 1e3, "penetration_mm": r.penetration * 1e3,
                     "phases": r.n_contact_phases, "status": r.status})
    return pd.DataFrame(rows, columns=list(COLUMN_UNITS))


def run_demo(out: Path, *, engine=None, quick: bool = False, seed: int = 1) -> pd.DataFrame:
    """Run the DEM stage of the pipeline into ``out`` and print the table."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    engine = find_engine(engine)
    started = time.perf_counter()
    settings = SampleSettings(width_ratio=30.0 if quick else 60.0, seed=seed)
    print(f"[1/2] generating a {settings.width:.1f} m wide disc sample (R_m = {settings.mean_radius} m, "
          f"H = {settings.depth:.2f} m, seed {seed}) with {engine.version} ...", flush=True)
    sample = generate_sample(settings, out / "sample", engine=engine, n_points=10)
    print(f"      porosity {sample.porosity:.4f}, {sample.n_grains} grains, mass ratio "
          f"{sample.mass_ratio:.2f}, dt {sample.timestep:.3g} s", flush=True)
    speeds, angles, spins = ((5.0, 15.0), (0.0, 45.0), (0.0,)) if quick else \
        ((5.0, 15.0, 25.0), (0.0, 30.0, 60.0), (-6.0, 6.0))
    points = (0, 5) if quick else (0, 3, 6, 9)
    grid = list(itertools.product(points, speeds, angles, spins))
    print(f"[2/2] running {len(grid)} impacts (R_b = R_m) ...", flush=True)
    results = []
    for k, (point, v, a, w) in enumerate(grid):
        settings_k = ImpactSettings(speed=v, angle_deg=a, spin=w, point=point)
        results.append((point, run_impact(sample, settings_k, out / "impacts" / f"{k:04d}", engine=engine)))
    table = impact_table(results)
    table.to_csv(out / "impacts.csv", index=False)
    summary = {"rockpipe_version": __version__, **engine.describe(), "seed": seed,
               "sample": {k: v for k, v in sample.to_dict().items() if k != "impact_points"},
               "n_impacts": len(table), "status_counts": table["status"].value_counts().to_dict(),
               "units": COLUMN_UNITS, "wall_time_s": time.perf_counter() - started}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    with pd.option_context("display.width", 160, "display.max_columns", 20):
        print(table.round(3).to_string(index=False))
    print(f"\nwrote {out / 'impacts.csv'} and {out / 'summary.json'} "
          f"in {summary['wall_time_s']:.1f} s", flush=True)
    return table

"""The main job: soil, impacts and the bouncing model, end to end.

Builds a disc bed by gravity deposition (embedded defaults, seed 1), runs a
reduced impact campaign (resumable, one worker per core), prints and writes
the database summary (``impacts.csv``, units in ``summary.json``), and -
except with ``--quick`` - fits the hierarchical bouncing model to it in Stan
(``library/``) and draws the distributions of the a_i (``figure7.png``).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import pandas as pd

from . import __version__
from .campaign.config import CampaignConfig
from .campaign.database import UNITS, load_database
from .campaign.run import run_campaign
from .dem.sample import Sample, generate_sample
from .dem.settings import SampleSettings
from .engine import find_engine
from .errors import SampleError

log = logging.getLogger(__name__)


def _sample(folder: Path, settings: SampleSettings, engine, n_points: int) -> Sample:
    """The demo's bed: reused when a previous run left the same one."""
    try:
        sample = Sample.load(folder)
        if sample.settings == settings and len(sample.impact_points) == n_points:
            return sample
    except SampleError:
        pass
    return generate_sample(settings, folder, engine=engine, n_points=n_points)


def run_demo(out: Path, *, engine=None, quick: bool = False, seed: int = 1) -> pd.DataFrame:
    """Run the DEM stage of the pipeline into ``out`` and print the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    engine = find_engine(engine)
    started = time.perf_counter()
    settings = SampleSettings(width_ratio=30.0 if quick else 60.0, seed=seed)
    steps = 2 if quick else 3
    print(f"[1/{steps}] soil sample: {settings.width:.1f} m wide disc bed (R_m = {settings.mean_radius} m, "
          f"H = {settings.depth:.2f} m, seed {seed}) with {engine.version} ...", flush=True)
    sample = _sample(out / "sample", settings, engine, n_points=10)
    print(f"      porosity {sample.porosity:.4f}, {sample.n_grains} grains, mass ratio "
          f"{sample.mass_ratio:.2f}, dt {sample.timestep:.3g} s", flush=True)
    # The fit needs many points more than many conditions per point: the
    # full demo takes all 10 points over a 3 x 3 x 3 slice of Table 2.
    grid = ({"speed": [5.0, 15.0, 25.0], "angle_deg": [0.0, 30.0, 60.0], "spin": [0.0]} if quick else
            {"speed": [5.0, 15.0, 25.0], "angle_deg": [0.0, 30.0, 60.0], "spin": [-6.0, 0.0, 6.0]})
    config = CampaignConfig.from_dict({"campaign": {"n_points": 2 if quick else 10},
                                       "samples": {"folders": [str(sample.folder)]}, "grid": grid})
    n = len(config.speeds) * len(config.angles_deg) * len(config.spins) * (config.n_points or 0)
    print(f"[2/{steps}] reduced campaign: {config.n_points} impact points x {len(config.speeds)} V x "
          f"{len(config.angles_deg)} alpha x {len(config.spins)} omega = {n} impacts (R_b = R_m) ...",
          flush=True)
    summary = run_campaign(config, out / "campaign")
    table = load_database(out / "campaign")
    table.to_csv(out / "impacts.csv", index=False)
    fit = None if quick else _fit(out, seed)
    wall = time.perf_counter() - started
    report = {"rockpipe_version": __version__, **engine.describe(), "seed": seed,
              "sample": {k: v for k, v in sample.to_dict().items() if k != "impact_points"},
              "n_impacts": int(len(table)), "status_counts": summary["counts"],
              "per_config": json.loads(summary["per_config"].to_json(orient="index")),
              "units": UNITS, "fit": fit, "wall_time_s": wall}
    (out / "summary.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    print(f"\n{len(table)} impacts in the database ({summary['n_run']} run now, "
          f"{summary['n_skipped']} already done); by status: {summary['counts']}")
    by_angle = (table[table["status"] == "ok"].groupby("alpha")[["vx_re", "vy_re", "Rw_re"]]
                .agg(["mean", "std"]).round(3))
    with pd.option_context("display.width", 160, "display.max_columns", 20):
        print("\nreflected generalized velocity [m/s] by incident angle alpha [deg]:")
        print(by_angle.to_string())
    if fit:
        print(f"\nbouncing model (posterior mean of M_a, row-major a_xx .. a_ww): "
              + " ".join(f"{m:+.3f}" for m in fit["M_a_mean"]))
        print(f"diagnostics {'ok' if fit['diagnostics_ok'] else 'NOT ok (see library/index.json)'}; "
              f"figure {fit['figure7']}")
    print(f"\nwrote {out / 'impacts.csv'}, {out / 'summary.json'} and the database in "
          f"{out / 'campaign'} in {wall:.1f} s", flush=True)
    return table


def _fit(out: Path, seed: int) -> dict:
    """Fit the hierarchical model to the demo's campaign; Figure 7 of the result."""
    from .bouncing.library import fit_library
    from .bouncing.plots import figure7

    print("[3/3] fitting the hierarchical bouncing model in Stan (the first run compiles it, "
          "about a minute) ...", flush=True)
    # the marginal model: A_p integrated out, so NUTS sees no funnel on few points
    library = fit_library(out / "campaign", out / "library", model="marginal", chains=4, warmup=500,
                          draws=1000, seed=seed,
                          progress=lambda message: print(f"      {message}", flush=True))
    if not len(library):
        return {"diagnostics_ok": False, "errors": library.errors, "M_a_mean": [], "figure7": None}
    config_id = library.config_ids[0]
    M_a, _ = library.draws(config_id)
    return {"config_id": config_id, "diagnostics_ok": bool(library.index[config_id]["diagnostics_ok"]),
            "M_a_mean": [float(v) for v in M_a.mean(axis=0)],
            "figure7": str(figure7(library, [config_id], out / "figure7.png"))}

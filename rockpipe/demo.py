"""The main job: soil -> impacts -> bouncing model -> hazard maps -> diagnosis -> report, end to end.

``rockpipe demo [--quick | --full] [--out DIR]`` runs six stages into one folder:

1. ``sample``       a disc bed by gravity deposition (seed ``--seed``), ``bed.png``;
2. ``campaign``     a reduced impact campaign at R_b = R_m (``impacts.csv``, the resumable database
                    ``campaign/``, ``summary.json``);
3. ``fit``          the hierarchical bouncing model (marginal Stan program) fitted to it (``library/``),
                    diagnostics, R coefficients, ``figure7.png``;
4. ``trajectories`` 10,000 boulders on the shipped scenario ``scenarios/vaujany/scenario.toml`` with the
                    bounce law of the fit (or of a shipped posterior library covering the scenario's
                    R_b/R_m), the run folder ``trajectories/`` (rasters, lines, stops, maps), EL1 against the
                    paper's Table 2, ``hazard_maps.png``, ``el1_table2.png``;
5. ``diagnosis``    one trajectory-level diagnosis (issue 6) on synthetic recordings with a hidden effect,
                    when :mod:`rockpipe.diagnose` provides ``diagnose_trajectory``; otherwise a stage marked
                    "not available in this version";
6. ``report``       ``report.html`` (self-contained) and ``report.json`` with the same numbers.

Every stage is resumable: its record ``stages/<name>.json`` holds a key (the settings and the SHA-256 of
its inputs) and the SHA-256 of its outputs; a rerun skips a stage whose key is unchanged and whose outputs
are intact, and recomputes it (and, through the keys, everything downstream) otherwise. The campaign and
the fit also resume inside a stage (finished impacts and fitted configurations are kept). A change of
rockpipe's own code does not invalidate a stage: delete ``stages/<name>.json`` to recompute it.

Modes: ``quick`` (a 30 R_m bed, 72 impacts, a short fit, 1,000 boulders: about a minute warm), default
(60 R_m, 10 points x 27 conditions, 4 x (500 + 1000) draws, 10,000 boulders), ``full`` (the paper-sized
campaign: a 150 R_m bed, 100 points x the whole Table 2 grid = 15,000 impacts; hours on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import shutil
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from . import __version__
from .bounce_law_choice import RB_RANGE_SEED, choose_bounce_law, find_shipped_library, needed_rb_rm, relabel_zones
from .checks import check_range
from .errors import InputError, RockpipeError, SampleError
from .rundir import sha256_file, write_json_atomic

log = logging.getLogger(__name__)

MODES = ("quick", "default", "full")
STAGES = ("sample", "campaign", "fit", "trajectories", "diagnosis", "report")
STAGE_DIR = "stages"
DEMO_FILE = "demo.json"
#: The shipped scenario, beside the package in a source checkout.
DEFAULT_SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "vaujany" / "scenario.toml"
#: Seed of the synthetic recordings of the diagnosis stage.
DIAGNOSIS_SEED = 7


class DemoError(RockpipeError):
    """A stage of the main job failed in a way a rerun or the user must fix."""


# ----------------------------------------------------------------------------------------------------- plan
@dataclass(frozen=True)
class DemoPlan:
    """What one mode of the main job runs (every size and seed in one place).

    Attributes
    ----------
    mode : str
        ``"quick"``, ``"default"`` or ``"full"``.
    seed : int
        Seed of the bed and of the Stan fit.
    width_ratio : float
        Bed width / R_m [-].
    n_points : int
        Impact points of the campaign.
    grid : dict
        Incident conditions: ``speed`` [m/s], ``angle_deg`` [deg], ``spin`` [rad/s] (R_b = R_m).
    chains, warmup, draws : int
        NUTS settings of the fit.
    n_boulders : int or None
        Trajectories (None: the scenario's ``simulation.n_boulders``).
    trajectory_seed : int or None
        Seed of the trajectories (None: the scenario's ``simulation.seed``).
    scenario : Path
        Scenario file of the trajectory stage.
    """

    mode: str = "default"
    seed: int = 1
    width_ratio: float = 60.0
    n_points: int = 10
    grid: dict = field(default_factory=lambda: {"speed": [5.0, 15.0, 25.0], "angle_deg": [0.0, 30.0, 60.0],
                                                "spin": [-6.0, 0.0, 6.0]})
    chains: int = 4
    warmup: int = 500
    draws: int = 1000
    n_boulders: int | None = None
    trajectory_seed: int | None = None
    scenario: Path = DEFAULT_SCENARIO
    diagnosis_boulders: int = 2000

    @classmethod
    def for_mode(cls, mode: str = "default", *, seed: int = 1, scenario=None, boulders: int | None = None,
                 trajectory_seed: int | None = None) -> "DemoPlan":
        """The plan of a mode; ``scenario``, ``boulders`` and ``trajectory_seed`` override its defaults."""
        if mode not in MODES:
            raise InputError("mode", mode, f"one of {MODES}")
        check_range("--seed", seed, 0, 2 ** 31, high_open=True, integer=True)
        if boulders is not None:
            check_range("--boulders", boulders, 1, 10_000_000, integer=True)
        if trajectory_seed is not None:
            check_range("--trajectory-seed", trajectory_seed, 0, integer=True)
        scenario = DEFAULT_SCENARIO if scenario is None else Path(scenario)
        common = dict(mode=mode, seed=seed, scenario=scenario, trajectory_seed=trajectory_seed)
        if mode == "quick":
            # >= 3 points for the fit; two spins so that the spin column of A is identified at all
            return cls(**common, width_ratio=30.0, n_points=4,
                       grid={"speed": [5.0, 15.0, 25.0], "angle_deg": [0.0, 30.0, 60.0], "spin": [-6.0, 6.0]},
                       warmup=300, draws=500, n_boulders=1000 if boulders is None else boulders,
                       diagnosis_boulders=500)
        if mode == "full":
            from .campaign.config import DEFAULT_ANGLES, DEFAULT_SPEEDS, DEFAULT_SPINS
            return cls(**common, width_ratio=150.0, n_points=100,
                       grid={"speed": list(DEFAULT_SPEEDS), "angle_deg": list(DEFAULT_ANGLES),
                             "spin": list(DEFAULT_SPINS)}, n_boulders=boulders)
        # The fit needs many points more than many conditions per point: 10 points over a 3 x 3 x 3
        # slice of Table 2.
        return cls(**common, n_boulders=boulders)

    @property
    def n_impacts(self) -> int:
        return self.n_points * len(self.grid["speed"]) * len(self.grid["angle_deg"]) * len(self.grid["spin"])


# ---------------------------------------------------------------------------------------------- stage records
@dataclass
class StageRecord:
    """The record of one stage (``stages/<name>.json``).

    Attributes
    ----------
    name : str
    status : str
        ``"done"`` or ``"unavailable"`` (a stage this version cannot run, e.g. the diagnosis).
    key : dict
        Settings and input digests; a rerun with another key recomputes the stage.
    outputs : dict
        ``{path relative to the demo folder: SHA-256}`` of the stage's files.
    data : dict
        The stage's numbers (copied into ``report.json``).
    seconds : float
        Wall time of the computation [s] (of the run that computed it).
    finished : str
        UTC time the stage finished (ISO 8601).
    reused : bool
        True when this run found the stage up to date (not stored).
    """

    name: str
    status: str
    key: dict
    outputs: dict
    data: dict
    seconds: float
    finished: str
    reused: bool = False

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("reused")
        return d


def _canonical(obj):
    """JSON round trip: what a record holds after being written and read back."""
    return json.loads(json.dumps(obj, sort_keys=True, default=_json_default))


def _json_default(v):
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.bool_,)):
        return bool(v)
    return str(v)


def _clean(obj):
    """NaN/inf -> None recursively (strict JSON)."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def stage_path(out: Path, name: str) -> Path:
    return Path(out) / STAGE_DIR / f"{name}.json"


def load_record(out: Path, name: str) -> StageRecord | None:
    """The stored record of a stage, or None (missing or unreadable)."""
    path = stage_path(out, name)
    try:
        d = json.loads(path.read_text())
        return StageRecord(**{k: d[k] for k in ("name", "status", "key", "outputs", "data", "seconds", "finished")})
    except (OSError, ValueError, KeyError, TypeError):
        return None


def check_record(out: Path, record: StageRecord | None, key: dict) -> str | None:
    """Why ``record`` cannot be reused for ``key`` (None: it can)."""
    if record is None:
        return "not run yet"
    if record.key != _canonical(key):
        changed = sorted(k for k in set(record.key) | set(_canonical(key))
                         if record.key.get(k) != _canonical(key).get(k))
        return f"its inputs changed ({', '.join(changed)})"
    for rel, digest in record.outputs.items():
        p = Path(out) / rel
        if not p.is_file():
            return f"output {rel} is missing"
        if sha256_file(p) != digest:
            return f"output {rel} was modified"
    return None


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


class StageRunner:
    """Runs stages into a demo folder: reuse when up to date, else compute, hash and record."""

    def __init__(self, out: Path, say=print):
        self.out = Path(out)
        self.say = say
        self.records: dict[str, StageRecord] = {}

    def run(self, name: str, key: dict, compute, *, label: str) -> StageRecord:
        """``compute()`` -> ``(data dict, [output paths], status)`` unless the stored record is reusable."""
        number = f"[{STAGES.index(name) + 1}/{len(STAGES)}]"
        old = load_record(self.out, name)
        why = check_record(self.out, old, key)
        if why is None:
            old.reused = True
            self.say(f"{number} {label}: up to date (computed in {old.seconds:.1f} s on {old.finished}), skipped")
            self.records[name] = old
            return old
        if old is not None:
            self.say(f"{number} {label}: recomputing, {why}")
        else:
            self.say(f"{number} {label} ...")
        t0 = time.perf_counter()
        data, outputs, status = compute()
        outs = {}
        for p in outputs:
            p = Path(p)
            outs[str(p.resolve().relative_to(self.out.resolve()))] = sha256_file(p)
        record = StageRecord(name, status, _canonical(key), outs, _canonical(_clean(data)),
                             round(time.perf_counter() - t0, 2), _utc())
        (self.out / STAGE_DIR).mkdir(parents=True, exist_ok=True)
        write_json_atomic(stage_path(self.out, name), record.to_dict(), default=_json_default)
        self.records[name] = record
        return record


# ----------------------------------------------------------------------------------------------- result
@dataclass
class DemoResult:
    """What :func:`run_demo` returns.

    Attributes
    ----------
    folder : Path
        The demo folder.
    plan : DemoPlan
    stages : dict
        ``{name: StageRecord}`` in stage order.
    report_html, report_json : Path
        The report files.
    wall_time : float
        Wall time of this run [s].
    """

    folder: Path
    plan: DemoPlan
    stages: dict
    report_html: Path
    report_json: Path
    wall_time: float


# ----------------------------------------------------------------------------------------------- stages
def _sample_settings(plan: DemoPlan):
    from .dem.settings import SampleSettings
    return SampleSettings(width_ratio=plan.width_ratio, seed=plan.seed)


def _load_or_generate_sample(folder: Path, settings, engine, n_points: int):
    """The demo's bed: reused when a previous run left the same one."""
    from .dem.sample import Sample, generate_sample
    try:
        sample = Sample.load(folder)
        if sample.settings == settings and len(sample.impact_points) == n_points:
            return sample
    except SampleError:
        pass
    return generate_sample(settings, folder, engine=engine, n_points=n_points)


def stage_sample(out: Path, plan: DemoPlan, engine_spec, say) -> tuple:
    """Stage 1: the bed (LAMMPS gravity deposition) and its picture."""
    from .engine import find_engine
    from .report.figures import bed_figure

    settings = _sample_settings(plan)
    engine = find_engine(engine_spec)
    say(f"      {settings.width:.1f} m wide disc bed (R_m = {settings.mean_radius} m, H = {settings.depth:.2f} m, "
        f"seed {plan.seed}) with {engine.version}")
    sample = _load_or_generate_sample(out / "sample", settings, engine, plan.n_points)
    bed = sample.bed()
    fig = bed_figure(bed["x"], bed["y"], bed["radius"], out / "bed.png", impact_points=sample.impact_points,
                     title=f"Soil sample: {sample.n_grains} discs, porosity {sample.porosity:.3f}, "
                           f"{settings.width:.1f} m wide (red ticks: the {len(sample.impact_points)} impact points)")
    say(f"      porosity {sample.porosity:.4f}, {sample.n_grains} grains, mass ratio {sample.mass_ratio:.2f}, "
        f"dt {sample.timestep:.3g} s")
    data = {"grain_shape": settings.grain_shape, "mean_radius": settings.mean_radius, "width": settings.width,
            "depth": sample.depth, "porosity": sample.porosity, "n_grains": sample.n_grains,
            "mass_ratio": sample.mass_ratio, "timestep": sample.timestep, "n_points": len(sample.impact_points),
            "seed": plan.seed, "generation_friction_deg": settings.generation_friction_deg,
            "engine": engine.describe(), "deposit_steps": sample.metadata.get("deposit_steps"),
            "settled": sample.metadata.get("settled")}
    return data, [sample.folder / "sample.json", sample.bed_file, fig], "done"


def stage_campaign(out: Path, plan: DemoPlan, say) -> tuple:
    """Stage 2: the reduced impact campaign at R_b = R_m, ``impacts.csv`` and ``summary.json``."""
    from .campaign.config import CampaignConfig
    from .campaign.database import UNITS, load_database
    from .campaign.run import run_campaign
    from .dem.sample import Sample

    sample = Sample.load(out / "sample")
    config = CampaignConfig.from_dict({"campaign": {"n_points": plan.n_points},
                                       "samples": {"folders": [str(sample.folder)]}, "grid": plan.grid})
    g = plan.grid
    say(f"      {plan.n_points} impact points x {len(g['speed'])} V x {len(g['angle_deg'])} alpha x "
        f"{len(g['spin'])} omega = {plan.n_impacts} impacts (R_b = R_m)")
    summary = run_campaign(config, out / "campaign")
    if summary.get("n_failed"):
        raise DemoError(f"campaign: {summary['n_failed']} impacts failed ({summary['failed_chunks'][:3]}); "
                        f"run the demo again to retry them (finished impacts are kept)")
    table = load_database(out / "campaign")
    table.to_csv(out / "impacts.csv", index=False)
    ok = table[table["status"] == "ok"]
    by_angle = ok.groupby("alpha")[["vx_re", "vy_re", "Rw_re"]].agg(["mean", "std"])
    say(f"      {len(table)} impacts in the database ({summary['n_run']} run now, {summary['n_skipped']} already "
        f"done); by status: {summary['counts']}")
    with pd.option_context("display.width", 160, "display.max_columns", 20):
        say("      reflected generalized velocity [m/s] by incident angle alpha [deg]:\n"
            + by_angle.round(3).to_string())
    legacy = {"rockpipe_version": __version__, "seed": plan.seed,
              "sample": {k: v for k, v in sample.to_dict().items() if k != "impact_points"},
              "n_impacts": int(len(table)), "status_counts": summary["counts"],
              "per_config": json.loads(summary["per_config"].to_json(orient="index")), "units": UNITS}
    write_json_atomic(out / "summary.json", legacy, default=_json_default)
    rows = [[float(a)] + [float(v) for v in by_angle.loc[a].to_numpy()] for a in by_angle.index]
    data = {"n_impacts": int(len(table)), "n_ok": int(len(ok)), "status_counts": summary["counts"],
            "n_run": summary["n_run"], "n_skipped": summary["n_skipped"], "grid": plan.grid,
            "n_points": plan.n_points, "radius_ratio": 1.0,
            "by_angle": {"columns": ["alpha [deg]", "vx_re mean", "vx_re sd", "vy_re mean", "vy_re sd",
                                     "Rw_re mean", "Rw_re sd"], "rows": rows}}
    return data, [out / "impacts.csv", out / "summary.json"], "done"


def stage_fit(out: Path, plan: DemoPlan, say) -> tuple:
    """Stage 3: the hierarchical bouncing model (marginal program), diagnostics, R coefficients, Figure 7."""
    from .bouncing.compare import simplified_check
    from .bouncing.library import fit_library
    from .bouncing.plots import figure7
    from .bouncing.simulate import COEFFICIENTS

    say(f"      Stan, marginal model (A_p integrated out), {plan.chains} chains x ({plan.warmup} + {plan.draws}) "
        f"draws, seed {plan.seed}; the first run compiles the program (about a minute)")
    try:
        library = fit_library(out / "campaign", out / "library", model="marginal", chains=plan.chains,
                              warmup=plan.warmup, draws=plan.draws, seed=plan.seed,
                              progress=lambda message: say(f"      {message}"))
    except TimeoutError as exc:   # asyncio.TimeoutError is TimeoutError from Python 3.11 on
        load = ", ".join(f"{v:.1f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
        raise DemoError("fit: PyStan gave up waiting for httpstan (its HTTP client times out after 5 minutes; "
                        f"compiling the Stan program on a loaded machine can take longer: load average {load}). "
                        "Run the demo again: the bed and the campaign are kept, and a program compiled "
                        "meanwhile is found in httpstan's cache") from exc
    if not len(library):
        raise DemoError(f"fit: no configuration could be fitted: {library.errors}")
    cid = library.config_ids[0]
    entry = library.index[cid]
    idata = library.idata(cid)
    M, S = library.draws(cid)
    q5, q95 = np.percentile(M, [5, 95], axis=0)
    sd = np.sqrt(np.maximum(np.einsum("nii->ni", S), 0.0))
    coefficients = [{"name": name, "mean": float(M[:, i].mean()), "q5": float(q5[i]), "q95": float(q95[i]),
                     "s_mean": float(sd[:, i].mean())} for i, name in enumerate(COEFFICIENTS)]
    check = simplified_check(idata)
    r = {comp: {k: (bool(v) if k == "ok" else float(v)) for k, v in row.items()}
         for comp, row in check.to_dict(orient="index").items()}
    fig = figure7(library, [cid], out / "figure7.png")
    diag = {k: entry.get(k) for k in ("diagnostics_ok", "rhat", "ess_bulk", "ess_tail", "divergences",
                                      "treedepth_saturation", "bfmi", "failures")}
    say(f"      M_a (posterior mean, a_xx .. a_ww): " + " ".join(f"{c['mean']:+.3f}" for c in coefficients))
    say(f"      diagnostics {'ok' if diag['diagnostics_ok'] else 'NOT ok'}: max R-hat {diag['rhat']:.4f}, "
        f"min ESS bulk {diag['ess_bulk']:.0f} / tail {diag['ess_tail']:.0f}, {diag['divergences']} divergences")
    say("      R coefficient (median over points): " + ", ".join(f"{c} {v['median_R']:.3f}" for c, v in r.items()))
    data = {"config_id": cid, "grain_shape": entry.get("grain_shape"), "rb_rm": entry.get("rb_rm"),
            "porosity": entry.get("porosity"), "n_points": entry.get("n_points"), "n_impacts": entry.get("n_impacts"),
            "model": entry.get("model"), "chains": plan.chains, "warmup": plan.warmup, "draws": plan.draws,
            "seed": plan.seed, "backend": idata.attrs.get("backend"),
            "backend_version": idata.attrs.get("backend_version"), "stan_version": idata.attrs.get("stan_version"),
            "fit_seconds": entry.get("fit_seconds"), "diagnostics": diag, "coefficients": coefficients,
            "R": r, "R_threshold": float(check.attrs["threshold"]), "simplified_ok": bool(check.attrs["ok"])}
    outputs = [out / "library" / "index.json", out / "library" / entry["file"], fig]
    return data, outputs, "done"


def _scenario_digest(scenario) -> dict:
    return {role: sha256_file(p) for role, p in sorted(scenario.input_files().items())}


def _law_digest(fit_record: StageRecord, shipped: Path | None) -> dict:
    d = {"fit": {k: v for k, v in fit_record.outputs.items() if k.startswith("library/")}}
    if shipped is not None:
        d["shipped"] = {str(p.relative_to(shipped)): sha256_file(p) for p in sorted(shipped.glob("*")) if p.is_file()}
    return d


def stage_trajectories(out: Path, plan: DemoPlan, scenario, shipped: Path | None, say) -> tuple:
    """Stage 4: the scenario's boulders with the fitted law, run folder, EL1 vs Table 2, hazard maps."""
    from .report.figures import el1_figure, hazard_maps
    from .report.hazard import PAPER_EL1, distance_to_polyline, line_statistics, pass_frequency_limit, \
        table2_comparison
    from .trajectory.engine import cell_statistics, simulate
    from .trajectory.grid import Raster
    from .trajectory.outputs import contour_lines, write_outputs

    t0 = time.perf_counter()
    surf, zones, release, _, lines = scenario.load()
    needed = needed_rb_rm(scenario.soils, release)
    law, shapes, law_info = choose_bounce_law(out / "library", scenario.soils, needed, shipped)
    zones = relabel_zones(zones, shapes)
    say(f"      bounce law: {law_info['source']}" + (" (stand-in, see the report)" if law_info["substitute"] else ""))
    say(f"      {scenario.n_boulders} boulders, seed {scenario.seed}, on {scenario.source_path} "
        f"(the first run compiles the trajectory kernel, about a minute)")
    t1 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        result = simulate(surf, zones, release, law, scenario.n_boulders, scenario.seed,
                          lines=[p for _, p in lines], progress=_progress_bar(scenario.n_boulders),
                          **scenario.simulate_kwargs)
    t2 = time.perf_counter()
    result.settings["density"] = release.density
    result.settings["warnings"] = [str(w.message) for w in caught]
    result.settings["bounce_law"] = law_info
    o = scenario.outputs
    folder = out / "trajectories"
    manifest = write_outputs(result, folder, surf, lines=lines, inputs=scenario.input_files(), scenario=scenario.source,
                             contour_level=o["contour_level"], percentiles=tuple(o["percentiles"]),
                             trajectories=o["trajectories"], histogram_bins=o["histogram_bins"], png=o["png"],
                             timings={"load": round(t1 - t0, 3), "simulate": round(t2 - t1, 3)})
    origin = np.nanmean(result.release_position[:, :2], axis=0)
    line_stats = []
    for k, (name, poly) in enumerate(lines):
        st = line_statistics(result.line_crossed[:, k], result.line_hmax[:, k], result.line_ecmax[:, k])
        st.update(line=name, distance_from_release=distance_to_polyline(origin, poly))
        line_stats.append(st)
    g = result.cell_grid
    xc, yc = g.centres()
    level = o["contour_level"]
    limit = pass_frequency_limit(result.pass_frequency, xc, yc, origin, level)
    figures = []
    el1 = next((s for s in line_stats if s["line"] == "EL1"), line_stats[0] if line_stats else None)
    if el1 is not None:
        k = [s["line"] for s in line_stats].index(el1["line"])
        cr = result.line_crossed[:, k]
        figures.append(el1_figure(result.line_hmax[cr, k], result.line_ecmax[cr, k], out / "el1_table2.png",
                                  reference=PAPER_EL1, line=el1["line"]))
    e_st = cell_statistics(result, "energy", (95,))
    h_st = cell_statistics(result, "height", (95,))
    cont = contour_lines(Raster(result.pass_frequency, g), level)
    figures.append(hazard_maps(g.x0, g.y0, g.dx, g.dy,
                               [("pass frequency", result.pass_frequency, "pass frequency [-]", True),
                                ("95th percentile of the kinetic energy", e_st["p95"] / 1e3, "energy p95 [kJ]", True),
                                ("95th percentile of the passing height", h_st["p95"], "height p95 [m]", False)],
                               out / "hazard_maps.png", contour=cont, lines=lines, release=origin[None], level=level))
    radius = result.radius
    imp = result.impacts
    gain = None
    if imp is not None and len(imp) and {"E_in", "E_out"} <= set(imp.columns):
        law_bounce = ~imp["rolled"].astype(bool) if "rolled" in imp else np.ones(len(imp), bool)
        if law_bounce.any():   # a bounce of the law that leaves with more kinetic energy than it came in with
            gain = float((imp.loc[law_bounce, "E_out"] > imp.loc[law_bounce, "E_in"]).mean())
    data = {"scenario": str(scenario.source_path), "n_boulders": int(result.n_boulders), "seed": int(result.seed),
            "engine": result.settings.get("engine"), "simulate_seconds": round(t2 - t1, 2),
            "law": law_info, "n_clamped": int(result.n_clamped), "energy_gain_share": gain,
            "energy_cap": bool(result.settings.get("energy_cap", False)),
            "n_capped": int(getattr(result, "n_capped", 0)),
            "warnings": result.settings["warnings"][:5],
            "end_reasons": manifest["end_reasons"], "n_impacts": manifest["n_impacts"],
            "runout_stopped": manifest["runout_stopped"], "lines": line_stats, "el1": el1,
            "table2": table2_comparison(el1) if el1 is not None else [], "table2_reference": PAPER_EL1,
            "pass_frequency_limit": limit, "release_origin": origin.tolist(),
            "boulder_radius": {"mean": float(radius.mean()), "p1": float(np.percentile(radius, 1)),
                               "p99": float(np.percentile(radius, 99))},
            "volume": list(release.volume), "fall_height": release.fall_height,
            "soils": {str(z): {"R_m": s.mean_radius, "grain_shape": s.grain_shape, **s.extra}
                      for z, s in scenario.soils.items()},
            "rb_range_seed": RB_RANGE_SEED, "grid": manifest["grid"], "run_folder": "trajectories"}
    if el1 is not None:
        say(f"      {el1['line']}: reached by {100 * el1['reach_probability']:.1f} %; H^max {el1['H_mean']:.2f} +- "
            f"{el1['H_sd']:.2f} m, Ec^max {el1['Ec_mean']:.0f} +- {el1['Ec_sd']:.0f} kJ "
            f"(paper experiments 1.4 +- 1.1 m, 205 +- 169 kJ)" if el1["n_crossed"] else
            f"      {el1['line']}: reached by nobody")
    outputs = [folder / "manifest.json"] + [folder / rel for rel in manifest["files"]] + figures
    return data, outputs, "done"


def _progress_bar(n: int):
    """A tqdm bar's update on a terminal (stderr), else None."""
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm
    bar = tqdm(total=n, unit="boulder", desc="      trajectories", file=sys.stderr, leave=False)
    return bar.update


# ------------------------------------------------------------------------------------------------ diagnosis
def diagnosis_available() -> bool:
    """Whether this version has :func:`rockpipe.diagnose.diagnose_trajectory` and its trajectory level."""
    try:
        from .diagnose import diagnose_trajectory  # noqa: F401
        from .diagnose.trajectory import TrajectoryLevel  # noqa: F401
    except ImportError:
        return False
    return True


#: The effect hidden in the synthetic recordings of the diagnosis stage (a catalogued mechanism).
HIDDEN_EFFECT = {"mechanism": "zone_dissipation", "location": "zone 1", "value": 0.15}
#: Recorded boulders of the synthetic field campaign (the paper's campaign had about 100).
N_RECORDED = 200


def synthetic_recordings(scenario, hidden: dict, n: int, seed: int) -> pd.DataFrame:
    """Field recordings made by ``scenario`` with one hidden mechanism switched on (seeded).

    Rows without ``line``: stop points ``x, y`` [m]; rows with ``line``: ``height`` [m], ``energy`` [kJ],
    ``speed`` [m/s] and the crossing point ``x, y`` [m] at the line (the observation schema of
    :mod:`rockpipe.diagnose`).
    """
    from .diagnose.trajectory import TrajectoryLevel

    level = TrajectoryLevel(scenario, n_boulders=n)
    cand = next((c for c in level.candidates()
                 if c.mechanism == hidden["mechanism"] and c.location == hidden["location"]), None)
    if cand is None:
        raise DemoError(f"diagnosis: the hidden effect {hidden['mechanism']} at {hidden['location']} is not in "
                        f"the catalogue of this scenario: {[(c.mechanism, c.location) for c in level.candidates()]}")
    sample = level.simulate(cand, hidden["value"], seed)
    stops = sample.stops[["x", "y"]].assign(line=None, height=np.nan, energy=np.nan, speed=np.nan)
    lines = sample.lines
    return pd.concat([stops, lines], ignore_index=True)[["line", "x", "y", "height", "energy", "speed"]]


def stage_diagnosis(out: Path, plan: DemoPlan, scenario, say) -> tuple:
    """Stage 5: one trajectory-level diagnosis on synthetic recordings, or a labelled 'not available' record."""
    if not diagnosis_available():
        message = "diagnosis: not available in this version (rockpipe.diagnose.diagnose_trajectory is missing)"
        say(f"      {message}")
        return {"available": False, "message": message}, [], "unavailable"
    from .diagnose import diagnose_trajectory

    folder = out / "diagnosis"
    folder.mkdir(parents=True, exist_ok=True)
    hidden = dict(HIDDEN_EFFECT)
    say(f"      synthetic recordings: {N_RECORDED} boulders of the scenario (its own bounce law) with a hidden "
        f"effect, seed {DIAGNOSIS_SEED}; diagnosis with {plan.diagnosis_boulders} boulders per simulation, seed "
        f"{DIAGNOSIS_SEED + 1}")
    observed = synthetic_recordings(scenario, hidden, N_RECORDED, DIAGNOSIS_SEED)
    observed.to_csv(folder / "recordings.csv", index=False)
    result = diagnose_trajectory(observed, scenario, folder, seed=DIAGNOSIS_SEED + 1, progress=sys.stderr.isatty(),
                                 n_boulders=plan.diagnosis_boulders)
    mech = result.mechanism or {}
    named = mech.get("name") if isinstance(mech, dict) else str(mech)
    where = mech.get("location") if isinstance(mech, dict) else None
    correct = named == hidden["mechanism"] and (where == hidden["location"] or where is None)
    say(f"      verdict {result.verdict}, mechanism {named} at {where} (hidden: {hidden['mechanism']} at "
        f"{hidden['location']}, {'found' if correct else 'NOT found'})")
    data = {"available": True, "hidden": hidden, "n_recorded": N_RECORDED, "n_boulders": plan.diagnosis_boulders,
            "seed": DIAGNOSIS_SEED + 1, "recordings_seed": DIAGNOSIS_SEED, "verdict": result.verdict,
            "mechanism": named, "location": where, "found_hidden_effect": bool(correct),
            "parameters": result.parameters, "n_mismatch": len(result.mismatch),
            "mismatch": result.mismatch[:5], "fit_before": result.fit_before, "fit_after": result.fit_after,
            "report_html": str(Path(result.report_html).resolve().relative_to(out.resolve())),
            "report_json": str(Path(result.report_json).resolve().relative_to(out.resolve())),
            "scenario_law": "the scenario's own [bounce] law"}
    return data, [folder / "recordings.csv", Path(result.report_json), Path(result.report_html)], "done"


# ------------------------------------------------------------------------------------------------ provenance
def _package_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version
    out = {}
    for name in ("numpy", "scipy", "pandas", "matplotlib", "arviz", "pystan", "httpstan", "numba", "lammps",
                 "rasterio", "meshio"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def _source_commit(root: Path) -> str | None:
    """The checkout's commit, read from ``.git`` (no git process)."""
    git = root / ".git"
    try:
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        if (git / ref).is_file():
            return (git / ref).read_text().strip()
        for line in (git / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split()[0]
    except OSError:
        return None
    return None


def provenance(plan: DemoPlan, load_start) -> dict:
    """Versions, seeds, host and load of this run."""
    return {"rockpipe_version": __version__, "source_commit": _source_commit(Path(__file__).resolve().parents[1]),
            "python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
            "load_average_start": list(load_start) if load_start else None,
            "load_average_end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "packages": _package_versions(), "command": " ".join(sys.argv) if sys.argv else None,
            "seeds": {"sample": plan.seed, "fit": plan.seed, "rb_rm_range (law selection)": RB_RANGE_SEED,
                      "diagnosis recordings": DIAGNOSIS_SEED, "diagnosis": DIAGNOSIS_SEED + 1}}


# ------------------------------------------------------------------------------------------------ run
def _check_folder(out: Path, plan: DemoPlan) -> None:
    """Refuse a folder left by another mode or seed (its stages would not match)."""
    p = out / STAGE_DIR / DEMO_FILE
    want = {"mode": plan.mode, "seed": plan.seed}
    if p.is_file():
        try:
            have = json.loads(p.read_text())
        except ValueError:
            have = {}
        if {k: have.get(k) for k in want} != want:
            raise InputError("--out", str(out), f"an empty folder or one of a previous demo with mode "
                                                f"{have.get('mode')!r} and seed {have.get('seed')}: this run is "
                                                f"mode {plan.mode!r}, seed {plan.seed}; choose another --out")
    else:
        (out / STAGE_DIR).mkdir(parents=True, exist_ok=True)
        write_json_atomic(p, want)


def run_demo(out, *, engine=None, mode: str | None = None, quick: bool = False, seed: int = 1,
             scenario=None, boulders: int | None = None, trajectory_seed: int | None = None,
             say=None) -> DemoResult:
    """Run (or resume) the main job into ``out``; see the module docstring.

    Parameters
    ----------
    out : path
        Demo folder (created; a previous run of the same mode and seed is resumed).
    engine : str, optional
        DEM engine (``--engine``), found as usual when None.
    mode : {"quick", "default", "full"}, optional
        Size of the run (``quick=True`` is ``mode="quick"``).
    seed : int
        Seed of the bed and of the fit.
    scenario : path, optional
        Trajectory scenario (default: the shipped ``scenarios/vaujany/scenario.toml``).
    boulders, trajectory_seed : int, optional
        Override the scenario's ``simulation.n_boulders`` / ``simulation.seed``.
    say : callable, optional
        Progress printer (default: ``print`` with flush).

    Returns
    -------
    DemoResult
    """
    from .report.main_job import write_report
    from .trajectory.scenario import load_scenario

    say = say or (lambda msg: print(msg, flush=True))
    mode = mode or ("quick" if quick else "default")
    plan = DemoPlan.for_mode(mode, seed=seed, scenario=scenario, boulders=boulders, trajectory_seed=trajectory_seed)
    if not plan.scenario.is_file():
        raise InputError("--scenario", str(plan.scenario), "an existing scenario file (the shipped one is "
                                                           "scenarios/vaujany/scenario.toml in a source checkout)")
    load_start = os.getloadavg() if hasattr(os, "getloadavg") else None
    started = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_folder(out, plan)
    sc = load_scenario(plan.scenario, overrides={"n_boulders": plan.n_boulders, "seed": plan.trajectory_seed})
    shipped = find_shipped_library()
    say(f"rockpipe {__version__} main job, mode {mode}, into {out.resolve()}")
    runner = StageRunner(out, say)
    settings = _sample_settings(plan)
    rec = runner.run("sample", {"settings": settings.to_dict(), "n_points": plan.n_points},
                     lambda: stage_sample(out, plan, engine, say), label="soil sample")
    campaign_key = {"sample": rec.outputs, "grid": plan.grid, "n_points": plan.n_points}
    old = load_record(out, "campaign")
    if old is not None and old.key.get("sample") != _canonical(rec.outputs) and (out / "campaign").is_dir():
        # the database resumes by configuration, not by bed: impacts on a previous bed must not be kept
        say("      the bed changed since the last campaign: its database is discarded")
        shutil.rmtree(out / "campaign")
    rec = runner.run("campaign", campaign_key, lambda: stage_campaign(out, plan, say), label="reduced impact campaign")
    from .bouncing.fit import ADAPT_DELTA, DEFAULT_ADAPT_DELTA   # lazy: Stan stack
    marginal_adapt_delta = DEFAULT_ADAPT_DELTA.get("marginal", ADAPT_DELTA)
    rec = runner.run("fit", {"impacts": rec.outputs.get("impacts.csv"), "model": "marginal", "chains": plan.chains,
                             "warmup": plan.warmup, "draws": plan.draws, "seed": plan.seed,
                             "adapt_delta": marginal_adapt_delta},
                     lambda: stage_fit(out, plan, say), label="bouncing model (Stan)")
    fit_rec = rec
    traj_key = {"scenario": _scenario_digest(sc), "n_boulders": sc.n_boulders, "seed": sc.seed,
                "law": _law_digest(fit_rec, shipped)}
    rec = runner.run("trajectories", traj_key, lambda: stage_trajectories(out, plan, sc, shipped, say),
                     label=f"{sc.n_boulders} trajectories on {plan.scenario.parent.name}")
    runner.run("diagnosis", {"available": diagnosis_available(), "scenario": traj_key["scenario"],
                             "seed": DIAGNOSIS_SEED, "hidden": HIDDEN_EFFECT, "n_recorded": N_RECORDED,
                             "n_boulders": plan.diagnosis_boulders},
               lambda: stage_diagnosis(out, plan, sc, say), label="diagnosis")
    say(f"[{len(STAGES)}/{len(STAGES)}] report ...")
    wall = time.perf_counter() - started
    html_path, json_path, summary = write_report(out, mode=mode, records=runner.records,
                                                 provenance=provenance(plan, load_start), wall_time=wall)
    say("\nsummary:")
    for line in summary:
        say(f"  - {line}")
    say(f"\nwrote {html_path} and {json_path} in {time.perf_counter() - started:.1f} s")
    return DemoResult(out, plan, dict(runner.records), html_path, json_path, time.perf_counter() - started)


# ------------------------------------------------------------------------------------------------ CLI
def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``rockpipe demo`` on the main parser's sub-parsers."""
    p = subparsers.add_parser("demo", help="the main job: soil, impacts, bouncing model, 10,000 trajectories, "
                                           "report.html")
    p.add_argument("--out", default="rockpipe-demo", help="output folder; a previous run is resumed "
                                                          "(default: %(default)s)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="a smaller bed, 72 impacts, a short fit, 1,000 boulders")
    size.add_argument("--full", action="store_true", help="the paper-sized campaign: 100 points x the whole "
                                                          "Table 2 grid (15,000 impacts; hours on 2 cores)")
    p.add_argument("--seed", type=int, default=1, help="seed of the bed and the fit (default 1)")
    p.add_argument("--scenario", default=None, help="trajectory scenario (default: the shipped "
                                                    "scenarios/vaujany/scenario.toml)")
    p.add_argument("--boulders", type=int, default=None, help="number of trajectories (default: the mode's, "
                                                              "10,000 from the scenario)")
    p.add_argument("--trajectory-seed", type=int, default=None, help="seed of the trajectories (default: the "
                                                                     "scenario's)")
    p.add_argument("--engine", default=None,
                   help="'python' (in-process LAMMPS) or the path of an lmp executable; default: $ROCKPIPE_LMP, "
                        "then the in-process binding, then lmp on the PATH")
    p.set_defaults(func=_cmd_demo)
    return p


def _cmd_demo(args) -> int:
    mode = "quick" if args.quick else "full" if args.full else "default"
    run_demo(Path(args.out), engine=args.engine, mode=mode, seed=args.seed, scenario=args.scenario,
             boulders=args.boulders, trajectory_seed=args.trajectory_seed)
    return 0

"""The blind benchmark: recordings generated with one hidden mechanism, diagnosed without telling.

:func:`run_benchmark` draws ``cases`` cases from ``seed``:

* trajectory level (the synthetic slope of :mod:`.synthetic`): a null case (no mechanism),
  ``zone_dissipation`` in a random zone with a random factor, ``forest`` and ``terrain_roughness``
  in a random band along the slope (random start and length, so it never matches a candidate band
  exactly) with a random magnitude (roughness: another random-field realisation than the
  candidates'), and an out-of-catalogue side slope (the terrain tilted sideways by 2-5 deg);
* impact level (:func:`rockpipe.diagnose.impact_sim.simulate_impacts`, the DEM): a null case, one of
  the five mechanisms with a random magnitude, and an out-of-catalogue inclined ground: the soil
  surface at the impact points dips 8-12 deg along the boulder's travel, while the set-up describes it
  level and the recordings are taken in the level frame (:func:`inclined_ground_recordings`). Before
  the draw the described set-up is recorded once and diagnosed as far as its detection limits
  (:func:`design_detection`); a magnitude is drawn beyond its mechanism's limit where the limit lies
  inside the drawn span, and the case is marked ``resolvable``.

The recordings of a case use their own seeds (never the diagnosis's). The diagnosis sees only the
recordings and the described set-up; it keeps its root seed across cases, so its baseline,
signature and grid simulations are computed once per set-up and reused (the cache of the level).

Scores: share of effect cases with the right mechanism at the right location (trajectory: the
named zone, or a named band overlapping the hidden area most or by at least half the shorter of
the two, :func:`band_located`), share of null cases found
"consistent", share of out-of-catalogue cases reported "unexplained" (or consistent when the
effect is too weak to be located), and whether the fit improved (deviance and PSIS-LOO) in every
correctly named case. Targets: >= 90 %, >= 95 %, all. At the impact level the naming target is
scored on the resolvable effect cases: a mechanism the recording design cannot resolve anywhere in its
span (porosity with 576 recordings, session 13) is drawn and reported, and the score counting every
effect case is reported beside it (``targets_met_counting_every_effect_case``).
"""

from __future__ import annotations

import json
import logging
import re
import time
from pathlib import Path

import numpy as np
import pandas as pd

from rockpipe.errors import InputError

log = logging.getLogger(__name__)

#: Observed boulders (trajectory) per case.
N_OBSERVED = 300
#: Simulated boulders per diagnosis simulation.
N_SIMULATED = 3000
#: The benchmark's synthetic slope (:func:`rockpipe.diagnose.synthetic.write_synthetic_scenario`): four
#: release points 15 m apart across a 110 m wide slope, and recordings that say which one each boulder
#: started from. With one release a rough band near it can deflect the whole cloud as a sideways tilt
#: does; a tilt moves every release's cloud alike, a field each its own way (docs/diagnose_runs.md, session 8).
SLOPE = {"n_releases": 4, "release_spacing": 15.0, "width": 110.0}
#: Case kinds and their draw weights at the trajectory level.
TRAJECTORY_KINDS = {"null": 0.25, "zone_dissipation": 0.25, "forest": 0.15, "terrain_roughness": 0.2,
                    "side_slope": 0.15}
#: The impact level's out-of-catalogue control is the inclined ground. Until session 17 it was a boulder
#: 2-3 times denser than described ("dense_boulder", still available to :func:`impact_truth`): 7 of the
#: 15 drawn since run 3 were named contact damping, and post hoc a boulder 2.13 times denser and its damping
#: fit, simulated on the same beds, differ by noise only in every check (largest of 32 z values 1.90,
#: docs/diagnose_runs.md, run 15). A control that is a look-alike of a catalogue mechanism cannot show
#: that an unexplained mismatch is reported as such.
IMPACT_KINDS = {"null": 0.25, "contact_damping": 0.13, "rolling_resistance": 0.13, "porosity": 0.13,
                "grain_shape": 0.13, "soil_depth": 0.13, "inclined_ground": 0.1}
OUT_OF_CATALOGUE = ("side_slope", "dense_boulder", "inclined_ground")
#: Dip of the inclined ground [deg] (drawn uniformly). Chosen on development sets (seed-71 conditions, new
#: recordings, obs seeds 7_750_000+; docs/diagnose_runs.md, "Session 17"): 3 and 4.5 deg were consistent (no
#: check past its bar), 8 and 12 deg unexplained, every candidate's fit failing its omnibus check. A control
#: below what the checks see would score "not named" without showing anything.
INCLINED_GROUND_DIP = (8.0, 12.0)
#: Impact level: recorded conditions per case, beds they are spread over, simulated beds
#: (replicates) per diagnosis simulation, bisection steps of the fit, bed width / R_m and impact
#: points per bed of the benchmark's set-up (small beds: a disc bed settles in 2-5 s, a clump bed in 20-50 s).
#: Session 8: 576 recordings, each condition simulated once (``IMPACT_SIM_PER_CONDITION``, spread over
#: the simulated beds as the recordings are over theirs): the sampling variance of a component's mean
#: difference is that of 384 recordings simulated 3 times each, at the DEM cost of 576 impacts.
#: Session 12: the recordings are spread over 24 beds (24 drops each, as a field campaign drops at many
#: places) and each simulation over 12, not 3 and 3. On these 6 m beds of about 60 grains the bed means
#: scatter as much as a porosity change of 0.1 moves them (session 11: e_n sd 0.027 over 24 beds), and at
#: 576 recordings that bed term, ``v_k (1 / B_o + 1 / B_s)``, was 1.67 times the sampling variance (session
#: 8); 1/24 + 1/12 is 0.19 of 1/3 + 1/3. The impacts per simulation stay 576: the beds cost 2-5 s each
#: (clumps 20-50 s; the clump beds of the level's seeds are shared by every case of a run).
IMPACT_N_OBSERVED, IMPACT_OBS_BEDS, IMPACT_REPLICATES, IMPACT_REFINE = 576, 24, 12, 2
IMPACT_SIM_PER_CONDITION = 1
#: Scatter beds of the bed variance (``ImpactLevel.scatter_beds``; 12 + 18 = 30 beds of the described
#: set-up, simulated once per level on every 3rd recorded condition, 192). With 576 recordings the bed term
#: weighs in every test, so its estimate decides their calibration: on 20 fresh null sets (session 8, dev
#: conditions) 15 beds gave 1 false alarm and mean z^2 1.26, 30 beds none and 1.04.
IMPACT_SCATTER_BEDS = 18
IMPACT_WIDTH_RATIO, IMPACT_POINTS = 20.0, 30
#: Share of the way from the baseline to the far end of a mechanism's allowed range over which the impact
#: benchmark draws a hidden magnitude; the last tenth is left so that the fit's grid reaches past the truth.
IMPACT_DRAW_SPAN = (0.4, 0.9)
#: Case number whose recording seed the design reference uses (:func:`design_detection`); runs draw fewer.
DESIGN_CASE = 999


def _kinds(weights: dict, n: int, rng, available) -> list[str]:
    """``n`` case kinds: one of each available kind first (so every kind is present), then weighted draws."""
    names = [k for k in weights if k in available]
    p = np.array([weights[k] for k in names])
    p = p / p.sum()
    first = list(names)[:n]
    rest = list(rng.choice(names, n - len(first), p=p)) if n > len(first) else []
    out = first + [str(k) for k in rest]
    rng.shuffle(out)
    return out


def overlap(a: tuple, b: tuple) -> float:
    """Length of the overlap of two intervals [m]."""
    return max(0.0, min(a[1], b[1]) - max(a[0], b[0]))


def trajectory_cases(n: int, seed: int, level) -> list[dict]:
    """Draw the hidden truth of ``n`` trajectory cases (kind, location, magnitude, seeds)."""
    rng = np.random.default_rng(seed)
    avail = set(level.available) | {"null", "side_slope"}
    kinds = _kinds(TRAJECTORY_KINDS, n, rng, avail)
    s_end = level.bands[-1][1]
    cases = []
    for i, kind in enumerate(kinds):
        c = {"case": i, "kind": kind, "obs_seed": int(1_000_000 + 1000 * seed + i), "location": None,
             "value": None}
        if kind == "zone_dissipation":
            c["zone"] = int(rng.choice(level.zones.ids))
            c["location"] = f"zone {c['zone']}"
            c["value"] = float(rng.uniform(0.15, 0.6))
        elif kind in ("forest", "terrain_roughness"):
            length = float(rng.uniform(0.25, 0.4) * s_end)
            a = float(rng.uniform(0.0, s_end - length))
            c["area"] = (round(a, 1), round(a + length, 1))
            c["location"] = f"s {a:.0f}-{a + length:.0f} m"
            c["value"] = float(rng.uniform(300, 1200) if kind == "forest" else rng.uniform(0.4, 1.2))
            c["roughness_seed"] = int(rng.integers(0, 2**31))
        elif kind == "side_slope":
            c["value"] = float(rng.uniform(2.0, 5.0)) * float(rng.choice([-1, 1]))
            c["location"] = "everywhere"
        cases.append(c)
    return cases


def trajectory_observations(case: dict, gen):
    """Simulate the recordings of a case with the generator level ``gen`` (its own boulder count).

    Records a field campaign could not have made are dropped, as the impact level drops failed
    impacts: a line crossing without a finite passing height or energy (seed 7717 case 10, a side
    slope of -4.5 deg: 2 of 603 line records had no height) and a stop point without finite coordinates.
    """
    from .name import Candidate
    from .trajectory import TRAJECTORY_MECHANISMS, band_polygon
    kind = case["kind"]
    if kind == "null":
        return _recordable(gen.simulate(None, None, case["obs_seed"]))
    if kind == "side_slope":
        return _recordable(gen.simulate(None, None, case["obs_seed"], extra={"tilt_deg": case["value"]}))
    info = TRAJECTORY_MECHANISMS[kind]
    spec = {"zone": case["zone"]} if kind == "zone_dissipation" else \
        {"polygon": band_polygon(gen._origin, gen._axis, *case["area"])}
    cand = Candidate(kind, case["location"], info.parameter, info.units, info.baseline, info.allowed, (),
                     info.doc, spec)
    return _recordable(gen.simulate(cand, case["value"], case["obs_seed"],
                                    extra={"roughness_seed": case.get("roughness_seed", 1)}))


def _recordable(sample):
    """``sample`` without the stop points and line records that have non-finite values (a new sample)."""
    from .trajectory import TrajectorySample
    stops = sample.stops[np.isfinite(sample.stops[["x", "y"]].to_numpy(float)).all(1)]
    lines = sample.lines[np.isfinite(sample.lines[["height", "energy"]].to_numpy(float)).all(1)]
    if len(stops) == len(sample.stops) and len(lines) == len(sample.lines):
        return sample
    return TrajectorySample(stops.reset_index(drop=True), lines.reset_index(drop=True), len(stops))


def _trajectory_correct(case: dict, result, bands) -> bool:
    if case["kind"] in ("null",):
        return result.verdict == "consistent"
    if case["kind"] in OUT_OF_CATALOGUE:
        return result.verdict in ("unexplained", "consistent")
    if result.verdict != "missing_physics" or result.mechanism["name"] != case["kind"]:
        return False
    if case["kind"] == "zone_dissipation":
        return result.mechanism["location"] == case["location"]
    return band_located(result.mechanism["location"], case["area"], bands)


def band_located(named: str, area: tuple, bands) -> bool:
    """Whether the named band locates the hidden ``area`` (s0, s1) [m].

    Right when the named band overlaps the area by at least half the shorter of the two, or when it
    is the candidate band overlapping the area most (the candidate bands overlap each other, so two
    of them can locate an area about equally well). The named band is a candidate band or one the
    diagnosis's location search moved (``band 65-130 m``).
    """
    m = re.fullmatch(r"band ([0-9.]+)-([0-9.]+) m", named)
    if m is None:
        return False
    b = (float(m.group(1)), float(m.group(2)))
    ov = overlap(b, area)
    if ov >= 0.5 * min(b[1] - b[0], area[1] - area[0]):
        return True
    if named in {f"band {c[0]:.0f}-{c[1]:.0f} m" for c in bands}:
        return ov >= max(overlap(c, area) for c in bands) - 1e-9
    return False


def _predicted_label(result) -> str:
    if result.verdict == "missing_physics":
        return result.mechanism["name"]
    return result.verdict


def run_benchmark(level: str, cases: int, seed: int, out, *, reports: bool = False, progress: bool = True,
                  scenario=None) -> dict:
    """Run the blind benchmark of one level; writes ``benchmark.json`` and ``confusion.csv`` into ``out``.

    Returns
    -------
    dict
        cases (truth, verdict, named mechanism and location, parameter estimate, correctness,
        fit improvement), confusion (nested dict true kind -> predicted label -> count), scores.
    """
    if level not in ("trajectory", "impact"):
        raise InputError("level", level, "'trajectory', 'impact' or 'both'")
    if not isinstance(cases, int) or cases < 1:
        raise InputError("cases", cases, "an integer >= 1")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = (_run_trajectory if level == "trajectory" else _run_impact)(cases, seed, out, reports, progress,
                                                                      scenario)
    summary = summarize(rows, level, seed)
    if (out / "design.json").is_file() and level == "impact":
        summary["design"] = json.loads((out / "design.json").read_text())
    summary["seconds"] = round(time.perf_counter() - t0, 1)                 # this run only
    # a resumed run: its own time covers only the cases it diagnosed; the cases' own times cover all
    summary["case_seconds"] = round(float(sum(r.get("seconds", 0.0) for r in rows)), 1)
    summary["resumed_cases"] = int(sum(bool(r.get("resumed")) for r in rows))
    (out / "benchmark.json").write_text(json.dumps(summary, indent=2, default=str))
    confusion_frame(summary).to_csv(out / "confusion.csv")
    return summary


def _bar(total, enabled, desc):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="case")


def _run_cases(out: Path, specs: list[dict], progress: bool, desc: str, diagnose_case) -> list[dict]:
    """Rows of every case of ``specs``: those an interrupted run finished (:func:`_finished_cases`), then
    ``diagnose_case(case)`` of the others in order, each saved as soon as it is done (:func:`_save_finished`)."""
    rows = [{**r, "resumed": True} for r in _finished_cases(out, specs)]     # diagnosed by an earlier run
    bar = _bar(len(specs), progress, desc)
    if bar is not None and rows:
        bar.update(len(rows))
    for c in specs[len(rows):]:
        rows.append(diagnose_case(c))
        _save_finished(out, rows)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return rows


def _run_trajectory(n, seed, out, reports, progress, scenario):
    from .core import Diagnosis
    from .report import write_report
    from .synthetic import write_synthetic_scenario
    from .trajectory import TrajectoryLevel
    path = scenario or write_synthetic_scenario(out / "scenario", **SLOPE)
    lv = TrajectoryLevel(path, n_boulders=N_SIMULATED)
    gen = TrajectoryLevel(path, n_boulders=N_OBSERVED)
    lv.simulate(None, None, 0)
    # the generator shares the geometry of the slope (axis, bands) to place hidden areas, nothing else
    gen._axis, gen.l_ref, gen.pass_distances, gen.bands = lv._axis, lv.l_ref, lv.pass_distances, lv.bands

    def one(c):
        t = time.perf_counter()
        obs = trajectory_observations(c, gen)
        result, samples = Diagnosis(lv, seed=0).run(obs)
        if reports:
            write_report(result, samples, lv, out / f"case_{c['case']:03d}")
        return _row(c, result, _trajectory_correct(c, result, lv.bands), time.perf_counter() - t)

    return _run_cases(out, trajectory_cases(n, seed, lv), progress, "benchmark trajectory", one)


def _save_finished(out: Path, rows: list[dict]) -> None:
    """Write the finished cases to ``out/cases_so_far.json`` (an interrupted run keeps them and resumes
    after them, :func:`_finished_cases`; the impact level's DEM results are also cached in ``out/cache``)."""
    (out / "cases_so_far.json").write_text(json.dumps(rows, indent=1, default=str))


def _finished_cases(out: Path, specs: list[dict]) -> list[dict]:
    """The rows of ``out/cases_so_far.json`` of an interrupted run of the same cases (resumed after them).

    A row counts when its case number, kind and recording seed are those of the case drawn now (the
    recording seed encodes the benchmark seed); the first case that differs ends the resumed part.
    """
    path = out / "cases_so_far.json"
    if not path.is_file():
        return []
    try:
        done = json.loads(path.read_text())
    except ValueError:
        return []
    rows = []
    for row, c in zip(done, specs):
        if any(row.get(k) != c[k] for k in ("case", "kind", "obs_seed")):
            break
        rows.append(row)
    if rows:
        log.info("resuming the benchmark in %s after %d finished case(s)", out, len(rows))
    return rows


def _row(c, result, correct, seconds):
    named = result.mechanism or {}
    return {**{k: v for k, v in c.items() if k not in ("roughness_seed",)},
            "verdict": result.verdict, "named": named.get("name"), "named_location": named.get("location"),
            "estimate": result.parameters.get("estimate"), "low": result.parameters.get("low"),
            "high": result.parameters.get("high"), "predicted": _predicted_label(result), "correct": bool(correct),
            "n_mismatch": len(result.mismatch), "chi2_before": result.fit_before.get("chi2"),
            "chi2_after": result.fit_after.get("chi2"),
            "elpd_diff": (result.fit_after.get("loo") or {}).get("elpd_diff"),
            "dse": (result.fit_after.get("loo") or {}).get("dse"),
            "fit_improved": bool(result.fit_after.get("improved", False)),
            "look_alikes": [a["name"] for a in named.get("look_alikes") or []],
            "detectable": beyond_detection_limit(c, result.fit_before.get("detection")), "seconds": round(seconds, 1)}


def beyond_detection_limit(case: dict, detection: dict | None) -> bool | None:
    """Whether a case's hidden magnitude lies beyond the diagnosis's own detection limit of its mechanism.

    None when the diagnosis reports no limits (the trajectory level) or the hidden kind has none (a null,
    a mechanism out of the catalogue). The limits come from the diagnosis's simulations only; the truth is
    read here, by the benchmark, to sort the cases the recordings could reveal from those they could not.

    >>> d = {"porosity": {"baseline": 0.165, "limit": 0.25}, "soil_depth": {"baseline": 3.75, "limit": None}}
    >>> [beyond_detection_limit({"kind": k, "value": v}, d)
    ...  for k, v in (("porosity", 0.26), ("porosity", 0.23), ("soil_depth", 1.0), ("null", None))]
    [True, False, False, None]
    """
    entry = (detection or {}).get(case.get("kind"))
    if entry is None or case.get("value") is None:
        return None
    if entry.get("limit") is None:
        return False
    base, limit, value = float(entry["baseline"]), float(entry["limit"]), float(case["value"])
    return bool((value - base) * np.sign(limit - base) >= abs(limit - base))


def impact_conditions(rng, n: int) -> pd.DataFrame:
    """Incident conditions of an impact case: angles 25-85 deg (4 set angles), speeds 4-12 m/s, no spin."""
    return pd.DataFrame({"v_in": rng.uniform(4.0, 12.0, n).round(2),
                         "alpha_in": rng.choice([25.0, 45.0, 65.0, 85.0], n),
                         "omega_in": np.zeros(n)})


def impact_setup():
    """The described set-up of the impact benchmark: the default soil on small beds (IMPACT_WIDTH_RATIO)."""
    from .impact_sim import ImpactSetup, SimulationSpec
    return ImpactSetup(simulation=SimulationSpec(width_ratio=IMPACT_WIDTH_RATIO, points=IMPACT_POINTS, seed=1))


def _obs_seed(seed: int, case: int) -> int:
    return int(1_000_000 + 1000 * seed + case)


def limit_fraction(baseline: float, far: float, limit) -> float | None:
    """Where a detection limit lies on the way from the baseline to the far end of a range [-].

    None when there is no limit, or it is not on the far end's side of the baseline.

    >>> limit_fraction(3.75, 0.3, 1.75), limit_fraction(0.165, 0.274, None), limit_fraction(1.0, 0.1, 1.2)
    (0.5797101449275363, None, None)
    """
    if limit is None or far == baseline:
        return None
    frac = (float(limit) - baseline) / (far - baseline)
    return float(frac) if frac > 0 else None


def impact_cases(n: int, seed: int, setup, names, limits: dict | None = None) -> list[dict]:
    """Draw the hidden truth of ``n`` impact cases (kind, magnitude, recording seed).

    A mechanism's magnitude is drawn uniformly over :data:`IMPACT_DRAW_SPAN` of the way from the
    baseline to the far end of its allowed range. With the design's detection ``limits``
    (:func:`design_detection`) the span starts at the limit where that lies inside it, so the case is
    one the recording design can resolve (``resolvable``); a mechanism whose limit lies beyond the
    span, or that has none within its probes, keeps the whole span and is marked not resolvable.
    The draws (one uniform per case) are the same numbers with or without limits.
    """
    rng = np.random.default_rng(seed)
    kinds = _kinds(IMPACT_KINDS, n, rng, set(names) | {"null", "inclined_ground"})
    cases = []
    for i, kind in enumerate(kinds):
        c = {"case": i, "kind": kind, "obs_seed": _obs_seed(seed, i), "location": "everywhere", "value": None}
        if kind == "inclined_ground":
            c["value"] = float(rng.uniform(*INCLINED_GROUND_DIP))
        elif kind != "null":
            spec = setup.mechanism_spec(kind)
            lo, hi = spec.allowed
            far = lo if abs(lo - spec.baseline) > abs(hi - spec.baseline) else hi
            start, end = IMPACT_DRAW_SPAN
            if limits is not None:
                limit = (limits.get(kind) or {}).get("limit")
                frac = limit_fraction(spec.baseline, far, limit)
                c["design_limit"] = limit
                c["resolvable"] = bool(frac is not None and frac < end)
                if c["resolvable"]:
                    start = max(start, frac)
            c["value"] = float(spec.baseline + rng.uniform(start, end) * (far - spec.baseline))
        cases.append(c)
    return cases


def impact_truth(case: dict, setup):
    """The set-up the recordings of ``case`` come from (its hidden mechanism switched on).

    The inclined ground keeps the described set-up: its recordings differ in geometry only
    (:func:`inclined_ground_recordings`).
    """
    import dataclasses
    if case["kind"] in ("null", "inclined_ground"):
        return setup
    if case["kind"] == "dense_boulder":
        return dataclasses.replace(setup, boulder=dataclasses.replace(
            setup.boulder, density=setup.boulder.density * case["value"]))
    return setup.with_mechanism(case["kind"], case["value"])


def inclined_ground_recordings(conds: pd.DataFrame, dip: float, simulate) -> pd.DataFrame:
    """Impacts on ground dipping ``dip`` [deg] along the travel, recorded in the level frame.

    The boulder meets the inclined surface ``dip`` more grazing than its recorded incidence, so each
    condition is simulated (``simulate(conditions)``, the DEM's bed frame) at ``alpha_in - dip``; the
    reflected velocity is then rotated into the level frame the recordings are taken in (surface tangent
    ``(cos d, -sin d)``, normal ``(sin d, cos d)``)::

        vt_out = vt cos d + vn sin d,    vn_out = vn cos d - vt sin d

    and the recorded ``alpha_in`` is the level-frame one. Spin is unchanged by the rotation. Gravity stays
    normal to the bed in the simulation, so two effects of a real inclined bed are left out of this
    control: the tangential pull g sin d (1.4-2.0 m/s^2 at 8-12 deg) while the boulder is in contact,
    and grains deposited under a tilted gravity.

    >>> import pandas as pd
    >>> conds = pd.DataFrame({"v_in": [10.0], "alpha_in": [45.0], "omega_in": [0.0]})
    >>> flat = lambda c: c.assign(vt_out=6.0, vn_out=2.0, omega_out=20.0, seen=c["alpha_in"])
    >>> r = inclined_ground_recordings(conds, 5.0, flat)
    >>> [round(float(r[k].iloc[0]), 4) for k in ("alpha_in", "seen", "vt_out", "vn_out", "omega_out")]
    [45.0, 40.0, 6.1515, 1.4695, 20.0]
    """
    d = np.radians(dip)
    out = simulate(conds.assign(alpha_in=conds["alpha_in"] - dip))
    vt, vn = out["vt_out"].to_numpy(float), out["vn_out"].to_numpy(float)
    return out.assign(alpha_in=conds.loc[out.index, "alpha_in"].to_numpy(),
                      vt_out=vt * np.cos(d) + vn * np.sin(d), vn_out=vn * np.cos(d) - vt * np.sin(d))


def impact_observations(case: dict, truth, conds: pd.DataFrame, simulator, cache) -> pd.DataFrame:
    """The recordings of a case: ``conds`` simulated on the truth, spread over IMPACT_OBS_BEDS beds.

    The beds and points come from the case's own seeds (``obs_seed + 100000 k`` for bed k), never
    from the diagnosis's; a simulator without a ``bed_seed`` argument (a stand-in) gets one call.
    Impacts that did not end ``ok`` are dropped, as a field campaign drops failed recordings.
    """
    import inspect

    def record(table, **seeds):
        run = lambda c: simulator(truth, c, cache_dir=cache, progress=False, **seeds)  # noqa: E731
        if case["kind"] == "inclined_ground":
            return inclined_ground_recordings(table, case["value"], run)
        return run(table)

    if "bed_seed" in inspect.signature(simulator).parameters:
        parts = [record(conds.iloc[k::IMPACT_OBS_BEDS], seed=case["obs_seed"] + 100_000 * k,
                        bed_seed=case["obs_seed"] + 100_000 * k) for k in range(IMPACT_OBS_BEDS)]
        # the bed of each recording: the diagnosis adds the bed-to-bed variance of the means
        obs = pd.concat([p.assign(bed=k) for k, p in enumerate(parts)]).sort_index()
        case["obs_bed_porosity"] = [round(float(p.attrs.get("impact_sim", {}).get("bed_porosity", np.nan)), 4)
                                    for p in parts]
    else:
        obs = record(conds, seed=case["obs_seed"])
    if "status" in obs:
        obs = obs[obs["status"] == "ok"]
    return obs.reset_index(drop=True)


def design_detection(out: Path, seed: int, conds: pd.DataFrame, setup, simulator, cache, level_of) -> dict | None:
    """The detection limits of the benchmark's recording design, found before any case is drawn.

    The described set-up (no hidden mechanism) is recorded once with the run's conditions on beds of its
    own (the recording seed of case :data:`DESIGN_CASE`, which no case uses), and the diagnosis of those
    recordings computes its detection limits (:meth:`rockpipe.diagnose.core.Diagnosis.detection`): from
    the level's simulations and the recordings' count and beds, the same for every case of the run up to
    the impacts a case loses. The cases' magnitudes are then drawn where the design can resolve them
    (:func:`impact_cases`). Kept in ``out/design.json`` and reused by a resumed run; None when the level
    reports no limits.
    """
    from .core import Diagnosis
    path = out / "design.json"
    ref = {"case": DESIGN_CASE, "kind": "null", "obs_seed": _obs_seed(seed, DESIGN_CASE), "value": None}
    if path.is_file():
        saved = json.loads(path.read_text())
        if saved.get("obs_seed") == ref["obs_seed"] and saved.get("n_conditions") == len(conds):
            return saved
    t = time.perf_counter()
    obs = impact_observations(ref, setup, conds, simulator, cache)
    level = level_of(obs)
    detection = Diagnosis(level, seed=0, refine=IMPACT_REFINE).detection(level.observed)
    if not detection:
        return None
    design = {"obs_seed": ref["obs_seed"], "n_conditions": int(len(conds)), "n_observed": int(len(obs)),
              "detection": detection, "seconds": round(time.perf_counter() - t, 1)}
    path.write_text(json.dumps(design, indent=1, default=str))
    log.info("impact benchmark design: limits %s, %.0f s",
             {k: v.get("limit") for k, v in detection.items()}, design["seconds"])
    return design


def _run_impact(n, seed, out, reports, progress, setup=None, simulator=None, n_obs: int = None):
    from .core import Diagnosis
    from .impact import ImpactLevel
    from .report import write_report
    n_obs = IMPACT_N_OBSERVED if n_obs is None else n_obs
    if simulator is None:
        from .impact_sim import IMPACT_MECHANISMS, simulate_impacts
        simulator = simulate_impacts
        setup = setup or impact_setup()
        names = list(IMPACT_MECHANISMS)
    else:
        names = list(simulator.mechanisms)
    conds = impact_conditions(np.random.default_rng(seed + 1), n_obs)
    cache = out / "cache"

    def level_of(obs):
        # A level of the case's own recordings, as `rockpipe diagnose impact` builds it: the strata edges
        # and the simulated conditions come from the impacts that were recorded, which differ from case to
        # case where an impact failed. (Reusing case 0's level changed seed 47 case 3's verdict.) The DEM's
        # disk cache keeps the cost of the repeated simulations to reading them.
        return ImpactLevel(obs, setup, simulator=simulator, cache_dir=cache, replicates=IMPACT_REPLICATES,
                           impacts_per_condition=IMPACT_SIM_PER_CONDITION, scatter_beds=IMPACT_SCATTER_BEDS)

    design = design_detection(out, seed, conds, setup, simulator, cache, level_of)
    specs = impact_cases(n, seed, setup, names, design["detection"] if design else None)

    def one(c):
        t = time.perf_counter()
        obs = impact_observations(c, impact_truth(c, setup), conds, simulator, cache)
        level = level_of(obs)
        result, samples = Diagnosis(level, seed=0, refine=IMPACT_REFINE).run(level.observed)
        if reports:
            write_report(result, samples, level, out / f"case_{c['case']:03d}")
        if c["kind"] == "null":
            correct = result.verdict == "consistent"
        elif c["kind"] in OUT_OF_CATALOGUE:
            correct = result.verdict in ("unexplained", "consistent")
        else:
            correct = result.verdict == "missing_physics" and result.mechanism["name"] == c["kind"]
        row = {**_row(c, result, correct, time.perf_counter() - t), "n_observed": len(obs)}
        log.info("impact case %d (%s %s): %s, %.0f s", c["case"], c["kind"], c["value"], row["predicted"],
                 row["seconds"])
        return row

    return _run_cases(out, specs, progress, "benchmark impact", one)


def summarize(rows: list[dict], level: str, seed: int) -> dict:
    """Confusion matrix and scores of benchmark rows."""
    df = pd.DataFrame(rows)
    confusion = pd.crosstab(df["kind"], df["predicted"]).to_dict(orient="index") if len(df) else {}
    eff = df[~df["kind"].isin(("null",) + OUT_OF_CATALOGUE)]
    nul = df[df["kind"] == "null"]
    ooc = df[df["kind"].isin(OUT_OF_CATALOGUE)]
    right = eff[eff["correct"]]
    # the effect cases beyond the diagnosis's own detection limit (impact level, read after the run): the
    # rest no test of their recordings could reveal
    seen = eff[eff["detectable"].eq(True)] if "detectable" in eff else eff.iloc[:0]
    # the effect cases drawn beyond the design's limit, known before the case was drawn (impact level,
    # :func:`design_detection`): the naming target is scored on these when the run has them
    drawn = "resolvable" in eff and eff["resolvable"].notna().any()
    resolvable = eff[eff["resolvable"].eq(True)] if drawn else eff
    scores = {
        "effect_cases": int(len(eff)), "effect_correct": int(eff["correct"].sum()),
        "effect_correct_rate": float(eff["correct"].mean()) if len(eff) else None,
        "null_cases": int(len(nul)), "null_consistent": int(nul["correct"].sum()),
        "null_consistent_rate": float(nul["correct"].mean()) if len(nul) else None,
        "out_of_catalogue_cases": int(len(ooc)),
        "out_of_catalogue_unexplained": int((ooc["verdict"] == "unexplained").sum()) if len(ooc) else 0,
        "out_of_catalogue_not_named": int(ooc["correct"].sum()) if len(ooc) else 0,
        "fit_improved_in_correct": int(right["fit_improved"].sum()),
        "fit_improved_all_correct": bool(right["fit_improved"].all()) if len(right) else None,
        # a right name the recordings could not tell from another explaining mechanism (the report says so)
        "correct_with_look_alikes": int(right["look_alikes"].map(lambda v: bool(v) if isinstance(v, list) else False)
                                        .sum()) if "look_alikes" in right else 0,
        "air_drag_named": int((df["named"] == "air_drag").sum()),
        "effect_detectable_cases": int(len(seen)), "effect_detectable_correct": int(seen["correct"].sum()),
        "effect_scored_on": "resolvable" if drawn else "all",
        "effect_resolvable_cases": int(len(resolvable)),
        "effect_resolvable_correct": int(resolvable["correct"].sum()),
        "effect_resolvable_rate": float(resolvable["correct"].mean()) if len(resolvable) else None,
    }
    others = (scores["null_consistent_rate"] if scores["null_consistent_rate"] is not None else 1.0) >= 0.95 \
        and scores["fit_improved_all_correct"] is not False \
        and (not len(ooc) or scores["out_of_catalogue_not_named"] == len(ooc))
    scores["targets_met"] = bool((scores["effect_resolvable_rate"] or 0) >= 0.9 and others)
    scores["targets_met_counting_every_effect_case"] = bool((scores["effect_correct_rate"] or 0) >= 0.9 and others)
    return {"level": level, "seed": seed, "cases": rows, "confusion": confusion, "scores": scores}


def confusion_frame(summary: dict) -> pd.DataFrame:
    """The confusion matrix as a DataFrame (rows: hidden kind, columns: diagnosis)."""
    return pd.DataFrame(summary["confusion"]).T.fillna(0).astype(int) if summary["confusion"] else pd.DataFrame()


def format_confusion(summary: dict) -> str:
    """Printable confusion matrix with the scores' headline."""
    cf = confusion_frame(summary)
    s = summary["scores"]
    lines = [f"blind benchmark, {summary['level']} level, seed {summary['seed']}: {len(summary['cases'])} cases",
             "rows: hidden mechanism; columns: diagnosis", cf.to_string() if len(cf) else "(no cases)",
             f"right mechanism and location: {s['effect_correct']}/{s['effect_cases']}; null consistent: "
             f"{s['null_consistent']}/{s['null_cases']}; out of catalogue not named: "
             f"{s['out_of_catalogue_not_named']}/{s['out_of_catalogue_cases']} (unexplained "
             f"{s['out_of_catalogue_unexplained']}); fit improved in {s['fit_improved_in_correct']} correctly "
             f"named case(s); air_drag named {s['air_drag_named']} time(s); targets met: {s['targets_met']}"]
    if s.get("correct_with_look_alikes"):
        from .core import LOOK_ALIKE_SE
        lines.append(f"correctly named case(s) reported with a look-alike (another mechanism explaining within "
                     f"{LOOK_ALIKE_SE:g} SE of PSIS-LOO): {s['correct_with_look_alikes']}")
    design = (summary.get("design") or {}).get("detection") or {}
    if design:
        lines.append("the design's detection limits: " + ", ".join(
            (f"{k} {v['limit']:.4g}" if v.get("limit") is not None else f"{k} none within the probes")
            + (f" (on {v['bed_sets']['sets']} independent bed sets; the level's own beds: "
               f"{v['level_beds']['limit']:.4g})" if v.get("bed_sets") and v.get("level_beds") else "")
            for k, v in design.items()))
    if s.get("effect_scored_on") == "resolvable":
        lines.append(f"effect cases drawn beyond the design's detection limit: right {s['effect_resolvable_correct']}/"
                     f"{s['effect_resolvable_cases']} (the naming target is scored on these); counting every "
                     f"effect case the targets are met: {s['targets_met_counting_every_effect_case']}")
    if s.get("effect_detectable_cases") or any(c.get("detectable") is False for c in summary["cases"]):
        lines.append(f"effect cases beyond the diagnosis's own detection limit: right "
                     f"{s['effect_detectable_correct']}/{s['effect_detectable_cases']}")
    return "\n".join(lines)

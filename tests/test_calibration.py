"""Porosity calibration against impact recordings (paper 2.2-2.3, Figure 6)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rockpipe import calibration as cal
from rockpipe.errors import InputError

SETUP = """
[boulder]
radius = 0.3

[soil]
mean_radius = 0.3
mass_ratio = 10
grain_shape = "disc"
width_ratio = 40

[candidates]
generation_friction_deg = [0, 60]

[simulation]
seeds = [1, 2]
impact_points = 30
"""


def _recordings(n=40, seed=0, **shift) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    return pd.DataFrame({"speed": np.full(n, 6.0), "angle_deg": rng.choice([0.0, 30.0], n),
                         "vx_re": rng.normal(1.0 + shift.get("x", 0.0), 1.0, n),
                         "vy_re": rng.normal(0.8 + shift.get("y", 0.0), 0.5, n)})


# -- statistics ---------------------------------------------------------------
def test_ecdf_is_right_continuous_and_merges_ties():
    xs, fs = cal.ecdf([3.0, 1.0, 2.0, 2.0])
    assert xs.tolist() == [1.0, 2.0, 3.0] and fs.tolist() == [0.25, 0.75, 1.0]
    assert cal.ecdf_at([3.0, 1.0, 2.0, 2.0], [0.0, 1.0, 1.5, 2.0, 3.0, 9.0]).tolist() == \
        [0.0, 0.25, 0.25, 0.75, 1.0, 1.0]
    xs, fs = cal.ecdf([1.0, 2.0], weights=[3.0, 1.0])
    assert fs.tolist() == [0.75, 1.0]


def test_dkw_band_halfwidth_and_clipping():
    assert cal.dkw_halfwidth(100, 0.95) == pytest.approx(math.sqrt(math.log(40.0) / 200.0))
    assert cal.dkw_halfwidth(400) == pytest.approx(cal.dkw_halfwidth(100) / 2)
    xs, fs, lo, hi = cal.dkw_band(np.arange(10.0))
    assert np.all(lo >= 0) and np.all(hi <= 1) and np.all(lo <= fs) and np.all(fs <= hi)
    with pytest.raises(InputError, match="confidence"):
        cal.dkw_halfwidth(10, 1.0)


def test_dkw_band_covers_the_true_cdf_at_its_level():
    from scipy.stats import norm

    rng = np.random.default_rng(1)
    misses = 0
    for _ in range(400):
        x = rng.normal(size=50)
        xs, fs = cal.ecdf(x)
        eps = cal.dkw_halfwidth(50, 0.9)
        f = norm.cdf(xs)
        worst = max(np.max(np.abs(fs - f)), np.max(np.abs(np.r_[0.0, fs[:-1]] - f)))
        misses += worst > eps
    assert misses / 400 <= 0.1


def test_ks_distance_matches_scipy_and_weights_reweight_conditions():
    from scipy.stats import ks_2samp

    rng = np.random.default_rng(2)
    a, b = rng.normal(size=120), rng.normal(0.4, 1.0, 90)
    assert cal.ks_distance(a, b) == pytest.approx(ks_2samp(a, b).statistic)
    assert cal.ks_distance(a, a) == 0.0
    # a duplicated half weighted 1/2 is the original sample
    doubled = np.r_[a, a[:60]]
    w = np.r_[np.where(np.arange(120) < 60, 0.5, 1.0), np.full(60, 0.5)]
    assert cal.ks_distance(doubled, a, weights_a=w) == pytest.approx(0.0, abs=1e-12)
    assert cal.effective_size(np.ones(10)) == pytest.approx(10.0)
    assert 0.0 < cal.ks_pvalue(0.2, 100, 100) < cal.ks_pvalue(0.1, 100, 100) <= 1.0


def test_conditions_round_and_weights_give_the_recorded_shares():
    rec = cal.validate_recordings(pd.DataFrame({"speed": [5.9, 6.1, 6.04, 6.0, 6.2],
                                                "angle_deg": [0.4, 29.0, 31.0, 30.2, 0.0],
                                                "vx_re": 0.0, "vy_re": 1.0}))
    conds = cal.conditions(rec, speed_step=0.5, angle_step=5.0)
    assert conds[["speed", "angle_deg", "n"]].values.tolist() == [[6.0, 0.0, 2], [6.0, 30.0, 3]]
    sim = pd.DataFrame({"V": [6.0] * 5, "alpha": [0.0, 0.0, 30.0, 30.0, 45.0], "omega": 0.0})
    w = cal.condition_weights(sim, conds)
    assert w.tolist() == pytest.approx([0.2, 0.2, 0.3, 0.3, 0.0])


def _fake_candidate(rec, shift_y, friction, porosity, n=300, seed=5):
    rng = np.random.default_rng(seed)
    table = pd.DataFrame({"V": 6.0, "alpha": rng.choice([0.0, 30.0], n), "omega": 0.0,
                          "vx_re": rng.normal(1.0, 1.0, n), "vy_re": rng.normal(0.8 + shift_y, 0.5, n)})
    return friction, {"table": table, "porosities": {1: porosity}, "n_failed": 0}


def test_scores_pick_the_candidate_that_fits_both_components():
    rec = cal.validate_recordings(_recordings(200, seed=3))
    conds = cal.conditions(rec)
    sims = dict([_fake_candidate(rec, -0.6, 0.0, 0.16), _fake_candidate(rec, 0.0, 30.0, 0.19),
                 _fake_candidate(rec, 0.6, 60.0, 0.22)])
    scores = cal.evaluate(rec, sims, conds)
    best, interpolated = cal.choose(scores)
    assert best.friction_deg == 30.0 and best.within_band and best.inside_x and best.inside_y
    assert all(not s.inside_y for s in scores if s.friction_deg != 30.0)
    assert all(s.inside_x for s in scores)  # x does not depend on the "porosity" here
    assert 0.16 < interpolated < 0.22 and interpolated == pytest.approx(0.19, abs=0.015)
    assert best.score == max(best.ks_x, best.ks_y)
    assert best.consistent() and not min(scores, key=lambda s: s.friction_deg).consistent()


def test_choose_at_the_end_of_the_range_returns_the_candidate():
    mk = lambda f, p, d: cal.CandidateScore(f, p, {1: p}, 10, 0, d, d, True, True, 1.0, 1.0, 0.0, 0.0)
    best, interp = cal.choose([mk(0, 0.16, 0.05), mk(30, 0.19, 0.2), mk(60, 0.21, 0.3)])
    assert best.friction_deg == 0 and interp == 0.16


def test_parabola_vertex_is_the_minimum_of_the_exact_parabola_in_any_order():
    x = np.array([3.0, 0.0, 2.0, 1.0])
    assert cal.parabola_vertex(x, 2.0 * (x - 1.3) ** 2 + 1.0) == pytest.approx(1.3, abs=1e-12)
    x = np.arange(4.0)
    y = (x - 1.8) ** 2                                     # best grid point 2, vertex of (1, 2, 3) at 1.8
    assert cal.parabola_vertex(x, y) == pytest.approx(1.8, abs=1e-12)
    assert cal.parabola_vertex(x, y, 0.0, 1.5) == 1.5      # clipped to the bounds
    assert cal.parabola_vertex(x, y, 1.9, 3.0) == 1.9
    assert cal.parabola_vertex([0, 1, 2], [10.0, 0.0, 0.1]) <= 2.0      # never past the neighbours


def test_parabola_vertex_at_the_edge_on_ties_and_on_degenerate_triples():
    import warnings
    assert cal.parabola_vertex([0, 1, 2, 3], [9, 4, 1, 0]) == 3.0      # best at the end: its abscissa
    assert cal.parabola_vertex([0, 1, 2, 3], [9, 4, 1, 0], 0, 2.5) == 2.5
    assert cal.parabola_vertex([0.3], [1.0]) == 0.3
    assert cal.parabola_vertex([0, 1, 2], [1.0, 1.0, 1.0]) == 0.0      # flat: the first of the tied points
    assert cal.parabola_vertex([0, 1, 2], [1.0, 1.0, 1.0], best=2) == 2.0
    # two tied minima: the default interpolates around the smaller x, ``best`` around the one named
    # (vertex of the parabola through (0, 5), (1, 1), (2, 3): 1 + 1/6; its mirror image: 3 - 1/6)
    x, y = [0, 1, 2, 3, 4], [5.0, 1.0, 3.0, 1.0, 5.0]
    assert cal.parabola_vertex(x, y) == pytest.approx(7 / 6, abs=1e-12)
    assert cal.parabola_vertex(x, y, best=3) == pytest.approx(17 / 6, abs=1e-12)
    assert cal.parabola_vertex([0, 1, 2], [0.0, 1.0, 0.0], best=1) == 1.0   # a concave triple: no step
    with warnings.catch_warnings():
        warnings.simplefilter("error")                     # no division by zero on a repeated abscissa
        assert cal.parabola_vertex([0, 1, 1, 2], [2.0, 0.5, 0.7, 2.0]) == 1.0
        assert cal.parabola_vertex([0, 1, math.nan], [2.0, 0.1, 1.0]) == 1.0          # NaN sorts last: a neighbour
    with pytest.raises(ValueError, match="same non-zero length"):
        cal.parabola_vertex([0, 1], [1.0])


def test_choose_breaks_ties_on_the_smaller_friction_and_interpolates_around_it():
    mk = lambda f, p, d: cal.CandidateScore(f, p, {1: p}, 10, 0, d, d, True, True, 1.0, 1.0, 0.0, 0.0)
    # porosity 1 and 3 tie; friction 70 (porosity 3) wins, so the step is around porosity 3
    scores = [mk(100 - 10 * k, float(k), s) for k, s in enumerate([5.0, 1.0, 3.0, 1.0, 5.0])]
    best, interp = cal.choose(scores[::-1])
    assert best.friction_deg == 70 and interp == pytest.approx(17 / 6, abs=1e-12)
    best, interp = cal.choose([mk(0, 0.16, 0.2), mk(30, 0.19, 0.2), mk(60, 0.21, 0.2)])   # flat
    assert best.friction_deg == 0 and interp == 0.16


def test_plot_writes_a_png(tmp_path):
    rec = cal.validate_recordings(_recordings(60))
    conds = cal.conditions(rec)
    sims = dict([_fake_candidate(rec, -0.5, 0.0, 0.16), _fake_candidate(rec, 0.0, 60.0, 0.2)])
    scores = cal.evaluate(rec, sims, conds)
    path = cal.plot_comparison(rec, sims, conds, scores, tmp_path / "f.png", chosen=60.0)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- input validation -------------------------------------------------------------
def test_recordings_missing_column_is_a_clear_error(tmp_path):
    path = tmp_path / "r.csv"
    _recordings().drop(columns="vy_re").to_csv(path, index=False)
    with pytest.raises(InputError, match="vy_re") as info:
        cal.read_recordings(path)
    assert "speed [m/s]" in str(info.value)


@pytest.mark.parametrize("column, value, allowed", [("speed", -1.0, "(0, 200]"), ("angle_deg", 90.0, "[0, 90)"),
                                                    ("vy_re", "abc", "finite"), ("spin", 5000.0, "[-1000, 1000]")])
def test_recordings_bad_values_name_the_column_and_row(tmp_path, column, value, allowed):
    table = _recordings()
    table["spin"] = 0.0
    table[column] = table[column].astype(object)
    table.loc[3, column] = value
    path = tmp_path / "r.csv"
    table.to_csv(path, index=False)
    with pytest.raises(InputError, match=f"'{column}' \\(row 4\\)") as info:
        cal.read_recordings(path)
    assert allowed in str(info.value)


def test_recordings_spin_defaults_to_zero_and_file_must_exist(tmp_path):
    path = tmp_path / "r.csv"
    _recordings().to_csv(path, index=False)
    assert (cal.read_recordings(path)["spin"] == 0.0).all()
    with pytest.raises(InputError, match="recordings"):
        cal.read_recordings(tmp_path / "missing.csv")
    with pytest.raises(InputError, match="at least 5"):
        cal.validate_recordings(_recordings(3))


def test_setup_parses_and_maps_to_the_samples():
    setup = cal.load_setup(SETUP, text=True)
    assert setup.frictions_deg == (0.0, 60.0) and setup.seeds == (1, 2) and setup.radius_ratio == 1.0
    assert setup.width == pytest.approx(12.0) and setup.width_ratio == pytest.approx(40.0)
    assert setup.sample_settings(60.0)["generation_friction_deg"] == 60.0
    by_porosity = cal.load_setup(SETUP.replace("generation_friction_deg = [0, 60]", "porosity = [0.166, 0.2]"),
                                 text=True)
    assert by_porosity.frictions_deg == (0.0, 30.0)


@pytest.mark.parametrize("old, new, key", [
    ("\nradius = 0.3", "\nradius = 3.0", "boulder.radius"),
    ("\nradius = 0.3", "\n", "boulder.radius"),
    ("mass_ratio = 10", "mass_ratio = 0.5", "soil.mass_ratio"),
    ('grain_shape = "disc"', 'grain_shape = "cube"', "soil.grain_shape"),
    ("generation_friction_deg = [0, 60]", "generation_friction_deg = [0, 95]",
     "candidates.generation_friction_deg[1]"),
    ("generation_friction_deg = [0, 60]", "generation_friction_deg = [0]", "candidates.generation_friction_deg"),
    ("generation_friction_deg = [0, 60]", "porosity = [0.17, 0.4]", "candidates.porosity[1]"),
    ("seeds = [1, 2]", "seeds = [1, 1]", "simulation.seeds"),
    ("impact_points = 30", "impact_points = 500", "simulation.impact_points"),
    ("impact_points = 30", "colour = 3", "simulation.colour"),
])
def test_setup_errors_name_the_key(old, new, key):
    with pytest.raises(InputError) as info:
        cal.load_setup(SETUP.replace(old, new), text=True)
    assert info.value.parameter == key


@pytest.mark.parametrize("old, new, message", [
    ("\nradius = 0.3", "\nradius = 0.0", "boulder.radius = 0.0 is not allowed: expected a number in (0.0, 100.0] [m]"),
    ("mass_ratio = 10", "mass_ratio = true", "soil.mass_ratio = True is not allowed: expected a number in [1.0, 100.0]"),
    ("width_ratio = 40", "width = 2.0", "soil.width = 2.0 is not allowed: expected a number in [3.0, 600.0] [m] "
                                        "(10 to 2000 times soil.mean_radius = 0.3 m)"),
    ("generation_friction_deg = [0, 60]", "generation_friction_deg = [0, 90]",
     "candidates.generation_friction_deg[1] = 90 is not allowed: expected a number in [0.0, 90.0) [deg]"),
    ("impact_points = 30", "impact_points = 0", "simulation.impact_points = 0 is not allowed: expected an integer "
                                                "in [1, 144] (on a 12 m wide sample, points at least 0.05 m apart)"),
    ("impact_points = 30", "workers = -1",
     "simulation.workers = -1 is not allowed: expected an integer >= 0 (0: one per core)"),
    ("impact_points = 30", "speed_step = 0", "simulation.speed_step = 0 is not allowed: expected a number in "
                                             "(0.0, 100.0] [m/s]"),
])
def test_setup_range_errors_say_the_key_the_value_and_the_range(old, new, message):
    with pytest.raises(InputError) as info:
        cal.load_setup(SETUP.replace(old, new), text=True)
    assert str(info.value) == message


def test_setup_file_errors(tmp_path):
    with pytest.raises(InputError, match="valid TOML") as info:
        cal.load_setup("[boulder\nradius = ", text=True)
    assert info.value.parameter == "setup"
    with pytest.raises(InputError) as info:
        cal.load_setup(SETUP + "\n[grid]\nspeed = [6.0]\n", text=True)
    assert info.value.parameter == "grid"
    with pytest.raises(InputError, match="existing TOML"):
        cal.load_setup(tmp_path / "missing.toml")
    with pytest.raises(InputError) as info:
        cal.load_setup(SETUP.replace("width_ratio = 40", "width_ratio = 40\nwidth = 12.0"), text=True)
    assert info.value.parameter == "soil"


def test_cli_reports_input_errors_without_traceback(tmp_path, capsys):
    from rockpipe.cli import main

    rec = tmp_path / "r.csv"
    _recordings().drop(columns="speed").to_csv(rec, index=False)
    setup = tmp_path / "s.toml"
    setup.write_text(SETUP)
    assert main(["calibrate", str(rec), "--setup", str(setup), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "speed" in err and "Traceback" not in err


# -- recovery of a hidden porosity ----------------------------------------------------
def _hidden_recordings(folder: Path, friction: float, seeds: list[int], setup: cal.CalibrationSetup,
                       angles=(0.0, 30.0, 60.0), speed=6.0) -> pd.DataFrame:
    """Recordings made on DEM beds the calibration does not see (other seeds)."""
    from rockpipe.campaign.config import CampaignConfig
    from rockpipe.campaign.database import load_database
    from rockpipe.campaign.run import run_campaign

    config = CampaignConfig.from_dict({
        "campaign": {"chunk_size": 15},
        "samples": {"seeds": seeds, "impact_points": setup.impact_points,
                    "settings": setup.sample_settings(friction)},
        "grid": {"radius_ratios": [setup.radius_ratio], "speed": [speed], "angle_deg": list(angles),
                 "spin": [0.0]},
    })
    run_campaign(config, folder, progress=False)
    return cal.recordings_from_database(load_database(folder))


def _recovery(engine, root: Path, *, hidden_friction, hidden_seeds, frictions, seeds, width_ratio, angles,
              radius_ratio=2.0, points=30):
    setup = cal.setup_from_dict({
        "boulder": {"radius": radius_ratio * 0.3},
        "soil": {"mean_radius": 0.3, "mass_ratio": 10.0, "grain_shape": "disc", "width_ratio": width_ratio},
        "candidates": {"generation_friction_deg": list(frictions)},
        "simulation": {"seeds": list(seeds), "impact_points": points},
    })
    hidden = root / "hidden"
    # the hidden beds: same set-up, a generation friction and seeds the calibration is not told
    from rockpipe.campaign.run import SAMPLES_DIR
    from rockpipe.dem.settings import SampleSettings

    cal.generate_samples([(SampleSettings(**{**setup.sample_settings(hidden_friction),
                                            "aspect_ratio_range": setup.aspect_ratio_range}, seed=s),
                           hidden / SAMPLES_DIR / f"seed{s}", points) for s in hidden_seeds])
    recordings = _hidden_recordings(hidden, hidden_friction, list(hidden_seeds), setup, angles=angles)
    meta = json.loads((hidden / "campaign.json").read_text())["samples"]
    hidden_porosity = float(np.mean([m["porosity"] for m in meta.values()]))
    path = root / "recordings.csv"
    recordings.drop(columns="spin").to_csv(path, index=False)  # no hidden information in the file
    result = cal.calibrate(path, setup, root / "calibration")
    return result, hidden_porosity, recordings


@pytest.fixture(scope="module")
def recovery(engine, tmp_path_factory):
    """Hidden: 2 dense beds (friction 0, seeds 3 and 11); candidates 0 and 60 deg, 2 beds each.

    R_b = 2 R_m: at R_b = R_m the normal component is too noisy for beds
    this narrow (40 R_m); V_x^re does not tell the porosities apart.
    """
    import time

    root = tmp_path_factory.mktemp("recovery")
    start = time.perf_counter()
    result, hidden_porosity, recordings = _recovery(
        engine, root, hidden_friction=0.0, hidden_seeds=(3, 11), frictions=(0.0, 60.0), seeds=(1, 2),
        width_ratio=40.0, angles=(0.0, 60.0))
    return {"root": root, "result": result, "hidden_porosity": hidden_porosity, "recordings": recordings,
            "total_time": time.perf_counter() - start}


def test_calibration_recovers_a_hidden_porosity(recovery):
    result, hidden_porosity, root = recovery["result"], recovery["hidden_porosity"], recovery["root"]
    by_friction = {c.friction_deg: c for c in result.candidates}
    report = json.loads((root / "calibration" / "report.json").read_text())
    print(json.dumps({"hidden_porosity": hidden_porosity, "run_time": result.run_time,
                      "total_time": recovery["total_time"], "chosen": result.chosen_friction_deg,
                      "interpolated": result.interpolated_porosity, "eps": result.band_halfwidth,
                      "candidates": report["candidates"]}, indent=1))
    assert result.chosen_friction_deg == 0.0
    assert abs(result.chosen_porosity - hidden_porosity) < 0.01
    assert by_friction[60.0].porosity - by_friction[0.0].porosity > 0.02
    assert by_friction[0.0].ks_y < by_friction[60.0].ks_y
    assert result.consistent and not by_friction[60.0].consistent()  # two-sample KS at 5 %
    assert report["chosen_friction_deg"] == 0.0 and len(report["candidates"]) == 2
    assert report["seeds"] == [1, 2] and report["n_recordings"] == len(recovery["recordings"])
    assert (root / "calibration" / "figure6.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_calibrate_resumes_the_same_folder(recovery, capsys):
    """The command line on the calibration's folder: nothing is simulated again."""
    from rockpipe.cli import main

    root = recovery["root"]
    report = json.loads((root / "calibration" / "report.json").read_text())
    setup_file = root / "setup.toml"
    setup_file.write_text(SETUP.replace("\nradius = 0.3", "\nradius = 0.6"))
    capsys.readouterr()
    assert main(["calibrate", str(root / "recordings.csv"), "--setup", str(setup_file),
                 "--out", str(root / "calibration"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "chosen porosity" in out and "<- chosen" in out
    again = json.loads((root / "calibration" / "report.json").read_text())
    assert again["chosen_friction_deg"] == 0.0 and again["run_time"] < 30
    assert [c["ks_y"] for c in again["candidates"]] == [c["ks_y"] for c in report["candidates"]]


@pytest.mark.slow
@pytest.mark.parametrize("hidden_friction", [0.0, 60.0])
def test_calibration_recovers_a_hidden_porosity_full_size(engine, tmp_path, hidden_friction):
    """Wider beds (60 R_m), 3 hidden beds, 3 candidates x 4 beds, the paper's angles 0-75 deg."""
    result, hidden_porosity, _ = _recovery(
        engine, tmp_path, hidden_friction=hidden_friction, hidden_seeds=(21, 22, 23),
        frictions=(0.0, 30.0, 60.0), seeds=(1, 2, 3, 4), width_ratio=60.0,
        angles=(0.0, 15.0, 30.0, 45.0, 60.0, 75.0))
    print(json.dumps(result.to_dict(), indent=1, default=str))
    if hidden_friction == 0.0:
        assert result.chosen_friction_deg == 0.0
    else:  # 30 and 60 deg give nearly the same porosity (saturation): either is a recovery
        assert result.chosen_friction_deg in (30.0, 60.0)
    assert abs(result.chosen_porosity - hidden_porosity) < 0.015

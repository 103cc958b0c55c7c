"""Error messages of the range checks that go through :func:`rockpipe.checks.check_range`.

One case per converted check: the call is made with a bad value and the whole message is compared,
so a check that stops firing, a renamed parameter or a changed range all fail here. Every call
fails before any simulation, sampling or engine run, so the file runs in about a second.
"""

from __future__ import annotations

import argparse
import math

import pytest

from rockpipe.errors import InputError


def _trajectories_args(**kw):
    return argparse.Namespace(**{"n": 10, "seed": 0, **kw})


def _fit_args(**kw):
    return argparse.Namespace(**{"chains": 2, "warmup": 10, "draws": 10, **kw})


def _law():
    from rockpipe.trajectory.bounce import ClassicalBounceLaw
    return ClassicalBounceLaw(0.3, 0.0, 0.8, 0.0)


def _simulate(**kw):
    from rockpipe.trajectory.engine import simulate
    # terrain, zones and release are never reached: every check below fails first
    n = kw.pop("n_boulders", 1)
    return simulate(None, None, None, _law(), n, 0, engine="numpy", **kw)


def _zones(mu_roll):
    from rockpipe.trajectory.zones import SoilParams, Zones
    return Zones(None, {1: SoilParams(0.3, "disc"), 4: SoilParams(0.3, "disc", {"mu_roll": mu_roll})})


def _fast_run(**kw):
    pytest.importorskip("numba", reason="the compiled kernel needs numba")
    from rockpipe.trajectory import fast
    return fast.run(None, None, None, [], None, None, None, None, 0, S0=None, S1=None, seg_line=None, nl=0,
                    deviation=False, deviation_classes=None, clamp_deviation=False, vn_min=0.1, stop_energy=None,
                    stop_speed=0.1, max_impacts=1, max_steps=1, record_paths=0, rolling="friction", vn_roll=1.0,
                    mu_roll=0.3, g=9.81, **kw)


def _ext_arrays(mu_roll):
    from rockpipe.trajectory import fast
    return fast._ext_arrays(None, None, _zones(mu_roll), 0.3)


def _cmd_trajectories(**kw):
    from rockpipe.trajectory.cli import cmd_trajectories
    return cmd_trajectories(_trajectories_args(**kw))


def _run_scenario(**kw):
    from rockpipe.trajectory.cli import run_scenario
    return run_scenario("no-such-scenario.toml", "out", **kw)       # the checks come before the file is read


def _soil(value):
    from rockpipe.trajectory.io import soil_from_mapping
    return soil_from_mapping({} if value is None else {"R_m": value}, "zones.soils.3")


def _impact_points(n):
    from rockpipe.dem.sample import choose_impact_points
    return choose_impact_points(3.0, n)


def _generate_sample(n, tmp_path):
    from rockpipe.dem.sample import generate_sample
    from rockpipe.dem.settings import SampleSettings
    return generate_sample(SampleSettings(width_ratio=10.0), tmp_path / "s", engine="no-such-lmp", n_points=n)


def _fit_kwargs(**kw):
    from rockpipe.bouncing.cli import _fit_kwargs
    return _fit_kwargs(_fit_args(**kw))


def _fit(**kw):
    from rockpipe.bouncing.fit import fit_bouncing_model
    return fit_bouncing_model(None, **{"chains": 2, "warmup": 10, "draws": 10, **kw})


def _split(n, fraction=0.5):
    from rockpipe.validation.calibration import split_indices
    return split_indices(n, 0, fraction=fraction)


def _point_releases(n_each):
    from rockpipe.validation.sim import run_point_releases
    # terrain, zones, law and releases are never reached: the count is checked first
    return run_point_releases(None, None, None, [], n_each, 0)


def _impact_values(tmp_path, **kw):
    from types import SimpleNamespace

    from rockpipe.dem.impact import impact_values
    from rockpipe.dem.settings import ImpactSettings
    # a stand-in sample: the checks need only its width and impact points, and come before the bed is used
    sample = SimpleNamespace(settings=SimpleNamespace(width=3.0), impact_points=[1.0, 1.5, 2.0])
    return impact_values(sample, ImpactSettings(**kw), None, bed=object())


def _calibration(name, value):
    from rockpipe import calibration as cal
    return cal.dkw_halfwidth(value) if name == "n" else cal.friction_for_porosity(value)


def _lock(timeout_s, tmp_path):
    from rockpipe.bouncing.backends import build_lock
    with build_lock(tmp_path, "prog", timeout_s=timeout_s):
        pass


def _validate(site, **kw):
    # the data folder is never reached: the size is checked first
    if site == "authume":
        from rockpipe.validation.authume import validate_authume
        return validate_authume(None, None, **kw)
    from rockpipe.validation.chant_sura import validate_chant_sura
    return validate_chant_sura(None, None, **kw)


def _metric(name, value):
    from rockpipe.validation import metrics
    if name == "frequency":
        return metrics.share_inside_frequency(None, [(0.0, 0.0)], value)
    if name == "quantile":
        return metrics.share_inside_quantiles([1.0, 2.0], [1.5], value)
    return metrics.interval_coverage([[1.0], [2.0]], [1.5], value)


def _authume_terrain(tmp_path, zone_cell):
    from rockpipe.validation import loaders
    # the STL files are never read: the cell size is checked first
    return loaders.read_authume_terrain(tmp_path, zone_cell=zone_cell)


def _endpoints(tmp_path, line):
    from rockpipe.validation import loaders
    f = tmp_path / "Endpoints_P1.txt"
    f.write_text(line + "\n")
    return loaders.read_authume_endpoints(f)


def _contact_events(tmp_path, mass, radius):
    from rockpipe.validation import loaders
    f = tmp_path / "events.csv"
    f.write_text("event_id,trajectory_id,x_m,y_m,z_m,incoming_vx_mps,incoming_vy_mps,incoming_vz_mps,"
                 "outgoing_vx_mps,outgoing_vy_mps,outgoing_vz_mps,mass_kg,radius_m\n"
                 f"e0,t0,0,0,0,0,-4,-5,1,-2,1,210,0.3\ne1,t0,0,0,0,0,-4,-5,1,-2,1,{mass},{radius}\n")
    return loaders.read_contact_events(f)


def _recorded_volumes(volumes):
    import numpy as np

    from rockpipe.validation.sim import RecordedSizesRelease
    return RecordedSizesRelease(recorded_volumes=volumes).sample_volumes(3, np.random.default_rng(0))


def _factor_grid(grid):
    from rockpipe.validation.calibration import fit_zone_dissipation
    return fit_zone_dissipation(lambda zone, factor, seed: 0.0, [1], 0, grid=grid)


def _pass_frequency_limit(level):
    from rockpipe.report.hazard import pass_frequency_limit
    return pass_frequency_limit([[0.5]], [0.0], [0.0], (0.0, 0.0), level)


def _equivalent_radii(density):
    import pandas as pd

    from rockpipe.figures import equivalent_radii
    return equivalent_radii(pd.DataFrame({"mol": [1, 1], "mass": [1.0, 2.0]}), density)


def _priors(**kw):
    from rockpipe.bouncing.data import Priors
    # with sigma_prior_sd given, the impacts are never read
    return Priors(**{"sigma_prior_sd": 1.0, **kw}).to_data(None)


def _library_lookup(rb_rm):
    from types import SimpleNamespace

    from rockpipe.bouncing.library import PosteriorLibrary
    # R_b/R_m is checked before the library's entries are read
    return PosteriorLibrary.lookup(SimpleNamespace(), "disc", rb_rm)


def _point_indices(n_available, n_points):
    from rockpipe.campaign.run import _point_indices
    return _point_indices(n_available, n_points)


def _wall_velocity(vy):
    from rockpipe.dem.verify import wall_impact_values
    return wall_impact_values(0.1, (1.0, vy), 0.0, 1e-6, None, None)


def _oblique(angle_deg, tmp_path):
    from rockpipe.dem.verify import oblique_case
    # the angle is checked before the run folder is created or the engine looked for
    return oblique_case(angle_deg, folder=tmp_path / "oblique", engine="no-such-lmp")


def _setup(**sections):
    from rockpipe.calibration import setup_from_dict
    data = {"boulder": {"radius": 0.3}, "soil": {"mean_radius": 0.3},
            "candidates": {"generation_friction_deg": [0, 60]}}
    for section, table in sections.items():                     # a key given None is left out
        data[section] = {k: v for k, v in {**data.get(section, {}), **table}.items() if v is not None}
    return setup_from_dict(data)


def _campaign(data):
    from rockpipe.campaign.config import CampaignConfig
    return CampaignConfig.from_dict({"samples": {"seeds": [1]}, **data})


CASES = [
    # rockpipe/trajectory/cli.py
    ("trajectories --n", lambda tmp: _cmd_trajectories(n=0), "--n = 0 is not allowed: expected an integer >= 1"),
    ("trajectories --seed", lambda tmp: _cmd_trajectories(seed=-1),
     "--seed = -1 is not allowed: expected an integer >= 0"),
    ("run --boulders", lambda tmp: _run_scenario(boulders=0),
     "--boulders = 0 is not allowed: expected an integer >= 1"),
    ("run --seed", lambda tmp: _run_scenario(seed=-3), "--seed = -3 is not allowed: expected an integer >= 0"),
    # rockpipe/trajectory/engine.py
    ("simulate vn_min", lambda tmp: _simulate(vn_min=0.0),
     "vn_min = 0.0 is not allowed: expected a number > 0.0 [m/s]"),
    ("simulate vn_min nan", lambda tmp: _simulate(vn_min=math.nan),
     "vn_min = nan is not allowed: expected a number > 0.0 [m/s]"),
    ("simulate mu_roll", lambda tmp: _simulate(mu_roll=10.5),
     "mu_roll = 10.5 is not allowed: expected a number in [0.0, 10.0]"),
    ("simulate n_boulders", lambda tmp: _simulate(n_boulders=0),
     "n_boulders = 0 is not allowed: expected an integer >= 1"),
    ("simulate n_boulders float", lambda tmp: _simulate(n_boulders=2.5),
     "n_boulders = 2.5 is not allowed: expected an integer >= 1"),
    # rockpipe/trajectory/fast.py
    ("zone mu_roll", lambda tmp: _ext_arrays(-1.0),
     "zones.soils.4.mu_roll = -1.0 is not allowed: expected a number in [0.0, 10.0]"),
    ("zone mu_roll inf", lambda tmp: _ext_arrays(math.inf),
     "zones.soils.4.mu_roll = inf is not allowed: expected a number in [0.0, 10.0]"),
    ("kernel workers", lambda tmp: _fast_run(workers=0), "workers = 0 is not allowed: expected an integer >= 1"),
    ("kernel chunk_size", lambda tmp: _fast_run(chunk_size=0),
     "chunk_size = 0 is not allowed: expected an integer >= 1"),
    # rockpipe/trajectory/io.py
    ("soil R_m", lambda tmp: _soil(0), "zones.soils.3.R_m = 0 is not allowed: expected a number in (0.0, 100.0) [m]"),
    ("soil R_m large", lambda tmp: _soil(100.0),
     "zones.soils.3.R_m = 100.0 is not allowed: expected a number in (0.0, 100.0) [m]"),
    ("soil R_m missing", lambda tmp: _soil(None),
     "zones.soils.3.R_m = None is not allowed: expected a number in (0.0, 100.0) [m]"),
    # rockpipe/dem/sample.py
    ("impact points spacing", lambda tmp: _impact_points(38),
     "n_points = 38 is not allowed: expected an integer in [1, 37] (on a 3 m wide sample, points at least "
     "0.05 m apart)"),
    ("generate_sample n_points", lambda tmp: _generate_sample(0, tmp),
     "n_points = 0 is not allowed: expected an integer >= 1"),
    # rockpipe/bouncing/cli.py
    ("fit --chains", lambda tmp: _fit_kwargs(chains=0), "--chains = 0 is not allowed: expected an integer >= 1"),
    ("fit --warmup", lambda tmp: _fit_kwargs(warmup=0), "--warmup = 0 is not allowed: expected an integer >= 1"),
    ("fit --draws", lambda tmp: _fit_kwargs(draws=-5), "--draws = -5 is not allowed: expected an integer >= 1"),
    # rockpipe/bouncing/fit.py
    ("fit chains", lambda tmp: _fit(chains=0), "chains = 0 is not allowed: expected an integer >= 1"),
    ("fit warmup", lambda tmp: _fit(warmup=1.5), "warmup = 1.5 is not allowed: expected an integer >= 1"),
    ("fit draws", lambda tmp: _fit(draws=0), "draws = 0 is not allowed: expected an integer >= 1"),
    ("fit adapt_delta", lambda tmp: _fit(adapt_delta=1.0),
     "adapt_delta = 1.0 is not allowed: expected a number in (0.0, 1.0) (or None for the model's default)"),
    # rockpipe/validation/calibration.py
    ("split n", lambda tmp: _split(1), "recordings to split = 1 is not allowed: expected an integer >= 2"),
    ("split fraction", lambda tmp: _split(10, 1.0),
     "fit fraction = 1.0 is not allowed: expected a number in (0.0, 1.0)"),
    # rockpipe/validation/sim.py
    ("point releases n_each", lambda tmp: _point_releases(0),
     "boulders per release = 0 is not allowed: expected an integer >= 1"),
    ("point releases n_each float", lambda tmp: _point_releases(2.5),
     "boulders per release = 2.5 is not allowed: expected an integer >= 1"),
    # rockpipe/dem/impact.py
    ("impact x", lambda tmp: _impact_values(tmp, x=3.0),
     "x = 3.0 is not allowed: expected a number in (0.0, 3.0) [m] (inside the sample)"),
    ("impact point", lambda tmp: _impact_values(tmp, point=3),
     "point = 3 is not allowed: expected an integer in [0, 2] (the index of one of the sample's 3 impact points)"),
    # rockpipe/calibration.py
    ("dkw n", lambda tmp: _calibration("n", 0), "n = 0 is not allowed: expected an integer >= 1"),
    ("candidates.porosity", lambda tmp: _calibration("porosity", 0.4),
     "candidates.porosity = 0.4 is not allowed: expected a number in [0.166, 0.207] (the range the generation "
     "friction reaches on disc beds; give candidates.generation_friction_deg otherwise)"),
    # rockpipe/bouncing/backends.py
    ("build_lock timeout_s", lambda tmp: _lock(-1.0, tmp),
     "timeout_s = -1.0 is not allowed: expected a number >= 0.0 [s]"),
    # rockpipe/validation/authume.py, chant_sura.py
    ("authume n_boulders", lambda tmp: _validate("authume", n_boulders=0),
     "n_boulders = 0 is not allowed: expected an integer in [1, 10000000]"),
    ("authume n_boulders float", lambda tmp: _validate("authume", n_boulders=40.5),
     "n_boulders = 40.5 is not allowed: expected an integer in [1, 10000000]"),
    ("chant sura n_draws", lambda tmp: _validate("chant_sura", n_draws=5),
     "n_draws = 5 is not allowed: expected an integer in [20, 1000000] (draws per event)"),
    # rockpipe/validation/metrics.py
    ("pass-frequency level", lambda tmp: _metric("frequency", 1.0),
     "pass-frequency level = 1.0 is not allowed: expected a number in (0.0, 1.0)"),
    ("quantile level", lambda tmp: _metric("quantile", 0.5),
     "quantile level = 0.5 is not allowed: expected a number in (0.0, 0.5)"),
    ("interval width", lambda tmp: _metric("width", math.nan),
     "interval width = nan is not allowed: expected a number in (0.0, 1.0)"),
    # rockpipe/validation/loaders.py
    ("authume zone_cell", lambda tmp: _authume_terrain(tmp, 0),
     "zone_cell = 0 is not allowed: expected a number > 0.0 [m]"),
    ("authume endpoints mass", lambda tmp: _endpoints(tmp, "1 2 3 -100 0.8 0.5 0.3"),
     "authume endpoints mass[0] = -100.0 is not allowed: expected a number > 0.0 [kg]"),
    ("authume endpoints L3", lambda tmp: _endpoints(tmp, "1 2 3 100 0.8 0.5 0"),
     "authume endpoints L3[0] = 0.0 is not allowed: expected a number > 0.0 [m]"),
    ("contact events radius", lambda tmp: _contact_events(tmp, 210, 0),
     "chant sura contact events radius_m[1] = 0.0 is not allowed: expected a number > 0.0 [m]"),
    ("contact events mass", lambda tmp: _contact_events(tmp, -1.5, 0.3),
     "chant sura contact events mass_kg[1] = -1.5 is not allowed: expected a number > 0.0 [kg]"),
    # rockpipe/validation/sim.py
    ("recorded volumes", lambda tmp: _recorded_volumes((1.0, 0.0)),
     "recorded_volumes[1] = 0.0 is not allowed: expected a number > 0.0 [m^3]"),
    ("recorded volumes empty", lambda tmp: _recorded_volumes(()),
     "recorded_volumes = () is not allowed: expected a non-empty list, each a number > 0.0 [m^3]"),
    # rockpipe/validation/calibration.py
    ("factor grid item", lambda tmp: _factor_grid((0.0, 0.5, 1.0)),
     "calibration factor grid[2] = 1.0 is not allowed: expected a number in [0.0, 1.0)"),
    ("factor grid short", lambda tmp: _factor_grid((0.0, 0.5)),
     "calibration factor grid = (0.0, 0.5) is not allowed: expected a list of at least 3 values, each a number "
     "in [0.0, 1.0)"),
    # rockpipe/report/hazard.py
    ("pass frequency limit level", lambda tmp: _pass_frequency_limit(0.0),
     "level = 0.0 is not allowed: expected a number in (0.0, 1.0) (a pass frequency)"),
    # rockpipe/figures.py
    ("equivalent radii density", lambda tmp: _equivalent_radii(0.0),
     "density = 0.0 is not allowed: expected a finite number > 0.0 [kg/m^3]"),
    ("equivalent radii density inf", lambda tmp: _equivalent_radii(math.inf),
     "density = inf is not allowed: expected a finite number > 0.0 [kg/m^3]"),
    # rockpipe/bouncing/data.py
    ("priors M_a_prior_sd", lambda tmp: _priors(M_a_prior_sd=0.0),
     "M_a_prior_sd = 0.0 is not allowed: expected a finite number > 0.0"),
    ("priors lkj_eta inf", lambda tmp: _priors(lkj_eta=math.inf),
     "lkj_eta = inf is not allowed: expected a finite number > 0.0"),
    ("priors M_a_prior_mean length", lambda tmp: _priors(M_a_prior_mean=(0.0,) * 8),
     f"M_a_prior_mean = {(0.0,) * 8} is not allowed: expected a list of 9 values, each a finite number "
     "(row-major vec(A))"),
    ("priors M_a_prior_mean nan", lambda tmp: _priors(M_a_prior_mean=(0.0,) * 4 + (math.nan,) + (0.0,) * 4),
     "M_a_prior_mean[4] = nan is not allowed: expected a finite number (row-major vec(A))"),
    # rockpipe/bouncing/library.py
    ("library lookup rb_rm", lambda tmp: _library_lookup(math.nan),
     "rb_rm = nan is not allowed: expected a finite number > 0.0 (R_b/R_m)"),
    ("library lookup rb_rm zero", lambda tmp: _library_lookup(0.0),
     "rb_rm = 0.0 is not allowed: expected a finite number > 0.0 (R_b/R_m)"),
    # rockpipe/campaign/run.py
    ("campaign n_points", lambda tmp: _point_indices(37, 50),
     "campaign.n_points = 50 is not allowed: expected an integer in [1, 37] (at most the sample's impact points)"),
    # rockpipe/campaign/config.py
    ("campaign grid not a list", lambda tmp: _campaign({"grid": {"speed": 10.0}}),
     "grid.speed = 10.0 is not allowed: expected a non-empty list, each a number in (0.0, 200.0] [m/s]"),
    ("campaign seeds empty", lambda tmp: _campaign({"samples": {"seeds": []}}),
     "samples.seeds = [] is not allowed: expected a non-empty list, each an integer >= 0"),
    # rockpipe/dem/verify.py
    ("wall impact velocity", lambda tmp: _wall_velocity(0.5),
     "velocity[1] = 0.5 is not allowed: expected a number < 0.0 [m/s] (a normal velocity towards the wall)"),
    ("oblique angle", lambda tmp: _oblique(20.0, tmp),
     "angle_deg = 20.0 is not allowed: expected a number in [28.9, 90.0) [deg] (gross sliding for mu = 0.092, "
     "e = 1)"),
    ("oblique angle 90", lambda tmp: _oblique(90.0, tmp),
     "angle_deg = 90.0 is not allowed: expected a number in [28.9, 90.0) [deg] (gross sliding for mu = 0.092, "
     "e = 1)"),
    # rockpipe/calibration.py
    ("setup aspect_ratio_range item", lambda tmp: _setup(soil={"aspect_ratio_range": [0.5, 4.0]}),
     "soil.aspect_ratio_range[0] = 0.5 is not allowed: expected a number in [1.0, 10.0] (L/w)"),
    ("setup aspect_ratio_range order", lambda tmp: _setup(soil={"aspect_ratio_range": [4.0, 2.0]}),
     "soil.aspect_ratio_range[1] = 2.0 is not allowed: expected a number in [4.0, 10.0] "
     "(at least soil.aspect_ratio_range[0])"),
    ("setup aspect_ratio_range length", lambda tmp: _setup(soil={"aspect_ratio_range": [2.0]}),
     "soil.aspect_ratio_range = [2.0] is not allowed: expected a list of 2 values, each a number in [1.0, 10.0] "
     "(L/w)"),
    ("setup porosity item", lambda tmp: _setup(candidates={"generation_friction_deg": None, "porosity": [0.17, "x"]}),
     "candidates.porosity[1] = 'x' is not allowed: expected a number in [0.166, 0.207] (the range the generation "
     "friction reaches on disc beds; give candidates.generation_friction_deg otherwise)"),
    ("setup friction list", lambda tmp: _setup(candidates={"generation_friction_deg": [10]}),
     "candidates.generation_friction_deg = [10] is not allowed: expected a list of at least 2 values, each a "
     "number in [0.0, 90.0) [deg]"),
    ("setup seeds", lambda tmp: _setup(simulation={"seeds": [1, -2]}),
     "simulation.seeds[1] = -2 is not allowed: expected an integer >= 0"),
]


@pytest.mark.parametrize("call, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_value_names_the_parameter_and_the_allowed_range(call, message, tmp_path):
    with pytest.raises(InputError) as info:
        call(tmp_path)
    assert str(info.value) == message


GOOD = [
    ("impact points at the limit", lambda tmp: _impact_points(37)),
    ("soil R_m", lambda tmp: _soil(0.25)),
    ("split", lambda tmp: _split(10, 0.3)),
    ("build_lock timeout 0", lambda tmp: _lock(0.0, tmp)),
    ("zone mu_roll", lambda tmp: _ext_arrays(10.0)),
    ("factor grid", lambda tmp: _factor_grid((0.0, 0.5, 0.999))),
    ("priors", lambda tmp: _priors(M_a_prior_sd=1e-9)),
    ("campaign n_points", lambda tmp: _point_indices(37, 37)),
    ("setup aspect_ratio_range equal", lambda tmp: _setup(soil={"aspect_ratio_range": [3.0, 3.0]})),
]


@pytest.mark.parametrize("call", [c[1] for c in GOOD], ids=[c[0] for c in GOOD])
def test_values_at_the_edge_of_the_range_pass(call, tmp_path):
    call(tmp_path)


def test_oblique_angle_at_the_rounded_threshold_passes_the_check(tmp_path):
    from rockpipe.dem.verify import gross_sliding_angle, is_gross_sliding
    from rockpipe.errors import EngineNotFoundError
    # 28.9 deg is the threshold 28.8987 deg for mu = 0.092, e = 1 rounded up: it slides, and the run goes on
    # to look for the engine
    assert gross_sliding_angle(0.092) < 28.9
    assert is_gross_sliding(math.sin(math.radians(28.9)), -math.cos(math.radians(28.9)), 0.0, 0.092, 1.0)
    with pytest.raises(EngineNotFoundError):
        _oblique(28.9, tmp_path)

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
]


@pytest.mark.parametrize("call", [c[1] for c in GOOD], ids=[c[0] for c in GOOD])
def test_values_at_the_edge_of_the_range_pass(call, tmp_path):
    call(tmp_path)

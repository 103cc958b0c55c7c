"""DEM simulation layer of the impact-level mechanisms (rockpipe.diagnose.impact_sim).

Small beds (20 R_m wide, 10 impact points) and few impacts; the engine
tests share one bed generated once per module (about 15 s).
"""

import math

import numpy as np
import pandas as pd
import pytest

from rockpipe.diagnose.impact_sim import (IMPACT_MECHANISMS, ImpactSetup, MechanismSpec, SimulationSpec,
                                          bed_seed, deposition_protocol, impact_points, normal_restitution,
                                          simulate_impacts)
from rockpipe.errors import InputError

SMALL = ImpactSetup(simulation=SimulationSpec(width_ratio=20.0, points=10, seed=1))


def conditions(n, alpha, v=10.0, omega=0.0):
    return pd.DataFrame({"v_in": [v] * n, "alpha_in": [alpha] * n, "omega_in": [omega] * n,
                         "id": [f"c{i}" for i in range(n)]})


# -- interface and validation (no engine) ------------------------------------------
def test_catalogue_has_the_five_mechanisms_with_their_parameters():
    assert set(IMPACT_MECHANISMS) == {"contact_damping", "rolling_resistance", "porosity", "grain_shape",
                                      "soil_depth"}
    params = {k: v.parameter for k, v in IMPACT_MECHANISMS.items()}
    assert params == {"contact_damping": "restitution", "rolling_resistance": "rolling_friction",
                      "porosity": "porosity", "grain_shape": "elongation", "soil_depth": "depth"}
    default = ImpactSetup()
    for name, spec in IMPACT_MECHANISMS.items():
        assert isinstance(spec, MechanismSpec) and spec.doc
        low, high = spec.allowed
        assert low <= spec.baseline <= high
        assert default.mechanism_value(name) == pytest.approx(spec.baseline)  # absent under the default set-up


@pytest.mark.parametrize("name, value", [("contact_damping", 0.05), ("contact_damping", 1.2),
                                         ("rolling_resistance", -0.1), ("porosity", 0.5),
                                         ("grain_shape", 5.0), ("soil_depth", 10.0), ("soil_depth", 0.0)])
def test_out_of_range_mechanism_value_names_parameter_and_range(name, value):
    spec = SMALL.mechanism_spec(name)
    with pytest.raises(InputError) as err:
        SMALL.with_mechanism(name, value)
    assert spec.parameter in err.value.parameter and name in err.value.parameter
    assert f"[{spec.allowed[0]}, {spec.allowed[1]}]" in str(err.value)


def test_unknown_mechanism_lists_the_catalogue():
    with pytest.raises(InputError, match="soil_depth"):
        SMALL.with_mechanism("air_drag", 0.1)


def test_with_mechanism_switches_the_dem_option():
    s = SMALL.with_mechanism("contact_damping", 0.4)
    assert s.contact_law(for_impact=True).restitution == 0.4
    assert s.contact_law(for_impact=False).restitution is None  # the bed is generated as before
    r = SMALL.with_mechanism("rolling_resistance", 0.3).contact_law(for_impact=True).rolling
    assert r.friction == 0.3
    clumps = SMALL.with_mechanism("grain_shape", 3.0).sample_settings(5)
    assert clumps.grain_shape == "clump" and clumps.aspect_ratio_range == (1.0, 3.0)
    assert SMALL.with_mechanism("grain_shape", 1.0).soil.grain_shape == "disc"
    # an elongation that rounds to 1 is a disc bed (fix rigid/small refuses single-disc bodies)
    assert SMALL.with_mechanism("grain_shape", 1.2).sample_settings(5) == SMALL.sample_settings(5)
    loose = SMALL.with_mechanism("porosity", 0.24).sample_settings(5)
    assert loose.generation_rolling_friction > 0
    assert SMALL.with_mechanism("soil_depth", 0.9).soil.bedrock_depth == 0.9
    assert SMALL.with_mechanism("soil_depth", SMALL.soil.depth).soil.bedrock_depth is None  # = baseline


def test_deposition_protocol_is_monotone_in_porosity():
    grid = np.linspace(*IMPACT_MECHANISMS["porosity"].allowed, 20)
    protocol = np.array([deposition_protocol(p) for p in grid])
    assert (np.diff(protocol[:, 0]) >= 0).all() and (np.diff(protocol[:, 1]) >= 0).all()
    assert deposition_protocol(grid[0]) == (0.0, 0.0)


def test_setup_toml_reads_aliases_and_rejects_unknown_keys(tmp_path):
    path = tmp_path / "SETUP.toml"
    path.write_text('[soil]\nmean_radius = 0.2\ndepth = 2.0\nporosity = 0.19\nrestitution = 0.8\n'
                    '[boulder]\nrb_rm = 2.0\ndensity = 2500.0\n[simulation]\nwidth_ratio = 40\nseed = 3\n'
                    'points = 20\n')
    s = ImpactSetup.from_toml(path)
    assert s.soil.depth_ratio == pytest.approx(10.0) and s.boulder.radius == pytest.approx(0.4)
    assert s.mechanism_value("contact_damping") == 0.8 and s.mechanism_value("porosity") == 0.19
    assert s.mechanism_spec("soil_depth").allowed == (0.2, pytest.approx(2.0))
    path.write_text("[soil]\nporosty = 0.2\n")
    with pytest.raises(InputError, match="soil.porosty"):
        ImpactSetup.from_toml(path)
    path.write_text("[boulder]\nradius = 5.0\n")
    with pytest.raises(InputError, match=r"boulder.radius.*\[0.15, 1.5\]"):
        ImpactSetup.from_toml(path)


@pytest.mark.parametrize("column, value, allowed", [("alpha_in", 0.0, "(0.0, 90.0]"), ("alpha_in", 95.0, "(0.0, 90.0]"),
                                                    ("v_in", -1.0, "(0.0, 200.0]"),
                                                    ("omega_in", float("nan"), "[-1000.0, 1000.0]")])
def test_bad_conditions_name_the_column_and_range(column, value, allowed, tmp_path):
    table = conditions(3, 45.0)
    table.loc[1, column] = value
    with pytest.raises(InputError) as err:
        simulate_impacts(SMALL, table, cache_dir=tmp_path)
    assert err.value.parameter == column and allowed in str(err.value)
    with pytest.raises(InputError, match="omega_in"):
        simulate_impacts(SMALL, table.drop(columns="omega_in"), cache_dir=tmp_path)
    with pytest.raises(InputError, match="workers"):
        simulate_impacts(SMALL, conditions(2, 45.0), cache_dir=tmp_path, workers=3)


def test_each_seed_has_its_own_bed():
    seeds = {bed_seed(SMALL, s) for s in range(50)}
    assert len(seeds) == 50 and bed_seed(SMALL, 3) == bed_seed(SMALL, 3)
    other = ImpactSetup(simulation=SimulationSpec(width_ratio=20.0, points=10, seed=2))
    assert bed_seed(other, 0) != bed_seed(SMALL, 0)
    # the generation settings carry it: same seed, same bed (tests/test_sample.py)
    assert SMALL.sample_settings(bed_seed(SMALL, 3)).seed == bed_seed(SMALL, 3)


def test_impact_points_come_from_the_seed():
    a, b = impact_points(SMALL, 0, 30), impact_points(SMALL, 0, 30)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, impact_points(SMALL, 1, 30))
    assert a.min() >= 0 and a.max() < SMALL.simulation.points


# -- with the engine --------------------------------------------------------------------
@pytest.fixture(scope="module")
def cache(engine, tmp_path_factory):
    return tmp_path_factory.mktemp("impact_sim_cache")


@pytest.fixture(scope="module")
def oblique(cache):
    table = conditions(16, 45.0)
    return table, simulate_impacts(SMALL, table, seed=0, cache_dir=cache, workers=1)


@pytest.fixture(scope="module")
def normal(cache, oblique):
    table = conditions(16, 90.0)
    return table, simulate_impacts(SMALL, table, seed=0, cache_dir=cache, workers=1)


def test_simulation_returns_the_rows_with_reflected_velocities(oblique):
    table, out = oblique
    assert list(out.index) == list(table.index) and (out["id"] == table["id"]).all()
    for column in ("vt_out", "vn_out", "omega_out"):
        assert np.isfinite(out[column]).all()
    assert (out["status"] == "ok").mean() >= 0.9
    ok = out[out["status"] == "ok"]
    assert (ok["vn_out"] > 0).all()  # it bounced away from the soil
    speed_in = 10.0
    assert (np.hypot(ok["vt_out"], ok["vn_out"]) < speed_in).all()  # the soil dissipates
    meta = out.attrs["impact_sim"]
    assert meta["seed"] == 0 and meta["n_run"] + meta["n_cached"] == len(table)
    assert 0.1 < meta["bed_porosity"] < 0.3


def test_second_call_reuses_bed_and_impacts(oblique, cache):
    table, first = oblique
    again = simulate_impacts(SMALL, table, seed=0, cache_dir=cache, workers=1)
    meta = again.attrs["impact_sim"]
    assert meta["n_run"] == 0 and meta["n_cached"] == len(table)
    assert meta["bed"] == first.attrs["impact_sim"]["bed"]
    pd.testing.assert_frame_equal(again, first)
    # impact-only mechanisms run on the very same bed
    damped = simulate_impacts(SMALL.with_mechanism("contact_damping", 0.5), table.iloc[:2], seed=0,
                              cache_dir=cache, workers=1)
    assert damped.attrs["impact_sim"]["bed"] == meta["bed"]
    assert damped.attrs["impact_sim"]["n_run"] == 2


def test_same_seed_same_numbers_when_rerun(oblique, cache):
    """Rerunning (impact cache removed) gives the same numbers bit for bit."""
    import shutil
    from pathlib import Path

    table, first = oblique
    shutil.rmtree(Path(first.attrs["impact_sim"]["bed"]) / "impacts")
    rerun = simulate_impacts(SMALL, table.iloc[:6], seed=0, cache_dir=cache, workers=1)
    assert rerun.attrs["impact_sim"]["n_run"] > 0
    np.testing.assert_array_equal(rerun[["vt_out", "vn_out", "omega_out"]].to_numpy(),
                                  first.iloc[:6][["vt_out", "vn_out", "omega_out"]].to_numpy())


def test_a_cached_failure_is_run_again_and_then_read_back(engine, tmp_path):
    """An impact cached as ``error`` (a LAMMPS failure of this machine or of an older rockpipe) is re-run
    on the next call, and its new result, not the error, is read back afterwards."""
    from pathlib import Path

    table = conditions(2, 45.0)
    first = simulate_impacts(SMALL, table, seed=0, cache_dir=tmp_path, workers=1)
    parts = sorted((Path(first.attrs["impact_sim"]["bed"]) / "impacts").glob("*.parquet"))
    for part in parts:  # as if both impacts had failed
        failed = pd.read_parquet(part).assign(status="error", vt_out=np.nan, vn_out=np.nan)
        failed.to_parquet(part)
    retried = simulate_impacts(SMALL, table, seed=0, cache_dir=tmp_path, workers=1)
    assert retried.attrs["impact_sim"]["n_run"] == 2 and (retried["status"] == "ok").all()
    np.testing.assert_array_equal(retried["vn_out"].to_numpy(), first["vn_out"].to_numpy())
    again = simulate_impacts(SMALL, table, seed=0, cache_dir=tmp_path, workers=1)
    assert again.attrs["impact_sim"]["n_run"] == 0 and (again["status"] == "ok").all()


def test_bed_seed_runs_on_another_seeds_bed_at_its_own_points(oblique, cache):
    table, first = oblique
    other = simulate_impacts(SMALL, table.iloc[:6], seed=5, bed_seed=0, cache_dir=cache, workers=1)
    meta = other.attrs["impact_sim"]
    assert meta["bed"] == first.attrs["impact_sim"]["bed"]  # the bed of seed 0 ...
    assert meta["seed"] == 5 and meta["bed_call_seed"] == 0
    points = impact_points(SMALL, 5, 6)
    assert not np.array_equal(points, impact_points(SMALL, 0, 6))  # ... at the points of seed 5
    from rockpipe.dem.sample import Sample
    np.testing.assert_allclose(other["x_impact"], Sample.load(meta["bed"]).impact_points[points])
    with pytest.raises(InputError, match="bed_seed"):
        simulate_impacts(SMALL, table.iloc[:2], seed=0, bed_seed=-1, cache_dir=cache)


def _paired_shift(base, other, column):
    ok = (base["status"] == "ok") & (other["status"] == "ok")
    d = other.loc[ok, column] - base.loc[ok, column]
    return d.mean(), d.std(ddof=1) / math.sqrt(len(d))


def test_contact_damping_lowers_vn_out(oblique, cache):
    table, base = oblique
    damped = simulate_impacts(SMALL.with_mechanism("contact_damping", 0.2), table, seed=0, cache_dir=cache,
                              workers=1)
    shift, se = _paired_shift(base, damped, "vn_out")
    assert shift < 0 and shift < -se


def test_rolling_resistance_lowers_spin(oblique, cache):
    table, base = oblique
    rolling = simulate_impacts(SMALL.with_mechanism("rolling_resistance", 1.0), table, seed=0,
                               cache_dir=cache, workers=1)
    shift, se = _paired_shift(base.assign(spin=base["omega_out"].abs()),
                              rolling.assign(spin=rolling["omega_out"].abs()), "spin")
    assert shift < 0 and shift < -2 * se


def test_shallow_bedrock_raises_normal_restitution(normal, cache):
    table, base = normal
    shallow = simulate_impacts(SMALL.with_mechanism("soil_depth", 0.3), table, seed=0, cache_dir=cache,
                               workers=1)
    assert shallow.attrs["impact_sim"]["bed"] != base.attrs["impact_sim"]["bed"]
    shift, se = _paired_shift(base.assign(e_n=normal_restitution(base)),
                              shallow.assign(e_n=normal_restitution(shallow)), "e_n")
    assert shift > 0 and shift > 2 * se


def test_two_workers_give_the_numbers_of_one(oblique, cache):
    """The process pool runs the same deck on the same bed: same numbers."""
    import shutil
    from pathlib import Path

    table, base = oblique
    setup = SMALL.with_mechanism("rolling_resistance", 0.5)
    two = simulate_impacts(setup, table.iloc[:4], seed=0, cache_dir=cache, workers=2)
    assert two.attrs["impact_sim"]["workers"] == 2 and two.attrs["impact_sim"]["n_run"] == 4
    shutil.rmtree(Path(two.attrs["impact_sim"]["bed"]) / "impacts")
    one = simulate_impacts(setup, table.iloc[:4], seed=0, cache_dir=cache, workers=1)
    assert one.attrs["impact_sim"]["n_run"] == 4
    np.testing.assert_array_equal(one[["vt_out", "vn_out", "omega_out"]].to_numpy(),
                                  two[["vt_out", "vn_out", "omega_out"]].to_numpy())


# -- regenerated beds: slow --------------------------------------------------------------
@pytest.mark.slow
def test_looser_soil_lowers_tangential_velocity_at_grazing_incidence(engine, tmp_path):
    """Measured signature of porosity (docs/dem.md): vt_out drops at alpha_in = 30 deg."""
    setup = ImpactSetup(simulation=SimulationSpec(width_ratio=60.0, points=50, seed=1))
    table = conditions(40, 30.0)
    dense, loose = (simulate_impacts(s, table, seed=0, cache_dir=tmp_path, workers=1)
                    for s in (setup, setup.with_mechanism("porosity", 0.25)))
    assert loose.attrs["impact_sim"]["bed_porosity"] > dense.attrs["impact_sim"]["bed_porosity"] + 0.04
    assert loose["vt_out"].mean() < dense["vt_out"].mean()


@pytest.mark.slow
def test_clump_soil_runs_and_differs(engine, tmp_path):
    table = conditions(12, 45.0)
    base = simulate_impacts(SMALL, table, seed=0, cache_dir=tmp_path, workers=1)
    clumps = simulate_impacts(SMALL.with_mechanism("grain_shape", 4.0), table, seed=0, cache_dir=tmp_path,
                              workers=1)
    assert (clumps["status"] == "ok").mean() >= 0.8
    assert not np.allclose(clumps["vn_out"], base["vn_out"])

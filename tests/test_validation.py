"""rockpipe.validation: readers, scores and the three validations on tiny fixtures (no ../shared needed).

The fixtures in tests/data/validation are made up (make_fixtures.py) in the
formats of ../shared/data; the real-data checks are in test_validation_real.py.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from rockpipe.errors import InputError
from rockpipe.trajectory import Raster
from rockpipe.trajectory.grid import GridSpec
from rockpipe.validation import loaders, metrics

FIX = Path(__file__).parent / "data" / "validation"


# ----------------------------------------------------------------------------- readers
def test_authume_frame_is_a_rotation_to_z_up():
    p = loaders.authume_to_local([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(p, [[1.0, -3.0, 2.0]])
    # right-handed: the image of the file axes has determinant +1
    basis = loaders.authume_to_local(np.eye(3))
    assert np.linalg.det(basis) == pytest.approx(1.0)


def test_authume_terrain_merges_three_zones_with_their_ids():
    t = loaders.read_authume_terrain(FIX / "authume" / "Geometries" / "STL")
    # 2 / 4 / 4 columns of 4 quads, 2 triangles each
    assert {k: int((t.triangle_zone == k).sum()) for k in (1, 2, 3)} == {1: 16, 2: 32, 3: 32}
    # shared border vertices merged: 11 x 5 grid points
    assert len(t.surface.vertices) == 55
    # the zone raster at a point in each zone; local y = -z_file
    z = t.zone_raster.sample(np.array([4.0, 20.0, 44.0]), np.array([0.0, 3.0, -7.0]))
    np.testing.assert_array_equal(z, [1, 2, 3])
    # the file's vertical (y) is the height: height(x = 20 m) = 40 - 0.7 * 20
    assert t.surface.height_at(20.0, 0.0) == pytest.approx(26.0)


def test_authume_endpoints_positions_rockable():
    e = loaders.read_authume_endpoints(FIX / "authume" / "EXP_endpoints" / "Endpoints_P1.txt")
    assert list(e.columns) == ["x", "y", "z", "mass", "L1", "L2", "L3"]
    assert len(e) == 5 and e.loc[0, "y"] == -1.0 and e.loc[0, "z"] == 19.4
    d = loaders.read_authume_positions(FIX / "authume" / "Drop_conditions" / "positions_P1.xyz")
    np.testing.assert_allclose(d[0], [2.0, -1.0, 43.0])
    r = loaders.read_rockable_endpoints(FIX / "authume" / "rockable_simulated_endpoints.csv", "P1")
    assert len(r) == 4 and set(r["profile"]) == {"P1"}
    np.testing.assert_allclose(r[["x", "y", "z"]].iloc[0], [20.0, -0.5, 26.3])
    q = loaders.read_authume_orientations(FIX / "authume" / "Drop_conditions" / "orientations.txt")
    assert q.shape == (2, 4)
    with pytest.raises(InputError, match="profile"):
        loaders.read_rockable_endpoints(FIX / "authume" / "rockable_simulated_endpoints.csv", "P3")


def test_readers_name_missing_columns_and_files(tmp_path):
    bad = tmp_path / "events.csv"
    bad.write_text("event_id,trajectory_id,x_m,y_m\na,b,1,2\n")
    with pytest.raises(InputError, match="incoming_vx_mps"):
        loaders.read_contact_events(bad)
    ep = tmp_path / "Endpoints_P1.txt"
    ep.write_text("1 2 3 4 5 6\n")
    with pytest.raises(InputError, match="7 columns"):
        loaders.read_authume_endpoints(ep)
    ep.write_text("1 2 3 100 0.5 0.8 0.3\n")                       # L1 < L2
    with pytest.raises(InputError, match="L1 >= L2 >= L3"):
        loaders.read_authume_endpoints(ep)
    with pytest.raises(InputError, match="existing file"):
        loaders.read_tschamut_releases(tmp_path / "nope.csv")
    txt = tmp_path / "dep.csv"
    txt.write_text("trajectory_id,x_m,y_m,z_m,release_x_m,release_y_m,observed_runout_m,block_id,mass_kg,radius_m\n"
                   "v1,a,2,3,4,5,6,1,40,0.1\n")
    with pytest.raises(InputError, match="numeric"):
        loaders.read_tschamut_deposition(txt)
    with pytest.raises(InputError, match="authume Blue zone STL"):
        loaders.read_authume_terrain(tmp_path)


def test_chant_sura_and_tschamut_readers():
    root = FIX / "chant_sura_2020"
    ev = loaders.read_contact_events(root / "observed_contact_events_extended.csv")
    assert len(ev) == 3
    dem = loaders.read_crop(root / "terrain_rf16_contact_extended.asc")
    assert dem.crs == "EPSG:2056" and dem.spec.dx == pytest.approx(0.05)
    tr = loaders.read_tschamut_releases(FIX / "tschamut_2014" / "calibration_release_points.csv")
    dep = loaders.read_tschamut_deposition(FIX / "tschamut_2014" / "calibration_observed_deposition.csv")
    assert list(tr["trajectory_id"]) == list(dep["trajectory_id"])
    surf = loaders.read_tschamut_terrain(FIX / "tschamut_2014" / "terrain.asc")
    assert surf.dem_spec.dx == 10.0


def test_plane_normal_recovers_a_tilted_plane():
    spec = GridSpec(0.0, 0.0, 0.05, 0.05, 40, 40)
    xc, yc = spec.centres()
    X, Y = np.meshgrid(xc, yc)
    dem = Raster(0.3 * X - 0.5 * Y + 10.0, spec)
    n, k = loaders.plane_normal(dem, 1.0, 1.0, 0.3)
    expect = np.array([-0.3, 0.5, 1.0]) / np.linalg.norm([-0.3, 0.5, 1.0])
    np.testing.assert_allclose(n, expect, atol=1e-9)
    assert k > 100
    with pytest.raises(InputError, match="contact position"):
        loaders.plane_normal(dem, 50.0, 50.0, 0.3)


# ----------------------------------------------------------------------------- scores
def test_energy_distance_matches_scipy_in_1d_and_detects_a_shift():
    rng = np.random.default_rng(1)
    a, b = rng.normal(0, 1, 300), rng.normal(0, 1, 200)
    assert metrics.energy_distance(a, b) == pytest.approx(stats.energy_distance(a, b), rel=1e-9)
    assert metrics.energy_distance(a, a) == pytest.approx(0.0, abs=1e-12)
    near = metrics.energy_distance(rng.normal(0, 1, (300, 2)), rng.normal(0, 1, (200, 2)))
    far = metrics.energy_distance(rng.normal(0, 1, (300, 2)), rng.normal(3, 1, (200, 2)))
    assert far > 5 * near


def test_coverage_pit_quantile_and_frequency_shares():
    s = np.linspace(0, 1, 1001)[:, None] * np.ones((1, 3))
    cov = metrics.interval_coverage(s, [0.5, 0.8, 0.99], 0.5)
    np.testing.assert_array_equal(cov, [True, False, False])
    np.testing.assert_allclose(metrics.pit(s, [0.5, 0.8, 0.99]), [0.5, 0.8, 0.99], atol=2e-3)
    assert metrics.share_inside_quantiles(np.arange(100.0), [50, 0.5, 99.5], 0.01) == pytest.approx(1 / 3)
    f = Raster(np.array([[0.0, 0.02], [0.06, 0.5]]), GridSpec(0, 0, 1, 1, 2, 2))
    pts = [[0.5, 0.5], [1.5, 0.5], [0.5, 1.5], [1.5, 1.5], [9.0, 9.0]]
    assert metrics.share_inside_frequency(f, pts, 0.01) == pytest.approx(3 / 5)
    assert metrics.share_inside_frequency(f, pts, 0.05) == pytest.approx(2 / 5)
    with pytest.raises(InputError, match="pass-frequency level"):
        metrics.share_inside_frequency(f, pts, 1.5)


def test_log_and_energy_scores_prefer_the_centre():
    rng = np.random.default_rng(2)
    s = rng.normal(0, 1, (2000, 2, 3))
    obs = np.array([[0.0, 0.0, 0.0], [3.0, 3.0, 3.0]])
    ls = metrics.kde_log_score(s, obs)
    es = metrics.energy_score(s, obs)
    assert ls[0] > ls[1] and es[0] < es[1]
    # the KDE log density at the centre of a standard 3D normal is close to log((2 pi)^-1.5) = -2.76
    assert ls[0] == pytest.approx(-2.76, abs=0.3)
    # degenerate draws (one constant component) still give a finite score
    d = s.copy()
    d[:, :, 2] = 1.0
    assert np.all(np.isfinite(metrics.kde_log_score(d, obs)))


# ----------------------------------------------------------------------------- validations
def test_report_page_has_the_sections_in_order_and_metrics_without_nan(tmp_path):
    import re

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rockpipe import __version__
    from rockpipe.validation.report import Report, read_metrics, write_report
    rep = Report("V <1>", ["Source & co, doi 10.1/x"])
    rep.text("Set-up", "one", "two")
    rep.table("Scores", [{"law": "model", "mae": 1.23456}, {"law": "classical", "n": 3}])
    rep.table("Empty", [])
    fig, ax = plt.subplots(figsize=(1, 1))
    rep.figure("Map", fig)
    page, mpath = write_report(tmp_path, rep, {"a": float("nan"), "b": np.int64(2)})
    text = page.read_text()
    assert re.findall(r"<h2>(.*?)</h2>", text) == ["Data sources", "Set-up", "Scores", "Empty", "Map"]
    assert "<h1>V &lt;1&gt;</h1>" in text and f"rockpipe {__version__}" in text
    assert "<li>Source &amp; co, doi 10.1/x</li>" in text and "<p>one</p><p>two</p>" in text
    assert '<td class="num">1.235</td>' in text and text.count('<td class="num">-</td>') == 2  # 4 digits; missing
    assert text.count("data:image/png;base64,") == 1 and "<script" not in text
    assert read_metrics(tmp_path) == {"a": None, "b": 2}


def _html_ok(folder: Path, cite: str) -> dict:
    page = (folder / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 2 and cite in page and "<script" not in page
    return json.loads((folder / "metrics.json").read_text())


def test_authume_validation_on_fixture(tmp_path):
    from rockpipe.validation.authume import validate_authume
    m = validate_authume(FIX, tmp_path / "a", n_boulders=40, seed=3, engine="numpy")
    j = _html_ok(tmp_path / "a", "Engineering Geology 310")
    assert j["n_boulders"] == 40 and j["seeds"] == [3, 4]
    assert j["observed"]["n"] == 5
    assert {z["zone"] for z in j["zones"]} == {1, 2, 3}
    rp = j["rockpipe_vs_observed"]
    assert 0 <= rp["share_obs_inside_pass_frequency_0.01"] <= 1 and rp["energy_distance_xy_m"] >= 0
    assert j["rockable_all_shapes_vs_observed"]["n_sim"] == 4
    assert "fitted_on_these_data" in j and "bounce_law" in j
    # the fall height is the drop height above the STL (43 m file-y at x = 2 m over a 38.6 m terrain)
    assert j["fall_heights_m"][0] == pytest.approx(43.0 - (40.0 - 0.7 * 2.0))
    m2 = validate_authume(FIX, tmp_path / "b", n_boulders=40, seed=3, engine="numpy")
    assert m2["rockpipe_vs_observed"] == m["rockpipe_vs_observed"]          # same seed, same numbers


def test_chant_sura_validation_on_fixture(tmp_path):
    from rockpipe.validation.chant_sura import validate_chant_sura
    m = validate_chant_sura(FIX, tmp_path, n_draws=300, seed=1)
    j = _html_ok(tmp_path, "10.16904/envidat.174")
    assert j["excluded_events"] == ["T1_impact_01"] and j["n_events"] == 2
    for law in ("model", "classical"):
        assert set(j[law]["coverage_0.9"]) >= {"v_t", "v_n", "v_w", "speed"}
        assert np.isfinite(j[law]["energy_score_mean_mps"])
    assert len(j["events"]) == 2
    assert validate_chant_sura(FIX, tmp_path / "again", n_draws=300, seed=1)["model"]["log_score_mean"] == \
        m["model"]["log_score_mean"]


def test_chant_sura_predictions_follow_the_law():
    """A deterministic classical law (sd 0, no deviation spread) gives v_n,out = -R_n v_n,in exactly."""
    from rockpipe.trajectory import ClassicalBounceLaw
    from rockpipe.validation.chant_sura import predict_outgoing
    law = ClassicalBounceLaw(rn_mean=0.4, rn_sd=0.0, rt_mean=0.7, rt_sd=0.0)
    n = np.array([0.0, 0.0, 1.0])
    v = predict_outgoing(law, [3.0, 0.0, -5.0], [0, 0, 0], n, 0.3, "disc", 2.0, 50, np.random.default_rng(0))
    np.testing.assert_allclose(v[:, 2], 2.0)
    np.testing.assert_allclose(np.hypot(v[:, 0], v[:, 1]), 2.1)


def test_tschamut_validation_on_fixture(tmp_path):
    from rockpipe.validation.tschamut import validate_tschamut
    validate_tschamut(FIX, tmp_path, n_each=10, seed=0, engine="numpy")
    j = _html_ok(tmp_path, "10.16904/envidat.34")
    assert j["n_boulders"] == 30 and len(j["per_release"]) == 3
    p = j["per_release"][0]
    assert p["observed_runout_m"] == pytest.approx(90.0)
    assert 0 <= j["coverage_90"] <= 1 and j["runout_mae_m"] >= 0


def test_missing_dataset_folder_is_a_clear_error(tmp_path):
    from rockpipe.validation.tschamut import validate_tschamut
    with pytest.raises(InputError, match="tschamut_2014"):
        validate_tschamut(tmp_path, tmp_path / "out")


def test_cli_validate_all_on_fixtures(tmp_path, capsys):
    from rockpipe.cli import main
    rc = main(["validate", "all", "--data-dir", str(FIX), "--out", str(tmp_path), "--boulders", "24",
               "--engine", "numpy", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"authume", "chant_sura", "tschamut"}
    for name in out:
        assert (tmp_path / name / "report.html").is_file() and (tmp_path / name / "metrics.json").is_file()
    rc = main(["validate", "tschamut", "--data-dir", str(tmp_path / "none"), "--out", str(tmp_path / "x")])
    assert rc == 2
    assert "--data-dir" in capsys.readouterr().err


def test_fixtures_are_reproducible(tmp_path):
    """make_fixtures.py regenerates exactly the committed fixture files."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_fixtures", FIX / "make_fixtures.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.authume(tmp_path / "authume")
    mod.chant_sura(tmp_path / "chant_sura_2020")
    mod.tschamut(tmp_path / "tschamut_2014")
    for f in tmp_path.rglob("*"):
        if f.is_file():
            assert f.read_bytes() == (FIX / f.relative_to(tmp_path)).read_bytes(), f
    shutil.rmtree(tmp_path)


def test_diagnosis_scenario_is_loadable_and_wired(tmp_path, monkeypatch):
    """The scenario handed to the mismatch discovery loads, and its summary says what was fitted."""
    pytest.importorskip("rockpipe.diagnose")
    import types

    import rockpipe.diagnose as dg
    from rockpipe.validation import diagnosis
    from rockpipe.validation.common import choose_law
    from rockpipe.trajectory import SoilParams

    seen = {}

    def fake(obs, sc, out, **kw):
        surf, zones, release, law, lines = sc.load()
        seen.update(n_obs=len(obs), n_tri=surf.n_triangles, vol=release.volume, shapes=law.shapes, kw=kw)
        return types.SimpleNamespace(verdict="missing_physics", mismatch=[{"quantity": "runout", "where": "all",
                                                                           "effect_size": -1.0}],
                                     mechanism={"name": "forest", "location": "band 0-10 m"},
                                     parameters={"name": "stem_density", "estimate": 300.0, "units": "stems/ha"},
                                     candidates=[], report_html=out / "report.html", report_json=out / "report.json")

    monkeypatch.setattr(dg, "diagnose_trajectory", fake)
    choice = choose_law()
    rel = diagnosis.scenario_release([[50.0, 130.0], [40.0, 125.0]], [0.02, 0.03], 0.2, 2500.0)
    assert rel.volume[0] == "lognormal" and rel.volume[1] == pytest.approx(0.025)
    d = diagnosis.run(tmp_path, FIX / "tschamut_2014" / "terrain.asc", None, {1: SoilParams(0.1)}, rel, choice,
                      np.array([[50.0, 40.0], [38.0, 55.0]]), seed=5)
    assert seen["n_obs"] == 2 and seen["n_tri"] > 0 and seen["kw"]["seed"] == 5
    assert set(seen["shapes"]) == set(choice.shapes)
    assert d["verdict"] == "missing_physics" and "stem_density = 300.0" in d["fitted"]


def test_choose_law_rule(tmp_path):
    from rockpipe.validation.common import choose_law, library_candidates, pick_shape, soil_for_ratio
    with pytest.raises(InputError, match="--library"):
        choose_law(tmp_path)                                  # an explicit folder that is no library
    c = choose_law()
    if not library_candidates():
        assert c.source.startswith("default_test_law()")
    shape = pick_shape(c, "no-such-shape")
    assert shape in c.shapes
    lo, hi = c.rb_rm_range(shape)
    s = soil_for_ratio(c, shape, 0.5, 1000.0)                 # clamped to the fitted range
    assert s.extra["rb_rm_target"] == hi and s.mean_radius == pytest.approx(0.5 / hi)


def test_sizes_are_checked(tmp_path):
    from rockpipe.validation.authume import validate_authume
    from rockpipe.validation.chant_sura import validate_chant_sura
    from rockpipe.validation.tschamut import validate_tschamut
    with pytest.raises(InputError, match="n_boulders"):
        validate_authume(FIX, tmp_path, n_boulders=0)
    with pytest.raises(InputError, match="n_draws"):
        validate_chant_sura(FIX, tmp_path, n_draws=5)
    with pytest.raises(InputError, match="boulders per release"):
        validate_tschamut(FIX, tmp_path, n_each=0)


def test_tschamut_release_without_deposition_is_an_error(tmp_path):
    from rockpipe.validation.tschamut import validate_tschamut
    root = tmp_path / "tschamut_2014"
    shutil.copytree(FIX / "tschamut_2014", root)
    dep = root / "calibration_observed_deposition.csv"
    lines = dep.read_text().splitlines()
    dep.write_text("\n".join(lines[:-1]) + "\n")                   # drop v003's deposition
    with pytest.raises(InputError, match="v003"):
        validate_tschamut(tmp_path, tmp_path / "out", n_each=2, engine="numpy")


# ----------------------------------------------------------------------------- calibration step
def test_split_is_seeded_disjoint_and_stratified():
    from rockpipe.validation.calibration import split_indices
    fit, held = split_indices(41, 700)
    assert len(fit) == 20 and len(held) == 21 and not set(fit) & set(held)
    assert sorted(set(fit) | set(held)) == list(range(41))
    again, _ = split_indices(41, 700)
    np.testing.assert_array_equal(fit, again)                              # same seed, same split
    assert not np.array_equal(split_indices(41, 701)[0], fit)
    blocks = np.repeat([1, 2, 4], 6)
    fit, held = split_indices(18, 3, groups=blocks)
    for b in (1, 2, 4):                                                    # three of each block on each side
        assert (blocks[fit] == b).sum() == 3 and (blocks[held] == b).sum() == 3
    with pytest.raises(InputError, match="fit fraction"):
        split_indices(10, 0, fraction=1.0)
    with pytest.raises(InputError, match="recordings to split"):
        split_indices(1, 0)


def test_grid_fit_finds_the_minimum_and_the_zone():
    from rockpipe.validation.calibration import fit_zone_dissipation, grid_fit, parabola_vertex
    assert parabola_vertex([0, 1, 2, 3], [9, 4, 1, 0], 0, 3) == 3          # at the end of the grid: the grid value
    assert parabola_vertex([0, 1, 2], [1.0, 0.0, 1.0], 0, 2) == pytest.approx(1.0)
    est, at, vals, n = grid_fit(lambda x: (x - 2.6) ** 2, [1, 2, 3, 4, 5], 1, 5)
    assert est == pytest.approx(2.6) and at == pytest.approx(0.0, abs=1e-12) and n == 6
    calls = []

    def objective(zone, factor, seed):                                    # zone 2 at 0.37 fits best
        calls.append(seed)
        best = {1: (0.2, 1.0), 2: (0.37, 0.5), 3: (0.6, 2.0)}
        if zone is None or factor == 0:
            return 3.0
        f0, floor = best[zone]
        return floor + 10 * (factor - f0) ** 2

    r = fit_zone_dissipation(objective, [1, 2, 3], seed=11)
    assert r.zone == 2 and r.factor == pytest.approx(0.37, abs=1e-9) and r.objective_at_factor == pytest.approx(0.5)
    assert set(calls) == {11} and r.n_simulations == len(calls)            # one seed: common random numbers
    with pytest.raises(InputError, match="factor grid"):
        fit_zone_dissipation(objective, [1], seed=0, grid=(0.1, 0.2, 0.3))


def test_tschamut_calibration_on_fixture(tmp_path):
    """The R_b/R_m calibration names the runs it was fitted on and scores both halves, reproducibly."""
    from rockpipe.validation.tschamut import crps, validate_tschamut
    assert crps([1.0, 1.0, 1.0], 3.0) == pytest.approx(2.0)               # a point forecast: CRPS = |x - y|
    x = np.random.default_rng(0).normal(size=20000)
    assert crps(x, 0.0) == pytest.approx((np.sqrt(2) - 1) / np.sqrt(np.pi), abs=0.01)   # standard normal at 0
    m = validate_tschamut(FIX, tmp_path, n_each=8, seed=2, engine="numpy", calibrate=True)
    c = m["calibration"]
    assert c["status"] == "run" and len(c["fitting_runs"]) + len(c["held_out_runs"]) == 3
    assert not set(c["fitting_runs"]) & set(c["held_out_runs"])
    for run_id in c["fitting_runs"]:
        assert run_id in m["fitted_on_these_data"]
    assert m["fitted_on_these_data"].startswith("headline comparison: nothing")
    assert min(c["fit"]["grid"]) <= c["fit"]["estimate"] <= max(c["fit"]["grid"])
    assert c["fit"]["objective_at_estimate"] <= min(c["fit"]["objective"]) + 1e-12
    assert set(c["before"]) == {"fitting", "held_out", "all"}
    assert "Calibration step" in (tmp_path / "report.html").read_text()
    again = validate_tschamut(FIX, tmp_path / "again", n_each=8, seed=2, engine="numpy", calibrate=True)
    assert again["calibration"]["fit"] == c["fit"]                          # same seed, same fit


def test_authume_calibration_on_fixture(tmp_path):
    """Zone dissipation fitted on a seeded part of the 5 fixture stops; the rows used are named."""
    pytest.importorskip("numba")
    from rockpipe.validation.authume import validate_authume
    m = validate_authume(FIX, tmp_path, n_boulders=40, seed=0, calibrate=True)
    c = m["calibration"]
    assert c["status"] == "run" and c["split_seed"] == 700
    assert sorted(c["fitting_rows"] + c["held_out_rows"]) == list(range(5))
    assert f"rows {c['fitting_rows']}" in m["fitted_on_these_data"]
    assert m["fitted_on_these_data"].startswith("headline comparison: nothing")
    f = c["fit"]
    assert str(f["zone"]) in f["objective"] and 0 <= f["factor"] <= 0.75
    assert f["objective_at_factor"] <= min(min(v) for v in f["objective"].values()) + 1e-12
    assert set(c["before"]) == set(c["after"]) == set(c["rockable_all_shapes"]) == {"fitting", "held_out", "all"}
    # the headline is the uncalibrated run: the same as without the step
    plain = validate_authume(FIX, tmp_path / "plain", n_boulders=40, seed=0)
    assert plain["rockpipe_vs_observed"] == m["rockpipe_vs_observed"]
    assert c["before"]["all"]["energy_distance_xy_m"] == \
        pytest.approx(m["rockpipe_vs_observed"]["energy_distance_xy_m"])


def test_authume_calibration_needs_numba_and_says_so(tmp_path):
    from rockpipe.validation.authume import validate_authume
    m = validate_authume(FIX, tmp_path, n_boulders=8, seed=0, engine="numpy", calibrate=True)
    assert m["calibration"]["status"].startswith("not run") and "numba" in m["calibration"]["status"]


# ----------------------------------------------------------------------------- impact-level diagnosis
def test_impact_observations_in_the_local_frame():
    from rockpipe.validation.diagnosis import impact_observations
    flat = [[0.0, 0.0, 1.0]]
    o = impact_observations(["a"], [[3.0, 0.0, -4.0]], [[1.0, 0.0, 2.0]], flat, [[0.0, 2.0, 0.0]], [0.3])
    assert o.v_in[0] == pytest.approx(5.0) and o.alpha_in[0] == pytest.approx(np.degrees(np.arcsin(0.8)))
    assert o.omega_in[0] == pytest.approx(2.0)          # spin about +y rolls a boulder moving along +x forward
    assert (o.vt_out[0], o.vn_out[0], o.vw_out[0]) == pytest.approx((1.0, 2.0, 0.0))
    # the same impact on a plane tilted 30 deg about y: the components are frame-invariant
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    t = impact_observations(["a"], [R @ [3.0, 0.0, -4.0]], [R @ [1.0, 0.0, 2.0]], [R @ [0, 0, 1.0]],
                            [R @ [0.0, 2.0, 0.0]], [0.3])
    for k in ("v_in", "alpha_in", "omega_in", "vt_out", "vn_out"):
        assert t[k][0] == pytest.approx(o[k][0])


def test_impact_setup_round_trips_through_the_toml(tmp_path):
    pytest.importorskip("rockpipe.diagnose")
    from rockpipe.diagnose.impact_sim import ImpactSetup
    from rockpipe.validation.diagnosis import DEFAULT_IMPACT_SOIL, impact_setup, write_setup_toml
    d = impact_setup(0.27, 2.0, 2670.0)
    assert d["soil"]["mean_radius"] == pytest.approx(0.135) and d["boulder"]["radius"] == 0.27
    s = ImpactSetup.from_toml(write_setup_toml(tmp_path / "SETUP.toml", d, "header\nline 2"))
    assert s.soil.mean_radius == pytest.approx(0.135) and s.soil.grain_shape == DEFAULT_IMPACT_SOIL["grain_shape"]
    assert s.soil.generation_friction == 0.0 and s.boulder.density == 2670.0 and s.soil.restitution is None


def _fake_events(n: int, rng) -> tuple:
    """``n`` made-up contact events on a flat plane (Chant Sura columns), outgoing with e_n 0.35, R_t 0.5."""
    import pandas as pd
    v = rng.uniform(4, 10, n)
    a = np.radians(rng.uniform(20, 50, n))
    vin = np.column_stack([v * np.cos(a), np.zeros(n), -v * np.sin(a)])
    vout = np.column_stack([0.5 * vin[:, 0], np.zeros(n), -0.35 * vin[:, 2]]) + rng.normal(0, 0.05, (n, 3))
    ev = pd.DataFrame({"event_id": [f"E{k}" for k in range(n)], "radius_m": 0.3, "mass_kg": 300.0,
                       **{f"incoming_v{c}_mps": vin[:, j] for j, c in enumerate("xyz")},
                       **{f"outgoing_v{c}_mps": vout[:, j] for j, c in enumerate("xyz")}})
    return ev, np.tile([0.0, 0.0, 1.0], (n, 1)), np.zeros((n, 3))


def test_impact_diagnosis_is_wired_and_names_a_hidden_damping(tmp_path):
    """diagnose_events -> diagnose_impact with a stand-in DEM: writes the set-up, lists the assumptions, and
    a restitution hidden in the made-up recordings is named (the stand-in returns e_n = 0.7 * restitution)."""
    pytest.importorskip("rockpipe.diagnose")
    from rockpipe.diagnose.impact_sim import ImpactSetup
    from rockpipe.validation.chant_sura import diagnose_events

    rng = np.random.default_rng(4)

    def stand_in(setup, conditions, *, seed=0, cache_dir=None, progress=False):
        r = np.random.default_rng(seed)
        e = 0.7 * (1.0 if setup.soil.restitution is None else setup.soil.restitution)
        out = conditions.copy()
        s = np.radians(out["alpha_in"])
        out["vn_out"] = e * out["v_in"] * np.sin(s) + r.normal(0, 0.05, len(out))
        out["vt_out"] = 0.5 * out["v_in"] * np.cos(s) + r.normal(0, 0.05, len(out))
        out["omega_out"] = out["vt_out"] / 0.3
        out["status"] = "ok"
        return out

    stand_in.mechanisms = ("contact_damping",)
    ev, normals, spins = _fake_events(12, rng)                     # recorded e_n 0.35 = 0.7 * 0.5
    d = diagnose_events(tmp_path, ev, normals, spins, 2.0, ["X"], seed=3, mechanisms=("contact_damping",),
                        simulator=stand_in)
    assert d["status"] == "run" and d["n_events"] == 12 and d["mechanisms_simulated"] == ["contact_damping"]
    assert ImpactSetup.from_toml(tmp_path / "SETUP.toml").soil.mean_radius == pytest.approx(0.15)
    assert (tmp_path / "observed.csv").is_file() and (tmp_path / "report.html").is_file()
    assert any("Soil: the recordings describe none" in a for a in d["assumptions"])
    assert any("['X']" in a for a in d["assumptions"])                  # the excluded event is listed
    assert d["verdict"] == "missing_physics" and d["mechanism"]["name"] == "contact_damping"
    assert d["parameters"]["low"] <= 0.5 <= d["parameters"]["high"]
    assert "recorded contact events" in d["fitted"]
    few = diagnose_events(tmp_path / "few", ev.iloc[:9], normals[:9], spins[:9], 2.0, [], simulator=stand_in)
    assert few["status"].startswith("not run") and "at least 10" in few["status"]


def test_pooled_comparison_and_detectable_offset():
    """The Welch z of the pooled means, and the offset the discovery could locate with these counts."""
    pytest.importorskip("rockpipe.diagnose")
    import pandas as pd
    from rockpipe.validation.diagnosis import pooled_comparison
    rng = np.random.default_rng(1)
    obs = pd.DataFrame({"v_in": 10.0, "alpha_in": 30.0, "vt_out": rng.normal(3, 1, 10), "vn_out": rng.normal(2, 1, 10)})
    sim = obs.iloc[np.arange(20) % 10].copy()
    sim["vt_out"] = rng.normal(5, 1, 20)
    sim["status"] = ["ok"] * 19 + ["stuck"]                       # a stuck impact is no response
    rows = {r["quantity"]: r for r in pooled_comparison(obs, sim)}
    r = rows["vt_out"]
    se = np.sqrt(obs.vt_out.var(ddof=1) / 10 + sim.vt_out[:19].var(ddof=1) / 19)
    assert r["n_simulated"] == 19 and r["welch_z"] == pytest.approx((obs.vt_out.mean() - sim.vt_out[:19].mean()) / se)
    assert r["z_critical"] == pytest.approx(3.144, abs=1e-3) and r["detectable_offset"] == pytest.approx(3.144 * se,
                                                                                                       rel=1e-3)
    assert rows["e_n"]["mean_recorded"] == pytest.approx((obs.vn_out / 5.0).mean())   # v_in sin 30 deg = 5 m/s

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

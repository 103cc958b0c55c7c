"""rockpipe.validation on the real recordings in ../shared/data (skipped when that folder is absent).

The readers are checked against the published counts (fast); the full
validations are ``slow`` (they also run as ``./run.sh validate-data``).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from rockpipe.validation import loaders
from rockpipe.validation.common import default_data_dir

DATA = default_data_dir()
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"no real recordings at {DATA} (../shared/data)")


def test_real_authume_files_read_as_documented():
    root = DATA / "authume"
    e = loaders.read_authume_endpoints(root / "EXP_endpoints" / "Endpoints_P1.txt")
    assert len(e) == 41
    d = loaders.read_authume_positions(root / "Drop_conditions" / "positions_P1.xyz")
    assert d.shape == (4, 3)
    assert len(loaders.read_authume_orientations(root / "Drop_conditions" / "orientations.txt")) == 64
    r = loaders.read_rockable_endpoints(root / "rockable_simulated_endpoints.csv", "P1")
    assert len(r) == 4 * 4 * 64
    t = loaders.read_authume_terrain(root / "Geometries" / "STL")
    assert set(np.unique(t.triangle_zone)) == {1, 2, 3}
    # in the z-up frame the drops are above the terrain and every measured stop is on it
    assert np.all(d[:, 2] > t.surface.height_at(d[:, 0], d[:, 1]))
    assert np.all(np.isfinite(t.surface.height_at(e["x"].to_numpy(), e["y"].to_numpy())))


def test_real_chant_sura_and_tschamut_files_read_as_documented():
    cs = DATA / "chant_sura_2020"
    assert len(loaders.read_contact_events(cs / "observed_contact_events_extended.csv")) == 11
    assert len(loaders.read_contact_events(cs / "observed_contact_events.csv")) == 2
    dem = loaders.read_crop(cs / "terrain_rf16_contact_extended.asc")
    assert dem.spec.dx == pytest.approx(0.05) and dem.data.shape == (154, 94)
    ts = DATA / "tschamut_2014"
    assert len(loaders.read_tschamut_releases(ts / "calibration_release_points.csv")) == 18
    dep = loaders.read_tschamut_deposition(ts / "calibration_observed_deposition.csv")
    assert len(dep) == 18


def test_real_chant_sura_events_in_the_impact_schema():
    """The 10 scored events, in the local frame, are valid impact recordings for the DEM diagnosis."""
    pytest.importorskip("rockpipe.diagnose")
    from rockpipe.diagnose.impact import read_impact_observations
    from rockpipe.diagnose.impact_sim import ImpactSetup
    from rockpipe.validation import diagnosis
    from rockpipe.validation.chant_sura import incoming_spin
    cs = DATA / "chant_sura_2020"
    ev = loaders.read_contact_events(cs / "observed_contact_events_extended.csv")
    dem = loaders.read_crop(cs / "terrain_rf16_contact_extended.asc")
    n = np.array([loaders.plane_normal(dem, x, y, r)[0] for x, y, r in ev[["x_m", "y_m", "radius_m"]].to_numpy()])
    vin = ev[["incoming_vx_mps", "incoming_vy_mps", "incoming_vz_mps"]].to_numpy()
    vout = ev[["outgoing_vx_mps", "outgoing_vy_mps", "outgoing_vz_mps"]].to_numpy()
    spin = incoming_spin(ev, loaders.read_trajectories(cs / "observed_trajectories_contact_extended.csv"))
    o = diagnosis.impact_observations(ev["event_id"], vin, vout, n, spin, ev["radius_m"])
    into = o["alpha_in"] > 0
    assert into.sum() == 10 and list(ev["event_id"][~into]) == ["RF20e200r1_impact_01"]
    obs = read_impact_observations(o[into].drop(columns="vw_out"))
    assert obs["v_in"].between(3, 11).all() and obs["alpha_in"].between(10, 60).all()
    # the incoming speed is frame-free: the local frame keeps |v|
    np.testing.assert_allclose(obs["v_in"], np.linalg.norm(vin[into.to_numpy()], axis=1))
    setup = ImpactSetup.from_dict(diagnosis.impact_setup(float(np.median(obs["boulder_radius"])), 2.0, 2670.0))
    assert setup.soil.mean_radius == pytest.approx(0.2658 / 2, rel=1e-3)
    assert (obs["boulder_radius"] <= 5 * setup.soil.mean_radius).all()


@pytest.mark.slow
def test_real_validations_write_their_reports(tmp_path):
    from rockpipe.cli import main
    assert main(["validate", "all", "--data-dir", str(DATA), "--out", str(tmp_path), "--calibrate"]) == 0
    for name in ("authume", "chant_sura", "tschamut"):
        m = json.loads((tmp_path / name / "metrics.json").read_text())
        assert m["elapsed_s"] < 300 and (tmp_path / name / "report.html").stat().st_size > 10_000
    a = json.loads((tmp_path / "authume" / "metrics.json").read_text())
    assert a["observed"]["n"] == 41 and a["rockable_all_shapes_vs_observed"]["n_sim"] == 1024
    # the calibration step: fitted on 20 stops, named, scored on the other 21; the headline stays uncalibrated
    c = a["calibration"]
    assert c["status"] == "run" and len(c["fitting_rows"]) == 20 and len(c["held_out_rows"]) == 21
    assert str(c["fitting_rows"]) in a["fitted_on_these_data"]
    assert c["before"]["all"]["energy_distance_xy_m"] == \
        pytest.approx(a["rockpipe_vs_observed"]["energy_distance_xy_m"])
    t = json.loads((tmp_path / "tschamut" / "metrics.json").read_text())["calibration"]
    assert len(t["fitting_runs"]) == 9 and not set(t["fitting_runs"]) & set(t["held_out_runs"])

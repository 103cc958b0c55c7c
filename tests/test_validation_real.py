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


@pytest.mark.slow
def test_real_validations_write_their_reports(tmp_path):
    from rockpipe.cli import main
    assert main(["validate", "all", "--data-dir", str(DATA), "--out", str(tmp_path)]) == 0
    for name in ("authume", "chant_sura", "tschamut"):
        m = json.loads((tmp_path / name / "metrics.json").read_text())
        assert m["elapsed_s"] < 300 and (tmp_path / name / "report.html").stat().st_size > 10_000
    a = json.loads((tmp_path / "authume" / "metrics.json").read_text())
    assert a["observed"]["n"] == 41 and a["rockable_all_shapes_vs_observed"]["n_sim"] == 1024

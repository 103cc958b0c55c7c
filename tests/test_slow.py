"""Longer checks, run by './run.sh validate' (marked slow)."""

import pytest

from rockpipe.dem.impact import run_impact
from rockpipe.dem.sample import generate_sample
from rockpipe.dem.settings import ImpactSettings, SampleSettings

pytestmark = pytest.mark.slow


def test_full_width_disc_sample_and_impacts(engine, tmp_path):
    """The campaign bed: 150 R_m wide, 12.5 R_m deep, generation friction 0."""
    sample = generate_sample(SampleSettings(seed=2), tmp_path / "bed", engine=engine)
    assert len(sample.impact_points) == 100
    assert 9.5 <= sample.mass_ratio <= 10.0
    assert 0.12 < sample.porosity < 0.22
    assert sample.n_grains > 350
    for point in (0, 33, 66, 99):
        r = run_impact(sample, ImpactSettings(speed=20.0, angle_deg=15.0, spin=6.0, point=point),
                       tmp_path / f"impact{point}", engine=engine)
        assert r.status == "ok" and r.v_re[1] > 0

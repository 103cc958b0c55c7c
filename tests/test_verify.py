"""Physics verification of the DEM contact (rockpipe.dem.verify) on the real engine.

A disc hitting a flat granular wall is compared with elastic Hertz theory
(normal impacts) and with the rigid-body gross-sliding solution (Chung &
Ooi 2011 test 4, oblique impacts). The engine tests skip, with the reason,
when no LAMMPS engine can be found. The thresholds are written out here
rather than taken from verify's tolerance tables, so that loosening those
tables cannot make these tests pass.
"""

from __future__ import annotations

import doctest
import json
import math

import numpy as np
import pandas as pd
import pytest

from rockpipe.dem import verify
from rockpipe.dem.settings import ContactLaw
from rockpipe.errors import InputError

RECORD_KEYS = {"case", "inputs", "measured", "expected", "relative_error", "tolerance", "passed"}


# ---------------------------------------------------------------- no engine

def test_doctests():
    assert doctest.testmod(verify).failed == 0


def test_gross_sliding_threshold_for_test4():
    # tan(alpha) = (1 + 1/k) mu (1 + e) = 3 * 0.092 * 2 for an elastic disc
    assert verify.gross_sliding_angle(0.092) == pytest.approx(math.degrees(math.atan(0.552)))
    assert all(a > verify.gross_sliding_angle(0.092) for a in verify.OBLIQUE_ANGLES)


def test_sliding_rebound_signs_and_symmetry():
    v, spin = verify.sliding_rebound(2.0, -1.0, 0.0, 0.1, 0.8)
    assert v == pytest.approx(2.0 - 0.1 * 1.8)
    assert spin == pytest.approx(-0.1 * 1.8 / 0.5)  # clockwise for motion in +x
    assert verify.sliding_rebound(-2.0, -1.0, 0.0, 0.1, 0.8) == pytest.approx((-v, -spin))


def test_contact_window_interpolates_both_crossings():
    # overlap R - y = 1 - |t - 5| sampled at integer steps, dt = 0.5 s:
    # it is positive from t = 4 to t = 6 (steps 8..12), duration exactly 2 s.
    steps = np.arange(21)
    track = pd.DataFrame({"timestep": steps, "y": 1.0 + np.abs(steps * 0.5 - 5.0) - 1.0 + 0.1})
    first, last, duration = verify.contact_window(track, radius=1.1, timestep=0.5)
    assert (first, last) == (9, 11)  # steps 8 and 12 have overlap exactly 0
    assert duration == pytest.approx(2.0)


def test_contact_window_refuses_unresolved_contact():
    track = pd.DataFrame({"timestep": [0, 1, 2], "y": [1.0, 0.9, 0.8]})
    with pytest.raises(verify.VerificationError):
        verify.contact_window(track, radius=0.95, timestep=1.0)


def test_oblique_case_refuses_angles_without_gross_sliding(tmp_path):
    with pytest.raises(InputError, match="gross sliding"):
        verify.oblique_case(20.0, folder=tmp_path)


# ---------------------------------------------------------------- engine runs

@pytest.fixture(scope="module")
def results(engine, tmp_path_factory):
    return {r["case"]: r for r in verify.run_verification(tmp_path_factory.mktemp("verify"), engine)}


def _case(results, prefix):
    [record] = [r for name, r in results.items() if name.startswith(prefix)]
    return record


@pytest.mark.engine
def test_records_are_plain_json(results):
    assert len(results) == len(verify.HERTZ_SPEEDS) + len(verify.OBLIQUE_ANGLES)
    for record in results.values():
        assert set(record) == RECORD_KEYS
        assert set(record["relative_error"]) == set(record["expected"]) == set(record["tolerance"])
        assert json.loads(json.dumps(record)) == record


@pytest.mark.engine
@pytest.mark.parametrize("speed", verify.HERTZ_SPEEDS)
def test_hertz_normal_impact(results, speed):
    record = _case(results, f"hertz R=0.3 m v={speed:g} m/s")
    err = record["relative_error"]
    assert record["inputs"]["effective_modulus"] == pytest.approx(100e9 / (2 * (1 - 0.25 ** 2)))
    assert err["mass"] < 1e-9  # density/disc: m = rho pi R^2
    for quantity in ("max_overlap", "peak_force", "contact_duration"):
        assert err[quantity] < 0.01, (quantity, record)
    assert err["restitution"] < 0.005
    assert record["passed"]


@pytest.mark.engine
@pytest.mark.parametrize("angle", verify.OBLIQUE_ANGLES)
def test_oblique_gross_sliding(results, angle):
    record = _case(results, f"oblique {angle:g} deg")
    err = record["relative_error"]
    assert err["tangential_velocity"] < 0.01
    assert err["spin"] < 0.01
    assert err["restitution"] < 0.005
    assert record["measured"]["spin"] < 0.0  # forward motion in +x gives clockwise spin
    assert record["passed"]


@pytest.mark.engine
def test_halving_the_timestep_changes_little(results, engine, tmp_path):
    coarse = _case(results, "hertz R=0.3 m v=10 m/s")
    fine = verify.hertz_case(0.3, 10.0, engine=engine, folder=tmp_path,
                             steps_per_contact=2 * verify.STEPS_PER_CONTACT)
    assert fine["inputs"]["timestep"] == pytest.approx(coarse["inputs"]["timestep"] / 2)
    for quantity in ("max_overlap", "peak_force", "contact_duration", "restitution"):
        a, b = coarse["measured"][quantity], fine["measured"][quantity]
        assert abs(a - b) / abs(b) < 0.01, quantity


@pytest.mark.engine
def test_dissipation_is_detected(engine, tmp_path):
    damped = verify.hertz_case(0.3, 10.0, contact=ContactLaw(restitution=0.5), engine=engine,
                               folder=tmp_path)
    assert damped["measured"]["restitution"] == pytest.approx(0.5, rel=0.02)
    # against the elastic expectations the comparison must fail, and loudly
    assert damped["relative_error"]["restitution"] > 0.4
    assert not damped["passed"]

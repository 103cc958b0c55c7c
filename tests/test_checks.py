"""Tests of the shared range checker (rockpipe.checks)."""

import math

import numpy as np
import pytest

from rockpipe.checks import check_range, describe_range, interval
from rockpipe.errors import InputError


@pytest.mark.parametrize("value, kwargs", [
    (0.0, {}), (1.0, {}), (0.5, {"low_open": True, "high_open": True}), (0, {}), (np.float64(0.3), {}),
    (np.int64(1), {"integer": True}), (7, {"integer": True, "high": math.inf}),
])
def test_values_inside_the_range_come_back_unchanged(value, kwargs):
    kw = {"low": 0.0, "high": 1.0, **kwargs}
    if kw.get("integer"):
        kw["high"] = kwargs.get("high", 10)
    out = check_range("x", value, **kw)
    assert out is value


@pytest.mark.parametrize("value, kwargs, allowed", [
    (-0.1, {}, "a number in [0.0, 1.0]"),
    (1.5, {}, "a number in [0.0, 1.0]"),
    (0.0, {"low_open": True}, "a number in (0.0, 1.0]"),
    (1.0, {"high_open": True}, "a number in [0.0, 1.0)"),
    (float("nan"), {}, "a number in [0.0, 1.0]"),
    ("0.5", {}, "a number in [0.0, 1.0]"),             # a quoted number is not a number
    (True, {}, "a number in [0.0, 1.0]"),
    (None, {}, "a number in [0.0, 1.0]"),
    (0.5, {"integer": True}, "an integer in [0.0, 1.0]"),
    (0.5, {"unit": "m/s", "low": 1.0, "high": 2.0}, "a number in [1.0, 2.0] [m/s]"),
    (3, {"integer": True, "low": 5, "high": math.inf, "note": "the number of draws"},
     "an integer >= 5 (the number of draws)"),
    (math.inf, {"high": math.inf, "high_open": True}, "a finite number >= 0.0"),
    (-2.0, {"low": -math.inf, "high": -3.0}, "a number <= -3.0"),
])
def test_bad_values_name_the_parameter_the_value_and_the_range(value, kwargs, allowed):
    kw = {"low": 0.0, "high": 1.0, **kwargs}
    with pytest.raises(InputError) as err:
        check_range("soil.porosity", value, **kw)
    e = err.value
    assert e.parameter == "soil.porosity" and e.allowed == allowed
    assert e.value is value or (isinstance(value, float) and math.isnan(value) and math.isnan(e.value))
    assert str(e).startswith(f"soil.porosity = {value!r} is not allowed: expected {allowed}")


def test_the_bounds_are_exact():
    assert check_range("x", 1.0, 1.0, 2.0) == 1.0
    with pytest.raises(InputError):
        check_range("x", math.nextafter(1.0, 0.0), 1.0, 2.0)
    with pytest.raises(InputError):
        check_range("x", 2.0, 1.0, 2.0, high_open=True)
    assert check_range("x", math.nextafter(2.0, 0.0), 1.0, 2.0, high_open=True) < 2.0


def test_range_wording():
    assert interval(0.0, 90.0, high_open=True) == "[0.0, 90.0)"
    assert describe_range(0.0, math.inf, low_open=True, high_open=True) == "a finite number > 0.0"
    assert describe_range(1, integer=True) == "an integer >= 1"
    assert describe_range() == "a number"
    assert describe_range(low_open=True, high_open=True) == "a finite number"


def test_large_integers_are_compared_exactly():
    # A float conversion would round 2**63 - 1 up to 2**63 and reject it.
    assert check_range("seed", 2**63 - 1, 0, 2**63 - 1, integer=True) == 2**63 - 1
    with pytest.raises(InputError):
        check_range("seed", 2**63, 0, 2**63 - 1, integer=True)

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


def test_check_each_returns_the_items_of_a_list_tuple_or_array():
    from rockpipe.checks import check_each
    assert check_each("x", [0.0, 0.5, 1.0], 0.0, 1.0) == [0.0, 0.5, 1.0]
    assert check_each("x", (1, 2), 0, integer=True, length=2) == [1, 2]
    out = check_each("x", np.array([0.25, 0.75]), 0.0, 1.0)
    assert out == [0.25, 0.75] and all(type(v) is float for v in out)     # Python numbers, not np.float64


@pytest.mark.parametrize("values, kwargs, parameter, allowed", [
    ([0.5, 1.5], {}, "soil.x[1]", "a number in [0.0, 1.0]"),
    ([0.5, math.nan], {}, "soil.x[1]", "a number in [0.0, 1.0]"),
    ([0.5, "0.7"], {}, "soil.x[1]", "a number in [0.0, 1.0]"),
    (np.array([0.5, -1.0]), {"unit": "m"}, "soil.x[1]", "a number in [0.0, 1.0] [m]"),
    ([1, 2.5], {"integer": True, "high": 10}, "soil.x[1]", "an integer in [0.0, 10]"),
    ([], {}, "soil.x", "a non-empty list, each a number in [0.0, 1.0]"),
    (0.5, {}, "soil.x", "a non-empty list, each a number in [0.0, 1.0]"),
    ("0.5", {}, "soil.x", "a non-empty list, each a number in [0.0, 1.0]"),
    ({"a": 0.5}, {}, "soil.x", "a non-empty list, each a number in [0.0, 1.0]"),
    ([0.5], {"length": 2, "note": "low, high"}, "soil.x", "a list of 2 values, each a number in [0.0, 1.0] (low, high)"),
    ([0.5, 0.6, 0.7], {"length": 2}, "soil.x", "a list of 2 values, each a number in [0.0, 1.0]"),
    ([0.5], {"min_length": 3}, "soil.x", "a list of at least 3 values, each a number in [0.0, 1.0]"),
])
def test_check_each_names_the_first_bad_item_or_the_list(values, kwargs, parameter, allowed):
    from rockpipe.checks import check_each
    kw = {"low": 0.0, "high": 1.0, **kwargs}
    with pytest.raises(InputError) as err:
        check_each("soil.x", values, **kw)
    assert err.value.parameter == parameter and err.value.allowed == allowed

"""Range checks of user input: one checker, one wording of its error.

:func:`check_range` returns the value when it is a number (or an integer)
in the allowed range and otherwise raises
:class:`~rockpipe.errors.InputError` naming the parameter, the value
received and the allowed range, e.g.
``speed = 0 is not allowed: expected a number in (0.0, 200.0] [m/s]``.

Settings objects call it in their ``validate()`` (scikit-learn's rule:
construction stores, validation happens at the point of use).

Examples
--------
>>> check_range("angle_deg", 30.0, 0.0, 90.0, high_open=True)
30.0
>>> check_range("seed", -1, 0, integer=True)
Traceback (most recent call last):
...
rockpipe.errors.InputError: seed = -1 is not allowed: expected an integer >= 0

:func:`check_each` does the same for every item of a list and names the
first bad one by its index:

>>> check_each("release.velocity", [1.0, 250.0, 0.0], -200.0, 200.0, length=3, unit="m/s")
Traceback (most recent call last):
...
rockpipe.errors.InputError: release.velocity[1] = 250.0 is not allowed: expected a number in [-200.0, 200.0] [m/s]
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

from .errors import InputError


def interval(low: float, high: float, *, low_open: bool = False, high_open: bool = False) -> str:
    """The range in interval notation: ``[0.0, 90.0)``, ``(0.0, inf)``."""
    return f"{'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"


def describe_range(low: float = -math.inf, high: float = math.inf, *, low_open: bool = False,
                   high_open: bool = False, integer: bool = False) -> str:
    """The allowed range in words: ``a number in (0.0, 200.0]``, ``an integer >= 1``, ``a number > 0.0``."""
    # an open infinite bound excludes infinity itself: say so ("a finite number > 0.0")
    finite = not integer and ((low == -math.inf and low_open) or (high == math.inf and high_open))
    kind = "an integer" if integer else ("a finite number" if finite else "a number")
    if low == -math.inf and high == math.inf:
        return kind
    if high == math.inf:
        return f"{kind} {'>' if low_open else '>='} {low}"
    if low == -math.inf:
        return f"{kind} {'<' if high_open else '<='} {high}"
    return f"{kind} in {interval(low, high, low_open=low_open, high_open=high_open)}"


def _allowed(low, high, low_open, high_open, integer, unit, note) -> str:
    allowed = describe_range(low, high, low_open=low_open, high_open=high_open, integer=integer)
    if unit:
        allowed += f" [{unit}]"
    if note:
        allowed += f" ({note})"
    return allowed


def _is_number(value, integer: bool) -> bool:
    # bool is an Integral in Python but never a meaningful count or quantity; strings are not numbers even
    # when they look like one (a quoted "4" in a settings file is a typo worth reporting)
    if isinstance(value, bool) or type(value).__name__ == "bool_":
        return False
    return isinstance(value, numbers.Integral if integer else numbers.Real)


def check_range(name: str, value, low: float = -math.inf, high: float = math.inf, *, low_open: bool = False,
                high_open: bool = False, integer: bool = False, unit: str = "", note: str = ""):
    """``value`` if it is a number in the range, else :class:`~rockpipe.errors.InputError`.

    Parameters
    ----------
    name : str
        The parameter as the user spells it (``"speed"``, ``"soil.porosity"``).
    value : object
        The value received.
    low, high : float
        Bounds of the allowed range [unit of ``value``]; infinite for none.
    low_open, high_open : bool
        Exclude the bound (``(0, 1]``) instead of including it (``[0, 1]``).
    integer : bool
        Only integers are allowed (``int`` or a numpy integer).
    unit : str
        Unit of the value, shown after the range (``"m/s"`` -> ``... (0.0, 200.0] [m/s]``).
    note : str
        Why the range is what it is, shown in parentheses after it.

    Returns
    -------
    object
        ``value`` unchanged.

    Raises
    ------
    InputError
        ``value`` is not a number (a bool or a string counts as none), is NaN, or lies outside the range.
    """
    allowed = _allowed(low, high, low_open, high_open, integer, unit, note)
    if not _is_number(value, integer):
        raise InputError(name, value, allowed)
    number = int(value) if integer else float(value)   # int stays exact beyond 2**53
    bad = (math.isnan(number)
           or (number <= low if low_open else number < low)
           or (number >= high if high_open else number > high))
    if bad:
        raise InputError(name, value, allowed)
    return value


def check_each(name: str, values, low: float = -math.inf, high: float = math.inf, *, length: int | None = None,
               min_length: int = 1, low_open: bool = False, high_open: bool = False, integer: bool = False,
               unit: str = "", note: str = "") -> list:
    """The items of ``values`` as a list if each is a number in the range, else :class:`~rockpipe.errors.InputError`.

    Parameters
    ----------
    name : str
        The list as the user spells it (``"release.velocity"``); item ``i`` is named ``name[i]``.
    values : sequence
        A list, tuple or 1-D array (a string or a mapping is not a list).
    low, high, low_open, high_open, integer, unit, note
        The range of every item, as in :func:`check_range`.
    length : int, optional
        The exact number of items; otherwise at least ``min_length``.
    min_length : int
        The smallest number of items when ``length`` is not given.

    Returns
    -------
    list
        The items (those of an array or a Series as Python numbers).

    Raises
    ------
    InputError
        ``values`` is not a list of the right length (names ``name``), or an item is not a number in the
        range (names the first such item ``name[i]`` and its value).
    """
    each = _allowed(low, high, low_open, high_open, integer, unit, note)
    if length is not None:
        count, enough = f"a list of {length} values", (lambda k: k == length)
    elif min_length <= 1:
        count, enough = "a non-empty list", (lambda k: k >= 1)
    else:
        count, enough = f"a list of at least {min_length} values", (lambda k: k >= min_length)
    # a string is a Sequence but never a list of numbers; numpy arrays and pandas Series count when 1-D
    is_list = (isinstance(values, Sequence) and not isinstance(values, (str, bytes))) or getattr(values, "ndim", 0) == 1
    if not is_list or not enough(len(values)):
        raise InputError(name, values, f"{count}, each {each}")
    # numpy and pandas items become Python numbers, so that an error shows 0.0 and not np.float64(0.0)
    items = values.tolist() if hasattr(values, "tolist") else list(values)
    for i, v in enumerate(items):
        check_range(f"{name}[{i}]", v, low, high, low_open=low_open, high_open=high_open, integer=integer,
                    unit=unit, note=note)
    return items

"""The small argument checks every layer uses: each returns the checked value and raises a ValueError that
names the argument, the value given and what was expected.

A value of the wrong type raises :class:`ArgumentTypeError`, which is both a TypeError and a ValueError, so
callers may catch either. Booleans are refused wherever a number is expected (``True`` is an ``int`` to
Python, never a count).
"""

from __future__ import annotations

import math
import numbers

__all__ = ["ArgumentTypeError", "check_int", "check_positive", "check_fraction", "check_in_range", "check_seeds"]


class ArgumentTypeError(TypeError, ValueError):
    """An argument of the wrong type (a string or a float where an integer count is expected, say)."""


def _unit(unit: str | None) -> str:
    return f" ({unit})" if unit else ""


def check_int(name: str, value, low: int | None = None, high: int | None = None) -> int:
    """``value`` as an int; it must be an integer (not a bool) in ``[low, high]`` (either bound optional).

    Integral floats such as ``3.0`` are refused too: a count given as a float is usually a mistake.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ArgumentTypeError(f"{name}={value!r} must be an integer" + _bounds(low, high))
    if (low is not None and value < low) or (high is not None and value > high):
        raise ValueError(f"{name}={value!r} must be an integer" + _bounds(low, high))
    return int(value)


def check_seeds(name: str, seeds) -> tuple[int, ...]:
    """``seeds`` as a tuple of distinct integers >= 0, at least one; ValueError naming ``name`` otherwise."""
    seeds = tuple(seeds)
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"{name}={seeds!r}; expected one or more distinct integers >= 0")
    return tuple(check_int(f"{name}[{i}]", k, 0) for i, k in enumerate(seeds))


def _bounds(low, high) -> str:
    if low is not None and high is not None:
        return f" in [{low}, {high}]"
    if low is not None:
        return " >= 1 (a positive integer)" if low == 1 else f" >= {low}"
    if high is not None:
        return f" <= {high}"
    return ""


def check_positive(name: str, value, unit: str | None = None) -> float:
    """``value`` as a float; it must be a finite real number > 0 (``unit`` is named in the error)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ArgumentTypeError(f"{name}={value!r} must be a positive, finite number{_unit(unit)}")
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name}={value!r} must be a positive, finite number{_unit(unit)}")
    return float(value)


def check_fraction(name: str, value, low_open: bool = False) -> float:
    """``value`` as a float in [0, 1] (``(0, 1]`` when ``low_open``)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name}={value!r} must be a number in {'(0, 1]' if low_open else '[0, 1]'}")
    if not (0 < value <= 1 if low_open else 0 <= value <= 1):
        raise ValueError(f"{name}={value!r} must lie in {'(0, 1]' if low_open else '[0, 1]'}")
    return float(value)


def check_in_range(name: str, value, low: float, high: float, unit: str | None = None) -> float:
    """``value`` as a float in the closed interval [``low``, ``high``]."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not low <= value <= high:
        raise ValueError(f"{name}={value!r} must be a number in [{low}, {high}]{_unit(unit)}")
    return float(value)

"""The checks of a layout file's values (``fmpc_shield.layout``), each naming the entry's place.

Each check takes the value as read (JSON or YAML: lists, numbers, strings, mappings) and the
entry's place (``barriers[3].size``) and returns the value to build with, or raises an
``InvalidArgumentError`` that starts with the place and states the rule. Numbers are finite
reals (a bool is refused, though Python counts it as an int), vectors lists of a given length,
mappings have string keys, and an entry's keys are those its kind takes, no more, no fewer.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from numbers import Real
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.errors import InvalidArgumentError

__all__ = ["check_keys", "fail", "mapping", "number", "points", "positive", "vector"]

Array = NDArray[np.float64]


def fail(place: str, rule: str) -> InvalidArgumentError:
    """The error to raise: the place, then the rule."""
    return InvalidArgumentError(f"{place}: {rule}")


def number(value: object, place: str) -> float:
    """A finite number (a bool refused)."""
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
        raise fail(place, f"must be a finite number, got {value!r}")
    return float(value)


def positive(value: object, place: str) -> float:
    """A finite number ``> 0``."""
    out = number(value, place)
    if out <= 0.0:
        raise fail(place, f"must be > 0, got {value!r}")
    return out


def vector(n: int, above_zero: bool = False) -> Callable[[object, str], Array]:
    """The check of a list of ``n`` finite numbers (each ``> 0`` if ``above_zero``)."""

    def check(value: object, place: str) -> Array:
        if not isinstance(value, list) or len(value) != n:
            raise fail(place, f"must be a list of {n} numbers, got {value!r}")
        each = positive if above_zero else number
        return np.array([each(v, f"{place}[{i}]") for i, v in enumerate(value)])

    return check


def points(value: object, place: str) -> Array:
    """A list of at least three ``[x, y]`` points."""
    if not isinstance(value, list) or len(value) < 3:
        raise fail(place, f"must be a list of at least 3 [x, y] points, got {value!r}")
    return np.array([vector(2)(v, f"{place}[{i}]") for i, v in enumerate(value)])


def mapping(value: object, place: str) -> Mapping[str, Any]:
    """A mapping with string keys (a JSON object)."""
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise fail(place, f"must be an object (a mapping of keys to values), got {value!r}")
    return value


def check_keys(
    entry: Mapping[str, Any], place: str, required: tuple, optional: tuple, what: str
) -> None:
    """Refuse unknown and missing keys of ``entry`` (``what`` names what it is)."""
    unknown = sorted(set(entry) - set(required) - set(optional))
    if unknown:
        raise fail(
            place, f"unknown key(s) {unknown}; {what} takes {sorted((*required, *optional))}"
        )
    missing = [k for k in required if k not in entry]
    if missing:
        raise fail(f"{place}.{missing[0]}", f"missing: {what} needs {list(required)}")

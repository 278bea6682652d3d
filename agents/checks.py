"""Checks of the JSON-able values a training configuration holds (``TrainConfig``, sweep
specs): each raises an error from ``fmpc_shield.errors`` naming the value and the rule."""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from fmpc_shield._validate import real_float
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = ["boolean", "check_json", "json_mapping", "nonnegative_int", "unit_interval"]


def boolean(value: object, name: str) -> bool:
    """``value`` as a bool (a Python or numpy bool only)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ArgumentTypeError(f"{name} must be a bool, got {type(value).__name__} {value!r}")
    return bool(value)


def nonnegative_int(value: object, name: str) -> int:
    """``value`` as an int ``>= 0`` (no bools, no floats)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ArgumentTypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    if value < 0:
        raise InvalidArgumentError(f"{name} must be >= 0, got {value}")
    return int(value)


def unit_interval(value: object, name: str, *, open_low: bool) -> float:
    """``value`` as a float in ``(0, 1]`` (``open_low``) or ``[0, 1]``."""
    out = real_float(value, name)
    low_ok = out > 0.0 if open_low else out >= 0.0
    if not (low_ok and out <= 1.0):
        rule = "in (0, 1]" if open_low else "in [0, 1]"
        raise InvalidArgumentError(f"{name} must be {rule}, got {out}")
    return out


def check_json(value: object, name: str) -> None:
    """Raise ``InvalidArgumentError`` (naming ``name``) unless JSON can hold ``value`` exactly."""
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(
            f"{name} must hold only JSON values (str, finite numbers, bool, None, lists, dicts): "
            f"{exc}"
        ) from exc


def json_mapping(value: object, name: str) -> dict[str, Any]:
    """A deep copy of ``value`` as a dict with string keys that JSON can hold."""
    if not isinstance(value, Mapping):
        raise ArgumentTypeError(f"{name} must be a mapping (dict), got {type(value).__name__}")
    out = copy.deepcopy(dict(value))
    for key in out:
        if not isinstance(key, str):
            raise ArgumentTypeError(f"{name} keys must be strings, got {key!r}")
    check_json(out, name)
    return out

"""Argument validation shared by the public entry points.

Each helper raises ``ValueError`` (or ``TypeError`` for a value that is not a number at all)
with a message that names the argument and the rule it broke.
"""

from __future__ import annotations

from numbers import Real

import numpy as np
from numpy.typing import ArrayLike, NDArray


def finite_array(
    value: ArrayLike,
    name: str,
    *,
    shape: tuple[int, ...] | None = None,
    last_dim: int | None = None,
) -> NDArray[np.float64]:
    """``value`` as a float array, checked finite and of the given shape or last dimension."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be an array of real numbers, got {value!r}") from exc
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if last_dim is not None and (arr.ndim == 0 or arr.shape[-1] != last_dim):
        raise ValueError(f"{name} must have last dimension {last_dim}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf), got {arr}")
    return arr


def real_float(value: object, name: str) -> float:
    """``value`` as a finite Python float."""
    if isinstance(value, bool) or not isinstance(value, (Real, np.floating, np.integer)):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    out = float(value)
    if not np.isfinite(out):
        raise ValueError(f"{name} must be finite, got {out}")
    return out


def positive_float(value: object, name: str) -> float:
    """``value`` as a finite float ``> 0``."""
    out = real_float(value, name)
    if out <= 0.0:
        raise ValueError(f"{name} must be > 0, got {out}")
    return out


def nonnegative_float(value: object, name: str) -> float:
    """``value`` as a finite float ``>= 0``."""
    out = real_float(value, name)
    if out < 0.0:
        raise ValueError(f"{name} must be >= 0, got {out}")
    return out


def positive_int(value: object, name: str) -> int:
    """``value`` as an int ``>= 1``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value}")
    return int(value)

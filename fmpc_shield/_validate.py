"""Argument validation shared by the public entry points.

Each helper raises ``InvalidArgumentError`` (a ``ValueError``), or ``ArgumentTypeError`` (a
``TypeError``) for a value that is not a number at all, with a message that names the argument
and the rule it broke (``fmpc_shield.errors``).
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

_FLOAT64 = np.dtype(np.float64)
#: Arrays up to this size are checked finite through the sum of their entries (a NaN or an
#: infinity makes it non-finite), which costs a fifth of ``np.isfinite`` on so few.
_SMALL = 32


def finite_array(
    value: ArrayLike,
    name: str,
    *,
    shape: tuple[int, ...] | None = None,
    last_dim: int | None = None,
) -> NDArray[np.float64]:
    """``value`` as a float array, checked real, finite and of the given shape or last dimension.

    Raises:
        TypeError: not real numbers: strings, booleans, complex numbers (their imaginary part
            would be dropped) or other objects.
        ValueError: another shape or last dimension, or a NaN or infinite entry.
    """
    if type(value) is np.ndarray and value.dtype == _FLOAT64:
        arr = value  # what the conversion below returns for it, without the calls
    else:
        arr = _real_array(value, name)
    if shape is not None and arr.shape != shape:
        raise InvalidArgumentError(f"{name} must have shape {shape}, got {arr.shape}")
    if last_dim is not None and (arr.ndim == 0 or arr.shape[-1] != last_dim):
        raise InvalidArgumentError(
            f"{name} must have last dimension {last_dim}, got shape {arr.shape}"
        )
    if not all_finite(arr):
        raise InvalidArgumentError(f"{name} must be finite (no NaN or inf), got {arr}")
    return arr


def all_finite(arr: NDArray[np.float64]) -> bool:
    """Every entry of the float array ``arr`` is finite (cheap for a few entries)."""
    if arr.size <= _SMALL and math.isfinite(sum(arr.ravel().tolist())):
        return True  # a NaN or an infinity makes the sum non-finite; an overflow is rechecked
    return bool(np.isfinite(arr).all())


def finite_floats(value: object, size: int) -> list[float] | None:
    """The entries of ``value`` as Python floats when it is a finite float64 vector of shape
    ``(size,)``, else None: the fast path of a public map for one state; on None the map
    takes its general path, which converts, checks and raises as ``finite_array`` does."""
    if type(value) is np.ndarray and value.dtype == _FLOAT64 and value.shape == (size,):
        entries = value.tolist()
        if math.isfinite(sum(entries)):  # a NaN or an infinity makes the sum non-finite
            return entries
    return None


def _real_array(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """``value`` as a float array, refusing what is not real numbers (``finite_array``)."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:  # e.g. ragged nesting
        raise ArgumentTypeError(f"{name} must be an array of real numbers, got {value!r}") from exc
    if arr.dtype.kind == "O" and all(_is_real(v) for v in arr.flat):
        arr = arr.astype(float)
    if arr.dtype.kind not in "iuf":
        raise ArgumentTypeError(
            f"{name} must be an array of real numbers, got {arr.dtype} data {value!r}"
        )
    return arr.astype(float, copy=False)


def _is_real(value: object) -> bool:
    return isinstance(value, (Real, np.floating, np.integer)) and not isinstance(
        value, (bool, np.bool_)
    )


def real_float(value: object, name: str) -> float:
    """``value`` as a finite Python float."""
    if isinstance(value, bool) or not isinstance(value, (Real, np.floating, np.integer)):
        raise ArgumentTypeError(
            f"{name} must be a real number, got {type(value).__name__} {value!r}"
        )
    out = float(value)
    if not np.isfinite(out):
        raise InvalidArgumentError(f"{name} must be finite, got {out}")
    return out


def positive_float(value: object, name: str) -> float:
    """``value`` as a finite float ``> 0``."""
    out = real_float(value, name)
    if out <= 0.0:
        raise InvalidArgumentError(f"{name} must be > 0, got {out}")
    return out


def nonnegative_float(value: object, name: str) -> float:
    """``value`` as a finite float ``>= 0``."""
    out = real_float(value, name)
    if out < 0.0:
        raise InvalidArgumentError(f"{name} must be >= 0, got {out}")
    return out


def positive_int(value: object, name: str) -> int:
    """``value`` as an int ``>= 1``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ArgumentTypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    if value < 1:
        raise InvalidArgumentError(f"{name} must be >= 1, got {value}")
    return int(value)

"""Small vector kernels the hot path's compiled code shares: element loops, summed in index
order (the order of numba's ``(a * b).sum()``, so the same bits), which compile far less than
the array expressions they replace (``docs/results/speed.md``, "Where a cold start goes")."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel

__all__ = ["row_dot", "span_norm"]

Array = NDArray[np.float64]


@kernel
def row_dot(A: Array, i: int, B: Array, j: int) -> float:
    """``A[i] . B[j]`` of two rows of equal length."""
    acc = 0.0
    for t in range(A.shape[1]):
        acc += A[i, t] * B[j, t]
    return acc


@kernel
def span_norm(x: Array, lo: int, hi: int) -> float:
    """``|x[lo:hi]|``."""
    acc = 0.0
    for i in range(lo, hi):
        acc += x[i] * x[i]
    return math.sqrt(acc)

"""The car's state against the barriers: the least ``h`` over them (``info["min_barrier"]``).

``least_h`` is what ``info["min_barrier"]`` and ``info["sample_cost"]`` read at the end of each
step (``fmpc_shield.envs.car.path`` judges the path between). It is the least of every
barrier's own ``h``, the same float, found faster: the quadratic barriers (discs, ellipses,
keep-in ellipses) are first bounded in one compiled pass and only those that could be least
are evaluated.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.barriers import Barrier, Circle, Ellipse, KeepInEllipse

__all__ = ["least_h"]

Array = NDArray[np.float64]

#: Relative bound (times ``scale (sum |E_ab d_a d_b| + 1)``) on the difference between two
#: roundings of ``h`` of a disc or ellipse: hundreds of times the few ulps either has.
_H_TOLERANCE = 1e-12


def least_h(z: Array, barriers: Sequence[Barrier]) -> float:
    """``min(float(b.h(z)) for b in barriers)``, the same float. Discs, ellipses and keep-in
    ellipses (their exact types, whose ``h`` is a quadratic form) are first bounded in one
    compiled pass (``_could_be_least``); only those whose bound reaches the least upper bound
    are evaluated by their own ``h``, every other barrier always is."""
    rows: list[float] = []
    for b in barriers:
        kind = type(b)
        if kind is Circle or kind is Ellipse:
            rows += [*b.center.tolist(), *b.E.ravel().tolist(), b.scale, 1.0]
        elif kind is KeepInEllipse:
            rows += [*b.center.tolist(), *b.W.ravel().tolist(), 1.0, -1.0]
    if not rows:
        return min(float(b.h(z)) for b in barriers)
    keep = iter(_could_be_least(float(z[0]), float(z[1]), np.array(rows).reshape(-1, 8)).tolist())
    quadratic = (Circle, Ellipse, KeepInEllipse)
    return min(float(b.h(z)) for b in barriers if type(b) not in quadratic or next(keep))


@kernel
def _could_be_least(px: float, py: float, rows: Array) -> NDArray[np.bool_]:
    """Which of the quadratic barriers ``rows (k, 8)`` (``cx, cy, E00, E01, E10, E11, scale,
    sign``: ``h = sign scale ((p - c)^T E (p - c) - 1)``) could have the least ``h`` at ``p``:
    ``h - err <= min(h + err)`` with ``err`` the ``_H_TOLERANCE`` bound on its rounding."""
    k = rows.shape[0]
    low, high = np.empty(k), np.empty(k)
    for j in range(k):
        dx, dy = px - rows[j, 0], py - rows[j, 1]
        terms = (rows[j, 2] * dx * dx, rows[j, 3] * dx * dy, rows[j, 4] * dy * dx,
                 rows[j, 5] * dy * dy)  # fmt: skip
        h = rows[j, 7] * rows[j, 6] * (terms[0] + terms[1] + terms[2] + terms[3] - 1.0)
        size = abs(terms[0]) + abs(terms[1]) + abs(terms[2]) + abs(terms[3]) + 1.0
        err = _H_TOLERANCE * rows[j, 6] * size
        low[j], high[j] = h - err, h + err
    return low <= high.min()

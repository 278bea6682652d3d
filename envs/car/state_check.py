"""The car's state against the barriers: the least ``h`` over them (``info["min_barrier"]``).

``least_h`` is what ``info["min_barrier"]`` and ``info["sample_cost"]`` read at the end of each
step (``fmpc_shield.envs.car.path`` judges the path between). It is the least of every
barrier's own ``h``, the same float, found faster: the quadratic barriers (discs, ellipses,
keep-in ellipses) and the convex polygons (a car park's parked cars) are first bounded in
compiled passes and only those that could be least are evaluated.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.barriers import Barrier, Circle, ConvexPolygon, Ellipse, KeepInEllipse

__all__ = ["least_h"]

Array = NDArray[np.float64]

#: Relative bound (times ``scale (sum |E_ab d_a d_b| + 1)``) on the difference between two
#: roundings of ``h`` of a disc or ellipse: hundreds of times the few ulps either has.
_H_TOLERANCE = 1e-12
#: Absolute slack (m) on a polygon's bounds, far above the rounding of its signed distance.
_POLYGON_SLACK = 1e-9


def least_h(z: Array, barriers: Sequence[Barrier]) -> float:
    """``min(float(b.h(z)) for b in barriers)``, the same float. Discs, ellipses and keep-in
    ellipses (their exact types, whose ``h`` is a quadratic form) are first bounded in one
    compiled pass (``_could_be_least``), convex polygons in another (``_polygon_could_be_least``:
    ``|p - m| - r <= h <= |p - v_0|`` with ``(m, r)`` a disc holding the polygon and ``v_0`` a
    vertex); only those whose bound reaches the least upper bound of their kind are evaluated
    by their own ``h``, every other barrier always is."""
    rows: list[float] = []
    polys: list[float] = []
    for b in barriers:
        kind = type(b)
        if kind is Circle or kind is Ellipse:
            rows += [*b.center.tolist(), *b.E.ravel().tolist(), b.scale, 1.0]
        elif kind is KeepInEllipse:
            rows += [*b.center.tolist(), *b.W.ravel().tolist(), 1.0, -1.0]
        elif kind is ConvexPolygon:
            polys += [*b.disc.tolist(), *b.vertices[0].tolist()]
    if not rows and not polys:
        return min(float(b.h(z)) for b in barriers)
    px, py = float(z[0]), float(z[1])
    quad = iter(_could_be_least(px, py, _table(rows, 8)).tolist() if rows else ())
    poly = iter(_polygon_could_be_least(px, py, _table(polys, 5)).tolist() if polys else ())
    skip = {Circle: quad, Ellipse: quad, KeepInEllipse: quad, ConvexPolygon: poly}
    return min(float(b.h(z)) for b in barriers if type(b) not in skip or next(skip[type(b)]))


def _table(flat: list[float], width: int) -> Array:
    return np.array(flat).reshape(-1, width)


@kernel
def _reaches_least(low: Array, high: Array) -> NDArray[np.bool_]:
    """``low <= high.min()`` in a loop (a NaN in ``high`` makes every entry False, as numpy's
    min does; no array expression, whose compile costs about half a second)."""
    least = math.inf
    for v in high:
        if v != v:
            least = v
            break
        least = min(least, v)
    out = np.empty(low.size, dtype=np.bool_)
    for j in range(low.size):
        out[j] = low[j] <= least
    return out


@kernel
def _polygon_could_be_least(px: float, py: float, rows: Array) -> NDArray[np.bool_]:
    """Which of the convex polygons ``rows (k, 5)`` (``mx, my, r, v0x, v0y``: the disc
    ``(m, r)`` holding the polygon, one vertex ``v_0``) could have the least ``h`` at ``p``: its
    lower bound ``|p - m| - r`` (the polygon lies in the disc, so its signed distance is at
    least the disc's) reaches the least upper bound ``|p - v_0|`` (no farther than a vertex),
    both widened by ``_POLYGON_SLACK``."""
    k = rows.shape[0]
    low, high = np.empty(k), np.empty(k)
    for j in range(k):
        r = rows[j, 2] * (1.0 + 1e-12)
        low[j] = math.hypot(px - rows[j, 0], py - rows[j, 1]) - r - _POLYGON_SLACK
        high[j] = math.hypot(px - rows[j, 3], py - rows[j, 4]) + _POLYGON_SLACK
    return _reaches_least(low, high)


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
    return _reaches_least(low, high)

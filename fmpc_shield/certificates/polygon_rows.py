"""Convex polygons as the car's compiled certificates read them: the rows, and the two facts
every polygon clearance rests on (``docs/design/safety.md``, "Polygons").

**Rows** (``planar_scene.PlanarParts.polygon``). One flat vertex array ``verts (total, 5)``,
per vertex ``(x, y, nx, ny, c)``: vertex ``i`` of its polygon (counter-clockwise) and the unit
outward half-plane ``n . p <= c`` of the edge from it to the next one; and one row per polygon,
``polys (k, 11)``: ``(offset, count, role, Sx, Sy, kind, p1, p2, cx, cy, rho)``. Its vertices
are ``verts[offset:offset + count]``; its role ``KEEP_OUT`` (a ``ConvexPolygon``), ``MOVING``
(a barrier in time whose shape is one: the vertices are the polygon with its centre at
``start``, ``S = end - start`` the sweep of its centre, ``(kind, p1, p2)`` the row of
``barriers.timed.segment_range``) or ``KEEP_IN`` (a ``KeepInPolygon``); ``(c, rho)`` a disc
holding the vertices' polygon (the cheap bound that skips a polygon which cannot lower a
clearance). A moving polygon occupies, during an interval whose centre parameters are
``[f_lo, f_hi]``, the region ``Q = P + [a, b]`` (``a = f_lo S``, ``b = f_hi S``): the Minkowski
sum of ``P`` with a segment, convex; a static one ``Q = P`` (``a = b = 0``).

**Boundary superset** (``boundary_segment``): the boundary of ``Q`` lies in the union of the
edges of ``P + a``, the edges of ``P + b`` and the traces ``v + [a, b]`` of the vertices, and
that union lies in ``Q``; so the distance from a connected set outside ``Q`` to ``Q`` is the
least distance to those segments, and a connected set that meets none of them lies wholly
inside ``Q`` or wholly outside it (``swept_in`` of one of its points tells which).

**Inside** (``swept_in``): ``q`` lies in ``P + a + f s`` (``s = b - a``) for some ``f`` in
``[0, 1]`` iff ``n_i . (q - a) - c_i <= f n_i . s`` for every edge: an interval of ``f`` per
edge, and ``q`` is inside iff their intersection with ``[0, 1]`` is not empty. It answers
"inside" up to ``SLACK`` outside (the safe side: a clearance then reads negative).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel

__all__ = [
    "KEEP_IN",
    "KEEP_OUT",
    "MET",
    "MOVING",
    "POLY_WIDTH",
    "SLACK",
    "VERTEX_WIDTH",
    "boundary_segment",
    "ring_segment",
    "segment_count",
    "swept_in",
]

Array = NDArray[np.float64]

#: The roles of a polygon row.
KEEP_OUT, MOVING, KEEP_IN = 0.0, 1.0, 2.0
#: Columns of a vertex row and of a polygon row.
VERTEX_WIDTH, POLY_WIDTH = 5, 11
#: Distance (m) outside a polygon that ``swept_in`` still calls inside: many times the
#: rounding of ``n . q - c`` for coordinates up to 10 km, so a point inside is never called
#: outside (the safe side: that would read the clearance of a path inside as positive).
SLACK = 1e-10
#: Depth (m) a path that meets a polygon's boundary is reported at beyond the margin, so that
#: its clearance is negative even with a zero margin (a path crossing into the polygon and one
#: only touching it are not told apart: both are refused).
MET = 1e-12


@kernel
def segment_count(count: int, sx: float, sy: float) -> int:
    """The number of segments of the boundary superset of ``P + [a, a + s]``: the ``count``
    edges when ``s = 0`` (a static polygon, or an interval with one centre), else also the
    edges of ``P + b`` and the vertices' traces."""
    return count if sx == 0.0 and sy == 0.0 else 3 * count


@kernel
def boundary_segment(
    verts: Array, off: int, count: int, k: int, ax: float, ay: float, sx: float, sy: float
) -> tuple[float, float, float, float]:
    """Segment ``k`` of the boundary superset of ``Q = P + [a, a + s]`` (module docstring),
    ``(x0, y0, x1, y1)``: ``k < count`` edge ``k`` of ``P + a``, then the edges of ``P + a +
    s``, then the traces ``v + [a, a + s]`` of the vertices."""
    j = k % count
    v = verts[off + j]
    if k >= 2 * count:
        x0, y0 = v[0] + ax, v[1] + ay
        return x0, y0, x0 + sx, y0 + sy
    w = verts[off + (j + 1) % count]
    dx, dy = (ax + sx, ay + sy) if k >= count else (ax, ay)
    return v[0] + dx, v[1] + dy, w[0] + dx, w[1] + dy


@kernel
def swept_in(
    qx: float, qy: float, verts: Array, off: int, count: int, ax: float, ay: float, sx: float,
    sy: float,
) -> bool:  # fmt: skip
    """Whether ``q`` lies in ``P + a + f s`` for some ``f`` in ``[0, 1]`` (module docstring),
    or within ``SLACK`` of it."""
    lo, hi = 0.0, 1.0
    for i in range(count):
        v = verts[off + i]
        g = v[2] * (qx - ax) + v[3] * (qy - ay) - v[4] - SLACK
        k = v[2] * sx + v[3] * sy
        if k > 0.0:
            lo = max(lo, g / k)
        elif k < 0.0:
            hi = min(hi, g / k)
        elif g > 0.0:
            return False
        if lo > hi:
            return False
    return True


@kernel
def ring_segment(
    ox: float, oy: float, R: float, ax: float, ay: float, bx: float, by: float
) -> float:
    """Distance (m) between the circle ``(O, R)`` (the curve) and the segment ``[a, b]``, exact:
    the distances from ``O`` of the segment's points fill ``[d_min, d_max]`` (a continuous
    function on a connected set; ``d_min`` the point-segment distance, ``d_max`` the farther
    end's, the distance being convex along the segment), and a point at distance ``d`` from
    ``O`` is ``|d - R|`` from the circle."""
    ux, uy = bx - ax, by - ay
    len2 = ux * ux + uy * uy
    t = ((ox - ax) * ux + (oy - ay) * uy) / len2 if len2 > 0.0 else 0.0
    t = min(max(t, 0.0), 1.0)
    d_min = math.hypot(ox - ax - t * ux, oy - ay - t * uy)
    if d_min > R:
        return d_min - R
    d_max = max(math.hypot(ox - ax, oy - ay), math.hypot(ox - bx, oy - by))
    return R - d_max if d_max < R else 0.0

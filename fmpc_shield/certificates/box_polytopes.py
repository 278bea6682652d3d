"""Clearance of axis-aligned boxes from keep-out polytopes: rotated 3-D boxes and vertical prisms.

The kernels of ``box_clearance`` for ``Box`` and for a planar ``ConvexPolygon`` in a 3-D scene
(the vertical prism over it), also the point mass's planar braking boxes
(``fmpc_shield.certificates.braking``). ``B = [lo, hi]`` is the axis-aligned box, ``K`` the
keep-out polytope. Per pair the value is

* ``max(ball, sat, dist(B, K))`` when ``B`` and ``K`` are apart, where ``dist`` is the exact
  distance of the two convex polytopes, ``ball = dist(c, B) - R`` (``K`` in the ball of radius
  ``R`` about ``c``) and ``sat`` the separating-axis bound below: the three are lower bounds on
  the distance (equal to it up to rounding for ``dist``);
* ``max(ball, sat) <= 0`` when they meet (the true distance is 0).

**The separating-axis bound.** For a unit direction ``n`` the projection onto ``n`` is
1-Lipschitz, so ``dist(B, K) >= gap_n``, the gap between the projected intervals,
``|n . (c_B - c)| - sum_k e_k |n_k| - sum_l h_l |n . u_l|`` for the box ``c_B +- e`` and ``K =
{c + sum_l s_l u_l : |s_l| <= h_l}`` (for a polygon, ``n`` its outward edge normal: ``min_B n .
p - c_n``). ``sat`` is the largest gap over the directions of the separating-axis theorem: the
faces of both (``e_i``, ``u_l``; the polygon's edge normals) and in 3-D the nine ``e_i x
u_l`` (skipped where the two edges are parallel, ``|e_i x u_l| < 1e-12``: the face normals then
separate). The theorem: two convex polytopes are apart iff some gap is positive (the Minkowski
difference of two boxes is a zonotope whose facet normals are cross products of the six edge
directions, and in the plane those are the edge normals), so ``sat > 0`` decides "apart"
exactly, up to rounding and the parallel pairs skipped, which can only call a pair that is
apart by less than the rounding "meeting" (the safe way).

**The exact distance of two polytopes apart.** Take a closest pair ``p``, ``q``, each in the
relative interior of a face of its polytope. While neither is a vertex, ``p - q`` is normal to
both faces; if their dimensions add up to 3 or more (2 in the plane), or both are parallel
edges, they share a direction orthogonal to ``p - q`` along which both points slide at constant
distance until one reaches the boundary of its face. So some closest pair is (a) a vertex and a
point of the other polytope, or (b) in 3-D, interior points of two non-parallel edges, along
``e_i`` and ``u_l``; then ``n = (p - q) / |p - q|`` is parallel to ``e_i x u_l``. The distance of
two disjoint convex sets is the largest gap over all directions, attained at ``n`` (unique: the
least-norm point of ``B - K``), so in case (b) ``dist = gap_n <= sat <= dist``: **the bound is
exact**. With ``V`` the least distance from a corner of either to the other (a clamp in the
other's frame; for a polygon, the least distance to its edges from a point outside), ``sat <=
dist <= V``, and in case (a) ``V = dist``. The kernel returns ``sat`` when ``V`` is within
rounding of it, or when for an edge axis whose gap is ``sat`` the two supporting edges along it
(``p`` minimises ``n . p`` over ``B`` and ``q`` maximises it over ``K``; both edges of a face
where a component of ``n`` ties at 0) are that close: then the distance lies between, within
rounding of ``sat``; otherwise no closest pair is of kind (b), so it is of kind (a), and the
distance is ``V``. (Edges parallel to within ``1e-12`` rad give no axis; their interior pairs
are then within ``1e-12`` times the edges' length of a corner's.) In the plane case (b) cannot
occur and the value is ``V``. Every bound is monotone in ``B`` (a subset of ``B`` projects into
its intervals and is at least as far from ``K``), so the value is **monotone**: a box inside
another gets at least its clearance.

**Cost.** Per box, the barriers are visited in the order of their ball bounds, and a barrier is
not looked at further once a bound reaches the least value so far (it cannot lower it): the
separating axes only for barriers whose ball is near, the exact distance only where the axes
leave it below the least.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel

__all__ = ["box_box_distance", "box_sat_gap", "oriented_boxes", "prisms", "rect_polygon_gap"]

Array = NDArray[np.float64]

#: ``|e_i x u_l|`` below this: the two edges are parallel and give no axis of their own.
PARALLEL = 1e-12
#: A component of an edge axis ``n`` below this times ``|n|`` counts as 0 (a face is the support).
TIE = 1e-9
#: Rounding forgiven (relative to the boxes' extent) when a candidate distance meets the bound.
ROUND = 1e-10


@kernel
def _axis_gap(
    n0: float, n1: float, n2: float, d0: float, d1: float, d2: float, e0: float, e1: float,
    e2: float, R: Array, h: Array,
) -> float:  # fmt: skip
    """``|n . d| - sum_k e_k |n_k| - sum_l h_l |n . R[:, l]|``: the gap along ``n`` times ``|n|``
    (``d`` the centres' offset, ``e`` the axis-aligned box's half sides)."""
    gap = abs(n0 * d0 + n1 * d1 + n2 * d2) - e0 * abs(n0) - e1 * abs(n1) - e2 * abs(n2)
    for col in range(3):
        gap -= h[col] * abs(n0 * R[0, col] + n1 * R[1, col] + n2 * R[2, col])
    return gap


@kernel
def _cross(i: int, col: int, R: Array) -> tuple[float, float, float]:
    """``e_i x R[:, col]``."""
    u0, u1, u2 = R[0, col], R[1, col], R[2, col]
    if i == 0:
        return 0.0, -u2, u1
    if i == 1:
        return u2, 0.0, -u0
    return -u1, u0, 0.0


@kernel
def box_sat_gap(lo: Array, hi: Array, c: Array, R: Array, h: Array, stop: float) -> float:
    """The largest gap of the projections of ``[lo, hi]`` and the box ``c + R s``, ``|s| <= h``,
    on the 15 separating axes (module docstring): ``> 0`` iff they are apart (up to rounding),
    and then a lower bound on their distance; returned as soon as it reaches ``stop``."""
    d0, d1, d2 = (
        0.5 * (lo[0] + hi[0]) - c[0],
        0.5 * (lo[1] + hi[1]) - c[1],
        0.5 * (lo[2] + hi[2]) - c[2],
    )
    e0, e1, e2 = 0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1]), 0.5 * (hi[2] - lo[2])
    best = -math.inf
    for i in range(3):  # the faces: e_i, then u_i
        x0, x1, x2 = 1.0 if i == 0 else 0.0, 1.0 if i == 1 else 0.0, 1.0 if i == 2 else 0.0
        best = max(best, _axis_gap(x0, x1, x2, d0, d1, d2, e0, e1, e2, R, h))
        best = max(best, _axis_gap(R[0, i], R[1, i], R[2, i], d0, d1, d2, e0, e1, e2, R, h))
    for i in range(3):  # the edges: e_i x u_col
        if best >= stop:
            return best
        for col in range(3):
            n0, n1, n2 = _cross(i, col, R)
            norm = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            if norm >= PARALLEL:
                gap = _axis_gap(n0, n1, n2, d0, d1, d2, e0, e1, e2, R, h) / norm
                best = max(best, gap)
    return best


@kernel
def _segment_distance2(p: Array, s: Array, q: Array, t: Array) -> float:
    """Squared distance between the segments ``p + a s`` and ``q + b t``, ``a, b in [0, 1]``: the
    minimiser of the convex quadratic over the unit square, clamped edge by edge (Ericson)."""
    r0, r1, r2 = p[0] - q[0], p[1] - q[1], p[2] - q[2]
    aa = s[0] * s[0] + s[1] * s[1] + s[2] * s[2]
    ee = t[0] * t[0] + t[1] * t[1] + t[2] * t[2]
    f = t[0] * r0 + t[1] * r1 + t[2] * r2
    a, b = 0.0, 0.0
    if aa <= 0.0 and ee <= 0.0:
        pass
    elif aa <= 0.0:
        b = min(max(f / ee, 0.0), 1.0)
    else:
        cc = s[0] * r0 + s[1] * r1 + s[2] * r2
        if ee <= 0.0:
            a = min(max(-cc / aa, 0.0), 1.0)
        else:
            bb = s[0] * t[0] + s[1] * t[1] + s[2] * t[2]
            denom = aa * ee - bb * bb
            a = min(max((bb * f - cc * ee) / denom, 0.0), 1.0) if denom > 0.0 else 0.0
            b = (bb * a + f) / ee
            if b < 0.0:
                b = 0.0
                a = min(max(-cc / aa, 0.0), 1.0)
            elif b > 1.0:
                b = 1.0
                a = min(max((bb - cc) / aa, 0.0), 1.0)
    out = 0.0
    for k in range(3):
        g = p[k] + a * s[k] - q[k] - b * t[k]
        out += g * g
    return out


@kernel
def _vertex_distance2(lo: Array, hi: Array, c: Array, R: Array, h: Array) -> float:
    """The least squared distance from a corner of either box to the other (a clamp in the
    other's frame)."""
    best = math.inf
    for corner in range(8):
        acc_k, acc_b = 0.0, 0.0
        v0 = (hi[0] if corner & 1 else lo[0]) - c[0]
        v1 = (hi[1] if corner & 2 else lo[1]) - c[1]
        v2 = (hi[2] if corner & 4 else lo[2]) - c[2]
        for col in range(3):  # this corner of [lo, hi] against the box, in its frame
            q = v0 * R[0, col] + v1 * R[1, col] + v2 * R[2, col]
            g = q - min(max(q, -h[col]), h[col])
            acc_k += g * g
        for i in range(3):  # the same corner of the box against [lo, hi]
            x = c[i]
            for col in range(3):
                x += (h[col] if (corner >> col) & 1 else -h[col]) * R[i, col]
            g = x - min(max(x, lo[i]), hi[i])
            acc_b += g * g
        best = min(best, acc_k, acc_b)
    return best


@kernel
def _support_edges(
    lo: Array, hi: Array, c: Array, R: Array, h: Array, i: int, col: int, n0: float, n1: float,
    n2: float, tie: float, scratch: Array,
) -> float:  # fmt: skip
    """The least squared distance between ``[lo, hi]``'s edges along ``e_i`` that minimise ``n .
    p`` and the box's edges along ``u_col`` that maximise ``n . q`` (both of a pair where a
    component ties at 0, below ``tie``: there the support is a face). ``scratch``: ``(4, 3)``."""
    p, s, q, t = scratch[0], scratch[1], scratch[2], scratch[3]
    best = math.inf
    for pick_b in range(4):
        ok = True
        j = 0
        for k in range(3):
            s[k] = 0.0
            if k == i:
                p[k], s[k] = lo[k], hi[k] - lo[k]
                continue
            nk = n0 if k == 0 else (n1 if k == 1 else n2)
            high = (pick_b >> j) & 1 == 1
            j += 1
            ok = ok and (abs(nk) <= tie or high == (nk < 0.0))
            p[k] = hi[k] if high else lo[k]
        if not ok:
            continue
        for pick_k in range(4):
            ok = True
            jj = 0
            for other in range(3):
                if other != col:
                    nu = n0 * R[0, other] + n1 * R[1, other] + n2 * R[2, other]
                    ok = ok and (abs(nu) <= tie or ((pick_k >> jj) & 1 == 1) == (nu > 0.0))
                    jj += 1
            if not ok:
                continue
            jj = 0
            for k in range(3):
                q[k] = c[k] - h[col] * R[k, col]
                t[k] = 2.0 * h[col] * R[k, col]
            for other in range(3):
                if other != col:
                    sign = 1.0 if (pick_k >> jj) & 1 else -1.0
                    jj += 1
                    for k in range(3):
                        q[k] += sign * h[other] * R[k, other]
            best = min(best, _segment_distance2(p, s, q, t))
    return best


@kernel
def box_box_distance(
    lo: Array, hi: Array, c: Array, R: Array, h: Array, sat: float, scratch: Array
) -> float:
    """Distance between ``[lo, hi]`` and the box ``c + R s``, ``|s| <= h``, when they are apart,
    given ``sat > 0``, their separating-axis bound (module docstring): ``sat`` when a corner of
    either, or the supporting edges of an edge axis whose gap is ``sat``, come within rounding
    of it (a closest pair is of one of the two kinds, and the distance lies between); else the
    least corner-to-box distance (no closest pair is of the second kind). ``scratch``:
    ``(4, 3)``."""
    d0, d1, d2 = (
        0.5 * (lo[0] + hi[0]) - c[0],
        0.5 * (lo[1] + hi[1]) - c[1],
        0.5 * (lo[2] + hi[2]) - c[2],
    )
    e0, e1, e2 = 0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1]), 0.5 * (hi[2] - lo[2])
    size = abs(d0) + abs(d1) + abs(d2) + e0 + e1 + e2 + h[0] + h[1] + h[2]
    near = sat + ROUND * (1.0 + size)
    corner = math.sqrt(_vertex_distance2(lo, hi, c, R, h))
    if corner <= near:
        return sat
    for i in range(3):
        for col in range(3):
            m0, m1, m2 = _cross(i, col, R)
            norm = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
            if norm < PARALLEL:
                continue
            gap = _axis_gap(m0, m1, m2, d0, d1, d2, e0, e1, e2, R, h) / norm
            if gap < sat - ROUND * (1.0 + size):
                continue  # not the direction of a closest pair: its gap would be the distance
            sign = 1.0 if m0 * d0 + m1 * d1 + m2 * d2 > 0.0 else -1.0  # from the box to [lo, hi]
            edges = _support_edges(lo, hi, c, R, h, i, col, sign * m0, sign * m1, sign * m2,
                                   TIE * norm, scratch)  # fmt: skip
            if math.sqrt(edges) <= near:
                return sat
    return corner


@kernel
def oriented_boxes(
    lo: Array, hi: Array, centre: Array, rot: Array, half: Array, radius: Array
) -> Array:
    """Each box ``[lo[b], hi[b]]`` (``(B, 3)``) against the ``k`` rotated boxes ``centre +
    rot s``, ``|s| <= half`` (bounding radius ``radius``): the least value over them, ``(B,)``."""
    B, k = lo.shape[0], centre.shape[0]
    out = np.full(B, np.inf)
    ball, scratch = np.empty(k), np.zeros((4, 3))
    for b in range(B):
        for m in range(k):
            acc = 0.0
            for i in range(3):
                g = centre[m, i] - min(max(centre[m, i], lo[b, i]), hi[b, i])
                acc += g * g
            ball[m] = math.sqrt(acc) - radius[m]
        for m in np.argsort(ball):
            if ball[m] >= out[b]:
                break  # the rest are at least as far
            sat = box_sat_gap(lo[b], hi[b], centre[m], rot[m], half[m], out[b])
            bound = max(ball[m], sat)
            if bound >= out[b]:
                continue
            if bound > 0.0:  # apart: the exact distance
                exact = box_box_distance(lo[b], hi[b], centre[m], rot[m], half[m], sat, scratch)
                bound = max(bound, exact)
            out[b] = min(out[b], bound)
    return out


@kernel
def rect_polygon_gap(lo: Array, hi: Array, V: Array, N: Array, off: Array) -> float:
    """The value of the rectangle ``[lo, hi]`` (``(2,)``) against the convex polygon of vertices
    ``V``, outward unit edge normals ``N`` and offsets ``off`` (``n_i . p <= off_i`` inside;
    rows may repeat): ``sat`` when they meet, else their exact distance (module docstring)."""
    M = V.shape[0]
    c0, c1 = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
    e0, e1 = 0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1])
    x_lo, x_hi, y_lo, y_hi = math.inf, -math.inf, math.inf, -math.inf
    for i in range(M):
        x_lo, x_hi = min(x_lo, V[i, 0]), max(x_hi, V[i, 0])
        y_lo, y_hi = min(y_lo, V[i, 1]), max(y_hi, V[i, 1])
    sat = max(lo[0] - x_hi, x_lo - hi[0], lo[1] - y_hi, y_lo - hi[1])
    for i in range(M):  # min over the rectangle of n_i . p, less the polygon's max, off_i
        n0, n1 = N[i, 0], N[i, 1]
        sat = max(sat, n0 * c0 + n1 * c1 - abs(n0) * e0 - abs(n1) * e1 - off[i])
    if sat <= 0.0:
        return sat
    best = math.inf
    for i in range(M):  # a vertex of the polygon to the rectangle
        g0 = V[i, 0] - min(max(V[i, 0], lo[0]), hi[0])
        g1 = V[i, 1] - min(max(V[i, 1], lo[1]), hi[1])
        best = min(best, g0 * g0 + g1 * g1)
    for corner in range(4):  # a corner of the rectangle (outside) to the polygon's edges
        p0 = hi[0] if corner & 1 else lo[0]
        p1 = hi[1] if corner & 2 else lo[1]
        for i in range(M):
            j = (i + 1) % M
            s0, s1 = V[j, 0] - V[i, 0], V[j, 1] - V[i, 1]
            r0, r1 = p0 - V[i, 0], p1 - V[i, 1]
            ss = s0 * s0 + s1 * s1
            a = min(max((r0 * s0 + r1 * s1) / ss, 0.0), 1.0) if ss > 0.0 else 0.0
            g0, g1 = r0 - a * s0, r1 - a * s1
            best = min(best, g0 * g0 + g1 * g1)
    return max(sat, math.sqrt(best))


@kernel
def prisms(
    lo: Array, hi: Array, centre: Array, radius: Array, V: Array, N: Array, off: Array
) -> Array:
    """Each rectangle ``[lo[b], hi[b]]`` (``(B, 2)``: a box's shadow on the plane, or a planar
    box) against the ``k`` convex polygons (``V``, ``N``, ``off``: ``(k, M, 2)``, ``(k, M, 2)``,
    ``(k, M)``, rows repeated to a common ``M``; each in the disc ``centre``, ``radius``): the
    least value over them, ``(B,)``."""
    B, k = lo.shape[0], centre.shape[0]
    out = np.full(B, np.inf)
    ball = np.empty(k)
    for b in range(B):
        for m in range(k):
            g0 = centre[m, 0] - min(max(centre[m, 0], lo[b, 0]), hi[b, 0])
            g1 = centre[m, 1] - min(max(centre[m, 1], lo[b, 1]), hi[b, 1])
            ball[m] = math.sqrt(g0 * g0 + g1 * g1) - radius[m]
        for m in np.argsort(ball):
            if ball[m] >= out[b]:
                break
            value = max(ball[m], rect_polygon_gap(lo[b], hi[b], V[m], N[m], off[m]))
            out[b] = min(out[b], value)
    return out

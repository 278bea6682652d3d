"""Compiled clearances of a ring (a backup circle flown for ever) and of a point, from the rows
of ``fmpc_shield.certificates.planar_scene`` (the formulas: ``circles`` module docstring).

``ellipse_consts`` prepares each ellipse once per call (axes, rotation); ``ring_one`` is one
ring's clearance against every barrier (a timed barrier by its whole envelope: a ring is flown
for ever), ``pose_ring`` the same for the ring tangent to a pose; ``point_ellipse`` the signed
clearance of a point from one ellipse (what the committed arcs' bisection reads).

Polygons (``polygon_rows``; ``polygons_ring``, exact, ``docs/design/safety.md`` "Polygons"):

* keep-out ``Q`` (a ``ConvexPolygon``, or a moving one's whole envelope ``P + [0, S]``): the
  least ``ring_segment`` over the boundary superset of ``Q`` is the distance ``d`` between the
  ring and ``Q``'s boundary; ``d > 0`` leaves the ring wholly outside ``Q`` (clearance ``d -
  margin``, passing outside or enclosing it) or wholly inside (``-d - margin``), which one
  point of the ring tells (``swept_in``); ``d = 0`` (it meets the boundary) reads ``-margin -
  MET``;
* keep-in ``K = {n_i . p <= c_i}``: ``min_i (c_i - n_i . O) - R - margin``, the least depth
  ``min_i (c_i - n_i . p)`` over the ring (``n_i . p`` peaks at ``n_i . O + R``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.barriers.ellipse_distance import (
    MIN_EIGENVALUE_RATIO,
    NUDGE,
    dual_bound,
    ellipse_axes,
)
from fmpc_shield.certificates.polygon_rows import (
    KEEP_IN,
    MET,
    boundary_segment,
    ring_segment,
    segment_count,
    swept_in,
)

__all__ = [
    "capsule_ring",
    "ellipse_consts",
    "point_ellipse",
    "polygon_ring",
    "polygons_ring",
    "pose_ring",
    "ring_one",
]

Array = NDArray[np.float64]


@kernel
def ellipse_consts(ellipses: Array) -> tuple[Array, int]:
    """Per ellipse ``1/a_maj^2, 1/a_min^2, a_maj^2, a_min^2, rot (re, im)``; the second output
    is the first ellipse ``ellipse_axes`` refuses (``-1``: none)."""
    ne = ellipses.shape[0]
    consts = np.empty((ne, 6))
    for j in range(ne):
        e = ellipses[j]
        lam_lo, lam_hi, phi = ellipse_axes(e[2], e[3], e[4], e[5])
        if not (lam_hi > 0.0 and lam_lo > MIN_EIGENVALUE_RATIO * lam_hi):
            return consts, j
        consts[j, 0], consts[j, 1] = lam_lo, lam_hi
        consts[j, 2], consts[j, 3] = 1.0 / lam_lo, 1.0 / lam_hi
        consts[j, 4], consts[j, 5] = -math.sin(phi), -math.cos(phi)  # the major axis, conjugated
    return consts, -1


@kernel
def capsule_ring(
    ox: float, oy: float, R: float, margin: float, ax: float, ay: float, bx: float, by: float,
    kr: float,
) -> float:  # fmt: skip
    """Clearance of the ring ``(O, R)`` from the capsule ``[a, b]``, radius ``kr``: it passes
    outside, or encloses it."""
    rx, ry = ox - ax, oy - ay
    sx, sy = bx - ax, by - ay
    len2 = sx * sx + sy * sy
    t = (rx * sx + ry * sy) * (1.0 / len2 if len2 > 0.0 else 0.0)
    t = min(max(t, 0.0), 1.0)
    d_seg = math.hypot(rx - t * sx, ry - t * sy)
    d_far = max(math.hypot(rx, ry), math.hypot(ox - bx, oy - by))
    return max(d_seg - kr - (R + margin), (R - margin) - kr - d_far)


@kernel
def polygon_ring(
    ox: float, oy: float, R: float, margin: float, verts: Array, off: int, count: int,
    sx: float, sy: float,
) -> float:  # fmt: skip
    """Clearance of the ring ``(O, R)`` from the keep-out ``P + [0, s]`` (``P`` the vertices
    ``verts[off:off + count]``; module docstring): its signed distance less ``margin``, exact
    when positive."""
    d = math.inf
    for k in range(segment_count(count, sx, sy)):
        x0, y0, x1, y1 = boundary_segment(verts, off, count, k, 0.0, 0.0, sx, sy)
        d = min(d, ring_segment(ox, oy, R, x0, y0, x1, y1))
        if d <= 0.0:
            return -margin - MET  # the ring meets the boundary
    if swept_in(ox + R, oy, verts, off, count, 0.0, 0.0, sx, sy):
        return -d - margin  # wholly inside
    return d - margin


@kernel
def polygons_ring(
    ox: float, oy: float, R: float, margin: float, verts: Array, polys: Array, best: float
) -> float:
    """The least of ``best`` and the ring's clearance from every polygon row (module
    docstring; a moving one by its whole envelope); a keep-out whose disc bound
    (``capsule_ring``) cannot lower the least is skipped. Stops once negative."""
    for j in range(polys.shape[0]):
        if best < 0.0:
            return best
        row = polys[j]
        off, count = int(row[0]), int(row[1])
        if row[2] == KEEP_IN:
            for i in range(count):
                v = verts[off + i]
                best = min(best, v[4] - v[2] * ox - v[3] * oy - R - margin)
            continue
        sx, sy = row[3], row[4]
        bound = capsule_ring(ox, oy, R, margin, row[8], row[9], row[8] + sx, row[9] + sy, row[10])
        if bound >= best:
            continue
        best = min(best, polygon_ring(ox, oy, R, margin, verts, off, count, sx, sy))
    return best


# inlined (``kernel``): called for every option's ring with the scene's arrays
@kernel(inline=True)
def ring_one(
    ox: float, oy: float, R: float, margin: float, circles: Array, capsules: Array,
    ellipses: Array, consts: Array, timed: Array, verts: Array, polys: Array, best: float,
) -> float:  # fmt: skip
    """The clearance of the ring ``(O, R)``: the least over the barriers, starting from
    ``best`` (``inf``; an ellipse that cannot lower it is not solved; the polygons last, each
    skipped when its disc bound cannot lower the least, and none once it is negative)."""
    r_out, r_in = R + margin, R - margin
    for j in range(circles.shape[0]):
        d = math.hypot(ox - circles[j, 0], oy - circles[j, 1])
        best = min(best, abs(d - R) - (circles[j, 2] + margin))
    for j in range(capsules.shape[0]):
        c = capsules[j]
        best = min(best, capsule_ring(ox, oy, R, margin, c[0], c[1], c[2], c[3], c[4]))
    for j in range(timed.shape[0]):  # flown for ever: the whole envelope
        c = timed[j]
        best = min(best, capsule_ring(ox, oy, R, margin, c[0], c[1], c[2], c[3], c[4]))
    for j in range(ellipses.shape[0]):
        inv_maj2, inv_min2, a_maj2, a_min2 = consts[j, 0], consts[j, 1], consts[j, 2], consts[j, 3]
        rot_re, rot_im = consts[j, 4], consts[j, 5]
        rx, ry = ox - ellipses[j, 0], oy - ellipses[j, 1]
        keep_in = ellipses[j, 6] > 0.5
        q0 = abs(rx * rot_re - ry * rot_im)  # q = (O - c) * rot in the ellipse's frame
        q1 = abs(rx * rot_im + ry * rot_re)
        rho2 = q0 * q0 * inv_maj2 + q1 * q1 * inv_min2
        inside = rho2 < 1.0
        a_maj, a_min = math.sqrt(a_maj2), math.sqrt(a_min2)
        if keep_in:  # depth bound (1 - rho) a_minor inside, (1 - rho) a_major outside
            low = (1.0 - math.sqrt(rho2)) * (a_min if inside else a_maj) - r_out
        else:  # the circumscribed disc
            low = abs(math.hypot(rx, ry) - R) - (a_maj + margin)
        if low >= best:  # this ellipse cannot lower the minimum: no solve
            continue
        lo0 = -a_min2 * (1.0 - NUDGE)
        d0 = dual_bound(q0, q1, a_maj, a_min, a_maj2, a_min2, lo0, 1.0)
        sd = -d0 if inside else d0  # signed distance to the boundary
        if keep_in:
            clr = -sd - r_out  # depth of the ring inside the boundary
        else:
            lo1 = a_maj2 * (1.0 + NUDGE)
            d1 = dual_bound(q0, q1, a_maj, a_min, -a_maj2, -a_min2, lo1, -1.0)
            clr = max(sd - r_out, r_in - d1)  # passes outside, or encloses it
        best = min(best, clr)
    if polys.shape[0] == 0:
        return best
    return polygons_ring(ox, oy, R, margin, verts, polys, best)


# inlined (``kernel``): called for every option's ring with the scene's arrays
@kernel(inline=True)
def pose_ring(
    px: float, py: float, th: float, kappa: float, margin: float, circles: Array,
    capsules: Array, ellipses: Array, consts: Array, timed: Array, verts: Array,
    polys: Array, best: float,
) -> float:  # fmt: skip
    """``ring_one`` of the ring of curvature ``kappa`` tangent to the pose ``(p, th)``: centre
    ``p + n / kappa`` with ``n = (-sin th, cos th)``, radius ``1 / |kappa|``."""
    inv = 1.0 / kappa
    ox, oy = px - math.sin(th) * inv, py + math.cos(th) * inv
    return ring_one(ox, oy, abs(inv), margin, circles, capsules, ellipses, consts, timed, verts,
                    polys, best)  # fmt: skip


@kernel
def point_ellipse(px: float, py: float, e: Array, k: Array) -> float:
    """A lower bound of the signed clearance (m) of the point ``p`` from one ellipse row ``e``
    (constants ``k``): its distance outside a keep-out ellipse (negative inside), its depth
    inside a keep-in one (negative outside); exact once the dual solve converged."""
    inv_maj2, inv_min2, a_maj2, a_min2 = k[0], k[1], k[2], k[3]
    rx, ry = px - e[0], py - e[1]
    q0 = abs(rx * k[4] - ry * k[5])
    q1 = abs(rx * k[5] + ry * k[4])
    inside = q0 * q0 * inv_maj2 + q1 * q1 * inv_min2 < 1.0
    a_maj, a_min = math.sqrt(a_maj2), math.sqrt(a_min2)
    d0 = dual_bound(q0, q1, a_maj, a_min, a_maj2, a_min2, -a_min2 * (1.0 - NUDGE), 1.0)
    sd = -d0 if inside else d0
    return -sd if e[6] > 0.5 else sd

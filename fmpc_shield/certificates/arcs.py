"""Compiled clearance of a path of constant curvature: a held step of the car, or a hold.

With ``kappa_c`` held, the car's path curvature is exactly ``kappa_c`` whatever its speed does
(``theta' = s kappa_c``): the path of a step, or of a backup's hold, is the arc of curvature
``kappa`` and length ``L`` from the pose ``(p, theta)``, a segment for ``kappa = 0``. Its
clearance from a scene (``planar_scene`` rows) is a lower bound of the least signed distance of
its points from the barriers, less the margin, where it is not negative (a negative value says
only that: the scan stops at it; ``docs/design/safety.md``, "Committed arcs"):

* disc ``(c, r)``: ``dist(c, arc) - r``, exact: ``| |c - O| - R |`` when the direction of ``c``
  from the arc's centre ``O`` lies in the swept angles, else the nearer end point;
* capsule ``[a, b]``, radius ``r`` (a moving barrier: the sub-capsule of the centres it can
  reach during the arc's time interval, ``barriers.timed.segment_range``): ``dist([a, b], arc)
  - r``, exact: zero when they cross; else the least of the four end-point distances and of the
  two arc points whose tangent is parallel to the segment (the only interior pairs with a
  common normal);
* keep-out ellipses: the distance is 1-Lipschitz along the arc (``|p(s) - p(s')| <= |s -
  s'|``), so a piece of half-length ``h`` whose midpoint has clearance ``f`` keeps ``f - h``
  everywhere: pieces are halved until ``f >= 2 h`` (then the piece keeps at least ``f / 2 >=
  0``) or a midpoint is closer than the margin (a point of the arc is: not certified), down to
  ``MIN_PIECE``;
* the keep-in arena: the depth inside a convex set is concave, so along a chord it is at least
  the least of its ends, and a piece of arc length ``l`` sweeping at most ``pi / 2`` lies
  within its sagitta ``|kappa| l^2 / 8`` of its chord (1-Lipschitz again): a piece keeps its
  ends' least less its sagitta; pieces are halved until the sagitta is at most half of that.
  The point values are the dual bounds of ``ellipse_distance`` (safe side). Before any of
  that, an arena that cannot lower the clearance the other barriers left is skipped, by cheap
  bounds with no solve (the depth is 1-Lipschitz too: at least the start's less ``L``, the
  midpoint's less ``L / 2``, the centre's less the radius; ``_depth_floor``): a held step of
  the committed trajectories almost never solves it.

Nearly straight arcs (sagitta ``|kappa| L^2 / 8 < STRAIGHT``) are taken as their chord, less the
sagitta (every point of the arc is within it of the chord): the arc's centre would be too far
for the rounding of ``|q - O| - R``.

Convex polygons are cleared by ``polygon_arcs`` (with ``segment_arc`` over a superset of their
boundary); ``polygon_arcs.arc_scene_clearance`` is an arc's clearance from a whole scene.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.barriers.timed import segment_range
from fmpc_shield.certificates.ring_kernels import point_ellipse

__all__ = ["MIN_PIECE", "STRAIGHT", "arc_clearance", "arc_point", "point_arc", "segment_arc"]

Array = NDArray[np.float64]

#: Sagitta (m) below which an arc is taken as its chord less the sagitta.
STRAIGHT = 1e-6
#: Shortest half-piece (m) the ellipse bisection splits to (then the piece's bound stands).
MIN_PIECE = 5e-4
_TWO_PI = 2.0 * math.pi


@kernel
def arc_point(px: float, py: float, th: float, kappa: float, s: float) -> tuple[float, float]:
    """The point at arc length ``s`` from the pose ``(p, th)`` along curvature ``kappa``: the
    chord ``2 sin(kappa s / 2) / kappa`` at the mean heading (``Ackermann.step``'s)."""
    turn = kappa * s
    half = 0.5 * turn
    chord = s * (math.sin(half) / half) if half != 0.0 else s
    mid = th + half
    return px + chord * math.cos(mid), py + chord * math.sin(mid)


@kernel
def _centre(px: float, py: float, th: float, kappa: float) -> tuple[float, float]:
    """The centre ``p + n / kappa`` (``n = (-sin th, cos th)``) of a curved arc (``kappa != 0``)."""
    return px - math.sin(th) / kappa, py + math.cos(th) / kappa


@kernel
def _far(ax: float, ay: float, bx: float, by: float) -> float:
    """``|a - b|`` as the skipping bounds take it: sqrt of the squares, five times cheaper than
    ``hypot`` (a bound need not be correctly rounded)."""
    dx, dy = ax - bx, ay - by
    return math.sqrt(dx * dx + dy * dy)


@kernel
def _point_segment(qx: float, qy: float, ax: float, ay: float, bx: float, by: float) -> float:
    sx, sy = bx - ax, by - ay
    len2 = sx * sx + sy * sy
    t = ((qx - ax) * sx + (qy - ay) * sy) / len2 if len2 > 0.0 else 0.0
    t = min(max(t, 0.0), 1.0)
    return math.hypot(qx - ax - t * sx, qy - ay - t * sy)


@kernel
def _in_sweep(qx: float, qy: float, ox: float, oy: float, phi0: float, sgn: float, sweep: float):
    """Whether the direction of ``q`` from ``O`` lies in the arc's swept angles."""
    delta = ((math.atan2(qy - oy, qx - ox) - phi0) * sgn) % _TWO_PI
    return delta <= sweep


@kernel
def point_arc(
    qx: float, qy: float, px: float, py: float, th: float, kappa: float, L: float
) -> float:
    """Distance (m) from ``q`` to the arc (module docstring), exact up to rounding (a nearly
    straight arc: a lower bound)."""
    sag = abs(kappa) * L * L / 8.0
    ex, ey = arc_point(px, py, th, kappa, L)
    if sag < STRAIGHT:
        return _point_segment(qx, qy, px, py, ex, ey) - sag
    R = 1.0 / abs(kappa)
    ox, oy = _centre(px, py, th, kappa)
    sweep = abs(kappa) * L
    ring = abs(math.hypot(qx - ox, qy - oy) - R) - 4e-16 * R  # rounding of |q - O| - R
    if sweep >= _TWO_PI:
        return ring
    phi0 = math.atan2(py - oy, px - ox)
    if _in_sweep(qx, qy, ox, oy, phi0, 1.0 if kappa > 0.0 else -1.0, sweep):
        return ring
    return min(math.hypot(qx - px, qy - py), math.hypot(qx - ex, qy - ey))


@kernel
def _segments(
    ax: float, ay: float, bx: float, by: float, cx: float, cy: float, dx: float, dy: float
) -> float:
    """Distance between the segments ``[a, b]`` and ``[c, d]`` (zero when they cross)."""
    ux, uy, wx, wy = bx - ax, by - ay, dx - cx, dy - cy
    den = ux * wy - uy * wx
    if den != 0.0:
        s = ((cx - ax) * wy - (cy - ay) * wx) / den
        t = ((cx - ax) * uy - (cy - ay) * ux) / den
        if 0.0 <= s <= 1.0 and 0.0 <= t <= 1.0:
            return 0.0
    return min(
        _point_segment(ax, ay, cx, cy, dx, dy),
        _point_segment(bx, by, cx, cy, dx, dy),
        _point_segment(cx, cy, ax, ay, bx, by),
        _point_segment(dx, dy, ax, ay, bx, by),
    )


@kernel
def segment_arc(
    ax: float, ay: float, bx: float, by: float, px: float, py: float, th: float, kappa: float,
    L: float,
) -> float:  # fmt: skip
    """Distance (m) between the segment ``[a, b]`` and the arc (module docstring)."""
    sag = abs(kappa) * L * L / 8.0
    ex, ey = arc_point(px, py, th, kappa, L)
    if sag < STRAIGHT:
        return _segments(ax, ay, bx, by, px, py, ex, ey) - sag
    R = 1.0 / abs(kappa)
    sgn = 1.0 if kappa > 0.0 else -1.0
    ox, oy = _centre(px, py, th, kappa)
    sweep = abs(kappa) * L
    phi0 = math.atan2(py - oy, px - ox)
    full = sweep >= _TWO_PI
    # crossing: |a + t u - O| = R for some t in [0, 1] with the point in the sweep
    ux, uy = bx - ax, by - ay
    A = ux * ux + uy * uy
    if A > 0.0:
        B = ux * (ax - ox) + uy * (ay - oy)
        C = (ax - ox) ** 2 + (ay - oy) ** 2 - R * R
        disc = B * B - A * C
        if disc >= 0.0:
            root = math.sqrt(disc)
            for t in ((-B - root) / A, (-B + root) / A):
                if 0.0 <= t <= 1.0:
                    qx, qy = ax + t * ux, ay + t * uy
                    if full or _in_sweep(qx, qy, ox, oy, phi0, sgn, sweep):
                        return 0.0
    best = min(
        point_arc(ax, ay, px, py, th, kappa, L),
        point_arc(bx, by, px, py, th, kappa, L),
        _point_segment(px, py, ax, ay, bx, by),
        _point_segment(ex, ey, ax, ay, bx, by),
    )
    if A > 0.0:  # the arc points whose tangent is parallel to the segment
        n = math.sqrt(A)
        nx, ny = -uy / n, ux / n
        for side in (1.0, -1.0):
            qx, qy = ox + side * R * nx, oy + side * R * ny
            if full or _in_sweep(qx, qy, ox, oy, phi0, sgn, sweep):
                best = min(best, _point_segment(qx, qy, ax, ay, bx, by))
    return max(best - 4e-16 * R, 0.0) if best > 0.0 else 0.0


@kernel
def _depth(qx: float, qy: float, ellipses: Array, consts: Array, idx: Array, n: int, margin: float):
    """The least bound of ``point_ellipse`` less ``margin`` over the rows ``idx[:n]``."""
    f = math.inf
    for i in range(n):
        j = idx[i]
        f = min(f, point_ellipse(qx, qy, ellipses[j], consts[j]) - margin)
    return f


@kernel
def _depth_floor(
    qx: float, qy: float, ellipses: Array, consts: Array, idx: Array, n: int, margin: float
) -> float:
    """A cheap lower bound of ``_depth`` (no solve): inside an ellipse ``E`` at ``rho`` of the
    way out (``q - c`` in ``rho E``), the disc of radius ``(1 - rho) a_min`` about ``q`` lies in
    ``E`` (it is in ``rho E + (1 - rho) E = E``); ``-inf`` outside any of them."""
    f = math.inf
    for i in range(n):
        j = idx[i]
        e, k = ellipses[j], consts[j]
        rx, ry = qx - e[0], qy - e[1]
        q0 = rx * k[4] - ry * k[5]
        q1 = rx * k[5] + ry * k[4]
        rho2 = q0 * q0 * k[0] + q1 * q1 * k[1]
        if not rho2 < 1.0:
            return -math.inf
        # less a rounding guard far above the few eps of these operations
        f = min(f, (1.0 - math.sqrt(rho2)) * math.sqrt(k[3]) - 1e-12 * math.sqrt(k[2]) - margin)
    return f


@kernel
def _keep_in_arc(
    px: float, py: float, th: float, kappa: float, L: float, mx: float, my: float,
    margin: float, ellipses: Array, consts: Array, idx: Array, n: int, best: float,
) -> float:  # fmt: skip
    """The least of ``best`` and the keep-in ellipses' depth bound along the arc (``m`` its
    midpoint): the depth is concave inside a convex set, so along a chord it is at least its
    ends' least, and a piece of arc length ``l`` (swept angle at most ``pi / 2``) lies within
    ``|kappa| l^2 / 8`` of its chord; pieces are halved until that sagitta is at most half the
    ends' least."""
    # The depth is 1-Lipschitz: no point of the arc is shallower than the start's less L, the
    # midpoint's less L / 2, or its centre's less the radius (cheap bounds first, no solve).
    if _depth_floor(px, py, ellipses, consts, idx, n, margin) - L >= best:
        return best
    if _depth_floor(mx, my, ellipses, consts, idx, n, margin) - 0.5 * L >= best:
        return best
    if kappa != 0.0:
        R = 1.0 / abs(kappa)
        ox, oy = _centre(px, py, th, kappa)
        if _depth_floor(ox, oy, ellipses, consts, idx, n, margin) - R >= best:
            return best
    da = _depth(px, py, ellipses, consts, idx, n, margin)
    if da - L >= best:
        return best
    ex, ey = arc_point(px, py, th, kappa, L)
    db = _depth(ex, ey, ellipses, consts, idx, n, margin)
    if da < 0.0 or db < 0.0:
        return min(best, da, db)  # an end within the margin of (or outside) the boundary
    lo, hi, flo, fhi = np.empty(64), np.empty(64), np.empty(64), np.empty(64)
    lo[0], hi[0], flo[0], fhi[0] = 0.0, L, da, db
    top = 1
    quarter = 0.5 * math.pi
    while top > 0:
        top -= 1
        a, b, fa, fb = lo[top], hi[top], flo[top], fhi[top]
        ends = min(fa, fb)
        sag = abs(kappa) * (b - a) ** 2 / 8.0
        bounded = abs(kappa) * (b - a) <= quarter
        low = ends - sag if bounded else -math.inf
        if bounded and (sag <= 0.5 * ends or low >= best):
            best = min(best, low)
            continue
        if 0.5 * (b - a) <= MIN_PIECE or top >= 62:
            best = min(best, low)
            continue
        m = 0.5 * (a + b)
        qx, qy = arc_point(px, py, th, kappa, m)
        fm = _depth(qx, qy, ellipses, consts, idx, n, margin)
        if fm < 0.0:
            return min(best, fm)  # a point of the arc within the margin
        lo[top], hi[top], flo[top], fhi[top] = a, m, fa, fm
        lo[top + 1], hi[top + 1], flo[top + 1], fhi[top + 1] = m, b, fm, fb
        top += 2
    return best


@kernel
def _ellipses_arc(
    px: float, py: float, th: float, kappa: float, L: float, margin: float, ellipses: Array,
    consts: Array, best: float,
) -> float:  # fmt: skip
    """The least of ``best`` and the ellipses' bound along the arc (module docstring)."""
    ne = ellipses.shape[0]
    half = 0.5 * L
    mx, my = arc_point(px, py, th, kappa, half)
    out_idx = np.empty(ne, dtype=np.int64)
    in_idx = np.empty(ne, dtype=np.int64)
    na = ni = 0
    for j in range(ne):  # a keep-out whose circumscribed disc leaves best as it is: skipped
        e, k = ellipses[j], consts[j]
        if e[6] > 0.5:
            in_idx[ni] = j
            ni += 1
        elif math.hypot(mx - e[0], my - e[1]) - math.sqrt(k[2]) - half - margin < best:
            out_idx[na] = j
            na += 1
    if ni:
        best = _keep_in_arc(px, py, th, kappa, L, mx, my, margin, ellipses, consts, in_idx, ni,
                            best)  # fmt: skip
        if best < 0.0:
            return best
    if na == 0:
        return best
    lo = np.empty(64)
    hi = np.empty(64)
    lo[0], hi[0] = 0.0, L
    top = 1
    while top > 0:
        top -= 1
        a, b = lo[top], hi[top]
        h = 0.5 * (b - a)
        qx, qy = arc_point(px, py, th, kappa, a + h)
        f = _depth(qx, qy, ellipses, consts, out_idx, na, margin)
        if f < 0.0:
            return min(best, f)  # a point of the arc within the margin
        if f >= 2.0 * h or h <= MIN_PIECE or top >= 62 or f - h >= best:
            best = min(best, f - h)
            continue
        lo[top], hi[top] = a, a + h
        lo[top + 1], hi[top + 1] = a + h, b
        top += 2
    return best


# inlined (``kernel``): called for every held step and hold with the scene's arrays
@kernel(inline=True)
def arc_clearance(
    px: float, py: float, th: float, kappa: float, L: float, t0: float, t1: float,
    margin: float, circles: Array, capsules: Array, ellipses: Array, consts: Array,
    timed: Array, best: float = math.inf,
) -> float:  # fmt: skip
    """The least of ``best`` and the clearance (m) of the arc flown during ``[t0, t1]`` (s from
    now) from every barrier, less ``margin`` (module docstring); ``best`` itself with none.
    Stops early once negative."""
    # A barrier whose distance from the start, less L, leaves best as it is, is not solved:
    # every point of the arc is within L of the start. The disc nearest the start goes first.
    nc = circles.shape[0]
    first, low = 0, math.inf
    for j in range(nc):
        d = _far(circles[j, 0], circles[j, 1], px, py) - circles[j, 2]
        if d < low:
            first, low = j, d
    # A curved arc lies on its circle (O, R): no nearer to a disc than that circle (with
    # point_arc's rounding guard; O is computed when first needed).
    curved = abs(kappa) * L * L / 8.0 >= STRAIGHT
    ox = oy = R = 0.0
    for i in range(nc):
        j = (first + i) % nc
        c = circles[j]
        if _far(c[0], c[1], px, py) - L - c[2] - margin >= best:
            continue
        if curved and best < math.inf:
            if R == 0.0:
                R = 1.0 / abs(kappa)
                ox, oy = _centre(px, py, th, kappa)
            if abs(_far(c[0], c[1], ox, oy) - R) - 1e-15 * R - c[2] - margin >= best:
                continue
        best = min(best, point_arc(c[0], c[1], px, py, th, kappa, L) - c[2] - margin)
    for j in range(capsules.shape[0]):
        c = capsules[j]
        if _point_segment(px, py, c[0], c[1], c[2], c[3]) - L - c[4] - margin >= best:
            continue
        d = segment_arc(c[0], c[1], c[2], c[3], px, py, th, kappa, L)
        best = min(best, d - c[4] - margin)
    for j in range(timed.shape[0]):
        c = timed[j]
        f_lo, f_hi = segment_range(c[5], c[6], c[7], t0, t1)
        sx, sy = c[2] - c[0], c[3] - c[1]
        ax, ay = c[0] + f_lo * sx, c[1] + f_lo * sy
        bx, by = c[0] + f_hi * sx, c[1] + f_hi * sy
        if _point_segment(px, py, ax, ay, bx, by) - L - c[4] - margin >= best:
            continue
        best = min(best, segment_arc(ax, ay, bx, by, px, py, th, kappa, L) - c[4] - margin)
    if best < 0.0 or ellipses.shape[0] == 0:
        return best
    return _ellipses_arc(px, py, th, kappa, L, margin, ellipses, consts, best)

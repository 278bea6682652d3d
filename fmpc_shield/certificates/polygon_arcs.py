"""Compiled clearance of a constant-curvature arc from convex polygons, and from a whole scene.

The arc (``arcs`` module docstring: ``kappa``, length ``L`` from the pose ``(p, theta)``,
flown during ``[t0, t1]``) against the polygon rows of ``polygon_rows``, exact
(``docs/design/safety.md``, "Polygons"):

* keep-out ``Q`` (a ``ConvexPolygon``; a moving one by what it occupies during ``[t0, t1]``,
  ``P + [f_lo S, f_hi S]``, ``segment_range``): the least ``arcs.segment_arc`` over the boundary
  superset of ``Q`` is the distance ``d`` from the arc to ``Q``'s boundary. ``d > 0``: the arc
  is wholly outside ``Q`` (clearance ``d - margin``) or wholly inside (``-d - margin``), which
  its first point tells (``swept_in``); ``d <= 0``: it meets the boundary, ``-margin - MET``;
* keep-in ``K = {n_i . p <= c_i}``: the least depth ``min_i (c_i - n_i . p)`` over the arc, less
  the margin. Along the arc ``n_i . p`` is ``n_i . O + R cos(phi - psi_i)`` (``O`` the arc's
  centre, ``psi_i`` the direction of ``n_i``), so its largest value is at an end or, when the
  direction ``psi_i`` lies in the swept angles, at the point ``O + R n_i`` (where the tangent
  is perpendicular to ``n_i``), ``R (1 - cos alpha_i)`` above the first point's (``alpha_i``
  the angle from the direction of the first point to ``n_i``: computed as ``R (n x u)^2 / (1 +
  n . u)``, free of cancellation). A nearly straight arc (``arcs.STRAIGHT``) is its chord, less
  the sagitta.

Negative values certify nothing and stop the loops; positive ones are exact (a nearly
straight arc's: a lower bound within twice its sagitta). ``arc_scene_clearance`` is the arc's
clearance from every barrier of a scene: ``arcs.arc_clearance``'s kinds, then the polygons.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.barriers.timed import segment_range
from fmpc_shield.certificates.arcs import STRAIGHT, arc_clearance, arc_point, segment_arc
from fmpc_shield.certificates.polygon_rows import (
    KEEP_IN,
    MET,
    MOVING,
    boundary_segment,
    segment_count,
    swept_in,
)

__all__ = ["arc_scene_clearance", "keep_in_arc", "polygon_arc", "polygons_arc"]

Array = NDArray[np.float64]

_TWO_PI = 2.0 * math.pi


@kernel
def polygon_arc(
    px: float, py: float, th: float, kappa: float, L: float, margin: float, verts: Array,
    off: int, count: int, ax: float, ay: float, sx: float, sy: float,
) -> float:  # fmt: skip
    """Clearance of the arc from the keep-out ``P + [a, a + s]`` (``P`` the vertices
    ``verts[off:off + count]``; module docstring): its signed distance less ``margin``, exact
    when positive."""
    d = math.inf
    for k in range(segment_count(count, sx, sy)):
        x0, y0, x1, y1 = boundary_segment(verts, off, count, k, ax, ay, sx, sy)
        d = min(d, segment_arc(x0, y0, x1, y1, px, py, th, kappa, L))
        if d <= 0.0:
            return -margin - MET  # the arc meets (or, nearly straight, may meet) the boundary
    if swept_in(px, py, verts, off, count, ax, ay, sx, sy):
        return -d - margin  # wholly inside
    return d - margin


@kernel
def keep_in_arc(
    px: float, py: float, th: float, kappa: float, L: float, margin: float, verts: Array,
    off: int, count: int,
) -> float:  # fmt: skip
    """The least depth of the arc in the keep-in polygon ``verts[off:off + count]``, less
    ``margin`` (module docstring)."""
    ex, ey = arc_point(px, py, th, kappa, L)
    sag = abs(kappa) * L * L / 8.0
    straight = sag < STRAIGHT
    sgn = 1.0 if kappa > 0.0 else -1.0
    ux, uy = sgn * math.sin(th), -sgn * math.cos(th)  # from the arc's centre to p
    phi0 = math.atan2(uy, ux)
    sweep = abs(kappa) * L
    R = 1.0 / abs(kappa) if not straight else 0.0
    low = math.inf
    for i in range(count):
        nx, ny, c = verts[off + i, 2], verts[off + i, 3], verts[off + i, 4]
        dp = c - nx * px - ny * py
        least = min(dp, c - nx * ex - ny * ey)
        if straight:
            least -= sag  # the chord's ends, less the sagitta
        elif sweep >= _TWO_PI or ((math.atan2(ny, nx) - phi0) * sgn) % _TWO_PI <= sweep:
            dot = nx * ux + ny * uy
            norm = math.hypot(nx, ny)
            if dot > 0.0:
                cross = nx * uy - ny * ux
                rise = R * (cross * cross) / (norm + dot)  # R (|n| - n . u), no cancellation
            else:
                rise = R * (norm - dot)
            least = min(least, dp - rise)
        low = min(low, least)
    return low - margin


@kernel
def polygons_arc(
    px: float, py: float, th: float, kappa: float, L: float, t0: float, t1: float,
    margin: float, verts: Array, polys: Array, best: float,
) -> float:  # fmt: skip
    """The least of ``best`` and the arc's clearance from every polygon row (module
    docstring), a moving one by what it occupies during ``[t0, t1]``; a keep-out whose disc
    bound (the capsule of its disc along ``[a, b]``) cannot lower the least is skipped. Stops
    once negative."""
    for j in range(polys.shape[0]):
        if best < 0.0:
            return best
        row = polys[j]
        off, count = int(row[0]), int(row[1])
        if row[2] == KEEP_IN:
            best = min(best, keep_in_arc(px, py, th, kappa, L, margin, verts, off, count))
            continue
        f_lo, f_hi = 0.0, 0.0
        if row[2] == MOVING:
            f_lo, f_hi = segment_range(row[5], row[6], row[7], t0, t1)
        ax, ay = f_lo * row[3], f_lo * row[4]
        bx, by = f_hi * row[3], f_hi * row[4]
        cx, cy = row[8], row[9]
        bound = segment_arc(cx + ax, cy + ay, cx + bx, cy + by, px, py, th, kappa, L)
        if bound - row[10] - margin >= best:
            continue
        v = polygon_arc(px, py, th, kappa, L, margin, verts, off, count, ax, ay, bx - ax, by - ay)
        best = min(best, v)
    return best


# inlined (``kernel``): called for every held step and hold with the scene's arrays
@kernel(inline=True)
def arc_scene_clearance(
    px: float, py: float, th: float, kappa: float, L: float, t0: float, t1: float,
    margin: float, circles: Array, capsules: Array, ellipses: Array, consts: Array,
    timed: Array, verts: Array, polys: Array, best: float = math.inf,
) -> float:  # fmt: skip
    """The least of ``best`` and the clearance (m) of the arc flown during ``[t0, t1]`` from
    every barrier of the scene, less ``margin``: ``arcs.arc_clearance`` (discs, capsules, timed
    capsules, ellipses), then the polygons; ``best`` itself with none. Stops early once
    negative."""
    best = arc_clearance(px, py, th, kappa, L, t0, t1, margin, circles, capsules, ellipses,
                         consts, timed, best)  # fmt: skip
    if best < 0.0 or polys.shape[0] == 0:
        return best
    return polygons_arc(px, py, th, kappa, L, t0, t1, margin, verts, polys, best)

"""The exact clearance of a car's arc from a convex polygon, keep-out or keep-in (compiled).

The car's path over one step is the arc ``p(sigma)``, ``sigma`` in ``[0, L]``, of curvature
``kappa`` tangent to the heading ``theta_0`` at ``p_0`` (a segment when ``kappa = 0``;
``fmpc_shield.envs.car.path.StepArc``): ``p(sigma) = p_0 + sigma sinc(kappa sigma / 2)
(cos, sin)(theta_0 + kappa sigma / 2)``, its heading ``psi(sigma) = theta_0 + kappa sigma``.
A polygon is the intersection of the half-planes ``n_i . p <= c_i``
(``fmpc_shield.barriers.ConvexPolygon``). Both clearances below are the least of the barrier's
``h`` over the arc, found exactly: the least of ``h`` at a finite set of *candidate* points of
the arc that is sure to hold a minimiser. Every candidate is a point of the arc, so the least
over them is never below the true minimum, and a minimiser among them makes it equal (up to
the rounding of a few operations).

**Keep-out** (``arc_polygon_clearance``; ``h`` the signed distance: ``dist(p, P)`` outside,
``max_i (n_i . p - c_i)`` inside). Along the arc each ``g_i(sigma) = n_i . p(sigma) - c_i`` is
a sinusoid (a line when ``kappa = 0``), stationary only where the heading is parallel to edge
``i``. Inside, ``h = max_i g_i`` is least at an end of the arc, at a stationary point of one
``g_i``, or where two tie, ``(n_i - n_j) . p = c_i - c_j``. Outside, the distance is least at
an end, where the arc passes nearest a vertex (its normal through the vertex: ``nearest_to``'s
candidates, ``sigma = (phi* + 2 pi k) / kappa``) or where it runs parallel to an edge (nearest
the edge's interior). The candidates are those of both cases: the arc's ends, per vertex its
nearest points, per edge the points parallel to it, per pair of edges the arc's crossings of
their tie line.

**Keep-in** (``arc_keep_in_clearance``; ``h = min_i (c_i - n_i . p)``): ``min_sigma h =
min_i (c_i - max_sigma n_i . p(sigma))``, and each ``n_i . p`` is greatest at an end or where
the heading is parallel to edge ``i``: those are the candidates.

**Crossing a line** ``a . p = b``: in the car's frame at ``p_0`` (``a'``, ``b' = b - a . p_0``)
the arc is ``(sin psi, 1 - cos psi) / kappa`` with ``psi = kappa sigma``, so ``a'_x sin psi +
a'_y (1 - cos psi) = kappa b'``; with ``t = tan(psi / 2)`` it is the quadratic ``(2 a'_y -
kappa b') t^2 + 2 a'_x t - kappa b' = 0``, solved without cancellation (the root near 0 as
``C / q``), so a nearly straight arc gives ``sigma`` to full precision; ``psi = pi`` (``t``
infinite) is a root when the ``t^2`` coefficient vanishes. A segment solves ``a'_x sigma = b'``.
Roots repeat every turn, ``2 pi / |kappa|`` in ``sigma``.
"""

from __future__ import annotations

import math

from numpy.typing import NDArray

from fmpc_shield._jit import kernel

__all__ = ["arc_keep_in_clearance", "arc_polygon_clearance"]

Array = NDArray

_TAU = 2.0 * math.pi


@kernel
def _point(x0: float, y0: float, heading: float, kappa: float, sigma: float) -> tuple:
    """``p(sigma)`` (``StepArc.points``' formula)."""
    half = 0.5 * kappa * sigma
    chord = sigma * (math.sin(half) / half if half != 0.0 else 1.0)
    return x0 + chord * math.cos(heading + half), y0 + chord * math.sin(heading + half)


@kernel
def _polygon_h(px: float, py: float, V: Array, N: Array, C: Array, keep_in: bool) -> float:
    """The keep-out polygon's ``h`` at ``p`` (``ConvexPolygon.h``), or the keep-in's."""
    m = V.shape[0]
    if keep_in:
        out = math.inf
        for i in range(m):
            out = min(out, C[i] - (N[i, 0] * px + N[i, 1] * py))
        return out
    excess = -math.inf
    for i in range(m):
        excess = max(excess, N[i, 0] * px + N[i, 1] * py - C[i])
    if excess <= 0.0:
        return excess
    dist = math.inf
    for i in range(m):
        ax, ay = V[i, 0], V[i, 1]
        ex, ey = V[(i + 1) % m, 0] - ax, V[(i + 1) % m, 1] - ay
        t = min(max(((px - ax) * ex + (py - ay) * ey) / (ex * ex + ey * ey), 0.0), 1.0)
        dist = min(dist, math.hypot(px - ax - t * ex, py - ay - t * ey))
    return dist


@kernel
def _at(
    best: float, sigma: float, arc: Array, V: Array, N: Array, C: Array, keep_in: bool
) -> float:
    """``min(best, h(p(sigma)))`` for ``sigma`` in ``[0, L]`` (``arc = (x0, y0, heading,
    kappa, L)``), else ``best``."""
    if not 0.0 <= sigma <= arc[4]:
        return best
    px, py = _point(arc[0], arc[1], arc[2], arc[3], sigma)
    return min(best, _polygon_h(px, py, V, N, C, keep_in))


@kernel
def _turns(
    best: float, psi: float, period: float, arc: Array, V: Array, N: Array, C: Array,
    keep_in: bool,
) -> float:  # fmt: skip
    """``_at`` over every ``sigma >= 0`` where the heading is ``theta_0 + psi`` modulo
    ``period`` (rad; ``pi`` for a direction, ``2 pi`` for a point of the circle)."""
    kappa, length = arc[3], arc[4]
    if kappa == 0.0:
        return best
    step = period / abs(kappa)
    sigma = psi / kappa
    sigma -= step * math.floor(sigma / step)  # the first turn's, in [0, step)
    while sigma <= length:
        best = _at(best, sigma, arc, V, N, C, keep_in)
        sigma += step
    return best


@kernel
def _crossings(
    best: float, ax: float, ay: float, b: float, arc: Array, V: Array, N: Array, C: Array
) -> float:
    """``_at`` at the arc's crossings of the line ``a . p = b`` (module docstring)."""
    x0, y0, heading, kappa = arc[0], arc[1], arc[2], arc[3]
    c, s = math.cos(heading), math.sin(heading)
    u, w = ax * c + ay * s, ay * c - ax * s  # a in the car's frame
    rhs = b - (ax * x0 + ay * y0)
    if kappa == 0.0:
        return _at(best, rhs / u, arc, V, N, C, False) if u != 0.0 else best
    qa, qb, qc = 2.0 * w - kappa * rhs, 2.0 * u, -kappa * rhs
    if qa == 0.0:
        best = _turns(best, math.pi, _TAU, arc, V, N, C, False)
        if qb != 0.0:
            best = _turns(best, 2.0 * math.atan(-qc / qb), _TAU, arc, V, N, C, False)
        return best
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0.0:
        return best
    q = -0.5 * (qb + math.copysign(math.sqrt(disc), qb))
    best = _turns(best, 2.0 * math.atan(q / qa), _TAU, arc, V, N, C, False)
    if q != 0.0:
        best = _turns(best, 2.0 * math.atan(qc / q), _TAU, arc, V, N, C, False)
    return best


@kernel
def _parallels(best: float, arc: Array, V: Array, N: Array, C: Array, keep_in: bool) -> float:
    """``_at`` at the ends of the arc and wherever its heading is parallel to an edge."""
    best = _at(best, 0.0, arc, V, N, C, keep_in)
    best = _at(best, arc[4], arc, V, N, C, keep_in)
    for i in range(N.shape[0]):  # edge i runs along (-n_y, n_x)
        best = _turns(best, math.atan2(N[i, 0], -N[i, 1]) - arc[2], math.pi, arc, V, N, C, keep_in)
    return best


@kernel
def arc_polygon_clearance(arc: Array, V: Array, N: Array, C: Array) -> float:
    """The least signed distance (m) over the arc ``arc = (x0, y0, theta_0, kappa, L)`` to the
    keep-out convex polygon of counter-clockwise vertices ``V (m, 2)`` and half-planes ``N
    (m, 2)``, ``C (m,)``: ``min_sigma h(p(sigma))``, negative iff the arc enters it (module
    docstring)."""
    best = _parallels(math.inf, arc, V, N, C, False)
    x0, y0, heading, kappa, length = arc[0], arc[1], arc[2], arc[3], arc[4]
    c, s = math.cos(heading), math.sin(heading)
    for i in range(V.shape[0]):  # the arc's nearest points to each vertex
        rx, ry = V[i, 0] - x0, V[i, 1] - y0
        cx, cy = rx * c + ry * s, ry * c - rx * s
        best = _at(best, min(max(cx, 0.0), length), arc, V, N, C, False)
        if kappa != 0.0:
            phi = math.atan2(kappa * cx, 1.0 - kappa * cy)
            for k in (-1.0, 0.0, 1.0):
                sigma = min(max((phi + _TAU * k) / kappa, 0.0), length)
                best = _at(best, sigma, arc, V, N, C, False)
    m = N.shape[0]
    for i in range(m):  # where two edges' excesses tie
        for j in range(i + 1, m):
            ax, ay = N[i, 0] - N[j, 0], N[i, 1] - N[j, 1]
            best = _crossings(best, ax, ay, C[i] - C[j], arc, V, N, C)
    return best


@kernel
def arc_keep_in_clearance(arc: Array, V: Array, N: Array, C: Array) -> float:
    """The least of the keep-in polygon's ``h = min_i (c_i - n_i . p)`` over the arc (as
    ``arc_polygon_clearance``): negative iff the arc leaves the polygon."""
    return _parallels(math.inf, arc, V, N, C, True)

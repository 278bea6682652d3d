"""Eq. 9 for polyhedral keep-outs (``ConvexPolygon`` in 2-D, ``Box`` in 3-D), as compiled kernels.

A polygon or a box constrains only the position ``p = z[:dp]`` (``dp = 2`` or ``3``). As for the
quadratic kinds (``fmpc_shield.safe_set.quadratic_contacts``), minimising ``(z - d)^T Q (z - d)``
over the other coordinates first (``w = d_w - K (p - d_p)``, ``K = Q_ww^{-1} Q_wp``) leaves

    min (p - d_p)^T S (p - d_p)   over the region P,

with the Schur complement ``S = Q_pp - Q_pw Q_ww^{-1} Q_wp``, and ``Q (z* - d) = [S (p* - d_p),
0]``. For ``d`` outside the convex ``P`` the minimiser (the ``S``-projection of ``d_p``) lies on
its boundary, and it is found exactly by enumerating the faces of the boundary:

* polygon: on each edge the one-dimensional quadratic is minimised in closed form and clamped
  to the edge (a clamped end is a vertex); the smallest over the edges is the projection;
* box, in its frame ``q = R^T (p - c)`` (``|q_i| <= h_i``, metric ``S_q = R^T S R``): on each of
  the 6 faces the minimiser over the face's plane (a 2x2 solve), kept when it lies in the face;
  on each of the 12 edges the minimiser over the edge's line clamped to the edge (its ends are
  the 8 vertices). Each candidate is a point of the box; the projection lies in the relative
  interior of one face, edge or vertex, where it minimises over that piece's affine hull (its
  KKT conditions), so it is a candidate: the smallest candidate is the projection.

The row is the supporting plane of ``P`` at the contact ``p*`` with normal ``-u``, where
``u = S (d_p - p*)`` (``a = 2 Q (z* - d)`` normalised, eq. 9) belongs to the normal cone of ``P``
at ``p*`` (the KKT condition of the projection). So that rounding can never tilt a row into
the region, ``u`` is taken from the active piece itself: on an edge of a polygon (a face of a
box) it is that edge's unit outward normal exactly and ``b`` its offset; at a vertex of a
polygon (an edge or vertex of a box) ``S (d_p - p*)`` is clipped into the normal cone (the
cone of the two edge normals; in the box frame, the orthant of the active axes' signs), and
``b = -u^T p*`` is the support value of ``P`` (``-(u^T c + sum_i |u_i| h_i)`` for a box). Every
point of ``P`` then satisfies ``a^T p >= b``: the whole region violates the row, and
``b - a^T d = u^T (d_p - p*) > 0``.

``lam = 2 |S (p* - d_p)|`` is the multiplier of eq. 9 with the unit normal-cone element ``u``
for the gradient of the signed distance ``h`` at the contact: ``2 Q (z* - d) + lam [u, 0] = 0``.
For ``d`` within ``ON_BOUNDARY`` of the boundary the contact is ``d`` itself (``lam = 0``) and
the row is the face of ``d``'s largest excess ``n_i^T d_p - c_i``. A row that fails to separate
``d`` (only possible within rounding of the boundary) is replaced by that face too, flagged as
a fallback (valid: every face's half-plane supports ``P``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.safe_set.quadratic_contacts import _schur

__all__ = ["ON_BOUNDARY", "box_contacts", "box_excess", "polygon_contacts", "polygon_excess"]

Array = NDArray[np.float64]

#: ``d`` counts as on a region's boundary when its largest excess is at most this (m).
ON_BOUNDARY = 1e-10


@kernel
def polygon_excess(d: Array, normals: Array, offsets: Array, starts: NDArray[np.int64]) -> Array:
    """``max_i (n_i . d[:2] - c_i)`` of each polygon (``> 0`` outside, ``h`` inside); polygon
    ``j``'s edges are rows ``starts[j]:starts[j + 1]`` of ``normals (M, 2)``, ``offsets (M,)``."""
    k = starts.size - 1
    out = np.empty(k)
    for j in range(k):
        best = -math.inf
        for i in range(starts[j], starts[j + 1]):
            best = max(best, normals[i, 0] * d[0] + normals[i, 1] * d[1] - offsets[i])
        out[j] = best
    return out


@kernel
def box_excess(d: Array, centers: Array, R: Array, half: Array) -> Array:
    """``max_i (|q_i| - h_i)`` of each box, ``q = R_j^T (d[:3] - c_j)`` (``> 0`` outside, ``h``
    inside); ``centers (k, 3)``, ``R (k, 3, 3)`` (columns: the axes), ``half (k, 3)``."""
    k = centers.shape[0]
    out = np.empty(k)
    for j in range(k):
        best = -math.inf
        for i in range(3):
            q = 0.0
            for a in range(3):
                q += R[j, a, i] * (d[a] - centers[j, a])
            best = max(best, abs(q) - half[j, i])
        out[j] = best
    return out


@kernel
def _complete(
    d: Array, S: Array, K: Array, coupled: bool, p: Array, u: Array, z_row: Array, a_row: Array
) -> float:
    """Write ``z* = [p*, d_w - K (p* - d_p)]`` and ``a = [-u, 0]`` for the contact ``p`` with
    unit outward normal ``u``; returns ``lam = 2 |S (p* - d_p)|``."""
    dp = p.size
    n = d.size
    for i in range(dp):
        z_row[i] = p[i]
        a_row[i] = -u[i]
    for i in range(dp, n):
        z_row[i] = d[i]
    if coupled:
        for i in range(n - dp):
            acc = 0.0
            for c in range(dp):
                acc += K[i, c] * (p[c] - d[c])
            z_row[dp + i] -= acc
    norm2 = 0.0
    for i in range(dp):
        acc = 0.0
        for c in range(dp):
            acc += S[i, c] * (p[c] - d[c])
        norm2 += acc * acc
    return 2.0 * math.sqrt(norm2)


@kernel
def polygon_contacts(
    d: Array, Q: Array, vertices: Array, normals: Array, offsets: Array, starts: NDArray[np.int64]
) -> tuple[Array, Array, Array, Array, NDArray[np.bool_], int, float]:
    """Eq. 9 for ``k`` convex polygons at once (module docstring).

    Args:
        d: ``(n,)``, ``n >= 2``; Q: ``(n, n)`` symmetric positive definite; vertices ``(M, 2)``
            counter-clockwise per polygon, normals ``(M, 2)`` unit outward (edge ``i`` from
            vertex ``i`` to the next), offsets ``(M,)``; polygon ``j`` is rows
            ``starts[j]:starts[j + 1]``.

    Returns:
        ``(z_star (k, n), lam (k,), A (k, n) unit rows, b (k,), fallback (k,), inside, h)``:
        ``inside`` the first polygon with ``d`` inside it (``-1`` if none; the other outputs
        are then meaningless) and ``h`` its ``max_i (n_i . d_p - c_i) < 0``.
    """
    n = d.size
    k = starts.size - 1
    excess = polygon_excess(d, normals, offsets, starts)
    for j in range(k):
        if excess[j] < 0.0:
            return (np.empty((0, n)), np.empty(0), np.empty((0, n)), np.empty(0),
                    np.empty(0, dtype=np.bool_), j, excess[j])  # fmt: skip
    S, K, coupled = _schur(Q, 2)
    z_star = np.empty((k, n))
    lam = np.zeros(k)
    A = np.zeros((k, n))
    b = np.empty(k)
    fallback = np.zeros(k, dtype=np.bool_)
    p = np.empty(2)
    u = np.empty(2)
    for j in range(k):
        lo, hi = starts[j], starts[j + 1]
        worst, w_ex = lo, -math.inf  # the edge of the largest excess
        for i in range(lo, hi):
            e_i = normals[i, 0] * d[0] + normals[i, 1] * d[1] - offsets[i]
            if e_i > w_ex:
                worst, w_ex = i, e_i
        on_boundary = w_ex <= ON_BOUNDARY
        sep = 0.0
        if not on_boundary:
            best, best_i, best_t = math.inf, lo, 0.0
            for i in range(lo, hi):
                i1 = i + 1 if i + 1 < hi else lo
                ex, ey = vertices[i1, 0] - vertices[i, 0], vertices[i1, 1] - vertices[i, 1]
                sx, sy = S[0, 0] * ex + S[0, 1] * ey, S[1, 0] * ex + S[1, 1] * ey
                rx, ry = d[0] - vertices[i, 0], d[1] - vertices[i, 1]
                t = min(max((rx * sx + ry * sy) / (ex * sx + ey * sy), 0.0), 1.0)
                wx, wy = t * ex - rx, t * ey - ry  # p - d_p
                dist2 = wx * (S[0, 0] * wx + S[0, 1] * wy) + wy * (S[1, 0] * wx + S[1, 1] * wy)
                if dist2 < best:
                    best, best_i, best_t = dist2, i, t
            i = best_i
            i1 = i + 1 if i + 1 < hi else lo
            if 0.0 < best_t < 1.0:  # inside an edge: its normal, exactly
                p[0] = vertices[i, 0] + best_t * (vertices[i1, 0] - vertices[i, 0])
                p[1] = vertices[i, 1] + best_t * (vertices[i1, 1] - vertices[i, 1])
                u[0], u[1] = normals[i, 0], normals[i, 1]
                b_j = -offsets[i]
            else:  # a vertex v: S (d_p - v) clipped into the cone of its edges' normals
                v = i if best_t == 0.0 else i1
                prev = v - 1 if v > lo else hi - 1
                p[0], p[1] = vertices[v, 0], vertices[v, 1]
                gx, gy = d[0] - p[0], d[1] - p[1]
                ux, uy = S[0, 0] * gx + S[0, 1] * gy, S[1, 0] * gx + S[1, 1] * gy
                n1x, n1y, n2x, n2y = (
                    normals[prev, 0],
                    normals[prev, 1],
                    normals[v, 0],
                    normals[v, 1],
                )
                left = n1x * uy - n1y * ux < 0.0  # clockwise of n1: outside the cone
                right = ux * n2y - uy * n2x < 0.0  # counter-clockwise of n2
                if left and right:
                    ux, uy = n1x + n2x, n1y + n2y
                elif left:
                    ux, uy = n1x, n1y
                elif right:
                    ux, uy = n2x, n2y
                norm = math.sqrt(ux * ux + uy * uy)
                u[0], u[1] = ux / norm, uy / norm
                b_j = -(u[0] * p[0] + u[1] * p[1])
            sep = b_j + u[0] * d[0] + u[1] * d[1]  # b - a^T d with a = -u
        if on_boundary or not sep > 0.0:
            # d on the boundary (z* = d), or a row that does not separate it: the face of the
            # largest excess, which supports P and leaves d on its safe side.
            u[0], u[1] = normals[worst, 0], normals[worst, 1]
            p[0] = d[0] - w_ex * u[0]
            p[1] = d[1] - w_ex * u[1]
            b_j = -offsets[worst]
            fallback[j] = not on_boundary
        lam[j] = _complete(d, S, K, coupled, p, u, z_star[j], A[j])
        if on_boundary:
            lam[j] = 0.0
        elif fallback[j]:
            lam[j] = np.nan
        b[j] = b_j
    return z_star, lam, A, b, fallback, -1, 0.0


@kernel
def _quad3(Sq: Array, q: Array, dq: Array) -> float:
    """``(q - dq)^T Sq (q - dq)``."""
    acc = 0.0
    for a in range(3):
        for c in range(3):
            acc += (q[a] - dq[a]) * Sq[a, c] * (q[c] - dq[c])
    return acc


@kernel
def _box_projection(Sq: Array, dq: Array, h: Array, best_q: Array, sign: Array) -> None:
    """The ``Sq``-projection ``best_q`` of ``dq`` (outside) onto the box ``|q_i| <= h_i``, and
    ``sign[i]`` = +-1 on the axes it is at a face of (0 elsewhere): the smallest of the face
    and edge candidates (module docstring); a face wins a tie."""
    best = math.inf
    q = np.empty(3)
    for i in range(3):  # faces q_i = s h_i: minimise over (q_j, q_l), a 2x2 solve
        jj, ll = (i + 1) % 3, (i + 2) % 3
        a11, a12, a22 = Sq[jj, jj], Sq[jj, ll], Sq[ll, ll]
        det = a11 * a22 - a12 * a12
        for s in (-1.0, 1.0):
            di = s * h[i] - dq[i]
            r1, r2 = -Sq[jj, i] * di, -Sq[ll, i] * di
            q[i] = s * h[i]
            q[jj] = dq[jj] + (a22 * r1 - a12 * r2) / det
            q[ll] = dq[ll] + (a11 * r2 - a12 * r1) / det
            if abs(q[jj]) <= h[jj] and abs(q[ll]) <= h[ll]:
                val = _quad3(Sq, q, dq)
                if val < best:
                    best = val
                    best_q[:] = q
                    sign[:] = 0.0
                    sign[i] = s
    for ll in range(3):  # edges along axis l: minimise over q_l, clamped (the ends: vertices)
        i, jj = (ll + 1) % 3, (ll + 2) % 3
        for si in (-1.0, 1.0):
            for sj in (-1.0, 1.0):
                q[i], q[jj] = si * h[i], sj * h[jj]
                pull = Sq[ll, i] * (q[i] - dq[i]) + Sq[ll, jj] * (q[jj] - dq[jj])
                free = dq[ll] - pull / Sq[ll, ll]
                q[ll] = min(max(free, -h[ll]), h[ll])
                val = _quad3(Sq, q, dq)
                if val < best:
                    best = val
                    best_q[:] = q
                    sign[:] = 0.0
                    sign[i], sign[jj] = si, sj
                    if free >= h[ll]:
                        sign[ll] = 1.0
                    elif free <= -h[ll]:
                        sign[ll] = -1.0


@kernel
def box_contacts(
    d: Array, Q: Array, centers: Array, R: Array, half: Array
) -> tuple[Array, Array, Array, Array, NDArray[np.bool_], int, float]:
    """Eq. 9 for ``k`` boxes at once (module docstring): ``centers (k, 3)``, ``R (k, 3, 3)``
    rotations (columns: the box axes), ``half (k, 3)`` half sides; ``d (n,)``, ``n >= 3``, ``Q``
    ``(n, n)`` symmetric positive definite. Returns as ``polygon_contacts`` (``h``: the first
    box with ``d`` inside, its ``max_i (|q_i| - h_i) < 0``)."""
    n = d.size
    k = centers.shape[0]
    excess = box_excess(d, centers, R, half)
    for j in range(k):
        if excess[j] < 0.0:
            return (np.empty((0, n)), np.empty(0), np.empty((0, n)), np.empty(0),
                    np.empty(0, dtype=np.bool_), j, excess[j])  # fmt: skip
    S, K, coupled = _schur(Q, 3)
    z_star = np.empty((k, n))
    lam = np.zeros(k)
    A = np.zeros((k, n))
    b = np.empty(k)
    fallback = np.zeros(k, dtype=np.bool_)
    dq = np.empty(3)
    Sq = np.empty((3, 3))
    SR = np.empty((3, 3))
    q = np.empty(3)
    sign = np.empty(3)
    uq = np.empty(3)
    u = np.empty(3)
    p = np.empty(3)
    for j in range(k):
        h = half[j]
        for i in range(3):
            acc = 0.0
            for a in range(3):
                acc += R[j, a, i] * (d[a] - centers[j, a])
            dq[i] = acc
        worst, w_ex = 0, abs(dq[0]) - h[0]  # the face of the largest excess
        for i in range(1, 3):
            if abs(dq[i]) - h[i] > w_ex:
                worst, w_ex = i, abs(dq[i]) - h[i]
        on_boundary = w_ex <= ON_BOUNDARY
        sep = 0.0
        if not on_boundary:
            for a in range(3):  # Sq = R^T S R
                for c in range(3):
                    acc = 0.0
                    for e in range(3):
                        acc += S[a, e] * R[j, e, c]
                    SR[a, c] = acc
            for a in range(3):
                for c in range(3):
                    acc = 0.0
                    for e in range(3):
                        acc += R[j, e, a] * SR[e, c]
                    Sq[a, c] = acc
            _box_projection(Sq, dq, h, q, sign)
            norm2 = 0.0
            for a in range(3):  # Sq (dq - q*), clipped into the normal cone (an orthant)
                acc = 0.0
                for c in range(3):
                    acc += Sq[a, c] * (dq[c] - q[c])
                uq[a] = sign[a] * max(sign[a] * acc, 0.0)
                norm2 += uq[a] * uq[a]
            if norm2 == 0.0:
                for a in range(3):
                    uq[a] = sign[a]
                    norm2 += uq[a] * uq[a]
            support = 0.0
            for a in range(3):
                uq[a] /= math.sqrt(norm2)
                support += abs(uq[a]) * h[a]
            sep = -support
            for a in range(3):
                u_a, p_a = 0.0, centers[j, a]
                for c in range(3):
                    u_a += R[j, a, c] * uq[c]
                    p_a += R[j, a, c] * q[c]
                u[a], p[a] = u_a, p_a
                sep += u_a * (d[a] - centers[j, a])
            b_j = -support
            for a in range(3):
                b_j -= u[a] * centers[j, a]
        if on_boundary or not sep > 0.0:
            # d on the boundary (z* = d), or a row that does not separate it: the face of the
            # largest excess (module docstring).
            s = 1.0 if dq[worst] >= 0.0 else -1.0
            b_j = -h[worst]
            for a in range(3):
                u[a] = s * R[j, a, worst]
                p[a] = d[a] - w_ex * u[a]
                b_j -= u[a] * centers[j, a]
            fallback[j] = not on_boundary
        lam[j] = _complete(d, S, K, coupled, p, u, z_star[j], A[j])
        if on_boundary:
            lam[j] = 0.0
        elif fallback[j]:
            lam[j] = np.nan
        b[j] = b_j
    return z_star, lam, A, b, fallback, -1, 0.0

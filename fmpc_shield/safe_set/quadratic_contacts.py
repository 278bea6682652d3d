"""Eq. 9 for quadratic keep-outs (circles, ellipses, spheres, ellipsoids), as one compiled kernel.

A quadratic keep-out ``h_j = s_j ((p - c_j)^T E_j (p - c_j) - 1)`` reads only the position
``p = z[:d]`` (``d = len(c_j)``: 2 for the car's circles and ellipses, 3 for a quadrotor's
spheres and ellipsoids). Split ``z = [p, w]``. For a fixed ``p`` the best ``w`` is
``d_w - Q_ww^{-1} Q_wp (p - d_p)``, which leaves the problem in the position alone,

    min (p - d_p)^T S (p - d_p)   s.t.  (p - c)^T E (p - c) = 1,

with the Schur complement ``S = Q_pp - Q_pw Q_ww^{-1} Q_wp``; then ``Q (z* - d) = [S (p* - d_p),
0]``: the rows have zero components beyond the position.

Stationarity ``S (p - d_p) + mu E (p - c) = 0`` (``mu = lam s``) gives ``p(mu) - c =
(S + mu E)^{-1} S (d_p - c)``. With ``S = L L^T`` (Cholesky), ``L^{-1} E L^{-T} = U diag(sigma)
U^T`` (Jacobi's method, exact for ``d = 2`` in one rotation), ``T = L^{-T} U`` (so ``T^T S T = I``,
``T^T E T = diag(sigma)``) and ``g = T^{-1} (d_p - c) = U^T L^T (d_p - c)``:

    q(mu) = (p - c)^T E (p - c) = sum_i sigma_i g_i^2 / (1 + mu sigma_i)^2,

strictly decreasing on ``mu >= 0`` from ``q(0) = q0 > 1`` (``d`` outside) to 0, so the minimiser
is its unique positive root of ``q = 1``, bracketed by ``(sqrt(q0) - 1) / sigma_max <= mu* <=
(sqrt(q0) - 1) / sigma_min``. Newton's method runs on ``psi(mu) = 1 - q^{-1/2}`` (convex and
nearly linear: exact in one step for a circle in the ``S`` metric) from the larger of two lower
bounds of the root (the bracket's end and one Newton step from 0; Newton steps from the left
stay left of the root of a convex ``psi``), keeping the bracket and bisecting when a step leaves
it, until ``|q - 1| <= 1e-12`` for every barrier of the batch, or ``max_iter`` steps.

A contact is accepted when it is on the boundary (``|q - 1| <= 1e-9``) and its row separates
``d`` (``a^T d < b``). Otherwise the row is the barrier's tangent at the point where the ray from
its centre through ``d`` meets the boundary, ``p_b = c + e / sqrt(q0)`` (``e = d_p - c``): its
outward normal is ``E e`` and ``(E e)^T (d_p - p_b) = (1 - 1/sqrt(q0)) q0 >= 0``, so it supports
the (convex) barrier and leaves ``d`` on the safe side (valid, more conservative), flagged as a
fallback. For ``d`` on the boundary (``q0 - 1 <= 1e-10``) that tangent plane is the exact limit of
eq. 9 (``z* = d``, ``lam = 0``, not a fallback).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield._vectors import span_norm

__all__ = ["MAX_ITER", "ON_BOUNDARY", "QUAD_TOL", "quadratic_contacts", "quadratic_forms"]

Array = NDArray[np.float64]

#: Newton iteration cap.
MAX_ITER = 50
#: Secular-equation tolerance on ``q = (p - c)^T E (p - c)`` at the contact (``|q - 1|``).
QUAD_TOL = 1e-12
#: ``d`` counts as on a barrier's boundary when ``q(d) - 1`` is below this.
ON_BOUNDARY = 1e-10
#: Jacobi sweeps for the eigensystem (``d = 2`` needs one rotation, ``d = 3`` about four sweeps).
_SWEEPS = 30


@kernel
def quadratic_forms(d: Array, centers: Array, E: Array) -> Array:
    """``q_j = (p - c_j)^T E_j (p - c_j)`` at the position ``p = d[:dp]`` of ``k`` barriers
    (``centers (k, dp)``, ``E (k, dp, dp)``); ``q_j < 1`` inside barrier ``j``."""
    k, dp = centers.shape
    q = np.zeros(k)
    for j in range(k):
        for a in range(dp):
            for c in range(dp):
                q[j] += E[j, a, c] * (d[a] - centers[j, a]) * (d[c] - centers[j, c])
    return q


@kernel
def _cholesky_lower(S: Array) -> Array:
    """``L`` with ``L L^T = S`` (symmetric positive definite, small)."""
    n = S.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        acc = S[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        L[j, j] = math.sqrt(acc)
        for i in range(j + 1, n):
            acc = S[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j]
    return L


@kernel
def _lower_inverse(L: Array) -> Array:
    """``L^{-1}`` of a lower-triangular ``L`` (forward substitution on the identity)."""
    n = L.shape[0]
    inv = np.zeros((n, n))
    for c in range(n):
        for i in range(c, n):
            acc = 1.0 if i == c else 0.0
            for k in range(c, i):
                acc -= L[i, k] * inv[k, c]
            inv[i, c] = acc / L[i, i]
    return inv


@kernel
def _jacobi_eigh(a: Array, U: Array, s_out: Array) -> None:
    """Eigenvalues ``s_out`` and orthonormal eigenvectors ``U`` (columns) of the small
    symmetric ``a`` (overwritten) by cyclic Jacobi rotations (Rutishauser's stable update),
    ``a = U diag(s) U^T``."""
    n = a.shape[0]
    U[:] = 0.0
    for i in range(n):
        U[i, i] = 1.0
    for _ in range(_SWEEPS):
        off = 0.0
        for p in range(n):
            for q in range(p + 1, n):
                off += a[p, q] * a[p, q]
        if off == 0.0:
            break
        for p in range(n):
            for q in range(p + 1, n):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                a[p, p] -= t * apq
                a[q, q] += t * apq
                a[p, q] = 0.0
                a[q, p] = 0.0
                for r in range(n):
                    if r != p and r != q:
                        arp, arq = a[r, p], a[r, q]
                        a[r, p] = c * arp - s * arq
                        a[p, r] = a[r, p]
                        a[r, q] = s * arp + c * arq
                        a[q, r] = a[r, q]
                for r in range(n):
                    urp, urq = U[r, p], U[r, q]
                    U[r, p] = c * urp - s * urq
                    U[r, q] = s * urp + c * urq
    for i in range(n):
        s_out[i] = a[i, i]


@kernel
def _matvec(M: Array, x: Array, out: Array) -> None:
    """``out = M x`` for a small ``M`` (plain loops: no BLAS call for a 2x2 or 3x3)."""
    for i in range(M.shape[0]):
        acc = 0.0
        for j in range(M.shape[1]):
            acc += M[i, j] * x[j]
        out[i] = acc


@kernel
def _rmatvec(M: Array, x: Array, out: Array) -> None:
    """``out = M^T x`` for a small ``M``."""
    for j in range(M.shape[1]):
        acc = 0.0
        for i in range(M.shape[0]):
            acc += M[i, j] * x[i]
        out[j] = acc


@kernel
def _congruence(Li: Array, E: Array, tmp: Array, out: Array) -> None:
    """``out = Li E Li^T``, symmetrised (``tmp``: scratch of the same shape)."""
    n = Li.shape[0]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += Li[i, k] * E[k, j]
            tmp[i, j] = acc
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += tmp[i, k] * Li[j, k]
            out[i, j] = acc
    for i in range(n):
        for j in range(i):
            mean = 0.5 * (out[i, j] + out[j, i])
            out[i, j] = mean
            out[j, i] = mean


@kernel
def _schur(Q: Array, dp: int) -> tuple[Array, Array, bool]:
    """``S = Q_pp - Q_pw K`` and ``K = Q_ww^{-1} Q_wp`` (``(n - dp, dp)``), and whether the
    position is coupled to the rest (``Q_pw != 0``)."""
    n = Q.shape[0]
    coupled = False
    for i in range(dp):
        for j in range(dp, n):
            if Q[i, j] != 0.0:
                coupled = True
    S = Q[:dp, :dp].copy()
    K = np.zeros((n - dp, dp))
    if coupled:
        Lw = _cholesky_lower(Q[dp:, dp:].copy())
        for c in range(dp):  # K[:, c] = Q_ww^{-1} Q_wp[:, c]: forward, then back substitution
            y = np.empty(n - dp)
            for i in range(n - dp):
                acc = Q[dp + i, c]
                for k in range(i):
                    acc -= Lw[i, k] * y[k]
                y[i] = acc / Lw[i, i]
            for i in range(n - dp - 1, -1, -1):
                acc = y[i]
                for k in range(i + 1, n - dp):
                    acc -= Lw[k, i] * K[k, c]
                K[i, c] = acc / Lw[i, i]
        for i in range(dp):
            for j in range(dp):
                acc = 0.0
                for k in range(n - dp):
                    acc += Q[i, dp + k] * K[k, j]
                S[i, j] -= acc
    return S, K, coupled


@kernel
def quadratic_contacts(
    d: Array, Q: Array, centers: Array, E: Array, scale: Array, max_iter: int
) -> tuple[Array, Array, Array, Array, NDArray[np.bool_], int, float]:
    """Eq. 9 for ``k`` quadratic keep-outs at once (module docstring).

    Args:
        d: the centre of the inflation, ``(n,)``; Q: the metric, ``(n, n)`` symmetric
            positive definite; centers ``(k, dp)``, E ``(k, dp, dp)`` symmetric positive
            definite, scale ``(k,)`` positive: the barriers (``dp <= n``); max_iter: Newton's cap.

    Returns:
        ``(z_star (k, n), lam (k,), A (k, n) unit rows, b (k,), fallback (k,), inside, q0)``:
        ``inside`` is the first barrier with ``d`` inside it (``-1`` if none; the other
        outputs are then meaningless) and ``q0`` its ``(d_p - c)^T E (d_p - c)``.
    """
    n = d.size
    k, dp = centers.shape
    S, K, coupled = _schur(Q, dp)
    L = _cholesky_lower(S)
    Li = _lower_inverse(L)
    sig = np.empty((k, dp))
    g = np.empty((k, dp))
    U = np.empty((k, dp, dp))
    q0 = quadratic_forms(d, centers, E)
    e = np.empty((k, dp))
    tmp = np.empty((dp, dp))
    Mj = np.empty((dp, dp))
    le = np.empty(dp)
    for j in range(k):
        for a in range(dp):
            e[j, a] = d[a] - centers[j, a]
        if q0[j] < 1.0:
            return (np.empty((0, n)), np.empty(0), np.empty((0, n)), np.empty(0),
                    np.empty(0, dtype=np.bool_), j, q0[j])  # fmt: skip
        _congruence(Li, E[j], tmp, Mj)
        _jacobi_eigh(Mj, U[j], sig[j])
        _rmatvec(L, e[j], le)  # L^T e, then g = U^T L^T e
        _rmatvec(U[j], le, g[j])
    sq0 = np.empty(k)
    for j in range(k):
        sq0[j] = math.sqrt(q0[j])
    w = np.empty((k, dp))
    lo = np.empty(k)
    hi = np.empty(k)
    mu = np.empty(k)
    for j in range(k):
        s_max, s_min, ws = -math.inf, math.inf, 0.0
        for i in range(dp):
            w[j, i] = sig[j, i] * g[j, i] * g[j, i]
            s_max, s_min = max(s_max, sig[j, i]), min(s_min, sig[j, i])
            ws += w[j, i] * sig[j, i]
        lo[j] = (sq0[j] - 1.0) / s_max
        hi[j] = (sq0[j] - 1.0) / s_min
        mu[j] = max(lo[j], (sq0[j] - 1.0) * q0[j] / ws)
    qq = np.empty(k)
    slope = np.empty(k)
    r = np.empty((k, dp))
    converged = False
    for _ in range(max_iter):
        worst = 0.0
        for j in range(k):
            acc, der = 0.0, 0.0
            for i in range(dp):
                ri = 1.0 / (1.0 + mu[j] * sig[j, i])
                r[j, i] = ri
                ti = w[j, i] * ri * ri
                acc += ti
                der += ti * sig[j, i] * ri
            qq[j] = acc
            slope[j] = der
            worst = max(worst, abs(acc - 1.0))
        if worst <= QUAD_TOL:
            converged = True
            break
        for j in range(k):
            err = qq[j] - 1.0
            if err > 0.0:  # psi(mu) > 0: left of the root
                lo[j] = mu[j]
            elif err < 0.0:
                hi[j] = mu[j]
            # Newton on psi = 1 - q^{-1/2}: mu - psi / psi' = mu - 2 q (sqrt(q) - 1) / q'.
            step = mu[j] + qq[j] * (math.sqrt(qq[j]) - 1.0) / slope[j]
            mu[j] = step if lo[j] <= step <= hi[j] else 0.5 * (lo[j] + hi[j])
    if not converged:
        for j in range(k):
            acc = 0.0
            for i in range(dp):
                ri = 1.0 / (1.0 + mu[j] * sig[j, i])
                r[j, i] = ri
                acc += w[j, i] * ri * ri
            qq[j] = acc

    z_star = np.empty((k, n))
    lam = np.empty(k)
    for j in range(k):
        lam[j] = mu[j] / scale[j]
    A = np.zeros((k, n))
    b = np.empty(k)
    fallback = np.zeros(k, dtype=np.bool_)
    y = np.empty(dp)
    uy = np.empty(dp)
    dpos = np.empty(dp)
    a = np.empty(dp)
    kd = np.empty(n - dp)
    for j in range(k):
        for i in range(dp):
            y[i] = g[j, i] * r[j, i]
        _matvec(U[j], y, uy)
        _rmatvec(Li, uy, dpos)  # p* - c = T y = L^{-T} U y
        for i in range(dp):
            dpos[i] -= e[j, i]  # p* - d_p
        _matvec(S, dpos, a)  # half the position part of 2 Q (z* - d)
        norm = span_norm(a, 0, dp)
        ok = abs(qq[j] - 1.0) <= 1e3 * QUAD_TOL and norm > 0.0
        inv = 1.0 / norm if ok else 1.0
        b_j, a_d = 0.0, 0.0
        for i in range(dp):
            b_j += a[i] * inv * (dpos[i] + d[i])
            a_d += a[i] * inv * d[i]
        ok = ok and b_j - a_d > 0.0  # the row must separate d: a^T d < b
        on_boundary = q0[j] - 1.0 <= ON_BOUNDARY
        if ok and not on_boundary:
            for i in range(dp):
                z_star[j, i] = dpos[i] + d[i]
                A[j, i] = a[i] * inv
            for i in range(dp, n):
                z_star[j, i] = d[i]
            if coupled:
                _matvec(K, dpos, kd)
                for i in range(n - dp):
                    z_star[j, dp + i] -= kd[i]
            b[j] = b_j
            continue
        # the barrier's tangent at p_b = c + e / sqrt(q0) (module docstring)
        _matvec(E[j], e[j], a)  # the outward normal E e
        norm = span_norm(a, 0, dp)
        b_j = 0.0
        for i in range(dp):
            p_b = centers[j, i] + e[j, i] / sq0[j]
            A[j, i] = -a[i] / norm
            b_j += A[j, i] * p_b
            z_star[j, i] = p_b
        b[j] = b_j
        for i in range(dp, n):
            z_star[j, i] = d[i]
        lam[j] = 0.0 if on_boundary else np.nan
        fallback[j] = not on_boundary
    return z_star, lam, A, b, fallback, -1, 0.0

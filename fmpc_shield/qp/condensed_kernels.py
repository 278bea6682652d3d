"""The compiled kernels of the condensed QP (``fmpc_shield.qp.condensed`` has its layout):
``write_step`` writes a step's numbers (the CBF rows, their bounds, the box bounds, the linear
term and FMPC-CBF's diagonal blocks; each CBF row's Toeplitz band by ``band``, as the working
set's rows of ``fmpc_shield.qp.lazy_rows``), ``unit_box`` the box coordinates they are written
in, ``widened_scale`` the scale with a working set's rows, ``check_plan`` and ``unpack_plan``
read an answer back (the largest violation; ``v_k = T w_k`` and the states by the dynamics).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel

__all__ = ["band", "check_plan", "unit_box", "unpack_plan", "widened_scale", "write_step"]

Array = NDArray[np.float64]


@kernel
def band(a: Array, P: Array, T: Array, rev: Array) -> None:
    """``rev = a^T P_q T`` for ``q = 0..N-1`` (``P (N, n, m)``), lag ``q`` at block
    ``N - 1 - q``: the row of step ``k`` is the slice from block ``N - 1 - k`` on."""
    N, n, m = P.shape
    for q in range(N):
        for c in range(m):
            acc = 0.0
            for e in range(m):
                ap = 0.0
                for j in range(n):
                    ap += a[j] * P[q, j, e]
                acc += ap * T[e, c]
            rev[(N - 1 - q) * m + c] = acc


@kernel
def write_step(
    H: Array,
    f: Array,
    blocks: Array,
    diagonal: bool,
    scalar: bool,
    T: Array,
    fv: Array,
    xi_coef: float,
    lo: Array,
    hi: Array,
    xi_max: float,
    A: Array,
    b: Array,
    starts: NDArray[np.int64],
    E_stack: Array,
    M: Array,
    z0: Array,
    alpha: float,
) -> tuple[Array, Array, Array, float]:
    """One step's numbers (the class docstring's layout): ``H``'s diagonal blocks
    ``T^T V_k T`` (when ``diagonal``; only their diagonals when ``scalar``) and ``f`` in place;
    returns the dense CBF rows and the ``upper``, ``lower`` bounds (simple bounds first, then one
    per row) and ``1 + max |bound|`` over the finite bounds."""
    r, n = A.shape
    m = T.shape[0]
    N = fv.size // m
    Nm = N * m
    nv = Nm + 1
    if diagonal:
        for k in range(N):  # (V_k T)^T T = T^T V_k T
            for i in range(m):
                for j in range(m):
                    if scalar and i != j:
                        H[k * m + i, k * m + j] = 0.0
                        continue
                    acc = 0.0
                    for a in range(m):
                        vt = 0.0
                        for c in range(m):
                            vt += blocks[k * m + a, c] * T[c, i]
                        acc += vt * T[a, j]
                    H[k * m + i, k * m + j] = acc
    for k in range(N):
        for j in range(m):
            acc = 0.0
            for i in range(m):
                acc += fv[k * m + i] * T[i, j]
            f[k * m + j] = acc
    f[Nm] = xi_coef
    nc = 0
    for i in range(r):
        nc += N - starts[i]
    rows = np.zeros((nc, nv))
    upper = np.empty(nv + nc)
    lower = np.empty(nv + nc)
    for k in range(N):
        for j in range(m):
            upper[k * m + j] = hi[j]
            lower[k * m + j] = lo[j]
    upper[Nm], lower[Nm] = xi_max, 0.0
    Ez = np.zeros((N, n))  # E_k z_t
    for k in range(N):
        for a in range(n):
            for c in range(n):
                Ez[k, a] += E_stack[k * n + a, c] * z0[c]
    rev = np.empty(N * m)  # a_i^T M_q T at block N - 1 - q: row (i, k) copies rev's tail
    row = 0
    for i in range(r):
        band(A[i], M, T, rev)
        for k in range(starts[i], N):
            # sum_{p<=k} a_i^T M_{k-p} T w_p: the Toeplitz band, zero where p > k (element
            # loops: a slice assignment compiles numba's broadcasting and its error messages)
            for p in range(k + 1):
                for j in range(m):
                    rows[row, p * m + j] = rev[(N - 1 - k + p) * m + j]
            rows[row, Nm] = 1.0
            aez = 0.0
            for a in range(n):
                aez += A[i, a] * Ez[k, a]
            upper[nv + row] = alpha * b[i] - aez
            lower[nv + row] = -math.inf
            row += 1
    big = 0.0
    for i in range(nv):
        big = max(big, abs(upper[i]), abs(lower[i]))
    for i in range(nc):
        big = max(big, abs(upper[nv + i]))
    return rows, upper, lower, 1.0 + big


@kernel
def check_plan(
    x: Array,
    z: Array,
    A: Array,
    b: Array,
    starts: NDArray[np.int64],
    alpha: float,
    upper: Array,
    lower: Array,
) -> float:
    """The largest excess (``>= 0``) at ``x`` of the simple bounds and of the CBF rows, these
    read off the plan's states ``z`` (``unpack_plan``): ``xi - (h_i(z_{k+1}) - (1 - alpha)
    h_i(z_k))`` for row ``i``, ``k >= starts[i]`` (the dense rows' own inequality, by the
    dynamics)."""
    nv = x.size
    worst = 0.0
    for i in range(nv):
        worst = max(worst, x[i] - upper[i], lower[i] - x[i])
    xi = x[nv - 1]
    N = z.shape[0] - 1
    for i in range(A.shape[0]):
        h_prev = b[i]
        for a in range(A.shape[1]):
            h_prev -= A[i, a] * z[starts[i], a]
        for k in range(starts[i], N):
            h_next = b[i]
            for a in range(A.shape[1]):
                h_next -= A[i, a] * z[k + 1, a]
            worst = max(worst, xi - (h_next - (1.0 - alpha) * h_prev))
            h_prev = h_next
    return worst


@kernel
def unpack_plan(x: Array, T: Array, z0: Array, Fd: Array, Gd: Array) -> tuple[Array, Array]:
    """``v_k = T w_k`` and ``z_0 = z_t``, ``z_{k+1} = F_d z_k + G_d v_k`` (eq. 6)."""
    m, n = T.shape[0], z0.size
    N = (x.size - 1) // m
    v = np.zeros((N, m))
    z = np.zeros((N + 1, n))
    for i in range(n):  # element loops: a row assignment compiles numba's broadcasting
        z[0, i] = z0[i]
    for k in range(N):
        for i in range(m):
            for j in range(m):
                v[k, i] += T[i, j] * x[k * m + j]
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += Fd[i, j] * z[k, j]
            for j in range(m):
                acc += Gd[i, j] * v[k, j]
            z[k + 1, i] = acc
    return v, z


@kernel
def unit_box(T: Array, lo: Array, hi: Array) -> tuple[Array, Array, Array]:
    """The box scaled to unit half-widths ``D`` (a side of no width keeps 1): ``T D`` and the
    bounds ``D^-1 lo``, ``D^-1 hi`` (numpy's ``np.where(hi > lo, 0.5 (hi - lo), 1)``, ``T *
    half``, ``lo / half``, ``hi / half``, element for element)."""
    m = lo.size
    TD, lo_d, hi_d = np.empty((m, m)), np.empty(m), np.empty(m)
    for j in range(m):
        half = 0.5 * (hi[j] - lo[j]) if hi[j] > lo[j] else 1.0
        for i in range(m):
            TD[i, j] = T[i, j] * half
        lo_d[j], hi_d[j] = lo[j] / half, hi[j] / half
    return TD, lo_d, hi_d


@kernel
def widened_scale(bounds: Array, start: int, stop: int, scale: float) -> float:
    """``max(scale, 1 + max |bounds[start:stop]|)`` as Python's ``max`` of numpy's (a NaN bound
    leaves ``scale``): the QP's scale once a working set's rows with those bounds are in."""
    big = 0.0
    for i in range(start, stop):  # numpy's max of |bound|: a NaN wins
        v = abs(bounds[i])
        big = v if v > big or v != v else big
    return 1.0 + big if 1.0 + big > scale else scale

"""The condensed QP's constraints imposed as a working set: the rows a dense solver is given.

The condensed form (``fmpc_shield.qp.condensed``) writes one dense row per constraint: CBF row
``i`` at step ``k >= starts[i]`` and state row ``j`` on ``z_{k+1}``. DAQP's time grows with its
rows (setting up its factors costs every row ``n`` flops), while at an optimum only a few of them
bind: on the quadrotor's QPs one or two of its CBF constraints and a few dozen of its state
constraints (the counts and DAQP's times with all rows and with those: ``docs/design/solvers.md``,
"The working set").
``PendingRows`` holds one step's constraints and hands the solver the pairs of a working set
``S``: a first guess, then, solve by solve, every pair the last answer violates
(``scan``), until the answer violates none.

**Exact.** An answer that is optimal with a subset of the constraints and satisfies all of them
is optimal with all of them (the feasible set shrinks, the answer stays in it); a subset that is
infeasible means the whole QP is. The answer is the QP's whatever the guess; the guess only
saves solves. A pair joins ``S`` when an answer exceeds it by more than ``VIOLATION_TOL``
relative to its size, far below the tolerance an answer is held to (``FEASIBILITY_TOL``).

Compiled kernels (``fmpc_shield._jit``) do the work: ``_prepare`` every pair's bound, ``_scan``
the excess of a plan, ``_take`` the dense rows of the pairs taken (the Toeplitz band of each
row computed once); ``_append`` writes them below the QP's rows in its buffers in one call,
``_read`` unpacks an answer, checks it and scans the pending pairs in one.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.models.flat import StateConstraints
from fmpc_shield.qp.condensed_kernels import band, check_plan, unpack_plan, widened_scale
from fmpc_shield.qp.pruning import CBFRows

__all__ = ["GUESS_TOL", "VIOLATION_TOL", "PendingRows"]

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]

#: A pair joins the working set when an answer exceeds it by more than this, relative to
#: ``1 + |b_i| + |a_i^T z_t|`` (CBF) or ``1 + |h_j|`` (state): above rounding, below any solver
#: tolerance.
VIOLATION_TOL = 1e-9
#: The first guess: the pairs that a predicted plan (the last one, shifted by a step) has within
#: this of binding, on the same scale (1e-2 took 1.5 solves a step on the quadrotor's closed
#: loop, 1e-5 took 1.8).
GUESS_TOL = 1e-2


@kernel
def _count(marked: Mask, every: bool, imposed: Mask, current: Mask) -> int:
    """The pairs ``(k, j)`` marked (or ``every`` one), imposed and not yet ``current``."""
    count = 0
    for k in range(marked.shape[0]):
        for j in range(marked.shape[1]):
            count += (every or marked[k, j]) and imposed[k, j] and not current[k, j]
    return count


@kernel
def _take(
    marked: Mask, every: bool, imposed: Mask, current: Mask, A: Array, rhs: Array, P: Array,
    T: Array, xi: float, rows: Array, upper: Array, lower: Array, r: int, s: int,
) -> None:  # fmt: skip
    """Write the dense rows in ``(w, xi)`` of the pairs ``(k, j)`` that ``_count`` counts (they
    join ``current``) into ``rows`` from row ``r``, and their bounds into ``upper`` (``lower``:
    ``-inf``) from entry ``s``: ``sum_{p<=k} a_j^T P_{k-p} T w_p + xi xi <= rhs[k, j]``, the band
    of each row ``j`` computed once."""
    N, _, m = P.shape
    bands = np.empty((A.shape[0], N * m))
    done = np.zeros(A.shape[0], dtype=np.bool_)
    for k in range(N):
        for j in range(A.shape[0]):
            if not ((every or marked[k, j]) and imposed[k, j] and not current[k, j]):
                continue
            if not done[j]:
                band(A[j], P, T, bands[j])
                done[j] = True
            current[k, j] = True
            for t in range(N * m):  # element loops: no slice assignment to compile
                rows[r, t] = bands[j, (N - 1 - k) * m + t] if t < (k + 1) * m else 0.0
            rows[r, N * m] = xi
            upper[s], lower[s] = rhs[k, j], -math.inf
            r += 1
            s += 1


@kernel
def _prepare(
    A: Array, b: Array, starts: NDArray[np.int64], G: Array, h: Array, z0: Array, E: Array,
    F: Array, alpha: float,
) -> tuple[Array, Array, Mask, Array]:  # fmt: skip
    """The bounds of every pair (CBF: ``alpha b_i - a_i^T E_k z_t``; state: ``h_j - g_j^T
    F_d^{k+1} z_t``), the CBF rows' scales ``1 + |b_i| + |a_i^T z_t|`` and the imposed pairs."""
    n = z0.size
    N = E.shape[0] // n
    Ez, Fz = np.zeros((N, n)), np.zeros((N, n))
    for k in range(N):
        for a in range(n):
            for c in range(n):
                Ez[k, a] += E[k * n + a, c] * z0[c]
                Fz[k, a] += F[k * n + a, c] * z0[c]
    r, s = A.shape[0], G.shape[0]
    cbf_rhs, state_rhs = np.empty((N, r)), np.empty((N, s))
    scale = np.empty(r)
    imposed = np.zeros((N, r), dtype=np.bool_)
    for i in range(r):
        az = 0.0
        for a in range(n):
            az += A[i, a] * z0[a]
        scale[i] = 1.0 + abs(b[i]) + abs(az)
        for k in range(N):
            acc = alpha * b[i]
            for a in range(n):
                acc -= A[i, a] * Ez[k, a]
            cbf_rhs[k, i] = acc
            imposed[k, i] = k >= starts[i]
    for j in range(s):
        for k in range(N):
            acc = h[j]
            for a in range(n):
                acc -= G[j, a] * Fz[k, a]
            state_rhs[k, j] = acc
    return cbf_rhs, state_rhs, imposed, scale


@kernel
def _scan(
    z: Array, xi: float, A: Array, b: Array, starts: NDArray[np.int64], alpha: float,
    G: Array, h: Array, cbf_set: Mask, state_set: Mask, cbf_scale: Array, tol: float,
) -> tuple[Mask, Mask, float]:  # fmt: skip
    """At the plan ``(z (N + 1, n), xi)``: the pairs outside the working set whose excess
    (CBF: ``xi - (h_i(z_{k+1}) - (1 - alpha) h_i(z_k))``; state: ``g_j^T z_{k+1} - h_j``) is above
    ``tol`` times their scale, and the largest excess in the set (0 when it is empty)."""
    N, n = z.shape[0] - 1, z.shape[1]
    hot_cbf = np.zeros(cbf_set.shape, dtype=np.bool_)
    hot_state = np.zeros(state_set.shape, dtype=np.bool_)
    worst = 0.0
    for i in range(A.shape[0]):
        h_prev = b[i]
        for a in range(n):
            h_prev -= A[i, a] * z[0, a]
        for k in range(N):
            h_next = b[i]
            for a in range(n):
                h_next -= A[i, a] * z[k + 1, a]
            if k >= starts[i]:
                e = xi - (h_next - (1.0 - alpha) * h_prev)
                if cbf_set[k, i]:
                    worst = max(worst, e)
                elif e > tol * cbf_scale[i]:
                    hot_cbf[k, i] = True
            h_prev = h_next
    for j in range(G.shape[0]):
        for k in range(N):
            e = -h[j]
            for a in range(n):
                e += G[j, a] * z[k + 1, a]
            if state_set[k, j]:
                worst = max(worst, e)
            elif e > tol * (1.0 + abs(h[j])):
                hot_state[k, j] = True
    return hot_cbf, hot_state, worst


@kernel
def _append(
    rows: Array, upper: Array, lower: Array, r: int, scale: float, cmarked: Mask, cevery: bool,
    imposed: Mask, cbf_set: Mask, A: Array, cbf_rhs: Array, M: Array, smarked: Mask,
    severy: bool, every_state: Mask, state_set: Mask, G: Array, state_rhs: Array, FG: Array,
    T: Array,
) -> tuple[int, float]:  # fmt: skip
    """Append the pairs marked to the QP's ``r`` rows in the buffers ``rows`` and ``upper``,
    ``lower`` (the bounds of its variables first: the rows' from entry ``rows.shape[1] + r``):
    ``_take`` of the CBF pairs, then of the state pairs when there are state rows. Returns the
    rows added and ``max(scale, 1 + max |bound|)`` over their bounds (a NaN bound leaves
    ``scale``, as Python's max), or ``(-needed, scale)``, nothing written, when the buffers hold
    fewer than the ``needed`` rows."""
    nc = _count(cmarked, cevery, imposed, cbf_set)
    ns = _count(smarked, severy, every_state, state_set) if G.shape[0] else 0
    k, s = nc + ns, rows.shape[1] + r
    if k == 0:
        return 0, scale
    if r + k > rows.shape[0] or s + k > upper.size:
        return -(r + k), scale
    _take(cmarked, cevery, imposed, cbf_set, A, cbf_rhs, M, T, 1.0, rows, upper, lower, r, s)
    if ns:  # CBF pairs first
        _take(smarked, severy, every_state, state_set, G, state_rhs, FG, T, 0.0, rows, upper,
              lower, r + nc, s + nc)  # fmt: skip
    return k, widened_scale(upper, s, s + k, scale)


@kernel
def _read(
    x: Array, T: Array, z0: Array, Fd: Array, Gd: Array, A: Array, b: Array,
    starts: NDArray[np.int64], alpha: float, upper: Array, lower: Array, pA: Array, pb: Array,
    pstarts: NDArray[np.int64], G: Array, h: Array, cbf_set: Mask, state_set: Mask,
    cbf_scale: Array, tol: float,
) -> tuple[Array, Array, float, Mask, Mask, float]:  # fmt: skip
    """An answer read in one call: ``unpack_plan``, ``check_plan`` of the written rows and the
    bounds, then ``_scan`` of the pending pairs at the plan (the same kernels, in that order)."""
    v, z = unpack_plan(x, T, z0, Fd, Gd)
    worst = check_plan(x, z, A, b, starts, alpha, upper, lower)
    hot_cbf, hot_state, pending = _scan(z, x[x.size - 1], pA, pb, pstarts, alpha, G, h, cbf_set,
                                        state_set, cbf_scale, tol)  # fmt: skip
    return v, z, worst, hot_cbf, hot_state, pending


class PendingRows:
    """One step's CBF and state constraints of the condensed QP, and the working set among them.

    A pair is ``(k, i)``: CBF row ``i`` at step ``k`` (``k >= starts[i]``), or state row ``j`` on
    ``z_{k+1}``; masks are ``(N, r)`` and ``(N, s)``.

    Args:
        rows: the CBF rows (``h_i(z) = b_i - a_i^T z`` from step ``starts[i]``).
        state: the state rows ``G z <= h``, or None.
        z0: ``z_t``; T: the box coordinates' ``v = T w``; alpha: the CBF rate.
        powers: ``(E, M, F, FG)`` (``fmpc_shield.qp.pruning.StackedPowers``): ``E_k`` stacked
            ``(N n, n)``, ``M_p`` as ``(N, n, m)``, ``F_d^{k+1}`` stacked ``(N n, n)`` and
            ``F_d^q G_d`` as ``(N, n, m)``.

    Attributes:
        cbf_set, state_set: the working set's masks.
    """

    def __init__(
        self,
        rows: CBFRows,
        state: StateConstraints | None,
        z0: Array,
        T: Array,
        alpha: float,
        powers: tuple[Array, Array, Array, Array],
    ) -> None:
        E, M, F, FG = powers
        N, n = M.shape[0], z0.size
        self._alpha, self._T, self._M, self._FG = alpha, T, M, FG
        self._A, self._b = np.ascontiguousarray(rows.A), np.ascontiguousarray(rows.b)
        self._starts = rows.start_steps
        if state is None:
            self._G, self._h = np.zeros((0, n)), np.zeros(0)
        else:
            self._G, self._h = np.ascontiguousarray(state.G), np.ascontiguousarray(state.h)
        out = _prepare(self._A, self._b, self._starts, self._G, self._h, z0, E, F, alpha)
        self._cbf_rhs, self._state_rhs, self._imposed, self._cbf_scale = out
        self._every_state = np.empty((N, self._h.size), dtype=bool)
        self._every_state.fill(True)  # np.ones, without its Python
        self.cbf_set = np.zeros((N, self._b.size), dtype=bool)
        self.state_set = np.zeros((N, self._h.size), dtype=bool)
        self._scanned: tuple | None = None  # the last scan (its plan, slack, tolerance, result)

    def scan(self, z: Array, xi: float, tol: float = VIOLATION_TOL) -> tuple[Mask, Mask, float]:
        """At the plan's states ``z (N + 1, n)`` and slack ``xi``: the pairs outside the working
        set whose excess is above ``tol`` times their scale (a negative ``tol``: within ``-tol``
        of binding), and the largest excess over the working set (0 when it is empty)."""
        last = self._scanned
        if last is not None and last[0] is z and last[1] == xi and last[2] == tol:
            return last[3]  # the same plan, checked and then scanned for the working set
        rows = (self._A, self._b, self._starts, self._alpha, self._G, self._h)
        out = _scan(np.ascontiguousarray(z), xi, *rows, self.cbf_set, self.state_set,
                    self._cbf_scale, tol)  # fmt: skip
        self._scanned = (z, xi, tol, out)
        return out

    def read(
        self, x: Array, unpack: tuple[Array, ...], written: tuple[Array, ...]
    ) -> tuple[Array, Array, float, float]:
        """An answer ``x`` read in one compiled call: ``(v, z)`` of ``unpack_plan(x, *unpack)``
        (``T, z_t, F_d, G_d``), the largest excess of the ``written`` rows and bounds
        (``check_plan``'s ``A, b, starts, upper, lower``) and of the working set at the plan, which
        is ``scan``'s (kept for the next ``scan`` of the same plan)."""
        A, b, starts, upper, lower = written
        v, z, worst, hot_cbf, hot_state, pending = _read(
            x, *unpack, A, b, starts, self._alpha, upper, lower, self._A, self._b, self._starts,
            self._G, self._h, self.cbf_set, self.state_set, self._cbf_scale, VIOLATION_TOL,
        )  # fmt: skip
        xi = float(x[-1])
        self._scanned = (z, xi, VIOLATION_TOL, (hot_cbf, hot_state, pending))
        return v, z, worst, pending

    def append(
        self, buffers: tuple[Array, Array, Array], r: int, scale: float, cbf: Mask | None,
        state: Mask | None,
    ) -> tuple[int, float]:  # fmt: skip
        """Append to the QP's ``r`` dense rows in ``buffers`` (``rows``, ``upper``, ``lower``:
        ``CondensedMPCQP``'s) the rows and upper bounds (lower ``-inf``) of the pairs marked
        (None: every pair) that are not yet in the working set, CBF pairs first; they join it.
        Returns the rows added and the QP's scale with their bounds, or ``(-needed, scale)``,
        nothing changed, when the buffers hold fewer than the ``needed`` rows."""
        self._scanned = None
        cmarked = self.cbf_set if cbf is None else cbf  # (not read when every pair is taken)
        smarked = self.state_set if state is None else state
        return _append(*buffers, r, scale, cmarked, cbf is None, self._imposed, self.cbf_set,
                       self._A, self._cbf_rhs, self._M, smarked, state is None,
                       self._every_state, self.state_set, self._G, self._state_rhs, self._FG,
                       self._T)  # fmt: skip

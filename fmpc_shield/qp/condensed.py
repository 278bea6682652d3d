"""The condensed form of the FMPC QP: eq. 11 / eq. 12 over the inputs in box coordinates.

The states are eliminated through the flat dynamics (eq. 6),
``z_k = F_d^k z_t + sum_{p<k} F_d^{k-1-p} G_d v_p``, and each input is written in the box
coordinates of the input set: where ``V(z_t)`` is a parallelepiped ``lo <= M v <= hi``
(``InputSet.box``), ``w_k = D^-1 M v_k`` with ``D = diag((hi - lo) / 2)`` (the box scaled to
unit half-widths, which keeps DAQP's verdicts right: ``docs/design/solvers.md``), i.e.
``v_k = T w_k`` with ``T = M^-1 D``, turns every input constraint into a simple bound.
Decision vector (``nv = N m + 1``, 101 at the paper's size)::

    x = [w_0, ..., w_{N-1}, xi]

    minimise    1/2 x^T H x + f^T x (+ a constant)
    subject to  D^-1 lo <= w_k <= D^-1 hi,   0 <= xi <= xi_max       (simple bounds)
                sum_{p<=k} a_i^T M_{k-p} T w_p + xi <= alpha b_i - a_i^T E_k z_t
                                                     CBF row i, k >= starts[i]  (dense rows)
                sum_{p<=k} g_j^T F_d^{k-p} G_d T w_p <= h_j - g_j^T F_d^{k+1} z_t
                                                     state row j on z_{k+1}, (k, j) in S

with ``E_k``, ``M_p`` the stacked powers the row pruner uses (``fmpc_shield.qp.pruning.
StackedPowers``; the row is ``h_i(z_{k+1}) - (1 - alpha) h_i(z_k) >= xi`` written in ``w``,
a Toeplitz band in ``k - p``). With ``Gamma`` the block lower-triangular map from
``v_0..v_{N-1}`` to ``z_1..z_N`` (blocks ``F_d^{k-p} G_d``), ``Phi`` the stack of
``F_d^{k+1}``, ``T_b = I_N (x) T`` and the objective's blocks ``V_k``, ``Z_k``
(``MPCStructure``) and linear terms ``c``, ``d`` (``LinearCost``)::

    H_v = blockdiag(V) + Gamma^T blockdiag(Z) Gamma          (constant for a filter)
    H   = [[T_b^T H_v T_b, 0], [0, 0]]                        (no cost on xi)
    f   = [T_b^T (c + Gamma^T (blockdiag(Z) Phi z_t + d)),  q_xi]

**A working set.** The model's state rows ``G z <= h`` (``MPCProblem.state``) hold at
``z_1..z_N``: ``N`` dense rows each (the quadrotor: 1,150). With ``update(problem, lazy=True)``
the QP starts with no CBF or state rows, and ``add_rows`` gives it the pairs of a working set
(``fmpc_shield.qp.lazy_rows``: exact, since a solver solves again until its answer violates none
of the others); otherwise every CBF row and every state row is written at once.

FMPC-CBF (eq. 11) has ``Z = 0``: ``H`` is block diagonal with ``T^T V_k T``, and diagonal when
``V_k = c_k I`` and the box has orthonormal ``M`` (the quadrotor's: ``T = M^T D``, ``T^T T =
D^2``); its off-diagonal entries, rounding then, are written as zeros, which DAQP needs to take
its diagonal path (it tests ``|H_ij| <= 1e-12``; its dense path is many times slower:
``docs/design/solvers.md``, "DAQP's diagonal path"). FMPC-CLF-CBF's
state cost (eq. 12) makes it dense, which a dense solver takes as it is. The same problem as
the row and reduced forms (same cost, same constraints, same optimum). CBF row ``i`` is imposed
from step ``starts[i]`` on (``CBFRows``). One compiled kernel (``fmpc_shield._jit``) writes a
step's numbers (``_write``: the CBF rows, their bounds, the box bounds, the linear term and
FMPC-CBF's diagonal blocks), two read an answer back (``_check``: the largest violation and
the bounds' scale; ``_plan``: ``v_k = T w_k`` and the states by the dynamics).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.qp.lazy_rows import PendingRows
from fmpc_shield.qp.problem import MPCPlan, MPCProblem, MPCStructure
from fmpc_shield.qp.pruning import CBFRows, StackedPowers

__all__ = ["CondensedMPCQP"]

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]


@kernel
def _write(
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
    M_stack: Array,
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
    rev = np.empty((N, m))  # a_i^T M_q T at row N - 1 - q: row (i, k) copies rev[N-1-k:]
    row = 0
    for i in range(r):
        for q in range(N):
            for j in range(m):
                acc = 0.0
                for c in range(m):
                    am = 0.0
                    for a in range(n):
                        am += A[i, a] * M_stack[a, q * m + c]
                    acc += am * T[c, j]
                rev[N - 1 - q, j] = acc
        for k in range(starts[i], N):
            # sum_{p<=k} a_i^T M_{k-p} T w_p: the Toeplitz band, zero where p > k (element
            # loops: a slice assignment compiles numba's broadcasting and its error messages)
            for p in range(k + 1):
                for j in range(m):
                    rows[row, p * m + j] = rev[N - 1 - k + p, j]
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
def _check(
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
    read off the plan's states ``z`` (``_plan``): ``xi - (h_i(z_{k+1}) - (1 - alpha) h_i(z_k))``
    for row ``i``, ``k >= starts[i]`` (the dense rows' own inequality, by the dynamics)."""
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
def _plan(x: Array, T: Array, z0: Array, Fd: Array, Gd: Array) -> tuple[Array, Array]:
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


class CondensedMPCQP:
    """The QP of eq. 11 / eq. 12 over the box coordinates of the inputs (module docstring).

    Built once per filter structure; ``update(problem)`` writes one step's numbers. The arrays
    are laid out for ``daqp.solve(H, f, A, upper, lower)``: the first ``num_variables``
    entries of ``upper`` / ``lower`` are the simple bounds, the rest belong to the rows of
    ``A`` (lower bound ``-inf``).

    Args:
        structure: the filter's constant part.

    Attributes:
        H: ``(nv, nv)`` Hessian; f: ``(nv,)`` linear term.
        A: ``(num_rows, nv)`` dense rows: the CBF rows written by ``update``, then those given
            by ``add_rows``; upper, lower: ``(nv + num_rows,)`` bounds.
        num_variables, num_rows: sizes.
        pending: the step's ``PendingRows`` (None when every row is in ``A``).
    """

    def __init__(self, structure: MPCStructure) -> None:
        N, n, m = structure.horizon, structure.flat_dim, structure.input_dim
        self.horizon, self.flat_dim, self.input_dim = N, n, m
        self.alpha, self.xi_max = structure.alpha, structure.xi_max
        powers = StackedPowers.of(structure.Fd, structure.Gd, structure.alpha, N)
        self._E_stack, self._M_stack = powers.E_stack, powers.M_stack
        lag = np.arange(N)[:, None] - np.arange(N)[None, :]
        blocks = np.where((lag >= 0)[:, :, None, None], powers.FG[np.maximum(lag, 0)], 0.0)
        self._Gamma = blocks.transpose(0, 2, 1, 3).reshape(N * n, N * m)  # z_{1..N} from v
        self._Phi = powers.F[1:].reshape(N * n, n)  # z_{1..N} from z_t
        M = np.ascontiguousarray(powers.M_stack.reshape(n, N, m).transpose(1, 0, 2))
        self._powers = (powers.E_stack, M, self._Phi, powers.FG)  # for PendingRows
        Zb = scipy.linalg.block_diag(*structure.z_hessian)
        GZ = self._Gamma.T @ Zb
        Hv = scipy.linalg.block_diag(*structure.v_hessian) + GZ @ self._Gamma
        self._Hv = 0.5 * (Hv + Hv.T)
        #: With no state cost H_v is block diagonal (``_write`` writes its blocks in H).
        self._diagonal = not np.any(structure.z_hessian)
        self._blocks = np.ascontiguousarray(np.array(structure.v_hessian).reshape(N * m, m))
        Vh = structure.v_hessian  # are the V_k multiples of I?
        self._scalar_v = bool(np.all(Vh == Vh[:, :1, :1] * np.eye(m)))
        self._Fd, self._Gd = structure.Fd, structure.Gd
        self._Kz = GZ @ self._Phi  # (N m, n): the state cost's linear term from z_t
        self._Czz = self._Phi.T @ Zb @ self._Phi
        self.num_variables = nv = N * m + 1
        self.num_rows = 0
        self.H = np.zeros((nv, nv))
        self.f = np.zeros(nv)
        self.A = np.zeros((0, nv))
        self.upper = np.zeros(nv)
        self.lower = np.zeros(nv)
        self._T = np.eye(m)
        self._z0 = np.zeros(n)
        self._constant = 0.0
        self._scale = 1.0
        self._rows = (np.zeros((0, n)), np.zeros(0), np.zeros(0, dtype=np.int64))
        self._no_rows = CBFRows(np.zeros((0, n)), np.zeros(0), ())
        self.pending: PendingRows | None = None

    # ------------------------------------------------------------------ per-step data
    def update(self, problem: MPCProblem, lazy: bool = False) -> None:
        """Write one step's numbers (``problem`` has this QP's structure); with ``lazy`` no CBF
        or state row yet (``add_rows``), else all of them.

        Raises:
            ValueError: the input set has no parallelepiped form (``InputSet.box`` is None).
        """
        box = problem.inputs.box
        if box is None:
            raise InvalidArgumentError(
                "input set: V(z_t) has no parallelepiped form (InputSet.box)"
            )
        N, m = self.horizon, self.input_dim
        # D: unit half-widths (in unscaled ones DAQP misjudged feasible QPs: solvers.md).
        half = np.where(box.hi > box.lo, 0.5 * (box.hi - box.lo), 1.0)
        Nm, T = N * m, box.T * half
        z0, rows, cost = problem.z0, problem.rows, problem.cost
        written = self._no_rows if lazy else rows

        if not self._diagonal:  # eq. 12: one GEMM each side, T_b^T H_v T_b
            HvT = (self._Hv.reshape(Nm * N, m) @ T).reshape(Nm, Nm)
            self.H[:Nm, :Nm] = (HvT.T.reshape(Nm * N, m) @ T).reshape(Nm, Nm)
        fv = cost.v.ravel()
        constant = cost.constant
        if not self._diagonal:
            fv = fv + self._Kz @ z0
            constant += 0.5 * float(z0 @ self._Czz @ z0)
        d = cost.z.ravel()
        if d.any():
            fv = fv + self._Gamma.T @ d
            constant += float(d @ (self._Phi @ z0))
        starts = np.array(written.starts, dtype=np.int64)
        scalar = self._scalar_v and box.orthonormal
        self.A, self.upper, self.lower, self._scale = _write(
            self.H, self.f, self._blocks, self._diagonal, scalar, T, np.ascontiguousarray(fv),
            cost.xi, box.lo / half, box.hi / half, self.xi_max, written.A, written.b, starts,
            self._E_stack, self._M_stack, z0, self.alpha,
        )  # fmt: skip
        self.num_rows = self.A.shape[0]
        self._T, self._z0, self._constant = T, z0, constant
        self._rows = (written.A, written.b, starts)
        self.pending = None
        if lazy or problem.state is not None:
            pending = rows if lazy else self._no_rows
            self.pending = PendingRows(pending, problem.state, z0, T, self.alpha, self._powers)
            if not lazy:
                self.add_rows()

    # ------------------------------------------------------------------ the working set
    def add_rows(self, cbf: Mask | None = None, state: Mask | None = None) -> int:
        """Give the QP the pending pairs marked (``PendingRows.take``; None: all of them); the
        number of rows added."""
        if self.pending is None:
            return 0
        block, bound = self.pending.take(cbf, state)
        if bound.size:
            self.A = np.concatenate([self.A, block])
            self.upper = np.concatenate([self.upper, bound])
            self.lower = np.concatenate([self.lower, np.full(bound.size, -np.inf)])
            self._scale = max(self._scale, 1.0 + float(np.abs(bound).max()))
            self.num_rows = self.A.shape[0]
        return int(bound.size)

    # ------------------------------------------------------------------ use
    def objective(self, x: ArrayLike) -> float:
        """``1/2 x^T H x + f^T x + constant`` (the eq. 11 / eq. 12 objective value)."""
        x = np.asarray(x, float)
        return float(0.5 * x @ self.H @ x + self.f @ x + self._constant)

    def max_violation(self, x: ArrayLike) -> float:
        """Largest excess of the simple bounds and of the CBF and state rows in ``A`` at ``x``
        (the rows evaluated on the plan's states, ``unpack``; the pending ones: ``pending``)."""
        x = np.asarray(x, float)
        return self.plan_violation(x, self.unpack(x))

    def plan_violation(self, x: Array, plan: MPCPlan) -> float:
        """``max_violation(x)`` given ``plan = unpack(x)``."""
        A, b, starts = self._rows
        worst = _check(x, plan.z, A, b, starts, self.alpha, self.upper, self.lower)
        if self.pending is not None:
            worst = max(worst, self.pending.scan(plan.z, plan.xi)[2])
        return worst

    def scale(self) -> float:
        """``1 + max |bound|`` over the finite bounds (for relative tolerances)."""
        return self._scale

    def unpack(self, x: ArrayLike) -> MPCPlan:
        """Split a solution into ``v_0..v_{N-1}`` (``v_k = T w_k``), ``z_0..z_N`` and ``xi``."""
        x = np.asarray(x, float)
        v, z = _plan(x, self._T, self._z0, self._Fd, self._Gd)
        return MPCPlan(v=v, z=z, xi=float(x[-1]))

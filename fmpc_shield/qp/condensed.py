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
``V_k = c_k I`` and the box's ``M`` has orthogonal rows (``Parallelepiped.orthogonal``: the
quadrotor's are orthonormal, ``T = M^T D``; the car's have the speed as their norm, ``T = M^T
S^-2 D``); its off-diagonal entries, rounding then, are written as zeros, which DAQP needs to
take its diagonal path (it tests ``|H_ij| <= 1e-12``; its dense path is several times slower:
``docs/design/solvers.md``, "DAQP's diagonal path"). FMPC-CLF-CBF's
state cost (eq. 12) makes it dense, which a dense solver takes as it is. The same problem as
the row and reduced forms (same cost, same constraints, same optimum). CBF row ``i`` is imposed
from step ``starts[i]`` on (``CBFRows``). Compiled kernels (``fmpc_shield.qp.condensed_kernels``)
write a step's numbers (``write_step``, in the box coordinates of ``unit_box``), add a working
set's rows (``lazy_rows``, into buffers the QP keeps) and read an answer back (``check_plan``,
``unpack_plan``).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.qp.condensed_kernels import (
    check_plan,
    unit_box,
    unpack_plan,
    write_step,
)
from fmpc_shield.qp.lazy_rows import PendingRows
from fmpc_shield.qp.problem import MPCPlan, MPCProblem, MPCStructure
from fmpc_shield.qp.pruning import CBFRows, StackedPowers

__all__ = ["CondensedMPCQP"]

#: The working set's buffers start with room for this many rows (they grow when short).
_ROWS = 64

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]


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
            by ``add_rows``; upper, lower: ``(nv + num_rows,)`` bounds. With pending rows the
            three are views of buffers the QP keeps and writes again at the next ``update``
            (``add_rows`` writes only the rows it adds): copy them to keep them.
        num_variables, num_rows: sizes.
        pending: the step's ``PendingRows`` (None when every row is in ``A``).
    """

    def __init__(self, structure: MPCStructure) -> None:
        N, n, m = structure.horizon, structure.flat_dim, structure.input_dim
        self.horizon, self.flat_dim, self.input_dim = N, n, m
        self.alpha, self.xi_max = structure.alpha, structure.xi_max
        powers = StackedPowers.of(structure.Fd, structure.Gd, structure.alpha, N)
        self._E_stack = powers.E_stack
        lag = np.arange(N)[:, None] - np.arange(N)[None, :]
        blocks = np.where((lag >= 0)[:, :, None, None], powers.FG[np.maximum(lag, 0)], 0.0)
        self._Gamma = blocks.transpose(0, 2, 1, 3).reshape(N * n, N * m)  # z_{1..N} from v
        self._Phi = powers.F[1:].reshape(N * n, n)  # z_{1..N} from z_t
        M = np.ascontiguousarray(powers.M_stack.reshape(n, N, m).transpose(1, 0, 2))
        self._M = M  # M_p as (N, n, m): the CBF rows' bands (condensed_kernels.band)
        self._powers = (powers.E_stack, M, self._Phi, powers.FG)  # for PendingRows
        Zb = scipy.linalg.block_diag(*structure.z_hessian)
        GZ = self._Gamma.T @ Zb
        Hv = scipy.linalg.block_diag(*structure.v_hessian) + GZ @ self._Gamma
        self._Hv = 0.5 * (Hv + Hv.T)
        #: With no state cost H_v is block diagonal (``write_step`` writes its blocks in H).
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
        #: The working set's rows and bounds (``A``, ``upper``, ``lower`` are views of their
        #: leading rows while a step has pending rows): kept between steps, grown when short.
        self._buffers = (np.empty((_ROWS, nv)), np.empty(nv + _ROWS), np.empty(nv + _ROWS))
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
        T, lo, hi = unit_box(box.T, box.lo, box.hi)
        Nm = N * m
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
        if np.count_nonzero(d):  # d.any(), without its Python
            fv = fv + self._Gamma.T @ d
            constant += float(d @ (self._Phi @ z0))
        starts = written.start_steps
        scalar = self._scalar_v and box.orthogonal
        A, upper, lower, self._scale = write_step(
            self.H, self.f, self._blocks, self._diagonal, scalar, T, np.ascontiguousarray(fv),
            cost.xi, lo, hi, self.xi_max, written.A, written.b, starts,
            self._E_stack, self._M, z0, self.alpha,
        )  # fmt: skip
        self.A, self.upper, self.lower, self.num_rows = A, upper, lower, A.shape[0]
        self._T, self._z0, self._constant = T, z0, constant
        self._rows = (written.A, written.b, starts)
        self.pending = None
        if lazy or problem.state is not None:
            pending = rows if lazy else self._no_rows
            self.pending = PendingRows(pending, problem.state, z0, T, self.alpha, self._powers)
            self._into_buffers(A.shape[0], 0)  # the rows written, then the working set's
            if A.shape[0]:
                self.A[...] = A
            self.upper[...], self.lower[...] = upper, lower
            if not lazy:
                self.add_rows()

    # ------------------------------------------------------------------ the working set
    def add_rows(self, cbf: Mask | None = None, state: Mask | None = None) -> int:
        """Give the QP the pending pairs marked (``PendingRows.append``; None: all of them); the
        number of rows added."""
        if self.pending is None:
            return 0
        r = self.num_rows
        added, scale = self.pending.append(self._buffers, r, self._scale, cbf, state)
        if added < 0:  # the buffers are short: grown (the rows so far kept), then again
            self._into_buffers(r, r, -added)
            added, scale = self.pending.append(self._buffers, r, self._scale, cbf, state)
        self._scale = scale
        if added:
            self._into_buffers(r + added, r + added)
        return added

    def _into_buffers(self, rows: int, keep: int, room: int = 0) -> None:
        """``A``, ``upper``, ``lower`` as the buffers' leading ``rows``; buffers for at least
        ``max(rows, room)`` rows first, grown when short (to twice the rows they had at least,
        the leading ``keep`` rows and their bounds copied)."""
        A, upper, lower = self._buffers
        nv, need = self.num_variables, max(rows, room)
        if need > A.shape[0]:
            cap = max(need, 2 * A.shape[0])
            grown = np.empty((cap, nv)), np.empty(nv + cap), np.empty(nv + cap)
            grown[0][:keep], grown[1][: nv + keep], grown[2][: nv + keep] = (
                A[:keep],
                upper[: nv + keep],
                lower[: nv + keep],
            )
            self._buffers = A, upper, lower = grown
        self.A, self.upper, self.lower = A[:rows], upper[: nv + rows], lower[: nv + rows]
        self.num_rows = rows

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
        worst = check_plan(x, plan.z, A, b, starts, self.alpha, self.upper, self.lower)
        if self.pending is not None:
            worst = max(worst, self.pending.scan(plan.z, plan.xi)[2])
        return worst

    def read(self, x: Array) -> tuple[MPCPlan, float]:
        """``(unpack(x), max_violation(x))`` of a float ``x`` of the QP's size, in one compiled
        call when there are pending rows (``PendingRows.read``)."""
        if self.pending is None:
            plan = self.unpack(x)
            return plan, self.plan_violation(x, plan)
        A, b, starts = self._rows
        v, z, worst, pending = self.pending.read(
            x, (self._T, self._z0, self._Fd, self._Gd), (A, b, starts, self.upper, self.lower)
        )
        return MPCPlan(v=v, z=z, xi=float(x[-1])), max(worst, pending)

    def scale(self) -> float:
        """``1 + max |bound|`` over the finite bounds (for relative tolerances)."""
        return self._scale

    def unpack(self, x: ArrayLike) -> MPCPlan:
        """Split a solution into ``v_0..v_{N-1}`` (``v_k = T w_k``), ``z_0..z_N`` and ``xi``."""
        x = np.asarray(x, float)
        v, z = unpack_plan(x, self._T, self._z0, self._Fd, self._Gd)
        return MPCPlan(v=v, z=z, xi=float(x[-1]))

"""The reduced form of the FMPC QP: eq. 11 / eq. 12 over the states only.

For an integrator chain ``z+ = F_d z + G_d v`` the last ``m`` rows of ``G_d`` form an invertible
block ``G_t`` (``dt I``, the highest derivative). Those rows of the dynamics give the input,
``v_k = T (z_{k+1}^t - F_t z_k)`` with ``T = G_t^-1`` and ``F_t`` the last ``m`` rows of ``F_d``,
and the other rows become equality constraints without ``v``. Decision vector
(``nv = N n + 1``)::

    x = [z_1, ..., z_N, xi],   v = D x + e   (D constant; e = -T F_t z_t in block 0)

    minimise    1/2 sum_k v_k^T V_k v_k + c_k^T v_k + 1/2 z_k^T Z_k z_k + d_k^T z_k
                + q_xi xi (+ a constant)     (= 1/2 x^T P x + q^T x + const, P constant)
    subject to  z_{k+1}^l - C z_{k+1}^t - K z_k = 0     k = 0..N-1   (C = G_l T,
                                                            K = F_l - C F_t; l: the other
                                                            n - m rows)
                a_i^T z_{k+1} - (1 - alpha) a_i^T z_k + xi <= alpha b_i   (CBF, as in the row
                                        form, ``fmpc_shield.qp.sparse``, for k >= starts[i])
                lo <= L v_k <= hi                        k = 0..N-1   (input rows)
                G z_{k+1} <= h                           k = 0..N-1   (state rows)
                0 <= xi <= xi_max                                     (variable bounds)

The same problem as the row form (same cost, same constraints, same optimum) without the
``N m`` input variables and their ``N m`` equality rows. The input set enters as ``p`` rows
``lo <= L v <= hi`` scaled to unit norm: a parallelepiped (``InputSet.box``) as ``(M, lo, hi)``,
``p = m`` two-sided rows, any other polytope ``H v <= g`` as ``(H, -inf, g)``. CBF row ``i`` is
imposed only from step ``starts[i]`` (``fmpc_shield.qp.pruning.CBFRows``): its constraints before
then are implied by the rest of the QP, so the optimum is unchanged. The state rows are the
model's (``MPCProblem.state``; none for the car). ``P`` and ``A`` never change; the pattern of
``G`` is fixed by ``layout(problem)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.problem import MPCPlan, MPCProblem, MPCStructure
from fmpc_shield.qp.sparse import fixed_pattern_csc

__all__ = ["ReducedLayout", "ReducedMPCQP"]

Array = NDArray[np.float64]

#: What fixes a reduced QP's pattern and which of its bounds are finite: (two-sided input rows,
#: number of input rows, the CBF rows' first steps, number of state rows).
ReducedLayout = tuple[bool, int, tuple[int, ...], int]

#: The attributes ``with_rows`` shares (never written after construction).
_SHARED = (
    "horizon",
    "flat_dim",
    "input_dim",
    "n_input_rows",
    "_T",
    "_TFt",
    "_K",
    "num_variables",
    "_ixi",
    "_D",
    "_Dt",
    "_W",
    "P",
    "A",
    "_fcols",
)


def _input_rows(inputs: InputSet) -> tuple[Array, Array, Array]:
    """``(L, lo, hi)`` with ``V = {lo <= L v <= hi}``: the box when there is one, else the rows."""
    if inputs.box is not None:
        return inputs.box.M, inputs.box.lo, inputs.box.hi
    return inputs.H, np.full(inputs.g.size, -np.inf), inputs.g


class ReducedMPCQP:
    """The QP of eq. 11 / eq. 12 over the states only (see the module docstring).

    Args:
        structure: the filter's constant part; the last ``m`` rows of ``Gd`` must be invertible
            (an integrator chain).
        n_input_rows: number ``p`` of input rows ``L`` (``>= 0``).
        row_starts: the first step of each CBF row (default: no rows).
        n_state_rows: number of state rows ``G z <= h`` (default 0).

    Raises:
        ValueError: the last ``m`` rows of ``Gd`` are not invertible.

    Attributes:
        P, A, G: the CSC matrices (their patterns never change; ``P`` and ``A`` not their
            numbers either).
        q, b, h_l, h_u, x_l, x_u: the dense vectors (``G x <= h_u``, ``h_l <= G x``).
        num_variables, num_rows: sizes.
    """

    def __init__(
        self,
        structure: MPCStructure,
        n_input_rows: int,
        row_starts: Sequence[int] = (),
        n_state_rows: int = 0,
    ) -> None:
        Fd, Gd, N = structure.Fd, structure.Gd, structure.horizon
        n, m = Gd.shape
        nl = n - m
        top_block = Gd[nl:]
        norms = np.linalg.norm(top_block, axis=1)
        if not (
            np.all(norms > 0.0)
            and abs(float(np.linalg.det(top_block))) > 1e-12 * float(np.prod(norms))
        ):
            raise InvalidArgumentError(
                f"Gd: its last {m} rows must form an invertible block (an integrator chain) "
                "to eliminate the inputs"
            )
        self.horizon, self.flat_dim, self.input_dim = N, n, m
        self.n_input_rows = int(n_input_rows)
        Vh, Zh = structure.v_hessian, structure.z_hessian
        T = np.linalg.inv(top_block)
        Ft, Fl, Gl = Fd[nl:], Fd[:nl], Gd[:nl]
        C = Gl @ T
        K = Fl - C @ Ft
        self._T, self._TFt, self._K = T, T @ Ft, K
        nv = N * n + 1
        self.num_variables = nv
        iz = np.arange(N * n).reshape(N, n)  # column of z_{k+1}[j]
        self._ixi = N * n
        top, low = iz[:, nl:], iz[:, :nl]  # (N, m), (N, nl)
        k_prev = np.arange(1, N)

        # v = D x + e: block k reads T z_{k+1}^t - T F_t z_k (z_0 = z_t goes into e).
        tr, tc = np.nonzero(np.ones((m, m), dtype=bool))  # T and its transforms: dense m x m
        fr, fc = np.nonzero(self._TFt)
        v_rows = np.arange(N * m).reshape(N, m)
        d_rows = np.concatenate([v_rows[:, tr].ravel(), v_rows[k_prev][:, fr].ravel()])
        d_cols = np.concatenate([top[:, tc].ravel(), iz[k_prev - 1][:, fc].ravel()])
        d_vals = np.concatenate([np.tile(T[tr, tc], N), np.tile(-self._TFt[fr, fc], N - 1)])
        self._D = sp.csc_matrix((d_vals, (d_rows, d_cols)), shape=(N * m, nv))
        self._Dt = self._D.T.tocsr()
        self._W = sp.block_diag(list(Vh), format="csr")
        # P = D^T W D + blockdiag(Z) (+ an explicit zero on xi), constant.
        Pv = (self._D.T @ self._W @ self._D).tocoo()
        kz, rz, cz = np.nonzero(Zh)
        rows = np.concatenate([Pv.row, iz[kz, rz], [self._ixi]])
        cols = np.concatenate([Pv.col, iz[kz, cz], [self._ixi]])
        vals = np.concatenate([Pv.data, Zh[kz, rz, cz], [0.0]])
        P = sp.coo_matrix((vals, (rows, cols)), shape=(nv, nv)).tocsc()
        P.sum_duplicates()
        P = (0.5 * (P + P.T)).tocsc()
        P.sort_indices()
        self.P = P

        # A: z_{k+1}^l - C z_{k+1}^t - K z_k = 0.
        eq = np.arange(N * nl).reshape(N, nl)
        cr, cc = np.nonzero(C)
        kr, kc = np.nonzero(K)
        rows = np.concatenate([eq.ravel(), eq[:, cr].ravel(), eq[k_prev][:, kr].ravel()])
        cols = np.concatenate([low.ravel(), top[:, cc].ravel(), iz[k_prev - 1][:, kc].ravel()])
        self.A, slot = fixed_pattern_csc(rows, cols, (N * nl, nv))
        self.A.data[slot] = np.concatenate(
            [np.ones(N * nl), np.tile(-C[cr, cc], N), np.tile(-K[kr, kc], N - 1)]
        )
        self._fcols = np.flatnonzero(np.any(self._TFt != 0.0, axis=0))  # z_k columns of T F_t
        self._build_rows(tuple(int(k) for k in row_starts), int(n_state_rows))

    @staticmethod
    def layout(problem: MPCProblem) -> ReducedLayout:
        """What the QP of ``problem`` needs: a reduced QP with another layout is another QP."""
        box, starts = problem.inputs.box, problem.rows.starts
        state = 0 if problem.state is None else problem.state.h.size
        if box is not None:
            return True, box.lo.size, starts, state
        return False, problem.inputs.num_rows, starts, state

    def with_rows(self, row_starts: Sequence[int], n_state_rows: int = 0) -> ReducedMPCQP:
        """The same QP with other CBF rows (one per entry of ``row_starts``, its first step)
        and ``n_state_rows`` state rows.

        The constant parts (model, cost Hessian ``P``, equality matrix ``A``) are shared with
        this QP; the rest is new. Much cheaper than a new ``ReducedMPCQP`` (no sparse products).
        """
        other = object.__new__(ReducedMPCQP)
        for name in _SHARED:
            setattr(other, name, getattr(self, name))
        other._build_rows(tuple(int(k) for k in row_starts), int(n_state_rows))
        return other

    def _build_rows(self, starts: tuple[int, ...], ns: int) -> None:
        """The per-structure part: ``G`` (CBF, input and state rows), bounds and vectors."""
        N, n, m, p = self.horizon, self.flat_dim, self.input_dim, self.n_input_rows
        nv, nl = self.num_variables, self.flat_dim - self.input_dim
        # The CBF constraints kept: row j at steps k >= starts[j], ordered by (k, j).
        kk, jj = np.nonzero(np.arange(N)[:, None] >= np.array(starts, dtype=np.intp)[None, :])
        nc = kk.size
        self._cbf_k, self._cbf_j = kk, jj
        self.n_state_rows = ns
        self.num_rows = nc + N * p + N * ns
        iz = np.arange(N * n).reshape(N, n)
        top = iz[:, nl:]

        # G: the kept CBF constraints (nc), then the input rows (N p), then the state rows.
        cbf = np.arange(nc)
        after = kk >= 1  # constraints with a z_k term (k >= 1)
        inp = nc + np.arange(N * p).reshape(N, p)
        self._state_rows = nc + N * p + np.arange(N * ns).reshape(N, ns)
        nf = self._fcols.size
        groups = (
            (np.broadcast_to(cbf[:, None], (nc, n)), iz[kk]),
            (np.broadcast_to(cbf[after][:, None], (int(after.sum()), n)), iz[kk[after] - 1]),
            (cbf, np.full(nc, self._ixi)),
            (
                np.broadcast_to(inp[:, :, None], (N, p, m)),
                np.broadcast_to(top[:, None, :], (N, p, m)),
            ),
            (
                np.broadcast_to(inp[1:, :, None], (N - 1, p, nf)),
                np.broadcast_to(iz[:-1][:, self._fcols][:, None, :], (N - 1, p, nf)),
            ),
            (
                np.broadcast_to(self._state_rows[:, :, None], (N, ns, n)),
                np.broadcast_to(iz[:, None, :], (N, ns, n)),
            ),
        )
        sizes = [gr.size for gr, _ in groups]
        rows = np.concatenate([np.ravel(gr) for gr, _ in groups])
        cols = np.concatenate([np.ravel(gc) for _, gc in groups])
        self.G, slot = fixed_pattern_csc(rows, cols, (self.num_rows, nv))
        bounds = np.cumsum([0, *sizes])
        shapes = [gr.shape for gr, _ in groups]
        (
            self._slot_next,
            self._slot_prev,
            slot_xi,
            self._slot_in_next,
            self._slot_in_prev,
            self._slot_state,
        ) = (slot[bounds[i] : bounds[i + 1]].reshape(shapes[i]) for i in range(len(groups)))
        self.G.data[slot_xi] = 1.0
        self._cbf_after = after
        self.h_l = np.full(self.num_rows, -np.inf)
        self.h_u = np.zeros(self.num_rows)

        self.b = np.zeros(N * nl)
        self.x_l = np.full(nv, -np.inf)
        self.x_u = np.full(nv, np.inf)
        self.x_l[self._ixi] = 0.0
        self.x_u[self._ixi] = 0.0
        self.q = np.zeros(nv)
        self._v_linear = np.zeros(N * m)
        self._z_linear = np.zeros(N * n)
        self._xi_linear = 0.0
        self._constant = 0.0
        self._offset = 0.0
        self._e = np.zeros(N * m)
        self._z0 = np.zeros(n)

    # ------------------------------------------------------------------ per-step data
    def update(self, problem: MPCProblem) -> None:
        """Write one step's numbers (``problem`` has this QP's ``layout``).

        Raises:
            ValueError: a row of the input set is zero (it cannot be scaled to unit norm).
        """
        N, n, m, p = self.horizon, self.flat_dim, self.input_dim, self.n_input_rows
        z0, rows, cost = problem.z0, problem.rows, problem.cost
        alpha = problem.structure.alpha
        L, lo, hi = _input_rows(problem.inputs)
        norm = np.sqrt(np.einsum("ij,ij->i", L, L))
        if not np.all(norm > 0.0):
            raise InvalidArgumentError("input set: a row of H is zero (no unit normal)")

        data = self.G.data
        kk, jj = self._cbf_k, self._cbf_j
        nc = kk.size
        a_rows = rows.A[jj]  # (nc, n): the row of each kept constraint
        data[self._slot_next] = a_rows
        data[self._slot_prev] = -(1.0 - alpha) * a_rows[self._cbf_after]
        h_cbf = alpha * rows.b[jj]
        first = kk == 0
        h_cbf[first] += (1.0 - alpha) * (a_rows[first] @ z0)
        self.h_u[:nc] = h_cbf

        Ln = L / norm[:, None]
        LT, LTF = Ln @ self._T, Ln @ self._TFt
        data[self._slot_in_next] = LT
        data[self._slot_in_prev] = -LTF[:, self._fcols]
        shift = LTF @ z0  # k = 0: L T z_1^t - L T F_t z_t
        h_l = self.h_l[nc : nc + N * p].reshape(N, p)
        h_u = self.h_u[nc : nc + N * p].reshape(N, p)
        h_l[:] = lo / norm
        h_u[:] = hi / norm
        h_l[0] += shift
        h_u[0] += shift
        if self.n_state_rows:
            data[self._slot_state] = problem.state.G  # type: ignore[union-attr]
            self.h_u[self._state_rows] = problem.state.h  # type: ignore[union-attr]

        self.x_u[self._ixi] = problem.structure.xi_max
        self.b[: n - m] = self._K @ z0
        self._e[:m] = -(self._TFt @ z0)
        self._z0 = z0
        self._v_linear = cost.v.ravel()
        self._z_linear = cost.z.ravel()
        self._xi_linear = cost.xi
        self._constant = cost.constant
        # q = D^T (W e + c) + d and the constant 1/2 e^T W e + c^T e (e: z_t).
        We = self._W @ self._e
        self.q[:] = self._Dt @ (We + self._v_linear)  # D has no xi column: q[xi] = 0 here
        self.q[: self._ixi] += self._z_linear
        self.q[self._ixi] = self._xi_linear
        self._offset = 0.5 * float(self._e @ We) + float(self._v_linear @ self._e)

    # ------------------------------------------------------------------ use
    def objective(self, x: ArrayLike) -> float:
        """``1/2 x^T P x + q^T x + constant`` (the eq. 11 / eq. 12 objective value)."""
        x = np.asarray(x, float)
        return float(0.5 * x @ (self.P @ x) + self.q @ x + self._offset + self._constant)

    def max_violation(self, x: ArrayLike) -> float:
        """Largest residual of ``A x = b`` and excess of the row and variable bounds at ``x``."""
        x = np.asarray(x, float)
        Gx = self.G @ x
        eq = float(np.max(np.abs(self.A @ x - self.b), initial=0.0))
        rows = float(np.max(np.maximum(Gx - self.h_u, self.h_l - Gx), initial=0.0))
        bounds = float(np.max(np.maximum(self.x_l - x, x - self.x_u), initial=0.0))
        return max(eq, rows, bounds)

    def scale(self) -> float:
        """``1 + max |rhs|`` over the right-hand sides and finite bounds."""
        low = self.h_l[np.isfinite(self.h_l)]
        return 1.0 + max(
            float(np.max(np.abs(self.h_u), initial=0.0)),
            float(np.max(np.abs(low), initial=0.0)),
            float(np.max(np.abs(self.b), initial=0.0)),
            abs(float(self.x_u[self._ixi])),
        )

    def unpack(self, x: ArrayLike) -> MPCPlan:
        """Split a solution into ``v_0..v_{N-1}`` (``v = D x + e``), ``z_0..z_N`` and ``xi``."""
        N, n, m = self.horizon, self.flat_dim, self.input_dim
        x = np.asarray(x, float)
        v = (self._D @ x + self._e).reshape(N, m)
        z = np.vstack([self._z0, x[: N * n].reshape(N, n)])
        return MPCPlan(v=v, z=z, xi=float(x[self._ixi]))

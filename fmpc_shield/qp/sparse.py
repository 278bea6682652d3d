"""The row form of the FMPC QP: eq. 11 / eq. 12 as written, over the inputs and the states.

``SparseMPCQP`` builds its CSC matrices ONCE for a structure and a number of CBF rows and
input rows; ``update(problem)`` only writes new numbers into their ``.data`` arrays (and into
the right-hand sides) through index maps computed at construction, so the sparsity pattern
never changes (explicit zeros are kept). Decision vector (``nv = N m + N n + 1``)::

    x = [v_0, ..., v_{N-1}, z_1, ..., z_N, xi]

``z_0 = z_t`` is not a variable: it enters through the right-hand sides. The QP is

    minimise    1/2 x^T P x + q^T x (+ a constant)
    subject to  A x = b        (dynamics:  z_{k+1} - F_d z_k - G_d v_k = 0,  k = 0..N-1)
                G x <= h       (CBF rows, input polytope, bounds on xi)

with, for CBF row ``i`` (``h_i(z) = b_i - a_i^T z``) and step ``k`` (``Delta h >= -alpha h + xi``
of eq. 11 rearranged; every row at every step)::

    a_i^T z_{k+1} - (1 - alpha) a_i^T z_k + xi  <=  alpha b_i          (k >= 1)
    a_i^T z_1 + xi  <=  alpha b_i + (1 - alpha) a_i^T z_t                (k = 0)

the frozen input polytope ``H v_k <= g`` for every ``k``, the state rows ``G z_{k+1} <= h``
for every ``k`` (``MPCProblem.state``; none for the car) and ``-xi <= 0``, ``xi <= xi_max``.
The bounds on ``xi`` are inequality rows, not variable bounds, so that every solver sees the
same problem (ECOS through qpsolvers needs finite variable bounds on every variable).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import nonnegative_float
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.qp.problem import MPCPlan, MPCProblem, MPCStructure

__all__ = ["SparseMPCQP", "fixed_pattern_csc"]

Array = NDArray[np.float64]
IndexArray = NDArray[np.intp]


def fixed_pattern_csc(
    rows: IndexArray, cols: IndexArray, shape: tuple[int, int]
) -> tuple[sp.csc_matrix, IndexArray]:
    """A CSC matrix with the given (unique) entries, all zero, and each entry's slot in ``.data``.

    The matrix is assembled from ``(data, indices, indptr)`` directly so that no entry is dropped
    however its value changes later.
    """
    rows = np.asarray(rows, dtype=np.intp).ravel()
    cols = np.asarray(cols, dtype=np.intp).ravel()
    order = np.lexsort((rows, cols))
    key = cols[order] * shape[0] + rows[order]
    if key.size and np.any(np.diff(key) == 0):
        raise InvalidArgumentError("internal error: duplicate entries in a sparsity pattern")
    indptr = np.zeros(shape[1] + 1, dtype=np.int64)
    np.cumsum(np.bincount(cols, minlength=shape[1]), out=indptr[1:])
    matrix = sp.csc_matrix((np.zeros(rows.size), rows[order].astype(np.int64), indptr), shape=shape)
    matrix.has_sorted_indices = True
    slot = np.empty(rows.size, dtype=np.intp)
    slot[order] = np.arange(rows.size, dtype=np.intp)
    return matrix, slot


class SparseMPCQP:
    """The fixed-pattern row-form QP of eq. 11 / eq. 12 (see the module docstring).

    Args:
        structure: the filter's constant part (dynamics, horizon, ``alpha``, Hessian blocks).
        n_rows: number ``r >= 0`` of CBF rows.
        n_input_rows: number ``p >= 0`` of rows of the input polytope ``H v <= g``.
        n_state_rows: number ``s >= 0`` of state rows ``G z <= h`` (default 0).
        regularization: ``>= 0`` added to every diagonal entry of ``P`` that is zero (variables
            with no quadratic cost, and ``xi``). Default 0 (the exact QP); a solver that needs a
            positive-definite ``P`` (ECOS through qpsolvers) gets a tiny one (``1e-9``), which
            moves the optimum by about ``1e-9 |x|^2``.

    The Hessian is fixed at construction; its pattern is the union of the blocks' nonzeros and
    the full diagonal (explicit zeros where a variable has no quadratic cost).

    Attributes:
        P, A, G: the CSC matrices (their patterns never change; ``P`` and ``A`` not their
            numbers either).
        q, b, h: the dense vectors.
        num_variables, num_rows: sizes.
    """

    def __init__(
        self,
        structure: MPCStructure,
        n_rows: int,
        n_input_rows: int,
        regularization: float = 0.0,
        n_state_rows: int = 0,
    ) -> None:
        counts = {"n_rows": n_rows, "n_input_rows": n_input_rows, "n_state_rows": n_state_rows}
        for name, value in counts.items():
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise InvalidArgumentError(f"{name} must be an integer >= 0, got {value!r}")
        regularization = nonnegative_float(regularization, "regularization")
        N, n, m = structure.horizon, structure.flat_dim, structure.input_dim
        self.horizon, self.flat_dim, self.input_dim = N, n, m
        self.n_rows, self.n_input_rows = int(n_rows), int(n_input_rows)
        self.n_state_rows = int(n_state_rows)
        R, p, ns = self.n_rows, self.n_input_rows, self.n_state_rows
        nv = N * m + N * n + 1
        self.num_variables = nv
        self.num_rows = N * R + N * p + N * ns + 2
        self._iv = np.arange(N * m).reshape(N, m)  # column of v_k[j]
        self._iz = N * m + np.arange(N * n).reshape(N, n)  # column of z_{k+1}[j]
        self._ixi = nv - 1
        self._build_hessian(structure.v_hessian, structure.z_hessian, regularization)
        self._build_dynamics(structure.Fd, structure.Gd)
        self._build_inequalities()
        self.q = np.zeros(nv)
        self._constant = 0.0
        self._z0 = np.zeros(n)

    # ------------------------------------------------------------------ construction
    def _build_hessian(self, Vh: Array, Zh: Array, regularization: float) -> None:
        n, m, nv = self.flat_dim, self.input_dim, self.num_variables
        mask_v = (Vh != 0.0) | np.eye(m, dtype=bool)
        mask_z = (Zh != 0.0) | np.eye(n, dtype=bool)
        kv, rv, cv = np.nonzero(mask_v)
        kz, rz, cz = np.nonzero(mask_z)
        rows = np.concatenate([self._iv[kv, rv], self._iz[kz, rz], [self._ixi]])
        cols = np.concatenate([self._iv[kv, cv], self._iz[kz, cz], [self._ixi]])
        self.P, slot = fixed_pattern_csc(rows, cols, (nv, nv))
        values = np.concatenate([Vh[kv, rv, cv], Zh[kz, rz, cz], [0.0]])
        values[(rows == cols) & (values == 0.0)] = regularization
        self.P.data[slot] = values

    def _build_dynamics(self, Fd: Array, Gd: Array) -> None:
        """``A x = b``: row ``k n + j`` is ``z_{k+1}[j] - (F_d z_k)[j] - (G_d v_k)[j] = 0``."""
        N, n, nv = self.horizon, self.flat_dim, self.num_variables
        eq = np.arange(N * n).reshape(N, n)
        fr, fc = np.nonzero(Fd)
        gr, gc = np.nonzero(Gd)
        k_all, k_prev = np.arange(N), np.arange(1, N)
        rows = [eq.ravel(), eq[k_prev][:, fr].ravel(), eq[k_all][:, gr].ravel()]
        cols = [
            self._iz.ravel(),
            self._iz[k_prev - 1][:, fc].ravel(),
            self._iv[k_all][:, gc].ravel(),
        ]
        vals = [
            np.ones(N * n),
            np.broadcast_to(-Fd[fr, fc], (N - 1, fr.size)).ravel(),
            np.broadcast_to(-Gd[gr, gc], (N, gr.size)).ravel(),
        ]
        self.A, slot = fixed_pattern_csc(np.concatenate(rows), np.concatenate(cols), (N * n, nv))
        self.A.data[slot] = np.concatenate(vals)
        self.b = np.zeros(N * n)

    def _build_inequalities(self) -> None:
        N, n, m = self.horizon, self.flat_dim, self.input_dim
        R, p, nv = self.n_rows, self.n_input_rows, self.num_variables
        ns = self.n_state_rows
        cbf = np.arange(N * R).reshape(N, R)  # row of (step k, CBF row i)
        inp = N * R + np.arange(N * p).reshape(N, p)  # row of (step k, input row j)
        sta = N * (R + p) + np.arange(N * ns).reshape(N, ns)  # row of (z_{k+1}, state row j)
        xi_lo, xi_hi = N * (R + p + ns), N * (R + p + ns) + 1
        groups = {
            # a_i^T z_{k+1}: (N, R, n)
            "next": (
                np.broadcast_to(cbf[:, :, None], (N, R, n)),
                np.broadcast_to(self._iz[:, None, :], (N, R, n)),
            ),
            # -(1 - alpha) a_i^T z_k for k >= 1: (N - 1, R, n)
            "prev": (
                np.broadcast_to(cbf[1:, :, None], (N - 1, R, n)),
                np.broadcast_to(self._iz[:-1, None, :], (N - 1, R, n)),
            ),
            # + xi on every CBF row: (N, R)
            "xi": (cbf, np.full((N, R), self._ixi)),
            # H v_k: (N, p, m)
            "input": (
                np.broadcast_to(inp[:, :, None], (N, p, m)),
                np.broadcast_to(self._iv[:, None, :], (N, p, m)),
            ),
            # G z_{k+1}: (N, s, n)
            "state": (
                np.broadcast_to(sta[:, :, None], (N, ns, n)),
                np.broadcast_to(self._iz[:, None, :], (N, ns, n)),
            ),
            "xi_bounds": (np.array([xi_lo, xi_hi]), np.array([self._ixi, self._ixi])),
        }
        sizes = [g[0].size for g in groups.values()]
        rows = np.concatenate([np.ravel(g[0]) for g in groups.values()])
        cols = np.concatenate([np.ravel(g[1]) for g in groups.values()])
        self.G, slot = fixed_pattern_csc(rows, cols, (self.num_rows, nv))
        bounds = np.cumsum([0, *sizes])
        self._slot = {
            name: slot[bounds[i] : bounds[i + 1]].reshape(np.shape(groups[name][0]))
            for i, name in enumerate(groups)
        }
        self.G.data[self._slot["xi"]] = 1.0
        self.G.data[self._slot["xi_bounds"]] = [-1.0, 1.0]
        self._cbf_rows, self._input_rows, self._state_rows = cbf, inp, sta
        self._xi_rows = (xi_lo, xi_hi)
        self.h = np.zeros(self.num_rows)

    # ------------------------------------------------------------------ per-step data
    def update(self, problem: MPCProblem) -> None:
        """Write one step's numbers (``problem`` has ``n_rows`` CBF rows, ``n_input_rows``
        input rows and ``n_state_rows`` state rows; every row is imposed at every step)."""
        N, n, m = self.horizon, self.flat_dim, self.input_dim
        z0, rows, cost = problem.z0, problem.rows, problem.cost
        alpha = problem.structure.alpha
        A, b = rows.A, rows.b
        data = self.G.data
        data[self._slot["next"]] = A
        data[self._slot["prev"]] = -(1.0 - alpha) * A
        data[self._slot["input"]] = problem.inputs.H

        h_cbf = np.empty((N, self.n_rows))
        h_cbf[:] = alpha * b
        h_cbf[0] += (1.0 - alpha) * (A @ z0)
        self.h[self._cbf_rows] = h_cbf
        self.h[self._input_rows] = problem.inputs.g
        if self.n_state_rows:
            data[self._slot["state"]] = problem.state.G  # type: ignore[union-attr]
            self.h[self._state_rows] = problem.state.h  # type: ignore[union-attr]
        self.h[self._xi_rows[0]] = 0.0
        self.h[self._xi_rows[1]] = problem.structure.xi_max
        self.b[:n] = problem.structure.Fd @ z0
        self._z0 = z0

        self.q[: N * m] = cost.v.ravel()
        self.q[N * m : N * m + N * n] = cost.z.ravel()
        self.q[self._ixi] = cost.xi
        self._constant = cost.constant

    # ------------------------------------------------------------------ use
    def objective(self, x: ArrayLike) -> float:
        """``1/2 x^T P x + q^T x + constant`` (the eq. 11 / eq. 12 objective value)."""
        x = np.asarray(x, float)
        return float(0.5 * x @ (self.P @ x) + self.q @ x + self._constant)

    def max_violation(self, x: ArrayLike) -> float:
        """Largest residual of ``A x = b`` and excess of ``G x <= h`` at ``x``."""
        x = np.asarray(x, float)
        eq = float(np.max(np.abs(self.A @ x - self.b), initial=0.0))
        ineq = float(np.max(self.G @ x - self.h, initial=0.0))
        return max(eq, ineq)

    def scale(self) -> float:
        """``1 + max |rhs|`` over the right-hand sides (for relative tolerances)."""
        return 1.0 + max(float(np.max(np.abs(self.h), initial=0.0)), float(np.max(np.abs(self.b))))

    def unpack(self, x: ArrayLike) -> MPCPlan:
        """Split a solution into ``v_0..v_{N-1}``, ``z_0..z_N`` and ``xi``."""
        N, n, m = self.horizon, self.flat_dim, self.input_dim
        x = np.asarray(x, float)
        v = x[: N * m].reshape(N, m).copy()
        z = np.vstack([self._z0, x[N * m : N * m + N * n].reshape(N, n)])
        return MPCPlan(v=v, z=z, xi=float(x[self._ixi]))

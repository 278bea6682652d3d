"""The sparse QP behind the FMPC-CBF (eq. 11) and FMPC-CLF-CBF (eq. 12) filters.

Both filters solve, over ``N`` steps of the exact discrete flat dynamics (eq. 6), a QP with the
same constraints and a cost that differs only in its weights. ``SparseMPCQP`` builds the
matrices of that QP ONCE for a given horizon ``N``, flat dimension ``n``, flat input dimension
``m``, input-polytope row count ``p`` and CBF row capacity ``R``; every step only writes new
numbers into the ``.data`` arrays of the fixed CSC matrices (and into the right-hand sides)
through index maps computed at construction. The sparsity pattern therefore never changes
(explicit zeros are kept), which a persistent solver (PIQP ``update()``) needs.

Decision vector (``nv = N m + N n + 1``)::

    x = [v_0, ..., v_{N-1}, z_1, ..., z_N, xi]

``z_0 = z_t`` is not a variable: it enters through the right-hand sides. The QP is

    minimise    1/2 x^T P x + q^T x (+ a constant)
    subject to  A x = b        (dynamics:  z_{k+1} - F_d z_k - G_d v_k = 0,  k = 0..N-1)
                G x <= h       (CBF rows, input polytope, bounds on xi)

with, for CBF row ``i`` (``h_i(z) = b_i - a_i^T z``) and step ``k`` (``Delta h >= -alpha h + xi``
of eq. 11 rearranged)::

    a_i^T z_{k+1} - (1 - alpha) a_i^T z_k + xi  <=  alpha b_i          (k >= 1)
    a_i^T z_1 + xi  <=  alpha b_i + (1 - alpha) a_i^T z_t                (k = 0)

the frozen input polytope ``H v_k <= g`` for every ``k`` and ``-xi <= 0``, ``xi <= xi_max``.
The bounds on ``xi`` are inequality rows, not variable bounds, so that every solver sees the
same problem (ECOS through qpsolvers needs finite variable bounds on every variable).

CBF rows are stored in a block of fixed capacity ``R``; a step that uses ``r < R`` rows writes
zero coefficients for ``a`` in the unused ones and a large finite right-hand side
(``INACTIVE_BOUND``; never ``inf``, which breaks a PIQP ``update()``): they read
``xi <= INACTIVE_BOUND`` and cannot bind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from qpsolvers import Problem

from fmpc_shield._validate import finite_array, nonnegative_float, real_float

__all__ = ["INACTIVE_BOUND", "MPCPlan", "SparseMPCQP"]

Array = NDArray[np.float64]
IndexArray = NDArray[np.intp]

#: Right-hand side of an unused (padded) CBF row: large, finite, and far above any ``xi_max``.
INACTIVE_BOUND = 1.0e6


@dataclass(frozen=True)
class MPCPlan:
    """A QP solution unpacked into the horizon.

    Attributes:
        v: flat inputs ``v_0..v_{N-1}``, shape ``(N, m)``.
        z: flat states ``z_0..z_N`` (``z_0 = z_t``), shape ``(N + 1, n)``.
        xi: the CBF slack.
    """

    v: Array
    z: Array
    xi: float


def _csc_pattern(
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
        raise ValueError("internal error: duplicate entries in a sparsity pattern")
    indptr = np.zeros(shape[1] + 1, dtype=np.int64)
    np.cumsum(np.bincount(cols, minlength=shape[1]), out=indptr[1:])
    matrix = sp.csc_matrix((np.zeros(rows.size), rows[order].astype(np.int64), indptr), shape=shape)
    matrix.has_sorted_indices = True
    slot = np.empty(rows.size, dtype=np.intp)
    slot[order] = np.arange(rows.size, dtype=np.intp)
    return matrix, slot


class SparseMPCQP:
    """The fixed-pattern sparse QP of eq. 11 / eq. 12 (see the module docstring for the layout).

    Args:
        Fd, Gd: discrete flat dynamics ``z+ = F_d z + G_d v`` (eq. 6), ``(n, n)`` and ``(n, m)``.
        horizon: ``N >= 1``.
        n_rows: capacity ``R >= 0`` of the CBF row block (rows of the safe-set polytope).
        n_input_rows: number ``p`` of rows of the input polytope ``H v <= g``.
        alpha: the CBF rate ``0 < alpha <= 1`` of eq. 11.
        v_hessian: ``(N, m, m)`` symmetric PSD blocks, the cost ``1/2 v_k^T V_k v_k``.
        z_hessian: ``(N, n, n)`` symmetric PSD blocks, the cost ``1/2 z_k^T Z_k z_k`` on
            ``z_1..z_N`` (row ``k - 1`` of the array belongs to ``z_k``).
        regularization: ``>= 0`` added to every diagonal entry of ``P`` that is zero (variables
            with no quadratic cost, and ``xi``). Default 0 (the exact QP); a solver that needs a
            positive-definite ``P`` (ECOS through qpsolvers) gets a tiny one (``1e-9``), which
            moves the optimum by about ``1e-9 |x|^2``.

    The Hessian is fixed at construction; its pattern is the union of the blocks' nonzeros and
    the full diagonal (explicit zeros where a variable has no quadratic cost). The linear cost
    (``set_linear_cost``) and the constraint data (``update``) change from step to step.

    Attributes:
        P, A, G: the CSC matrices (their patterns never change).
        q, b, h: the dense vectors.
        num_variables, num_rows: sizes.
    """

    def __init__(
        self,
        Fd: ArrayLike,
        Gd: ArrayLike,
        horizon: int,
        n_rows: int,
        n_input_rows: int,
        alpha: float,
        v_hessian: ArrayLike,
        z_hessian: ArrayLike,
        regularization: float = 0.0,
    ) -> None:
        Fd = finite_array(Fd, "Fd")
        if Fd.ndim != 2 or Fd.shape[0] != Fd.shape[1]:
            raise ValueError(f"Fd must be a square matrix, got shape {Fd.shape}")
        n = Fd.shape[0]
        Gd = finite_array(Gd, "Gd")
        if Gd.ndim != 2 or Gd.shape[0] != n:
            raise ValueError(f"Gd must have shape ({n}, m), got {Gd.shape}")
        m = Gd.shape[1]
        for value, name, low in ((horizon, "horizon", 1), (n_rows, "n_rows", 0)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise TypeError(f"{name} must be an integer, got {value!r}")
            if value < low:
                raise ValueError(f"{name} must be >= {low}, got {value}")
        if isinstance(n_input_rows, bool) or not isinstance(n_input_rows, (int, np.integer)):
            raise TypeError(f"n_input_rows must be an integer, got {n_input_rows!r}")
        if n_input_rows < 0:
            raise ValueError(f"n_input_rows must be >= 0, got {n_input_rows}")
        alpha = real_float(alpha, "alpha")
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha must satisfy 0 < alpha <= 1, got {alpha}")
        N, R, p = int(horizon), int(n_rows), int(n_input_rows)
        regularization = nonnegative_float(regularization, "regularization")
        Vh = finite_array(v_hessian, "v_hessian", shape=(N, m, m))
        Zh = finite_array(z_hessian, "z_hessian", shape=(N, n, n))
        for name, blocks in (("v_hessian", Vh), ("z_hessian", Zh)):
            if not np.allclose(blocks, np.swapaxes(blocks, 1, 2), rtol=1e-12, atol=1e-14):
                raise ValueError(f"{name} blocks must be symmetric")
            if np.min(np.linalg.eigvalsh(blocks)) < -1e-10 * max(1.0, float(np.abs(blocks).max())):
                raise ValueError(f"{name} blocks must be positive semi-definite")

        self.horizon, self.flat_dim, self.input_dim = N, n, m
        self.n_rows, self.n_input_rows, self.alpha = R, p, alpha
        self.Fd, self.Gd = Fd, Gd
        nv = N * m + N * n + 1
        self.num_variables = nv
        self.num_rows = N * R + N * p + 2
        self._iv = np.arange(N * m).reshape(N, m)  # column of v_k[j]
        self._iz = N * m + np.arange(N * n).reshape(N, n)  # column of z_{k+1}[j]
        self._ixi = nv - 1
        self._build_hessian(Vh, Zh, regularization)
        self._build_dynamics()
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
        self.P, slot = _csc_pattern(rows, cols, (nv, nv))
        values = np.concatenate([Vh[kv, rv, cv], Zh[kz, rz, cz], [0.0]])
        values[(rows == cols) & (values == 0.0)] = regularization
        self.P.data[slot] = values

    def _build_dynamics(self) -> None:
        """``A x = b``: row ``k n + j`` is ``z_{k+1}[j] - (F_d z_k)[j] - (G_d v_k)[j] = 0``.

        ``A`` is constant; its pattern holds the nonzeros of ``F_d`` and ``G_d`` (fixed here).
        """
        N, n, nv = self.horizon, self.flat_dim, self.num_variables
        eq = np.arange(N * n).reshape(N, n)
        fr, fc = np.nonzero(self.Fd)
        gr, gc = np.nonzero(self.Gd)
        k_all, k_prev = np.arange(N), np.arange(1, N)
        rows = [eq.ravel(), eq[k_prev][:, fr].ravel(), eq[k_all][:, gr].ravel()]
        cols = [
            self._iz.ravel(),
            self._iz[k_prev - 1][:, fc].ravel(),
            self._iv[k_all][:, gc].ravel(),
        ]
        vals = [
            np.ones(N * n),
            np.broadcast_to(-self.Fd[fr, fc], (N - 1, fr.size)).ravel(),
            np.broadcast_to(-self.Gd[gr, gc], (N, gr.size)).ravel(),
        ]
        self.A, slot = _csc_pattern(np.concatenate(rows), np.concatenate(cols), (N * n, nv))
        self.A.data[slot] = np.concatenate(vals)
        self.b = np.zeros(N * n)

    def _build_inequalities(self) -> None:
        N, n, m, R, p, nv = (
            self.horizon,
            self.flat_dim,
            self.input_dim,
            self.n_rows,
            self.n_input_rows,
            self.num_variables,
        )
        cbf = np.arange(N * R).reshape(N, R)  # row of (step k, CBF row i)
        inp = N * R + np.arange(N * p).reshape(N, p)  # row of (step k, input row j)
        xi_lo, xi_hi = N * R + N * p, N * R + N * p + 1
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
            "xi_bounds": (np.array([xi_lo, xi_hi]), np.array([self._ixi, self._ixi])),
        }
        sizes = [g[0].size for g in groups.values()]
        rows = np.concatenate([np.ravel(g[0]) for g in groups.values()])
        cols = np.concatenate([np.ravel(g[1]) for g in groups.values()])
        self.G, slot = _csc_pattern(rows, cols, (self.num_rows, nv))
        bounds = np.cumsum([0, *sizes])
        self._slot = {
            name: slot[bounds[i] : bounds[i + 1]].reshape(np.shape(groups[name][0]))
            for i, name in enumerate(groups)
        }
        self.G.data[self._slot["xi"]] = 1.0
        self.G.data[self._slot["xi_bounds"]] = [-1.0, 1.0]
        self._cbf_rows, self._input_rows = cbf, inp
        self._xi_rows = (xi_lo, xi_hi)
        self.h = np.zeros(self.num_rows)
        self.h[cbf] = INACTIVE_BOUND

    # ------------------------------------------------------------------ per-step data
    def set_linear_cost(
        self,
        v_linear: ArrayLike,
        z_linear: ArrayLike,
        xi_linear: float,
        constant: float = 0.0,
    ) -> None:
        """Set ``q`` (``v_linear`` ``(N, m)`` on ``v_k``, ``z_linear`` ``(N, n)`` on ``z_1..z_N``,
        ``xi_linear`` on ``xi``) and the constant added by ``objective``."""
        N, n, m = self.horizon, self.flat_dim, self.input_dim
        self.q[: N * m] = finite_array(v_linear, "v_linear", shape=(N, m)).ravel()
        self.q[N * m : N * m + N * n] = finite_array(z_linear, "z_linear", shape=(N, n)).ravel()
        self.q[self._ixi] = real_float(xi_linear, "xi_linear")
        self._constant = real_float(constant, "constant")

    def update(
        self,
        z0: ArrayLike,
        rows_A: ArrayLike,
        rows_b: ArrayLike,
        H: ArrayLike,
        g: ArrayLike,
        xi_max: float,
    ) -> None:
        """Write one step's constraint data.

        Args:
            z0: the current flat state ``z_t``, shape ``(n,)``.
            rows_A, rows_b: the safe-set polytope ``A z <= b`` (``h_i = b_i - a_i^T z``), with
                ``r <= n_rows`` rows; rows ``r..n_rows-1`` become inactive.
            H, g: the input polytope ``H v <= g`` frozen at ``z_t``, ``(p, m)`` and ``(p,)``.
            xi_max: upper bound on the slack, ``>= 0``.
        """
        N, n, m, R, p = self.horizon, self.flat_dim, self.input_dim, self.n_rows, self.n_input_rows
        z0 = finite_array(z0, "z0", shape=(n,))
        rows_A = finite_array(rows_A, "rows_A")
        if rows_A.ndim != 2 or rows_A.shape[1] != n or rows_A.shape[0] > R:
            raise ValueError(f"rows_A must have shape (r, {n}) with r <= {R}, got {rows_A.shape}")
        r = rows_A.shape[0]
        rows_b = finite_array(rows_b, "rows_b", shape=(r,))
        H = finite_array(H, "H", shape=(p, m))
        g = finite_array(g, "g", shape=(p,))
        xi_max = nonnegative_float(xi_max, "xi_max")
        alpha = self.alpha

        a_full = np.zeros((R, n))
        a_full[:r] = rows_A
        data = self.G.data
        data[self._slot["next"]] = a_full
        data[self._slot["prev"]] = -(1.0 - alpha) * a_full
        data[self._slot["input"]] = H

        h_cbf = np.full((N, R), INACTIVE_BOUND)
        h_cbf[:, :r] = alpha * rows_b
        h_cbf[0, :r] += (1.0 - alpha) * (rows_A @ z0)
        self.h[self._cbf_rows] = h_cbf
        self.h[self._input_rows] = g
        self.h[self._xi_rows[0]] = 0.0
        self.h[self._xi_rows[1]] = xi_max
        self.b[:n] = self.Fd @ z0
        self._z0 = z0

    # ------------------------------------------------------------------ use
    def problem(self) -> Problem:
        """The current QP as a ``qpsolvers.Problem`` (shares this object's arrays)."""
        return Problem(self.P, self.q, self.G, self.h, self.A, self.b)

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
        """``1 + max |rhs|`` over the active right-hand sides (for relative tolerances)."""
        h = self.h[np.abs(self.h) < INACTIVE_BOUND]
        return 1.0 + max(float(np.max(np.abs(h), initial=0.0)), float(np.max(np.abs(self.b))))

    def unpack(self, x: ArrayLike) -> MPCPlan:
        """Split a solution into ``v_0..v_{N-1}``, ``z_0..z_N`` and ``xi``."""
        N, n, m = self.horizon, self.flat_dim, self.input_dim
        x = np.asarray(x, float)
        v = x[: N * m].reshape(N, m).copy()
        z = np.vstack([self._z0, x[N * m : N * m + N * n].reshape(N, n)])
        return MPCPlan(v=v, z=z, xi=float(x[self._ixi]))

"""The sparse QPs behind the FMPC-CBF (eq. 11) and FMPC-CLF-CBF (eq. 12) filters.

Both filters solve, over ``N`` steps of the exact discrete flat dynamics (eq. 6), a QP with the
same constraints and a cost that differs only in its weights. Two fixed-pattern builders write
that QP: each builds its CSC matrices ONCE for a given horizon ``N``, flat dimension ``n``,
flat input dimension ``m``, input-row count and CBF row capacity ``R``; every step only writes
new numbers into the ``.data`` arrays of the fixed matrices (and into the right-hand sides and
bounds) through index maps computed at construction. The sparsity pattern therefore never
changes (explicit zeros are kept), which a persistent solver (PIQP ``update()``,
``fmpc_shield.solvers``) needs.

* ``SparseMPCQP``: the QP as written in eq. 11 over ``v`` and ``z``, the input polytope
  ``H v_k <= g`` as inequality rows and the bounds on ``xi`` as rows too (every solver sees
  the same problem: the reference formulation, solved through ``qpsolvers``).
* ``ReducedMPCQP``: the same QP over ``z`` only. For an integrator chain the last block row of
  the dynamics gives ``v_k`` from ``z_k`` and ``z_{k+1}``, so the inputs and their dynamics
  rows are eliminated; the input set becomes ``N p`` rows on ``z`` (two-sided for a
  parallelepiped, ``Parallelepiped``), ``0 <= xi <= xi_max`` variable bounds. Same optimum,
  about a third less PIQP time at the paper's size.

Decision vector of ``SparseMPCQP`` (``nv = N m + N n + 1``)::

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
In ``SparseMPCQP`` the bounds on ``xi`` are inequality rows, not variable bounds, so that every
solver sees the same problem (ECOS through qpsolvers needs finite variable bounds on every
variable).

CBF rows are stored in a block of fixed capacity ``R``; a step that uses ``r < R`` rows leaves
the others inert. ``SparseMPCQP`` writes zero coefficients for ``a`` and a large finite
right-hand side (``INACTIVE_BOUND``; never ``inf``, which breaks a PIQP ``update()``): they
read ``xi <= INACTIVE_BOUND`` and cannot bind. ``ReducedMPCQP`` also zeroes their ``xi``
coefficient, so they read ``0 <= PAD_BOUND``: measured with PIQP, padded rows that keep ``xi``
and a bound of ``1e6`` raise the interior-point iteration count from about 12 to about 19.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from qpsolvers import Problem

from fmpc_shield._validate import finite_array, nonnegative_float, real_float

__all__ = [
    "INACTIVE_BOUND",
    "PAD_BOUND",
    "MPCPlan",
    "Parallelepiped",
    "ReducedMPCQP",
    "SparseMPCQP",
    "reducible",
]

Array = NDArray[np.float64]
IndexArray = NDArray[np.intp]

#: Right-hand side of an unused (padded) CBF row: large, finite, and far above any ``xi_max``.
INACTIVE_BOUND = 1.0e6
#: Right-hand side of an unused (padded) CBF row of ``ReducedMPCQP``, whose coefficients are
#: all zero (it reads ``0 <= PAD_BOUND``).
PAD_BOUND = 1.0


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


def _check_structure(
    Fd: ArrayLike,
    Gd: ArrayLike,
    horizon: object,
    n_rows: object,
    alpha: object,
    v_hessian: ArrayLike,
    z_hessian: ArrayLike,
) -> tuple[Array, Array, int, int, float, Array, Array]:
    """Validate the arguments shared by the QP builders; ``(Fd, Gd, N, R, alpha, Vh, Zh)``."""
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
    alpha = real_float(alpha, "alpha")
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha must satisfy 0 < alpha <= 1, got {alpha}")
    N, R = int(horizon), int(n_rows)  # type: ignore[call-overload]
    Vh = finite_array(v_hessian, "v_hessian", shape=(N, m, m))
    Zh = finite_array(z_hessian, "z_hessian", shape=(N, n, n))
    for name, blocks in (("v_hessian", Vh), ("z_hessian", Zh)):
        if not np.allclose(blocks, np.swapaxes(blocks, 1, 2), rtol=1e-12, atol=1e-14):
            raise ValueError(f"{name} blocks must be symmetric")
        if np.min(np.linalg.eigvalsh(blocks)) < -1e-10 * max(1.0, float(np.abs(blocks).max())):
            raise ValueError(f"{name} blocks must be positive semi-definite")
    return Fd, Gd, N, R, alpha, Vh, Zh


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
        P, A, G: the CSC matrices (their patterns never change; ``P`` and ``A`` not their
            numbers either: ``static_matrices``).
        q, b, h: the dense vectors.
        num_variables, num_rows: sizes.
    """

    static_matrices = ("P", "A")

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
        Fd, Gd, N, R, alpha, Vh, Zh = _check_structure(
            Fd, Gd, horizon, n_rows, alpha, v_hessian, z_hessian
        )
        n, m = Gd.shape
        if isinstance(n_input_rows, bool) or not isinstance(n_input_rows, (int, np.integer)):
            raise TypeError(f"n_input_rows must be an integer, got {n_input_rows!r}")
        if n_input_rows < 0:
            raise ValueError(f"n_input_rows must be >= 0, got {n_input_rows}")
        p = int(n_input_rows)
        regularization = nonnegative_float(regularization, "regularization")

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


# ---------------------------------------------------------------------------------- box form
@dataclass(frozen=True, eq=False)
class Parallelepiped:
    """An input polytope of the form ``{v : lo <= M v <= hi}`` with ``M`` invertible.

    Attributes:
        M: ``(m, m)`` invertible; ``w = M v`` are the box coordinates.
        T: ``M^-1`` (``v = T w``).
        lo, hi: ``(m,)`` bounds on ``w``, ``lo <= hi``.
    """

    M: Array
    T: Array
    lo: Array
    hi: Array

    @classmethod
    def from_polytope(cls, H: ArrayLike, g: ArrayLike, tol: float = 1e-12) -> Parallelepiped | None:
        """``{H v <= g}`` as a parallelepiped, or None when it is not one.

        It is one when its ``2 m`` rows come in pairs of opposite normals
        (``H_j = -c H_i``, ``c > 0``, to within ``tol`` on the unit normals) whose ``m``
        representatives are linearly independent; then ``H_i v <= g_i`` and ``H_j v <= g_j`` read
        ``-g_j / c <= H_i v <= g_i``. An empty one (``lo > hi``) also gives None.
        """
        H = np.asarray(H, dtype=float)
        g = np.asarray(g, dtype=float)
        if H.ndim != 2 or g.shape != (H.shape[0],):
            return None
        p, m = H.shape
        if p != 2 * m or m < 1:
            return None
        if m == 2:  # the planar case (every flat car), in scalar arithmetic: no array overhead
            return cls._planar(H, g, tol)
        norms = np.sqrt(np.einsum("ij,ij->i", H, H))
        if not np.all(norms > 0.0):
            return None
        unit = H / norms[:, None]
        cos = unit @ unit.T
        partner = np.argmin(cos, axis=1)
        rows = np.arange(p)
        if not (
            np.all(cos[rows, partner] <= -1.0 + tol)
            and np.all(partner[partner] == rows)
            and np.all(partner != rows)
        ):
            return None
        reps = rows[rows < partner]
        if reps.size != m:
            return None
        mates = partner[reps]
        M = H[reps]
        # Linear independence, scale-free: |det M| against the product of its row norms.
        if abs(float(np.linalg.det(M))) <= 1e-12 * float(np.prod(norms[reps])):
            return None
        T = np.linalg.inv(M)
        hi = g[reps]
        lo = -g[mates] * norms[reps] / norms[mates]
        if np.any(lo > hi):
            return None
        return cls(M, T, lo, hi)

    @classmethod
    def _planar(cls, H: Array, g: Array, tol: float) -> Parallelepiped | None:
        """``from_polytope`` for ``m = 2`` (four rows), the same tests on Python floats."""
        rows = H.tolist()
        norms = [math.hypot(a, b) for a, b in rows]
        if min(norms) <= 0.0:
            return None
        unit = [(a / nr, b / nr) for (a, b), nr in zip(rows, norms, strict=True)]
        partner = []
        for i, (a, b) in enumerate(unit):
            cos = [a * c + b * d for c, d in unit]
            j = min(range(4), key=cos.__getitem__)
            if j == i or cos[j] > -1.0 + tol:
                return None
            partner.append(j)
        if any(partner[partner[i]] != i for i in range(4)):
            return None
        reps = [i for i in range(4) if i < partner[i]]
        if len(reps) != 2:
            return None
        (a, b), (c, d) = rows[reps[0]], rows[reps[1]]
        det = a * d - b * c
        if abs(det) <= 1e-12 * norms[reps[0]] * norms[reps[1]]:
            return None
        gl = g.tolist()
        hi = [gl[i] for i in reps]
        lo = [-gl[partner[i]] * norms[i] / norms[partner[i]] for i in reps]
        if lo[0] > hi[0] or lo[1] > hi[1]:
            return None
        M = np.array([[a, b], [c, d]])
        T = np.array([[d, -b], [-c, a]]) / det
        return cls(M, T, np.array(lo), np.array(hi))

    def vertices(self) -> Array:
        """The ``2^m`` vertices ``T c``, ``c`` the corners of ``[lo, hi]``; shape ``(2^m, m)``."""
        m = self.lo.size
        bits = (np.arange(2**m)[:, None] >> np.arange(m)) & 1  # (2^m, m)
        corners = np.where(bits == 1, self.hi, self.lo)
        return corners @ self.T.T


#: The attributes of a ``ReducedMPCQP`` that ``with_rows`` shares (never written after
#: construction).
_REDUCED_SHARED = (
    "horizon",
    "flat_dim",
    "input_dim",
    "n_input_rows",
    "alpha",
    "Fd",
    "Gd",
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


class ReducedMPCQP:
    """The QP of eq. 11 / eq. 12 over the states only: the inputs eliminated by the dynamics.

    The same problem as ``SparseMPCQP`` (same cost, same constraints, same optimum), for any
    discrete model ``z+ = F_d z + G_d v`` whose last ``m`` rows of ``G_d`` form an invertible
    block ``G_t`` (an integrator chain: ``G_t = dt I``, the highest derivative). Those rows of
    the dynamics give the input, ``v_k = T (z_{k+1}^t - F_t z_k)`` with ``T = G_t^-1`` and
    ``F_t`` the last ``m`` rows of ``F_d``, and the other rows become equality constraints
    without ``v``. Decision vector (``nv = N n + 1``)::

        x = [z_1, ..., z_N, xi],   v = D x + e   (D constant; e = -T F_t z_t in block 0)

        minimise    1/2 sum_k v_k^T V_k v_k + c_k^T v_k + 1/2 z_k^T Z_k z_k + d_k^T z_k
                    + q_xi xi (+ a constant)     (= 1/2 x^T P x + q^T x + const, P constant)
        subject to  z_{k+1}^l - C z_{k+1}^t - K z_k = 0     k = 0..N-1   (C = G_l T,
                                                                K = F_l - C F_t; l: the other
                                                                n - m rows)
                    a_i^T z_{k+1} - (1 - alpha) a_i^T z_k + xi <= alpha b_i   (CBF, as in
                                            SparseMPCQP, for k >= row_starts[i])
                    lo <= L v_k <= hi                        k = 0..N-1   (input rows)
                    0 <= xi <= xi_max                                     (variable bounds)

    The input set is given as ``p`` two-sided rows ``lo <= L v <= hi`` (``lo`` may be
    ``-inf``): a polytope ``H v <= g`` as ``(H, -inf, g)``, a parallelepiped as
    ``(M, lo, hi)`` with ``p = m`` rows (fewer rows: preferred). Rows are scaled to unit norm.
    Compared with ``SparseMPCQP`` this drops the ``N m`` input variables and ``N m`` equality
    rows (measured with PIQP at the paper's size: the same iteration count and about a third
    less time per solve). ``P`` and ``A`` never change; ``G``'s input block changes with ``L``.

    CBF slot ``j`` carries its constraint only at steps ``k >= row_starts[j]``: the caller puts
    a row into a slot only when its constraints at the earlier steps are implied by the rest of
    the QP (``fmpc_shield.mpc.RowPruner.first_binding_step``), so the optimum is unchanged.
    Most rows cannot bind early in the horizon (the car cannot get there yet); measured on the
    paper's closed loop (start steps rounded down to 3 levels) this keeps about half of the CBF
    constraints (mean 216 of 413), and PIQP's time grows about linearly with their number.
    Unused slots (``r < n_rows``) get all-zero coefficients (``xi`` included) and the bound
    ``PAD_BOUND``: they read ``0 <= PAD_BOUND``.

    Args:
        Fd, Gd, horizon, n_rows, alpha, v_hessian, z_hessian: as for ``SparseMPCQP``.
        n_input_rows: number ``p`` of input rows ``L`` (``>= 0``).
        row_starts: ``n_rows`` integers in ``[0, N - 1]``, the first step of each CBF slot
            (default all 0: every step).

    Raises:
        ValueError: the last ``m`` rows of ``Gd`` are not invertible (and the checks of
            ``SparseMPCQP``).

    Attributes:
        P, A, G: the CSC matrices (their patterns never change; ``P`` and ``A`` not their
            numbers either: ``static_matrices``).
        q, b, h_l, h_u, x_l, x_u: the dense vectors (``h`` is ``h_u``).
        num_variables, num_rows: sizes.
    """

    static_matrices = ("P", "A")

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
        row_starts: Sequence[int] | None = None,
    ) -> None:
        Fd, Gd, N, R, alpha, Vh, Zh = _check_structure(
            Fd, Gd, horizon, n_rows, alpha, v_hessian, z_hessian
        )
        n, m = Gd.shape
        if isinstance(n_input_rows, bool) or not isinstance(n_input_rows, (int, np.integer)):
            raise TypeError(f"n_input_rows must be an integer, got {n_input_rows!r}")
        if n_input_rows < 0:
            raise ValueError(f"n_input_rows must be >= 0, got {n_input_rows}")
        p = int(n_input_rows)
        if not reducible(Gd):
            raise ValueError(
                f"Gd: its last {m} rows must form an invertible block (an integrator chain) "
                "to eliminate the inputs; use SparseMPCQP"
            )
        self.horizon, self.flat_dim, self.input_dim = N, n, m
        self.n_input_rows, self.alpha = p, alpha
        self.Fd, self.Gd = Fd, Gd
        nl = n - m
        T = np.linalg.inv(Gd[nl:])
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
        self.A, slot = _csc_pattern(rows, cols, (N * nl, nv))
        self.A.data[slot] = np.concatenate(
            [np.ones(N * nl), np.tile(-C[cr, cc], N), np.tile(-K[kr, kc], N - 1)]
        )
        self._fcols = np.flatnonzero(np.any(self._TFt != 0.0, axis=0))  # z_k columns of T F_t
        self._build_rows(R, row_starts)

    def with_rows(self, n_rows: int, row_starts: Sequence[int] | None = None) -> ReducedMPCQP:
        """The same QP with another CBF block (capacity ``n_rows``, ``row_starts``).

        The constant parts (model, cost Hessian ``P``, equality matrix ``A``) are shared with
        this QP (they are never written after construction); the rest is new. Much cheaper
        than a new ``ReducedMPCQP`` (no sparse products).
        """
        if isinstance(n_rows, bool) or not isinstance(n_rows, (int, np.integer)) or n_rows < 0:
            raise ValueError(f"n_rows must be an integer >= 0, got {n_rows!r}")
        other = object.__new__(ReducedMPCQP)
        for name in _REDUCED_SHARED:
            setattr(other, name, getattr(self, name))
        other._build_rows(int(n_rows), row_starts)
        return other

    def _build_rows(self, R: int, row_starts: Sequence[int] | None) -> None:
        """The per-structure part: ``G`` (CBF slots and input rows), bounds and vectors."""
        N, n, m, p = self.horizon, self.flat_dim, self.input_dim, self.n_input_rows
        nv, nl = self.num_variables, self.flat_dim - self.input_dim
        if row_starts is None:
            starts = np.zeros(R, dtype=np.intp)
        else:
            starts = np.asarray(row_starts)
            if starts.shape != (R,) or (R and not np.issubdtype(starts.dtype, np.integer)):
                raise ValueError(f"row_starts must be {R} integers, got {row_starts!r}")
            if np.any(starts < 0) or np.any(starts > N - 1):
                raise ValueError(f"row_starts must lie in [0, {N - 1}], got {row_starts!r}")
            starts = starts.astype(np.intp)
        self.n_rows = R
        self.row_starts = tuple(int(k) for k in starts)
        # The CBF constraints kept: slot j at steps k >= row_starts[j], ordered by (k, j).
        kk, jj = np.nonzero(np.arange(N)[:, None] >= starts[None, :])
        nc = kk.size
        self._cbf_k, self._cbf_j = kk, jj
        self.num_rows = nc + N * p
        iz = np.arange(N * n).reshape(N, n)
        top = iz[:, nl:]

        # G: the kept CBF constraints (nc), then the input rows (N p).
        cbf = np.arange(nc)
        after = kk >= 1  # constraints with a z_k term (k >= 1)
        inp = nc + np.arange(N * p).reshape(N, p)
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
        )
        sizes = [gr.size for gr, _ in groups]
        rows = np.concatenate([np.ravel(gr) for gr, _ in groups])
        cols = np.concatenate([np.ravel(gc) for _, gc in groups])
        self.G, slot = _csc_pattern(rows, cols, (self.num_rows, nv))
        bounds = np.cumsum([0, *sizes])
        shapes = [gr.shape for gr, _ in groups]
        (
            self._slot_next,
            self._slot_prev,
            self._slot_xi,
            self._slot_in_next,
            self._slot_in_prev,
        ) = (slot[bounds[i] : bounds[i + 1]].reshape(shapes[i]) for i in range(len(groups)))
        self._cbf_after = after
        self.h_l = np.full(self.num_rows, -np.inf)
        self.h_u = np.full(self.num_rows, PAD_BOUND)
        self.h_u[inp] = 0.0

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

    @property
    def h(self) -> Array:
        """The upper bounds ``h_u`` (``G x <= h_u``; also ``h_l <= G x``)."""
        return self.h_u

    # ------------------------------------------------------------------ per-step data
    def _write_cost(self) -> None:
        """``q = D^T (W e + c) + d`` and the constant ``1/2 e^T W e + c^T e`` (``e``: ``z_t``)."""
        We = self._W @ self._e
        self.q[:] = self._Dt @ (We + self._v_linear)  # D has no xi column: q[xi] = 0 here
        self.q[: self._ixi] += self._z_linear
        self.q[self._ixi] = self._xi_linear
        self._offset = 0.5 * float(self._e @ We) + float(self._v_linear @ self._e)

    def set_linear_cost(
        self,
        v_linear: ArrayLike,
        z_linear: ArrayLike,
        xi_linear: float,
        constant: float = 0.0,
    ) -> None:
        """Set the linear cost in the original variables (``v_linear`` ``(N, m)`` on ``v_k``,
        ``z_linear`` ``(N, n)`` on ``z_1..z_N``, ``xi_linear`` on ``xi``) and the constant added
        by ``objective``."""
        N, n, m = self.horizon, self.flat_dim, self.input_dim
        self._v_linear = finite_array(v_linear, "v_linear", shape=(N, m)).ravel()
        self._z_linear = finite_array(z_linear, "z_linear", shape=(N, n)).ravel()
        self._xi_linear = real_float(xi_linear, "xi_linear")
        self._constant = real_float(constant, "constant")
        self._write_cost()

    def update(
        self,
        z0: ArrayLike,
        rows_A: ArrayLike,
        rows_b: ArrayLike,
        L: ArrayLike,
        lo: ArrayLike,
        hi: ArrayLike,
        xi_max: float,
    ) -> None:
        """Write one step's constraint data.

        Args:
            z0: the current flat state ``z_t``, shape ``(n,)``.
            rows_A, rows_b: the safe-set polytope ``A z <= b`` with ``r <= n_rows`` rows; rows
                ``r..n_rows-1`` become inert.
            L, lo, hi: the input set ``lo <= L v <= hi`` frozen at ``z_t``: ``L`` ``(p, m)``
                finite with nonzero rows, ``hi`` finite, ``lo`` finite or ``-inf``,
                ``lo <= hi``.
            xi_max: upper bound on the slack, ``>= 0``.
        """
        n, m, R, p = self.flat_dim, self.input_dim, self.n_rows, self.n_input_rows
        z0 = finite_array(z0, "z0", shape=(n,))
        rows_A = finite_array(rows_A, "rows_A")
        if rows_A.ndim != 2 or rows_A.shape[1] != n or rows_A.shape[0] > R:
            raise ValueError(f"rows_A must have shape (r, {n}) with r <= {R}, got {rows_A.shape}")
        r = rows_A.shape[0]
        rows_b = finite_array(rows_b, "rows_b", shape=(r,))
        L = finite_array(L, "L", shape=(p, m))
        hi = finite_array(hi, "hi", shape=(p,))
        lo = np.asarray(lo, dtype=float)
        if lo.shape != (p,) or np.any(np.isnan(lo)) or np.any(lo == np.inf):
            raise ValueError(f"lo must have shape ({p},), be finite or -inf, got {lo}")
        if np.any(lo > hi):
            raise ValueError("lo must be <= hi")
        norm = np.sqrt(np.einsum("ij,ij->i", L, L))
        if not np.all(norm > 0.0):
            raise ValueError("L must have nonzero rows")
        xi_max = nonnegative_float(xi_max, "xi_max")
        self._write(z0, rows_A, rows_b, L, norm, lo, hi, xi_max)

    def _write(
        self,
        z0: Array,
        rows_A: Array,
        rows_b: Array,
        L: Array,
        norm: Array,
        lo: Array,
        hi: Array,
        xi_max: float,
    ) -> None:
        """``update`` without the checks (for callers whose data is already validated;
        ``norm``: the row norms of ``L``)."""
        N, n, m, R, p = self.horizon, self.flat_dim, self.input_dim, self.n_rows, self.n_input_rows
        r = rows_A.shape[0]
        alpha = self.alpha
        data = self.G.data
        kk, jj = self._cbf_k, self._cbf_j
        nc = kk.size
        a_full = np.zeros((R, n))
        a_full[:r] = rows_A
        a_rows = a_full[jj]  # (nc, n): the row of each kept constraint
        data[self._slot_next] = a_rows
        data[self._slot_prev] = -(1.0 - alpha) * a_rows[self._cbf_after]
        used = jj < r
        data[self._slot_xi] = used
        b_full = np.full(R, PAD_BOUND / alpha)
        b_full[:r] = rows_b
        h_cbf = alpha * b_full[jj]  # unused slots: PAD_BOUND
        first = kk == 0
        h_cbf[first] += (1.0 - alpha) * (a_rows[first] @ z0)
        self.h_u[:nc] = h_cbf

        Ln = L / norm[:, None]
        LT, LTF = Ln @ self._T, Ln @ self._TFt
        data[self._slot_in_next] = LT
        data[self._slot_in_prev] = -LTF[:, self._fcols]
        shift = LTF @ z0  # k = 0: L T z_1^t - L T F_t z_t
        lo_n, hi_n = lo / norm, hi / norm
        h_l = self.h_l[nc:].reshape(N, p)
        h_u = self.h_u[nc:].reshape(N, p)
        h_l[:] = lo_n
        h_u[:] = hi_n
        h_l[0] += shift
        h_u[0] += shift

        self.x_u[self._ixi] = xi_max
        self.b[: n - m] = self._K @ z0
        self._e[:m] = -(self._TFt @ z0)
        self._z0 = z0
        self._write_cost()

    # ------------------------------------------------------------------ use
    def problem(self) -> Problem:
        """The current QP as a ``qpsolvers.Problem`` (finite lower row bounds as ``-G x <= -h_l``;
        ``xi``'s bounds as ``lb``/``ub``)."""
        low = np.isfinite(self.h_l)
        G = sp.vstack([self.G, -self.G[low]], format="csc")
        h = np.concatenate([self.h_u, -self.h_l[low]])
        return Problem(self.P, self.q, G, h, self.A, self.b, self.x_l, self.x_u)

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


def reducible(Gd: ArrayLike) -> bool:
    """True when the last ``m`` rows of ``Gd`` (``(n, m)``) form an invertible block, so that
    ``ReducedMPCQP`` can eliminate the inputs (always so for an integrator chain)."""
    Gd = np.asarray(Gd, dtype=float)
    if Gd.ndim != 2 or Gd.shape[0] < Gd.shape[1] or Gd.shape[1] < 1:
        return False
    top = Gd[Gd.shape[0] - Gd.shape[1] :]
    norms = np.linalg.norm(top, axis=1)
    if not np.all(norms > 0.0):
        return False
    return abs(float(np.linalg.det(top))) > 1e-12 * float(np.prod(norms))

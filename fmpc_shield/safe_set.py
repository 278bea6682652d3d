"""Convex approximation of the safe set around the current flat state (paper Section III).

The composite safe set ``C = {z : h_j(z) >= 0 for all j}`` (eq. 7) is replaced, at each step,
by a polytope ``{z : A z <= b}`` that lies inside ``C`` and contains the current flat state
``z_t`` (up to the thin shell a keep-in facet cuts off, see below). Each row gives an affine
barrier ``h_i(z) = b_i - a_i^T z`` (Section III-C) for the MPC of eq. 11.

* Keep-out barriers (the paper's "concave" barriers; ``{h < 0}`` convex): inflate the ellipsoid
  ``(z - d)^T Q (z - d)`` about ``d = z_t`` until it touches the barrier (eq. 9); the tangent
  plane of the ellipsoid at the contact point ``z*`` gives the row ``a = 2 Q (z* - d)``,
  ``b = a^T z*``. The ellipsoid is stretched along the direction of motion ``F z_t``
  (``stretch_matrix``; math.md section 5 fixes the paper's ambiguous ``Q``).
* Keep-in ellipsoids ``h = 1 - (z - p)^T W (z - p)`` (eq. 8): the convex hull of points on the
  unit ``c``-sphere (``c = rank W``) is mapped onto the ellipsoid (eq. 10).

Every row is scaled to a unit normal, so that ``h_i(z)`` is a signed distance in metres for
every barrier (math.md section 5: "the decision that matters most").

The facets of a keep-in ellipsoid depend only on the barrier, the flat dimension and the hull
size, so they are memoised (exactly: keyed on the bytes of the barrier's contents, see
``fmpc_shield.backup._barrier_key``, for the shipped ``KeepInEllipse`` and ``KeepInEllipsoid``
only); the ``Polytope`` that ``approximate_safe_set`` returns skips the re-validation of rows
it built itself when a cheap check shows that validation would pass.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import ConvexHull

from fmpc_shield._validate import finite_array, nonnegative_float, positive_float, positive_int
from fmpc_shield.backup import _barrier_key
from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    KeepInEllipse,
    KeepInEllipsoid,
    MovingBarrier,
    QuadraticKeepOut,
    rotation,
)

__all__ = [
    "DEFAULT_HULL_POINTS",
    "Polytope",
    "approximate_safe_set",
    "contact_points",
    "stretch_matrix",
    "unit_sphere_hull",
]

Array = NDArray[np.float64]

#: Points per axis of the cube grid for the keep-in hull. For ``c = 2`` this gives 24 facets,
#: which cover 98.7% of the ellipse area (math.md section 9: "about two dozen facets").
DEFAULT_HULL_POINTS = 7

#: Newton iteration cap for a contact point (eq. 9).
_MAX_ITER = 50
#: Secular-equation tolerance on ``q = (p - c)^T E (p - c)`` at the contact (``|q - 1|``).
_QUAD_TOL = 1e-12
#: General keep-out: boundary tolerance (m, as ``|h| / ||grad h||``) and relative
#: stationarity tolerance on ``||2 Q (z - d) + lam grad h||``.
_DIST_TOL = 1e-9
_STAT_TOL = 1e-9
#: Memory of the non-monotone line search of the general Newton iteration.
_NONMONOTONE = 5
_EPS = float(np.finfo(float).eps)
#: ``d`` counts as on a quadratic keep-out's boundary when ``q(d) - 1`` is below this.
_ON_BOUNDARY = 1e-10
#: Eigenvalues of a keep-in ``W`` below this fraction of the largest are treated as zero
#: (the same tolerance ``KeepInEllipsoid`` accepts for positive semi-definiteness).
_RANK_TOL = 1e-10
#: Tolerance on ``| ||a_i|| - 1 |`` accepted by ``Polytope``.
_UNIT_TOL = 1e-9
#: Keep-in facet sets memoised (``_keep_in_rows``).
_KEEP_IN_MEMO_SIZE = 64


def _frozen(arr: NDArray) -> NDArray:
    arr.setflags(write=False)
    return arr


# --------------------------------------------------------------------------------------------
# Polytope
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Polytope:
    """The safe-set approximation ``{z : A z <= b}`` (Section III-C).

    Each row is an affine barrier ``h_i(z) = b_i - a_i^T z`` with ``||a_i|| = 1``, so ``h_i`` is
    the signed distance (m) from ``z`` to the row's hyperplane, positive on the safe side.

    Attributes:
        A: ``(r, n)`` unit-norm rows.
        b: ``(r,)`` offsets.
        source: ``(r,)`` index into the ``barriers`` sequence that produced each row.
        fallback: ``(r,)`` True where a keep-out contact point (eq. 9) did not converge and a
            conservative tangent row was used instead (see ``approximate_safe_set``). Defaults
            to all False.

    The arrays are copied and made read-only.
    """

    A: Array
    b: Array
    source: NDArray[np.int64]
    fallback: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        try:
            A = np.array(self.A, dtype=float)
            b = np.array(self.b, dtype=float)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"Polytope: A and b must be arrays of real numbers ({exc})") from None
        if A.ndim != 2 or A.shape[1] < 1:
            raise ValueError(f"Polytope: A must be a 2-D array (r, n) with n >= 1, got {A.shape}")
        r = A.shape[0]
        if b.shape != (r,):
            raise ValueError(f"Polytope: b must have shape ({r},), got {b.shape}")
        if not (np.isfinite(A).all() and np.isfinite(b).all()):
            raise ValueError("Polytope: A and b must be finite (no NaN or inf)")
        source = np.array(self.source)
        if source.shape != (r,) or (r and source.dtype.kind not in "iu"):
            raise ValueError(
                f"Polytope: source must be an integer array of shape ({r},), got "
                f"{source.dtype} {source.shape}"
            )
        source = source.astype(np.int64, copy=False)
        if r and source.min() < 0:
            raise ValueError("Polytope: source indices must be >= 0")
        if r:
            dev = np.abs(np.einsum("ij,ij->i", A, A) - 1.0)
            if dev.max() > 2.0 * _UNIT_TOL:
                worst = int(np.argmax(dev))
                raise ValueError(
                    "Polytope: rows of A must have unit norm, row "
                    f"{worst} has norm {np.linalg.norm(A[worst]):.6g}"
                )
        if self.fallback is None:
            fallback = np.zeros(r, dtype=bool)
        else:
            fallback = np.array(self.fallback)
            if fallback.shape != (r,) or fallback.dtype != np.bool_:
                raise ValueError(
                    f"Polytope: fallback must be a bool array of shape ({r},), got "
                    f"{fallback.dtype} {fallback.shape}"
                )
        object.__setattr__(self, "A", _frozen(A))
        object.__setattr__(self, "b", _frozen(b))
        object.__setattr__(self, "source", _frozen(source))
        object.__setattr__(self, "fallback", _frozen(fallback))

    @classmethod
    def _from_rows(
        cls, A: Array, b: Array, source: NDArray[np.int64], fallback: NDArray[np.bool_]
    ) -> Polytope:
        """The ``Polytope`` of rows built by this module, without re-validating them.

        The arrays must be fresh (owned by no one else), of shapes ``(r, n)``, ``(r,)``,
        ``(r,)``, ``(r,)`` and dtypes float64, float64, int64 (``>= 0``) and bool: then the only
        checks of ``__post_init__`` that can fail are finiteness and unit norms, and they are
        made here, cheaply (the norm test is the same computation, and it also fails on a
        non-finite row of ``A``). If either fails, the full constructor runs and raises the same
        error as before (or accepts). The result equals ``Polytope(A, b, source, fallback)`` bit
        for bit.
        """
        if A.shape[0]:
            # A NaN or inf in A makes its row's deviation NaN or inf, failing the norm test; a
            # finite b @ b means a finite b (an overflow only sends it to the full check).
            dev = float(np.abs(np.einsum("ij,ij->i", A, A) - 1.0).max())
            if not (dev <= 2.0 * _UNIT_TOL and math.isfinite(float(b @ b))):
                return cls(A, b, source, fallback)
        out = object.__new__(cls)
        # As __post_init__, whose np.array copies keep the memory layout ("K"): a fresh, owned,
        # writeable C-ordered array needs no copy; a read-only one (memoised rows) is copied.
        for name, arr in (("A", A), ("b", b), ("source", source), ("fallback", fallback)):
            flags = arr.flags
            if not (flags.c_contiguous and flags.owndata and flags.writeable):
                arr = np.array(arr)
            object.__setattr__(out, name, _frozen(arr))
        return out

    @property
    def num_rows(self) -> int:
        """Number of rows ``r``."""
        return int(self.A.shape[0])

    @property
    def dim(self) -> int:
        """Dimension ``n`` of the flat state."""
        return int(self.A.shape[1])

    def h(self, z: ArrayLike) -> Array:
        """Affine barriers ``b - A z``, vectorised: ``(..., n) -> (..., r)``."""
        z = np.asarray(z, dtype=float)
        if z.ndim == 0 or z.shape[-1] != self.dim:
            raise ValueError(
                f"Polytope.h: z must have last dimension {self.dim}, got shape {z.shape}"
            )
        return self.b - z @ self.A.T

    def contains(self, z: ArrayLike, tol: float = 0.0) -> bool | NDArray[np.bool_]:
        """``all(h(z) >= -tol)``: a bool for one state ``(n,)``, an array for ``(..., n)``."""
        tol = nonnegative_float(tol, "tol")
        inside = np.all(self.h(z) >= -tol, axis=-1)
        return bool(inside) if inside.ndim == 0 else inside


# --------------------------------------------------------------------------------------------
# The stretched ellipsoid (Section III-A, math.md section 5)
# --------------------------------------------------------------------------------------------


def _stretch(z: Array, beta: float, q: int) -> Array:
    n = z.size
    zdot = np.zeros(n)
    zdot[: n - q] = z[q:]
    norm = float(np.sqrt(zdot @ zdot))
    if norm == 0.0:
        return np.eye(n)
    zhat = zdot / norm
    return np.eye(n) + (1.0 / beta**2 - 1.0) * np.outer(zhat, zhat)


def stretch_matrix(z: ArrayLike, beta: float, output_dim: int = 2) -> Array:
    """The inflation metric ``Q`` of eq. 9, stretched along the direction of motion.

    ``zhat`` is the unit vector of the autonomous flat derivative ``F z`` (eq. 5): for a chain
    of integrators on ``output_dim = m`` outputs, ``F z = [z_m, ..., z_{n-1}, 0, ..., 0]``
    (for the car, ``m = 2``: ``[z3, z4, 0, 0]``). With ``R = [zhat, Null(zhat^T)]``,

        Q = R diag(1 / beta^2, 1, ..., 1) R^T = I + (1 / beta^2 - 1) zhat zhat^T,

    so the level sets of ``(z - d)^T Q (z - d)`` have semi-axis ``beta`` (relative) along
    ``zhat``: a larger ``beta`` gives more room along the motion (math.md section 5 fixes the
    paper's ``Q = R^T M M R``, which shrinks the ellipsoid along ``zhat`` instead). If
    ``F z = 0`` the direction is undefined and ``beta = 1`` is used: ``Q = I``.

    Args:
        z: current flat state, shape ``(n,)``, ``n`` a multiple of ``output_dim``.
        beta: stretch factor, ``> 0``.
        output_dim: number of flat outputs ``m``.
    """
    z = finite_array(z, "z")
    if z.ndim != 1:
        raise ValueError(f"z must be a 1-D flat state, got shape {z.shape}")
    beta = positive_float(beta, "beta")
    q = positive_int(output_dim, "output_dim")
    if z.size % q != 0:
        raise ValueError(
            f"z: its dimension {z.size} must be a multiple of output_dim = {q} "
            "(flat state of an integrator chain)"
        )
    return _stretch(z, beta, q)


# --------------------------------------------------------------------------------------------
# Keep-out contact points (eq. 9)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Contacts:
    """Contact points and their unit rows for a group of keep-out barriers."""

    z_star: Array  # (k, n)
    lam: Array  # (k,)
    A: Array  # (k, n), unit rows
    b: Array  # (k,)
    fallback: NDArray[np.bool_]  # (k,)


def _quadratic_contacts(
    d: Array,
    Q: Array,
    centers: Array,
    E: Array,
    scale: Array,
    index: Sequence[int],
    name: str,
    max_iter: int = _MAX_ITER,
) -> _Contacts:
    """Eq. 9 for ``k`` planar quadratic keep-outs at once.

    ``h_j = s_j ((p - c_j)^T E_j (p - c_j) - 1)`` reads only the position ``p = z[:2]``. Split
    ``z = [p, w]``. For a fixed ``p`` the best ``w`` is ``d_w - Q_ww^{-1} Q_wp (p - d_p)``, which
    leaves the planar problem ``min (p - d_p)^T S (p - d_p)`` s.t. ``(p - c)^T E (p - c) = 1``
    with the Schur complement ``S = Q_pp - Q_pw Q_ww^{-1} Q_wp``; then
    ``Q (z* - d) = [S (p* - d_p), 0]``: the rows have zero velocity components.

    Stationarity ``S (p - d_p) + mu E (p - c) = 0`` (``mu = lam s``) gives
    ``p(mu) - c = (S + mu E)^{-1} S (d_p - c)``. With ``T`` such that ``T^T S T = I`` and
    ``T^T E T = diag(sigma)``, and ``g = T^{-1} (d_p - c)``:

        q(mu) = (p - c)^T E (p - c) = sum_i sigma_i g_i^2 / (1 + mu sigma_i)^2,

    strictly decreasing on ``mu >= 0`` from ``q(0) = q0 > 1`` (``d`` outside) to 0, so the
    minimiser is its unique positive root of ``q = 1``, bracketed by
    ``(sqrt(q0) - 1) / sigma_max <= mu* <= (sqrt(q0) - 1) / sigma_min``. Newton's method runs on
    ``psi(mu) = 1 - q^{-1/2}`` (convex and nearly linear: exact in one step for a circle in the
    ``S`` metric), keeping the bracket and bisecting when a step leaves it, until
    ``|q - 1| <= 1e-12`` or ``max_iter`` steps.

    A contact is accepted when it is on the boundary (``|q - 1| <= 1e-9``) and its row separates
    ``d`` (``a^T d < b``). Otherwise the row is the barrier's tangent at the point where the ray
    from its centre through ``d`` meets the boundary (valid, more conservative), flagged as a
    fallback with ``lam = nan``. For ``d`` on the boundary (``q0 - 1 <= 1e-10``) the same
    tangent is the exact limit of eq. 9 (``z* = d``, ``lam = 0``, not a fallback).
    """
    k = centers.shape[0]
    n = d.size
    dp = d[:2]
    Qpw = Q[:2, 2:]
    coupled = n > 2 and bool(Qpw.any())
    if coupled:
        K = np.linalg.solve(Q[2:, 2:], Qpw.T)  # (n-2, 2): w* - d_w = -K (p* - d_p)
        S = Q[:2, :2] - Qpw @ K
    else:
        S = Q[:2, :2]
    # Cholesky S = L L^T (2x2, closed form) and L^{-1} = [[i00, 0], [i10, i11]].
    l11 = math.sqrt(float(S[0, 0]))
    l21 = float(S[1, 0]) / l11
    l22 = math.sqrt(float(S[1, 1]) - l21 * l21)
    i00, i10, i11 = 1.0 / l11, -l21 / (l11 * l22), 1.0 / l22
    # M = L^{-1} E L^{-T} = U diag(s1, s2) U^T in closed form (s1 >= s2 > 0), T = L^{-T} U.
    E00, E01, E11 = E[:, 0, 0], E[:, 0, 1], E[:, 1, 1]
    m00 = i00 * i00 * E00
    m01 = i00 * (i10 * E00 + i11 * E01)
    m11 = i10 * i10 * E00 + 2.0 * i10 * i11 * E01 + i11 * i11 * E11
    s1 = 0.5 * (m00 + m11) + np.hypot(0.5 * (m00 - m11), m01)
    s2 = (m00 * m11 - m01 * m01) / s1
    phi = 0.5 * np.arctan2(2.0 * m01, m00 - m11)
    cs, sn = np.cos(phi), np.sin(phi)
    e0 = dp[0] - centers[:, 0]  # e = d_p - c
    e1 = dp[1] - centers[:, 1]
    q0 = E00 * e0 * e0 + 2.0 * E01 * e0 * e1 + E11 * e1 * e1
    inside = q0 < 1.0
    if inside.any():
        j = int(np.flatnonzero(inside)[0])
        raise ValueError(
            f"{name} is inside keep-out barrier {index[j]} (h = {scale[j] * (q0[j] - 1.0):.6g} < 0)"
        )
    le0 = l11 * e0 + l21 * e1  # L^T e
    le1 = l22 * e1
    g1 = cs * le0 + sn * le1  # g = T^{-1} e = U^T L^T e
    g2 = cs * le1 - sn * le0
    w1 = s1 * g1 * g1
    w2 = s2 * g2 * g2
    sq0 = np.sqrt(q0)
    lo = (sq0 - 1.0) / s1
    hi = (sq0 - 1.0) / s2
    # Start from the larger of two lower bounds of the root: the bracket's end and one Newton
    # step from mu = 0 (psi is convex, so Newton steps from the left stay left of the root).
    mu = np.maximum(lo, (sq0 - 1.0) * q0 / (w1 * s1 + w2 * s2))
    for _ in range(max_iter):
        r1 = 1.0 / (1.0 + mu * s1)
        r2 = 1.0 / (1.0 + mu * s2)
        t1 = w1 * r1 * r1
        t2 = w2 * r2 * r2
        qq = t1 + t2
        err = qq - 1.0
        if np.abs(err).max() <= _QUAD_TOL:
            break
        lo = np.where(err > 0.0, mu, lo)  # psi(mu) > 0: left of the root
        hi = np.where(err < 0.0, mu, hi)
        # Newton on psi = 1 - q^{-1/2}: mu - psi / psi' = mu - 2 q (sqrt(q) - 1) / q'.
        step = mu + qq * (np.sqrt(qq) - 1.0) / (t1 * s1 * r1 + t2 * s2 * r2)
        mu = np.where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi))
    else:
        r1 = 1.0 / (1.0 + mu * s1)
        r2 = 1.0 / (1.0 + mu * s2)
        qq = w1 * r1 * r1 + w2 * r2 * r2
    y1 = g1 * r1
    y2 = g2 * r2
    u1 = sn * y1 + cs * y2  # U y
    dpos = np.empty((k, 2))  # p* - d_p = c + L^{-T} U y - d_p
    dpos[:, 0] = i00 * (cs * y1 - sn * y2) + i10 * u1 - e0
    dpos[:, 1] = i11 * u1 - e1
    p_star = dpos + dp
    a = dpos @ S  # half the position part of 2 Q (z* - d); S symmetric
    norm = np.sqrt(a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1])
    ok = (np.abs(qq - 1.0) <= 1e3 * _QUAD_TOL) & (norm > 0.0)
    a_unit = a / np.where(ok, norm, 1.0)[:, None]
    b = a_unit[:, 0] * p_star[:, 0] + a_unit[:, 1] * p_star[:, 1]
    ok &= b - a_unit @ dp > 0.0  # the row must separate d from the barrier: a^T d < b
    z_star = np.empty((k, n))
    z_star[:, :2] = p_star
    z_star[:, 2:] = d[2:]
    if coupled:
        z_star[:, 2:] -= dpos @ K.T
    lam = mu / scale
    on_boundary = q0 - 1.0 <= _ON_BOUNDARY
    bad = ~ok | on_boundary
    if bad.any():
        # Tangent plane of the barrier at the point where the ray from its centre through d
        # meets its boundary, p_b = c + e / sqrt(q0): its outward normal is E e, and
        # (E e)^T (d - p_b) = (1 - 1/sqrt(q0)) q0 >= 0, so it supports the (convex) barrier and
        # leaves d on the safe side. At d on the boundary it is the exact limit of eq. 9.
        e = np.stack([e0, e1], axis=1)[bad]
        p_b = centers[bad] + e / sq0[bad, None]
        normal = np.einsum("kij,kj->ki", E[bad], e)
        a_fb = -normal / np.sqrt(np.einsum("ki,ki->k", normal, normal))[:, None]
        a_unit[bad] = a_fb
        b[bad] = np.einsum("ki,ki->k", a_fb, p_b)
        z_star[bad, :2] = p_b
        z_star[bad, 2:] = d[2:]
        lam[bad] = np.where(on_boundary[bad], 0.0, np.nan)
    A = np.zeros((k, n))
    A[:, :2] = a_unit
    return _Contacts(z_star, lam, A, b, ~ok & ~on_boundary)


def _general_contact(
    d: Array,
    Q: Array,
    barrier: Barrier,
    index: int,
    name: str,
    max_iter: int = _MAX_ITER,
) -> tuple[Array, float, Array, float, bool]:
    """Eq. 9 for one general keep-out barrier: Newton's method on the KKT system.

    With ``L(z, lam) = (z - d)^T Q (z - d) + lam h(z)``, solve ``grad L = 0``:

        [2 Q + lam H(z)   g(z)] [dz  ]     [2 Q (z - d) + lam g(z)]
        [g(z)^T           0   ] [dlam] = - [h(z)                  ]

    from a start on the descent ray of ``h`` (see the code), with non-monotone backtracking on
    the KKT residual ``||grad L||``, an iteration cap, and acceptance only when ``z`` is on the
    boundary (``|h| / ||g|| <= 1e-9`` m), stationary, and ``lam > 0`` (for a convex unsafe
    region such a KKT point is the global minimiser of eq. 9 with ``h <= 0``, Remark 1).

    Returns ``(z*, lam, a, b, fallback)`` with the unit row ``(a, b)``. If Newton fails, the
    row is the barrier's tangent plane at the boundary point found by bisection on the segment
    from ``d`` to a point Newton visited with ``h < 0`` (it supports the convex region
    ``{h <= 0}`` and leaves ``d`` on the safe side); if Newton never entered the region, the
    row is the linearisation ``h(d) + g(d)^T (z - d) >= 0``, which contains ``{h < 0}`` on its
    unsafe side whenever ``h`` is convex (true of every barrier shipped here). ``lam`` is
    ``nan`` for a fallback row.
    """
    h0 = float(barrier.h(d))
    if not np.isfinite(h0):
        raise ValueError(f"barriers[{index}]: h({name}) is not finite ({h0})")
    if h0 < 0.0:
        raise ValueError(f"{name} is inside keep-out barrier {index} (h = {h0:.6g} < 0)")
    g0 = np.asarray(barrier.grad(d), dtype=float)
    if g0.shape != d.shape:
        raise ValueError(
            f"barriers[{index}]: grad must return shape {d.shape} for {name}, got {g0.shape}"
        )
    g0_norm = float(np.sqrt(g0 @ g0))
    if not (g0_norm > 0.0 and np.isfinite(g0_norm)):
        raise ValueError(
            f"barriers[{index}]: grad h is {g0_norm} at {name}; a keep-out barrier needs a "
            "finite, nonzero gradient outside its unsafe region to give a separating row"
        )
    if h0 <= _DIST_TOL * g0_norm:
        # d on the boundary: the contact is d itself and the row is the tangent plane there
        # (the limit of a = 2 Q (z* - d), which is parallel to -g at the contact).
        a = -g0 / g0_norm
        return d.copy(), 0.0, a, float(a @ d), False

    Q2 = 2.0 * Q
    n = d.size
    z, lam = d.copy(), 0.0
    hz, gz = h0, g0
    inside_pt: Array | None = None  # a point Newton visited inside the barrier
    converged = False

    def residual(zz: Array, ll: float, hh: float, gg: Array) -> Array:
        out = np.empty(n + 1)
        out[:n] = Q2 @ (zz - d) + ll * gg
        out[n] = hh
        return out

    q2_norm = float(np.linalg.norm(Q2))
    d_norm = float(np.linalg.norm(d))

    def solved(zz: Array, ll: float, hh: float, gg: Array, FF: Array) -> bool:
        """On the boundary, stationary (relative to the pull ``2 Q (z - d)``, with a floor at
        the rounding error of ``z - d``), and a minimiser (``lam > 0``)."""
        g_norm = float(np.sqrt(gg @ gg))
        floor = 16.0 * _EPS * (q2_norm * (float(np.linalg.norm(zz)) + d_norm) + abs(ll) * g_norm)
        return bool(
            abs(hh) <= _DIST_TOL * g_norm
            and float(np.linalg.norm(FF[:n]))
            <= _STAT_TOL * float(np.linalg.norm(Q2 @ (zz - d))) + floor
            and ll > 0.0
        )

    # Start on the boundary: along the steepest descent of h, u = -g(d) (through the centre
    # of a circle or ball), go to the first root of the quadratic model
    # h0 + t g.u + t^2 u^T H u / 2 (exact for circles, balls and capsules; from far away a
    # linear model only halves the distance per Newton step), and take the least-squares
    # multiplier there. If the model has no root, take the linear step.
    u = -g0
    slope = float(g0 @ u)
    curv = float(u @ np.asarray(barrier.hess(d), dtype=float) @ u)
    disc = slope * slope - 2.0 * curv * h0
    t0 = 2.0 * h0 / (-slope + np.sqrt(disc)) if disc >= 0.0 else -h0 / slope
    z0 = d + t0 * u
    h_z0 = float(barrier.h(z0))
    if np.isfinite(h_z0):
        g_z0 = np.asarray(barrier.grad(z0), dtype=float)
        gg = float(g_z0 @ g_z0)
        if gg > 0.0 and np.all(np.isfinite(g_z0)):
            z, hz, gz = z0, h_z0, g_z0
            lam = max(0.0, -float(g_z0 @ (Q2 @ (z0 - d))) / gg)
            if h_z0 < 0.0:
                inside_pt = z0
    F = residual(z, lam, hz, gz)
    history: deque[float] = deque([float(np.linalg.norm(F))], maxlen=_NONMONOTONE)
    for _ in range(max_iter):
        if solved(z, lam, hz, gz, F):
            converged = True
            break
        J = np.zeros((n + 1, n + 1))
        J[:n, :n] = Q2 + lam * np.asarray(barrier.hess(z), dtype=float)
        J[:n, n] = gz
        J[n, :n] = gz
        try:
            step = np.linalg.solve(J, -F)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(step)):
            break
        # Non-monotone backtracking (Grippo-Lampariello-Lucidi): compare with the largest of
        # the last few residuals, so that the full Newton step is taken when it converges
        # through a transient increase (typical for a small, strongly curved barrier far away).
        f_ref = max(history)
        alpha, accepted = 1.0, False
        while alpha >= 2.0**-20:
            z_try = z + alpha * step[:n]
            lam_try = lam + alpha * step[n]
            h_try = float(barrier.h(z_try))
            if np.isfinite(h_try):
                if h_try < 0.0:
                    inside_pt = z_try
                g_try = np.asarray(barrier.grad(z_try), dtype=float)
                F_try = residual(z_try, lam_try, h_try, g_try)
                f_try = float(np.linalg.norm(F_try))
                if f_try <= (1.0 - 1e-4 * alpha) * f_ref:
                    z, lam, hz, gz, F = z_try, lam_try, h_try, g_try, F_try
                    history.append(f_try)
                    accepted = True
                    break
            alpha *= 0.5
        if not accepted:
            break
    else:
        converged = solved(z, lam, hz, gz, F)
    if converged:
        a = Q2 @ (z - d)
        a_norm = float(np.sqrt(a @ a))
        if a_norm > 0.0:
            a = a / a_norm
            b = float(a @ z)
            if b - float(a @ d) > 0.0:
                return z, lam, a, b, False

    # Fallback 1: tangent plane at the boundary point on the segment d -> inside_pt.
    if inside_pt is not None:
        t_out, t_in = 0.0, 1.0
        direction = inside_pt - d
        for _ in range(200):
            t_mid = 0.5 * (t_out + t_in)
            if float(barrier.h(d + t_mid * direction)) < 0.0:
                t_in = t_mid
            else:
                t_out = t_mid
            if t_in - t_out <= 1e-15:
                break
        z_b = d + t_out * direction  # h(z_b) >= 0: the tangent supports {h <= h(z_b)}
        g_b = np.asarray(barrier.grad(z_b), dtype=float)
        g_b_norm = float(np.sqrt(g_b @ g_b))
        if g_b_norm > 0.0 and np.isfinite(g_b_norm):
            a = -g_b / g_b_norm
            b = float(a @ z_b)
            if b - float(a @ d) > 0.0:
                return z_b, float("nan"), a, b, True
    # Fallback 2: the linearisation at d (valid for a convex h).
    a = -g0 / g0_norm
    b = float(a @ d) + h0 / g0_norm
    return d - (h0 / g0_norm) * (g0 / g0_norm), float("nan"), a, b, True


def _keep_out_contacts(
    d: Array,
    Q: Array,
    barriers: Sequence[Barrier],
    index: Sequence[int],
    name: str,
) -> _Contacts:
    """Contact points and unit rows for keep-out barriers, in the order given.

    Quadratic keep-outs (circles, ellipses) are solved together (``_quadratic_contacts``); the
    others one by one (``_general_contact``).
    """
    k, n = len(barriers), d.size
    quad = [i for i, bar in enumerate(barriers) if isinstance(bar, QuadraticKeepOut)]
    if quad:
        if n < 2:
            raise ValueError(f"{name} must have dimension >= 2 for planar barriers, got {n}")
        centers = np.array([barriers[i].center for i in quad])  # type: ignore[attr-defined]
        E = np.array([barriers[i].E for i in quad])  # type: ignore[attr-defined]
        scale = np.array([barriers[i].scale for i in quad], dtype=float)  # type: ignore[attr-defined]
        c = _quadratic_contacts(d, Q, centers, E, scale, [index[i] for i in quad], name)
        if len(quad) == k:
            return c
    z_star = np.empty((k, n))
    lam = np.empty(k)
    A = np.empty((k, n))
    b = np.empty(k)
    fallback = np.zeros(k, dtype=bool)
    if quad:
        z_star[quad], lam[quad], A[quad], b[quad], fallback[quad] = (
            c.z_star,
            c.lam,
            c.A,
            c.b,
            c.fallback,
        )
    for i, bar in enumerate(barriers):
        if not isinstance(bar, QuadraticKeepOut):
            z_star[i], lam[i], A[i], b[i], fallback[i] = _general_contact(d, Q, bar, index[i], name)
    return _Contacts(z_star, lam, A, b, fallback)


# --------------------------------------------------------------------------------------------
# Keep-in ellipsoids (eq. 10)
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=64)
def _unit_sphere_hull_cached(c: int, m: int) -> tuple[Array, Array]:
    if c == 1:
        At = np.array([[1.0], [-1.0]])
        bt = np.ones(2)
    else:
        grid = np.linspace(-1.0, 1.0, m)
        cube = np.array(list(itertools.product(grid, repeat=c)))
        surface = cube[np.max(np.abs(cube), axis=1) == 1.0]
        points = surface / np.linalg.norm(surface, axis=1, keepdims=True)
        eq = ConvexHull(points).equations  # normal . g + offset <= 0 inside; unit normals
        # Qhull triangulates coplanar facets into several simplices: merge equal planes.
        _, first = np.unique(np.round(eq, 10), axis=0, return_index=True)
        eq = eq[np.sort(first)]
        At = eq[:, :c] / np.linalg.norm(eq[:, :c], axis=1, keepdims=True)
        bt = -eq[:, c] / np.linalg.norm(eq[:, :c], axis=1)
    return _frozen(np.ascontiguousarray(At)), _frozen(np.ascontiguousarray(bt))


def unit_sphere_hull(c: int, points_per_axis: int) -> tuple[Array, Array]:
    """Inscribed polytope of the unit ``c``-sphere (Section III-B): ``At g <= bt => ||g|| <= 1``.

    Points are gridded on the surface of the cube ``[-1, 1]^c`` (``points_per_axis`` per axis),
    projected onto the sphere, and their convex hull taken (``scipy.spatial.ConvexHull``); its
    facets give unit-norm rows ``At`` (``(g, c)``) and offsets ``bt`` (``(g,)``). Every hull
    point has norm 1, so the hull lies in the ball. For ``c = 1`` the hull is ``[-1, 1]``.

    Facet counts for ``points_per_axis = 7``: 24 (``c = 2``), 432 (``c = 3``); a ``c = 4``
    ellipsoid wants 3 (384 facets). The result is cached (it depends only on ``c`` and the point
    count) and read-only.
    """
    c = positive_int(c, "c")
    m = positive_int(points_per_axis, "points_per_axis")
    if m < 2:
        raise ValueError(f"points_per_axis must be >= 2, got {m}")
    return _unit_sphere_hull_cached(c, m)


def _keep_in_rows(barrier: KeepInEllipsoid, n: int, hull_points: int) -> tuple[Array, Array]:
    """Unit rows of eq. 10 for one keep-in ellipsoid ``1 - (z - p)^T W (z - p) >= 0``.

    ``W = V S V^T``; with the ``c`` nonzero eigenvalues ``S_c`` and their vectors ``V_c``,
    ``B^{-1} = S_c^{1/2} V_c^T`` maps the ellipsoid onto the unit ball
    (``||B^{-1} (z - p)||^2 = (z - p)^T W (z - p)``), so ``At B^{-1} (z - p) <= bt`` is inside
    it: ``A_e = At B^{-1}``, ``b_e = bt + At B^{-1} p``. For a planar ``KeepInEllipse`` the
    decomposition is known in closed form (``V = R(angle)``, ``S = diag(1/a^2, 1/b^2)``).

    Memoised for the shipped types by the barrier's fingerprint (its contents' bytes, so an
    array mutated in place is a new key): the rows are computed from the values in the key,
    by the same arithmetic, and returned read-only.
    """
    if isinstance(barrier, KeepInEllipse) and n < 2:
        raise ValueError(f"KeepInEllipse needs a flat state of dimension >= 2, got {n}")
    key = _barrier_key(barrier)
    if key is None:
        return _keep_in_rows_of(barrier, n, hull_points)
    return _keep_in_rows_memo(key, n, hull_points)


def _keep_in_rows_of(barrier: KeepInEllipsoid, n: int, hull_points: int) -> tuple[Array, Array]:
    """``_keep_in_rows`` computed from the barrier, no memo."""
    if isinstance(barrier, KeepInEllipse):
        return _ellipse_rows(barrier.center, barrier.semi_axes, barrier.angle, n, hull_points)
    W, p = barrier.ellipsoid(n)
    return _ellipsoid_rows(W, p, hull_points)


def _ellipse_rows(
    center: Array, semi_axes: Array, angle: float, n: int, hull_points: int
) -> tuple[Array, Array]:
    At, bt = _unit_sphere_hull_cached(2, hull_points)
    B_inv = np.zeros((2, n))
    B_inv[:, :2] = (rotation(angle) / semi_axes).T
    p = np.zeros(n)
    p[:2] = center
    return _mapped_rows(At, bt, B_inv, p)


def _ellipsoid_rows(W: Array, p: Array, hull_points: int) -> tuple[Array, Array]:
    eig, V = np.linalg.eigh(W)
    keep = eig > _RANK_TOL * eig[-1]
    At, bt = _unit_sphere_hull_cached(int(keep.sum()), hull_points)
    B_inv = np.sqrt(eig[keep])[:, None] * V[:, keep].T
    return _mapped_rows(At, bt, B_inv, p)


def _mapped_rows(At: Array, bt: Array, B_inv: Array, p: Array) -> tuple[Array, Array]:
    Ae = At @ B_inv
    be = bt + Ae @ p
    norm = np.sqrt(np.einsum("ij,ij->i", Ae, Ae))
    return Ae / norm[:, None], be / norm


def _key_array(entry: object) -> Array:
    """The array stored in a ``_barrier_key`` entry ``(name, dtype, shape, bytes)``, as a fresh
    aligned array (the same values bit for bit)."""
    _, dtype, shape, data = entry  # type: ignore[misc]
    return np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape).copy()


def _key_scalar(entry: object) -> float | int:
    """The scalar stored in a ``_barrier_key`` entry: ``(name, float.hex)`` or
    ``(name, type, value)``."""
    if len(entry) == 2:  # type: ignore[arg-type]
        return float.fromhex(entry[1])  # type: ignore[index]
    return entry[2]  # type: ignore[index]


@lru_cache(maxsize=_KEEP_IN_MEMO_SIZE)
def _keep_in_rows_memo(key: tuple[object, ...], n: int, hull_points: int) -> tuple[Array, Array]:
    """``_keep_in_rows`` of the barrier whose ``_barrier_key`` is ``key``, from the key alone."""
    cls, fields = key[0], {entry[0]: entry for entry in key[1:]}  # type: ignore[index]
    if cls is KeepInEllipse:
        angle = _key_scalar(fields["angle"])
        Ae, be = _ellipse_rows(
            _key_array(fields["center"]), _key_array(fields["semi_axes"]), angle, n, hull_points
        )
    else:  # KeepInEllipsoid: ellipsoid(n) is (W, p), after its dimension check
        W, p = _key_array(fields["W"]), _key_array(fields["p"])
        if n != W.shape[0]:
            raise ValueError(
                f"KeepInEllipsoid: W is {W.shape[0]}x{W.shape[0]} but the flat state "
                f"has dimension {n}"
            )
        Ae, be = _ellipsoid_rows(W, p, hull_points)
    return _frozen(Ae), _frozen(be)


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------


def _state(value: ArrayLike, name: str) -> Array:
    z = finite_array(value, name)
    if z.ndim != 1 or z.size < 1:
        raise ValueError(f"{name} must be a non-empty 1-D flat state, got shape {z.shape}")
    return z


def _barrier_list(barriers: object) -> list[Barrier]:
    if isinstance(barriers, Barrier):
        raise TypeError("barriers must be a sequence of Barrier, got a single Barrier")
    if not isinstance(barriers, Sequence) or isinstance(barriers, (str, bytes)):
        raise TypeError(f"barriers must be a sequence of Barrier, got {type(barriers).__name__}")
    if len(barriers) == 0:
        raise ValueError("barriers must be a non-empty sequence")
    for i, bar in enumerate(barriers):
        if not isinstance(bar, Barrier):
            hint = " (a MovingBarrier: pass .at(t))" if isinstance(bar, MovingBarrier) else ""
            raise TypeError(f"barriers[{i}] must be a Barrier, got {type(bar).__name__}{hint}")
    return list(barriers)


def contact_points(d: ArrayLike, Q: ArrayLike, barriers: Sequence[Barrier]) -> tuple[Array, Array]:
    """Contact points of eq. 9 for keep-out barriers.

    For each barrier ``h_j``: ``z_j* = argmin (z - d)^T Q (z - d)`` s.t. ``h_j(z) = 0``, where
    the ellipsoid inflated about ``d`` first touches the barrier, with its multiplier
    ``lam_j > 0`` in ``2 Q (z_j* - d) + lam_j grad h_j(z_j*) = 0``.

    Args:
        d: centre of the inflation (the current flat state), shape ``(n,)``; outside every
            barrier (``h_j(d) >= 0``).
        Q: symmetric positive-definite ``(n, n)`` metric (``stretch_matrix``).
        barriers: keep-out barriers (``keep_in`` False).

    Returns:
        ``(z_star, lam)``, shapes ``(k, n)`` and ``(k,)``, in the order of ``barriers``. Where
        Newton's method did not converge, ``z_star`` is the boundary point of the conservative
        fallback row (see ``approximate_safe_set``) and ``lam`` is ``nan``. For ``d`` on a
        barrier's boundary, ``z_star = d`` and ``lam = 0``.

    Raises:
        TypeError: ``barriers`` is not a sequence of ``Barrier``.
        ValueError: bad ``d`` or ``Q``; a keep-in barrier; ``d`` inside a barrier.
    """
    d = _state(d, "d")
    n = d.size
    Q = finite_array(Q, "Q", shape=(n, n))
    if not np.allclose(Q, Q.T, rtol=1e-10, atol=1e-12):
        raise ValueError("Q must be symmetric")
    try:
        np.linalg.cholesky(Q)
    except np.linalg.LinAlgError:
        raise ValueError("Q must be positive definite") from None
    Q = 0.5 * (Q + Q.T)
    bars = _barrier_list(barriers)
    for i, bar in enumerate(bars):
        if bar.keep_in:
            raise ValueError(
                f"barriers[{i}] is a keep-in barrier; contact points (eq. 9) are for keep-out "
                "barriers (keep-in ellipsoids use eq. 10)"
            )
    c = _keep_out_contacts(d, Q, bars, list(range(len(bars))), "d")
    return c.z_star, c.lam


def approximate_safe_set(
    z: ArrayLike,
    barriers: Sequence[Barrier],
    beta: float = 3.0,
    *,
    reach: float | None = None,
    hull_points: int = DEFAULT_HULL_POINTS,
    output_dim: int = 2,
) -> Polytope:
    """Convex polytope approximation of the safe set around ``z`` (Section III, eq. 9, 10).

    Rows, each scaled to ``||a_i|| = 1`` (math.md section 5), stacked as in the paper
    (Section III-C): first one row per keep-out barrier, then the facets of each keep-in
    ellipsoid, each group in the order of ``barriers`` (``Polytope.source`` maps rows back):

    * keep-out barrier ``j`` (eq. 9): with ``Q = stretch_matrix(z, beta, output_dim)`` and
      ``d = z``, the contact point ``z_j* = argmin (z' - d)^T Q (z' - d)`` s.t. ``h_j(z') = 0``
      gives ``a_j = 2 Q (z_j* - d)``, ``b_j = a_j^T z_j*``, normalised; ``a_j^T d < b_j``. The
      row is tangent to the barrier at ``z_j*``, so the whole (convex) unsafe region violates
      it. Circles and ellipses are solved together by a safeguarded Newton iteration on their
      secular equation; other keep-outs (``Capsule``, ``KeepOut``) by safeguarded Newton on the
      KKT system. If a contact does not converge (none did in about 30,000 random contacts
      tested, gaps from 1e-7 m to 1e3 m), a conservative valid
      row is used instead and flagged in ``Polytope.fallback``: the barrier's tangent plane at
      the boundary point on the ray from its centre through ``z`` (circles, ellipses), or at a
      boundary point found by bisection towards a point inside it / the linearisation of ``h``
      at ``z`` (others). Each still separates ``z`` from the barrier; nothing is raised.
    * keep-in ellipsoid (eq. 10): the facets of ``unit_sphere_hull(c, hull_points)`` mapped onto
      the ellipsoid (``c = rank W``). The polytope lies inside the ellipsoid; a state in the
      thin shell between them has ``h_i(z) < 0`` for a facet, which is not an error.

    With unit rows, ``h_i(z) = b_i - a_i^T z`` is the signed distance from ``z`` to row ``i``.

    Args:
        z: current flat state ``z_t``, shape ``(n,)``; the planar barriers read ``z[:2]``.
        barriers: non-empty sequence of ``Barrier`` (keep-out barriers and ``KeepInEllipsoid``
            / ``KeepInEllipse``); ``source`` indexes into it.
        beta: ellipsoid stretch along the motion, ``> 0`` (paper: 3).
        reach: if given (``> 0``, m), drop rows farther than ``reach`` from ``z``
            (``b_i - a_i^T z > reach``): rows the MPC cannot reach within its horizon
            (math.md section 5). No row is dropped otherwise.
        hull_points: cube-grid points per axis for the keep-in hull (``>= 2``); the default
            gives 24 facets for a planar ellipse. The facet count grows like
            ``hull_points^(c-1)``: pass a smaller value for ``c >= 3``.
        output_dim: number of flat outputs (the integrator chain's ``m``) for ``F z``.

    Raises:
        TypeError: ``barriers`` is not a sequence of ``Barrier``, or holds a keep-in barrier
            that is not an ellipsoid.
        ValueError: bad ``z``, ``beta``, ``reach`` or ``hull_points``; ``z`` inside a keep-out
            barrier (``h_j(z) < 0``) or outside a keep-in ellipsoid (``h_j(z) < 0``).
    """
    z = _state(z, "z")
    n = z.size
    beta = positive_float(beta, "beta")
    if reach is not None:
        reach = positive_float(reach, "reach")
    hull_points = positive_int(hull_points, "hull_points")
    if hull_points < 2:
        raise ValueError(f"hull_points must be >= 2, got {hull_points}")
    q = positive_int(output_dim, "output_dim")
    if n % q != 0:
        raise ValueError(f"z: its dimension {n} must be a multiple of output_dim = {q}")
    bars = _barrier_list(barriers)

    out_idx: list[int] = []
    in_idx: list[int] = []
    for i, bar in enumerate(bars):
        if n < 2 and isinstance(bar, (QuadraticKeepOut, Capsule, KeepInEllipse)):
            raise ValueError(
                f"barriers[{i}] is planar (reads z[:2]): z must have dimension >= 2, got {n}"
            )
        if not bar.keep_in:
            out_idx.append(i)
        elif isinstance(bar, KeepInEllipsoid):
            in_idx.append(i)
        else:
            raise TypeError(
                f"barriers[{i}]: keep-in barriers must be ellipsoids (KeepInEllipsoid, "
                f"KeepInEllipse; eq. 8), got {type(bar).__name__}"
            )

    A_blocks: list[Array] = []
    b_blocks: list[Array] = []
    src_blocks: list[NDArray[np.int64]] = []
    fb_blocks: list[NDArray[np.bool_]] = []
    if out_idx:
        Q = _stretch(z, beta, q)
        c = _keep_out_contacts(z, Q, [bars[i] for i in out_idx], out_idx, "z")
        A_blocks.append(c.A)
        b_blocks.append(c.b)
        src_blocks.append(np.array(out_idx, dtype=np.int64))
        fb_blocks.append(c.fallback)
    for i in in_idx:
        bar = bars[i]
        try:
            h_i = float(bar.h(z))
        except ValueError as exc:
            raise ValueError(f"barriers[{i}]: {exc}") from None
        if h_i < 0.0:
            raise ValueError(f"z is outside keep-in barrier {i} (h = {h_i:.6g} < 0)")
        Ae, be = _keep_in_rows(bar, n, hull_points)  # type: ignore[arg-type]
        A_blocks.append(Ae)
        b_blocks.append(be)
        src_blocks.append(np.full(be.size, i, dtype=np.int64))
        fb_blocks.append(np.zeros(be.size, dtype=bool))

    if len(A_blocks) == 1:  # (memoised keep-in rows are read-only: _from_rows copies them)
        A, b, source, fallback = A_blocks[0], b_blocks[0], src_blocks[0], fb_blocks[0]
    else:
        A = np.concatenate(A_blocks)
        b = np.concatenate(b_blocks)
        source = np.concatenate(src_blocks)
        fallback = np.concatenate(fb_blocks)
    if reach is not None:
        keep = (b - A @ z) <= reach
        A, b, source, fallback = A[keep], b[keep], source[keep], fallback[keep]
    return Polytope._from_rows(A, b, source, fallback)

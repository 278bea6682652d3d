"""Keep-out contact points and their rows (paper eq. 9, Section III-A; math.md section 5).

For a keep-out barrier ``h_j`` (``{h_j < 0}`` convex) the ellipsoid ``(z - d)^T Q (z - d)``
inflated about ``d = z_t`` first touches the barrier at

    z_j* = argmin (z - d)^T Q (z - d)   s.t.  h_j(z) = 0,

with multiplier ``lam_j > 0`` in ``2 Q (z_j* - d) + lam_j grad h_j(z_j*) = 0``. Its tangent
plane there gives the row ``a_j = 2 Q (z_j* - d)``, ``b_j = a_j^T z_j*``, scaled to a unit normal:
``a_j^T d < b_j``, and the whole unsafe region violates it.

The method is chosen per barrier kind at one dispatch point, ``contact_solver``: circles and
ellipses (``QuadraticKeepOut``) are solved together by a safeguarded Newton iteration on their
secular equation; convex polygons (``ConvexPolygon``) and boxes (``Box``) together, exactly, by
enumerating their edges, faces and vertices (``polyhedral_contacts``); any other keep-out
(``Capsule``, ``KeepOut``: ``h``, ``grad`` and ``hess`` are all it needs) by a safeguarded Newton
iteration on the KKT system. Where a contact does not converge, a conservative row that still
separates ``d`` from the barrier is used and flagged as a fallback; nothing is raised.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import Barrier, Box, ConvexPolygon, QuadraticKeepOut
from fmpc_shield.barriers.dispatch import barrier_capability, implementations
from fmpc_shield.errors import InvalidArgumentError, NoSafeSetError
from fmpc_shield.safe_set.polyhedral_contacts import box_contacts, polygon_contacts
from fmpc_shield.safe_set.quadratic_contacts import MAX_ITER, quadratic_contacts

__all__ = ["contact_solver", "keep_out_contacts", "solve_quadratic"]

Array = NDArray[np.float64]

#: Newton iteration cap for a general contact point (eq. 9).
_MAX_ITER = 50
#: General keep-out: boundary tolerance (m, as ``|h| / ||grad h||``) and relative
#: stationarity tolerance on ``||2 Q (z - d) + lam grad h||``.
_DIST_TOL = 1e-9
_STAT_TOL = 1e-9
#: Memory of the non-monotone line search of the general Newton iteration.
_NONMONOTONE = 5
_EPS = float(np.finfo(float).eps)


class _Contacts(NamedTuple):
    """Contact points and their unit rows for a group of keep-out barriers."""

    z_star: Array  # (k, n)
    lam: Array  # (k,)
    A: Array  # (k, n), unit rows
    b: Array  # (k,)
    fallback: NDArray[np.bool_]  # (k,)


#: ``solve(d, Q, barriers, index, name)``: the contacts of a group of keep-outs of one kind.
Solver = Callable[[Array, Array, Sequence[Barrier], Sequence[int], str], _Contacts]


def _quadratic_contacts(
    d: Array,
    Q: Array,
    centers: Array,
    E: Array,
    scale: Array,
    index: Sequence[int],
    name: str,
    max_iter: int = MAX_ITER,
) -> _Contacts:
    """Eq. 9 for ``k`` quadratic keep-outs at once: ``h_j = s_j ((p - c_j)^T E_j (p - c_j) - 1)``
    on the position ``p = z[:dp]``, ``centers (k, dp)``, ``E (k, dp, dp)``, ``scale (k,)``; the
    compiled kernel ``fmpc_shield.safe_set.quadratic_contacts.quadratic_contacts`` (the method, its
    stopping rule and its fallback rows are written out there).

    Raises:
        NoSafeSetError: ``d`` is inside one of them (``index`` numbers them in errors).
    """
    z_star, lam, A, b, fallback, inside, q0 = quadratic_contacts(d, Q, centers, E, scale, max_iter)
    if inside >= 0:
        h = scale[inside] * (q0 - 1.0)
        raise NoSafeSetError(f"{name} is inside keep-out barrier {index[inside]} (h = {h:.6g} < 0)")
    return _Contacts(z_star, lam, A, b, fallback)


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
        raise NoSafeSetError(f"barriers[{index}]: h({name}) is not finite ({h0})")
    if h0 < 0.0:
        raise NoSafeSetError(f"{name} is inside keep-out barrier {index} (h = {h0:.6g} < 0)")
    g0 = np.asarray(barrier.grad(d), dtype=float)
    if g0.shape != d.shape:  # a malformed barrier, not a state without a safe set
        raise InvalidArgumentError(
            f"barriers[{index}]: grad must return shape {d.shape} for {name}, got {g0.shape}"
        )
    g0_norm = float(np.sqrt(g0 @ g0))
    if not (g0_norm > 0.0 and np.isfinite(g0_norm)):
        raise NoSafeSetError(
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


# --------------------------------------------------------------------------------------------
# One solver per barrier kind
# --------------------------------------------------------------------------------------------


def solve_quadratic(
    d: Array, Q: Array, barriers: Sequence[Barrier], index: Sequence[int], name: str
) -> _Contacts:
    """``_quadratic_contacts`` of circles, ellipses, spheres and ellipsoids, batched per
    position dimension (a planar circle in a 3-D flat state is a vertical cylinder)."""
    dims = [bar.center.shape[0] for bar in barriers]  # type: ignore[attr-defined]
    groups = [list(range(len(dims)))] if min(dims) == max(dims) else [
        [i for i, di in enumerate(dims) if di == dim] for dim in sorted(set(dims))
    ]  # fmt: skip
    parts = []
    for rows in groups:
        bars = [barriers[i] for i in rows]
        centers = np.array([bar.center for bar in bars])  # type: ignore[attr-defined]
        E = np.array([bar.E for bar in bars])  # type: ignore[attr-defined]
        scale = np.array([bar.scale for bar in bars], dtype=float)  # type: ignore[attr-defined]
        where = [index[i] for i in rows]
        parts.append((rows, _quadratic_contacts(d, Q, centers, E, scale, where, name)))
    return parts[0][1] if len(parts) == 1 else _merge(parts, len(barriers), d.size)


def _polyhedral(out: tuple, index: Sequence[int], name: str) -> _Contacts:
    """A polyhedral kernel's output as ``_Contacts``; ``NoSafeSetError`` for ``d`` inside."""
    z_star, lam, A, b, fallback, inside, h = out
    if inside >= 0:
        raise NoSafeSetError(f"{name} is inside keep-out barrier {index[inside]} (h = {h:.6g} < 0)")
    return _Contacts(z_star, lam, A, b, fallback)


def _solve_polygons(
    d: Array, Q: Array, barriers: Sequence[Barrier], index: Sequence[int], name: str
) -> _Contacts:
    """Convex polygons, exactly, in one kernel call (``polyhedral_contacts.polygon_contacts``):
    their edges stacked, polygon ``j``'s rows ``starts[j]:starts[j + 1]``."""
    starts = np.zeros(len(barriers) + 1, dtype=np.int64)
    starts[1:] = np.cumsum([bar.offsets.shape[0] for bar in barriers])  # type: ignore[attr-defined]
    V, N, C = (np.concatenate([getattr(bar, f) for bar in barriers])
               for f in ("vertices", "normals", "offsets"))  # fmt: skip
    return _polyhedral(polygon_contacts(d, Q, V, N, C, starts), index, name)


def _solve_boxes(
    d: Array, Q: Array, barriers: Sequence[Barrier], index: Sequence[int], name: str
) -> _Contacts:
    """3-D boxes, exactly, in one kernel call (``polyhedral_contacts.box_contacts``)."""
    centers, R, half = (np.array([getattr(bar, f) for bar in barriers])
                        for f in ("center", "rotation", "half"))  # fmt: skip
    return _polyhedral(box_contacts(d, Q, centers, R, half), index, name)


def _solve_general(
    d: Array, Q: Array, barriers: Sequence[Barrier], index: Sequence[int], name: str
) -> _Contacts:
    """``_general_contact`` of each barrier, one by one."""
    k, n = len(barriers), d.size
    z_star, lam, A, b = np.empty((k, n)), np.empty(k), np.empty((k, n)), np.empty(k)
    fallback = np.zeros(k, dtype=bool)
    for i, bar in enumerate(barriers):
        z_star[i], lam[i], A[i], b[i], fallback[i] = _general_contact(d, Q, bar, index[i], name)
    return _Contacts(z_star, lam, A, b, fallback)


@barrier_capability("keep-out contact (eq. 9)")
def contact_solver(barrier: Barrier) -> Solver:
    """The solver of eq. 9 for ``barrier``'s kind; the barriers of one solver go to it together
    (``keep_out_contacts``)."""


@contact_solver.register
def _(barrier: QuadraticKeepOut) -> Solver:
    return solve_quadratic


@contact_solver.register
def _(barrier: ConvexPolygon) -> Solver:
    return _solve_polygons


@contact_solver.register
def _(barrier: Box) -> Solver:
    return _solve_boxes


@contact_solver.register
def _(barrier: Barrier) -> Solver:  # any other keep-out: h, grad and hess are all it needs
    return _solve_general


def keep_out_contacts(
    d: Array, Q: Array, barriers: Sequence[Barrier], index: Sequence[int], name: str
) -> _Contacts:
    """Contact points and unit rows of the keep-out ``barriers``, in their order.

    Trusts its arguments (``d`` a float ``(n,)`` state named ``name`` in errors, ``Q`` symmetric
    positive definite, ``index[j]`` the number of ``barriers[j]`` in the caller's list); raises
    ``NoSafeSetError`` only for ``d`` inside a barrier or a barrier whose ``h`` or gradient at
    ``d`` is not finite or zero (no separating row exists there), and ``InvalidArgumentError``
    for a barrier whose gradient has the wrong shape (a malformed barrier).
    """
    groups: dict[Solver, list[int]] = {}
    solvers = implementations(contact_solver, barriers)  # once per kind
    for i, bar in enumerate(barriers):
        groups.setdefault(solvers[i](bar), []).append(i)
    parts = [
        (rows, solve(d, Q, [barriers[i] for i in rows], [index[i] for i in rows], name))
        for solve, rows in groups.items()
    ]
    return parts[0][1] if len(parts) == 1 else _merge(parts, len(barriers), d.size)


def _merge(parts: list[tuple[list[int], _Contacts]], k: int, n: int) -> _Contacts:
    """The contacts of groups of barriers (``rows``: their places among ``k``), in order."""
    z_star, lam, A, b = np.empty((k, n)), np.empty(k), np.empty((k, n)), np.empty(k)
    fallback = np.zeros(k, dtype=bool)
    for rows, c in parts:
        z_star[rows], lam[rows], A[rows], b[rows] = c.z_star, c.lam, c.A, c.b
        fallback[rows] = c.fallback
    return _Contacts(z_star, lam, A, b, fallback)

"""Convex approximation of the safe set around the current flat state (paper Section III).

The composite safe set ``C = {z : h_j(z) >= 0 for all j}`` (eq. 7) is replaced, at each step,
by a polytope ``{z : A z <= b}`` (``Polytope``) that lies inside ``C`` and contains the current
flat state ``z_t`` (up to the thin shell a keep-in facet cuts off, see below). Each row gives an
affine barrier ``h_i(z) = b_i - a_i^T z`` (Section III-C) for the MPC of eq. 11.

* Keep-out barriers (the paper's "concave" barriers; ``{h < 0}`` convex): inflate the ellipsoid
  ``(z - d)^T Q (z - d)`` about ``d = z_t`` until it touches the barrier (eq. 9); the tangent
  plane of the ellipsoid at the contact point ``z*`` gives the row ``a = 2 Q (z* - d)``,
  ``b = a^T z*`` (``fmpc_shield.safe_set.contacts``). The ellipsoid is stretched along the direction
  of motion, the velocity block of ``F z_t`` (``stretch_matrix``; math.md section 5 fixes the
  paper's ambiguous ``Q``).
* Keep-in ellipsoids ``h = 1 - (z - p)^T W (z - p)`` (eq. 8): the convex hull of points on the
  unit ``c``-sphere (``c = rank W``) is mapped onto the ellipsoid (eq. 10,
  ``fmpc_shield.safe_set.keep_in``); a keep-in box gives its faces, a keep-in polygon its edges.

Every row is scaled to a unit normal, so that ``h_i(z)`` is a signed distance in metres for
every barrier (math.md section 5: "the decision that matters most").

This module is the validated entry: ``approximate_safe_set``, ``contact_points`` and
``stretch_matrix`` check their arguments once, then call internals that trust them. A filter
that has checked its own arguments calls ``approximate_safe_set_unchecked`` (the same call and
result, no checks).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, positive_float, positive_int
from fmpc_shield.barriers import Barrier
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.barriers.dispatch import implementations
from fmpc_shield.barriers.fingerprint import fingerprinted
from fmpc_shield.errors import InvalidArgumentError, NoSafeSetError
from fmpc_shield.safe_set.contacts import contact_solver, keep_out_contacts, solve_quadratic
from fmpc_shield.safe_set.keep_in import DEFAULT_HULL_POINTS, keep_in_rows
from fmpc_shield.safe_set.polytope import UNIT_TOL, Polytope
from fmpc_shield.safe_set.positions import check_flat_dims, position_dim
from fmpc_shield.safe_set.quadratic_contacts import MAX_ITER
from fmpc_shield.safe_set.row_kernels import assemble, quadratic_rows, stretch

__all__ = [
    "DEFAULT_HULL_POINTS",
    "Polytope",
    "approximate_safe_set",
    "approximate_safe_set_unchecked",
    "check_flat_dims",
    "contact_points",
    "position_dim",
    "stretch_matrix",
]

Array = NDArray[np.float64]

#: The sources and fallback flags of no rows (read only: shared by every call).
_NO_SOURCE = np.zeros(0, dtype=np.int64)
_NO_FALLBACK = np.zeros(0, dtype=np.bool_)
_NO_SOURCE.flags.writeable = _NO_FALLBACK.flags.writeable = False


# --------------------------------------------------------------------------------------------
# The stretched ellipsoid (Section III-A, math.md section 5)
# --------------------------------------------------------------------------------------------


def stretch_matrix(z: ArrayLike, beta: float, output_dim: int = 2) -> Array:
    """The inflation metric ``Q`` of eq. 9, stretched along the direction of motion.

    ``zhat`` is the unit vector of the velocity block of the autonomous flat derivative ``F z``
    (eq. 5), in the position block: for a chain of integrators on ``output_dim = m`` outputs,
    ``zhat = [y', 0, ..., 0] / |y'|`` with ``y' = z[m:2m]``. For the car (``m = 2``, order 2)
    that is ``F z = [z3, z4, 0, 0]`` itself (the paper's); of order 3 the rest of ``F z``, the
    acceleration, has other units and is left out (``docs/design/quadrotor.md`` section 10).
    With ``R = [zhat, Null(zhat^T)]``,

        Q = R diag(1 / beta^2, 1, ..., 1) R^T = I + (1 / beta^2 - 1) zhat zhat^T,

    so the level sets of ``(z - d)^T Q (z - d)`` have semi-axis ``beta`` (relative) along
    ``zhat``: a larger ``beta`` gives more room along the motion (math.md section 5 fixes the
    paper's ``Q = R^T M M R``, which shrinks the ellipsoid along ``zhat`` instead). At rest
    (``y' = 0``) the direction is undefined and ``beta = 1`` is used: ``Q = I``.

    Args:
        z: current flat state, shape ``(n,)``, ``n`` a multiple of ``output_dim``.
        beta: stretch factor, ``> 0``.
        output_dim: number of flat outputs ``m``.
    """
    z = finite_array(z, "z")
    if z.ndim != 1:
        raise InvalidArgumentError(f"z must be a 1-D flat state, got shape {z.shape}")
    beta = positive_float(beta, "beta")
    q = positive_int(output_dim, "output_dim")
    if z.size % q != 0:
        raise InvalidArgumentError(
            f"z: its dimension {z.size} must be a multiple of output_dim = {q} "
            "(flat state of an integrator chain)"
        )
    return stretch(z, beta, q)


# --------------------------------------------------------------------------------------------
# Argument checks (once, here)
# --------------------------------------------------------------------------------------------


def _state(value: ArrayLike, name: str) -> Array:
    z = finite_array(value, name)
    if z.ndim != 1 or z.size < 1:
        raise InvalidArgumentError(
            f"{name} must be a non-empty 1-D flat state, got shape {z.shape}"
        )
    return z


def _barrier_list(barriers: object, n: int, name: str, output_dim: int | None) -> list[Barrier]:
    """A non-empty list of ``Barrier``, each acting on the flat state ``name`` of dimension
    ``n`` (``check_flat_dims``)."""
    barriers = barrier_tuple(barriers)
    if len(barriers) == 0:
        raise InvalidArgumentError("barriers must be a non-empty sequence")
    check_flat_dims(barriers, n, name, output_dim)
    return list(barriers)


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------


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
        ValueError: ``InvalidArgumentError`` for a bad ``d`` or ``Q`` or a keep-in barrier;
            ``NoSafeSetError`` for ``d`` inside a barrier.
    """
    d = _state(d, "d")
    n = d.size
    Q = finite_array(Q, "Q", shape=(n, n))
    if not np.allclose(Q, Q.T, rtol=1e-10, atol=1e-12):
        raise InvalidArgumentError("Q must be symmetric")
    try:
        np.linalg.cholesky(Q)
    except np.linalg.LinAlgError:
        raise InvalidArgumentError("Q must be positive definite") from None
    Q = 0.5 * (Q + Q.T)
    bars = _barrier_list(barriers, n, "d", None)
    for i, bar in enumerate(bars):
        if bar.keep_in:
            raise InvalidArgumentError(
                f"barriers[{i}] is a keep-in barrier; contact points (eq. 9) are for keep-out "
                "barriers (keep-in ellipsoids use eq. 10)"
            )
    c = keep_out_contacts(d, Q, bars, list(range(len(bars))), "d")
    return c.z_star, c.lam


def approximate_safe_set(
    z: ArrayLike,
    barriers: Sequence[Barrier],
    beta: float = 3.0,
    *,
    reach: float | None = None,
    hull_points: int | None = None,
    output_dim: int = 2,
    position_reach: float | None = None,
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
      secular equation; convex polygons and boxes exactly, by enumerating their edges, faces
      and vertices (``fmpc_shield.safe_set.polyhedral_contacts``); other keep-outs
      (``Capsule``, ``KeepOut``) by safeguarded Newton on the KKT system (the method per kind:
      ``fmpc_shield.safe_set.contacts.contact_solver``). If a
      contact does not converge, a conservative valid row is used instead and flagged in
      ``Polytope.fallback``: the barrier's tangent plane at the boundary point on the ray from
      its centre through ``z`` (circles, ellipses), or at a boundary point found by bisection
      towards a point inside it / the linearisation of ``h`` at ``z`` (others). Each still
      separates ``z`` from the barrier; nothing is raised.
    * keep-in ellipsoid (eq. 10): the facets of ``unit_sphere_hull(c, hull_points)`` mapped onto
      the ellipsoid (``c = rank W``; the kinds: ``fmpc_shield.safe_set.keep_in.keep_in_facets``).
      The polytope lies inside the ellipsoid; a state in the thin shell between them has
      ``h_i(z) < 0`` for a facet, which is not an error. A ``KeepInBox`` gives its faces and a
      ``KeepInPolygon`` its edges, exactly.

    With unit rows, ``h_i(z) = b_i - a_i^T z`` is the signed distance from ``z`` to row ``i``.

    Args:
        z: current flat state ``z_t``, shape ``(n,)``; the planar barriers read ``z[:2]``, the
            3-D ones ``z[:3]``.
        barriers: non-empty sequence of ``Barrier`` (keep-out barriers, ``KeepInEllipsoid`` /
            ``KeepInEllipse``, ``KeepInBox``, ``KeepInPolygon``); ``source`` indexes into it.
            A position barrier may read no more than the position ``z[:output_dim]``
            (``check_flat_dims``).
        beta: ellipsoid stretch along the motion, ``> 0`` (paper: 3).
        reach: if given (``> 0``, m), drop rows farther than ``reach`` from ``z``
            (``b_i - a_i^T z > reach``): rows the MPC cannot reach within its horizon
            (math.md section 5). No row is dropped otherwise.
        hull_points: cube-grid points per axis for the keep-in hull (``>= 2``), or None
            (default) for ``fmpc_shield.safe_set.keep_in.hull_points_for(c)`` by the rank: 24 facets
            for a planar ellipse, 78 for an ellipsoid of rank 3 (the count grows like
            ``hull_points^(c-1)``).
        output_dim: number of flat outputs (the integrator chain's ``m``): the position is
            ``z[:m]``, the velocity ``z[m:2m]``.
        position_reach: if given (``> 0``, m), also drop the rows on the position alone (zero
            beyond ``z[:m]``) farther than it (``fmpc_shield.qp.pruning.RowPruner.
            position_reach``, from a speed bound); the other rows are kept.

    Raises:
        TypeError: ``barriers`` is not a sequence of ``Barrier``; ``UnsupportedBarrierError``
            (a ``TypeError`` naming the type and the capability) for a keep-in barrier of a
            kind that gives no facets (not an ellipsoid).
        ValueError: ``InvalidArgumentError`` for a bad ``z``, ``beta``, ``reach``,
            ``position_reach`` or ``hull_points``, or a barrier that needs more of ``z`` than it
            has or more than the position; ``NoSafeSetError`` for ``z`` inside a keep-out
            barrier (``h_j(z) < 0``) or outside a keep-in one.
    """
    z = _state(z, "z")
    n = z.size
    beta = positive_float(beta, "beta")
    if reach is not None:
        reach = positive_float(reach, "reach")
    if position_reach is not None:
        position_reach = positive_float(position_reach, "position_reach")
    if hull_points is not None:
        hull_points = positive_int(hull_points, "hull_points")
        if hull_points < 2:
            raise InvalidArgumentError(f"hull_points must be >= 2, got {hull_points}")
    q = positive_int(output_dim, "output_dim")
    if n % q != 0:
        raise InvalidArgumentError(f"z: its dimension {n} must be a multiple of output_dim = {q}")
    bars = _barrier_list(barriers, n, "z", q)
    return approximate_safe_set_unchecked(
        z, bars, beta, reach=reach, hull_points=hull_points, output_dim=q,
        position_reach=position_reach,
    )  # fmt: skip


def approximate_safe_set_unchecked(
    z: Array,
    barriers: Sequence[Barrier],
    beta: float = 3.0,
    *,
    reach: float | None = None,
    hull_points: int | None = None,
    output_dim: int = 2,
    position_reach: float | None = None,
    keep_in_checked: bool = False,
) -> Polytope:
    """``approximate_safe_set``, the same rows bit for bit, with trusted arguments: ``z`` a
    finite float64 ``(n,)`` state, ``barriers`` a sequence of ``Barrier`` that act on it (empty:
    no rows), ``beta > 0``, ``reach`` and ``position_reach`` None or ``> 0``, ``hull_points``
    None or ``>= 2``, ``output_dim`` dividing ``n``; ``keep_in_checked``: the caller has found
    no keep-in barrier's ``h(z)`` below 0 (``fmpc_shield.filters.fallback.violates`` evaluates
    the same ``h``), so that test is not made again. Raises ``NoSafeSetError`` only where no
    safe set can be built at ``z`` (inside a keep-out or outside a keep-in barrier, a keep-out
    whose ``h`` or gradient at ``z`` is not finite or zero), and ``UnsupportedBarrierError`` for
    a barrier kind that gives no rows; anything else it raises is a malformed barrier or a bug,
    never a state."""
    n = z.size
    out_idx = [i for i, bar in enumerate(barriers) if not bar.keep_in]
    in_idx = [i for i, bar in enumerate(barriers) if bar.keep_in]
    inf, select = np.inf, reach is not None or position_reach is not None
    far = (inf if reach is None else reach, inf if position_reach is None else position_reach)
    group = _quadratic_group(barriers, out_idx, in_idx) if keep_in_checked and out_idx else None
    if group is not None:  # one compiled call (row_kernels.quadratic_rows): the same rows
        A2, b2, s2 = _keep_in(barriers, in_idx, z, hull_points, True)
        A, b, source, fallback, unit, inside, q0 = quadratic_rows(
            z, beta, *group, MAX_ITER, np.array(out_idx, dtype=np.int64), A2, b2, s2, select,
            *far, output_dim, 2.0 * UNIT_TOL,
        )  # fmt: skip
        if inside >= 0:  # contacts._quadratic_contacts' error
            h, j = group[2][inside] * (q0 - 1.0), out_idx[inside]
            raise NoSafeSetError(f"z is inside keep-out barrier {j} (h = {h:.6g} < 0)")
        return _polytope(A, b, source, fallback, unit)
    if out_idx:  # the keep-out rows, one per barrier
        Q = stretch(z, beta, output_dim)
        c = keep_out_contacts(z, Q, [barriers[i] for i in out_idx], out_idx, "z")
        A1, b1, s1, f1 = c.A, c.b, np.array(out_idx, dtype=np.int64), c.fallback
    else:
        A1, b1, s1, f1 = np.zeros((0, n)), np.zeros(0), _NO_SOURCE, _NO_FALLBACK
    A2, b2, s2 = _keep_in(barriers, in_idx, z, hull_points, keep_in_checked)
    A, b, source, fallback, unit = assemble(A1, b1, s1, f1, A2, b2, s2, z, select, *far,
                                            output_dim, 2.0 * UNIT_TOL)  # fmt: skip
    return _polytope(A, b, source, fallback, unit)


def _quadratic_group(
    barriers: Sequence[Barrier], out_idx: list[int], in_idx: list[int]
) -> tuple[Array, Array, Array] | None:
    """``(centers, E, scale)`` of the keep-outs ``out_idx`` when ``keep_out_contacts`` would give
    them all to ``contacts.solve_quadratic`` (each one's contact solver, as it picks them) and
    that takes them in one group (one position dimension), and every keep-in is of a
    fingerprinted type (its rows cannot raise before the keep-outs' contacts would), else
    None."""
    for i in in_idx:
        if not fingerprinted(barriers[i]):
            return None
    bars = [barriers[i] for i in out_idx]
    dim = bars[0].center.shape[0]  # type: ignore[attr-defined]
    for solver, b in zip(implementations(contact_solver, bars), bars, strict=True):
        if solver(b) is not solve_quadratic or b.center.shape[0] != dim:  # type: ignore[attr-defined]
            return None
    centers = np.array([b.center for b in bars])  # type: ignore[attr-defined]
    E = np.array([b.E for b in bars])  # type: ignore[attr-defined]
    return centers, E, np.array([b.scale for b in bars], dtype=float)  # type: ignore[attr-defined]


def _keep_in(
    barriers: Sequence[Barrier], in_idx: list[int], z: Array, hull_points: int | None,
    checked: bool,
) -> tuple[Array, Array, NDArray[np.int64]]:  # fmt: skip
    """The facets of the keep-in barriers ``in_idx``, stacked, and their sources; each tested
    first (``h(z) >= 0``) unless ``checked``."""
    n = z.size
    A_in: list[Array] = []
    b_in: list[Array] = []
    s_in: list[NDArray[np.int64]] = []
    for i in in_idx:  # then the facets of each keep-in barrier
        bar = barriers[i]
        if not checked:
            try:
                h_i = float(bar.h(z))
            except ValueError as exc:  # the barrier's refusal of z, named by its index
                raise InvalidArgumentError(f"barriers[{i}]: {exc}") from None
            if h_i < 0.0:
                raise NoSafeSetError(f"z is outside keep-in barrier {i} (h = {h_i:.6g} < 0)")
        Ae, be = keep_in_rows(bar, n, hull_points)
        A_in.append(Ae)
        b_in.append(be)
        source = np.empty(be.size, dtype=np.int64)
        source.fill(i)  # np.full, without its Python
        s_in.append(source)
    if len(A_in) == 1:
        return A_in[0], b_in[0], s_in[0]
    if A_in:
        return np.concatenate(A_in), np.concatenate(b_in), np.concatenate(s_in)
    return np.zeros((0, n)), np.zeros(0), _NO_SOURCE


def _polytope(A: Array, b: Array, source: NDArray[np.int64], fallback: NDArray[np.bool_],
              unit: bool) -> Polytope:  # fmt: skip
    """The assembled rows as a ``Polytope`` (``unit``: they passed its test)."""
    if not unit:
        return Polytope(A, b, source, fallback)  # raises the constructor's error (or accepts)
    if not b.size:  # no rows: the constructor's own empty arrays (numpy's strides for them)
        return Polytope._from_rows(A, b, source, fallback)
    return Polytope._adopt(A, b, source, fallback)

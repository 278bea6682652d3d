"""Distances from points to planar ellipses, as bounds in the safe direction, by duality.

The backup certificates (``fmpc_shield.certificates.circles``, ``fmpc_shield.certificates.braking``)
need the distance from a point to an ellipse's boundary and, for the backup rings, the distance to
its farthest point. Both are computed by Lagrange duality, so that every value is a bound in the
safe direction (a lower bound on the distance to the boundary, an upper bound on the farthest
distance), tight at convergence.

In the ellipse's axis frame (semi-axes ``a_i``, point ``q``),

    Phi(t) = |q|^2 - t - sum_i a_i^2 q_i^2 / (a_i^2 + t)

is the Lagrange dual function of ``min / max |x - q|^2`` subject to ``x^T E x = 1``: weak
duality gives ``dist(q, boundary)^2 >= Phi(t)`` for every ``t >= -min a_i^2`` and
``d_max^2 <= Phi(t)`` for every ``t <= -max a_i^2`` (elementary: for ``x`` on the boundary,
``|x - q|^2 = |x - q|^2 + t (x^T E x - 1)``, and the right side is minimised, or maximised,
over all ``x`` at ``Phi(t)``). Both problems have a single quadratic constraint, so the
S-lemma gives zero duality gap: the optimal ``t`` solves the secular equation
``sum a_i^2 q_i^2 / (a_i^2 + t)^2 = 1``. It is found by Newton's method on
``psi(t) = 1 - S(t)^(-1/2)``: ``S^(-1/2)`` is a power mean of exponent -2 of functions affine
in ``t``, hence concave, so ``psi`` is convex and decreasing and Newton's iterates, started
left of the root at ``max_i(a_i |q_i| - a_i^2)`` (where ``S >= 1``), increase monotonically
to it (for a circle in one step). Any iterate gives a valid bound, so an unfinished iteration
only makes a certificate more conservative.

``ellipse_axes`` is the closed-form 2x2 eigensystem of a shape matrix (``check_axes`` refuses
the ones the bounds cannot take), ``ellipse_row`` reads one ellipse's constants off it,
``ellipse_frames`` stacks them, ``ellipse_distance_bounds`` runs the solve for points already in
the ellipses' frames (``q = (point - center) * rot`` as complex numbers). The solve for one
point and problem, ``dual_bound``, and ``ellipse_axes`` are compiled kernels
(``fmpc_shield._jit``), which the ring clearance of ``fmpc_shield.certificates.circles`` calls too.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = [
    "EllipseFrames",
    "check_axes",
    "dual_bound",
    "ellipse_axes",
    "ellipse_distance_bounds",
    "ellipse_frames",
    "ellipse_row",
]

Array = NDArray[np.float64]

#: Iteration cap of the Newton solve (monotone; typically 2 to 5 iterations are used).
NEWTON_MAX_ITER = 30
#: The solve stops when ``S`` is within this of 1 (the bound's gap is second order in it).
NEWTON_TOL = 1e-8
#: Relative rounding allowance of a bound's squared value (16 eps: its five terms, each within
#: a few roundings, and their sum).
ROUNDING = 16.0 * 2.0**-52
#: Smallest ratio of the eigenvalues of an ellipse's shape matrix the bounds accept (minor/major
#: semi-axis ratio ``sqrt`` of it, 1e-6): thinner ellipses lose the Newton solve's accuracy.
MIN_EIGENVALUE_RATIO = 1e-12
#: Relative nudge of the Newton domains' ends to their inside (a few ulps).
NUDGE = 4e-16
#: ``sigma`` of the two problems (distance to the boundary, farthest point); read-only.
_SIGMA = np.array([1.0, -1.0])
_SIGMA.flags.writeable = False


class EllipseFrames(NamedTuple):
    """Ellipses in their axis frames, with the constants of the Newton solve.

    ``q = (point - center) * rot`` puts a point in an ellipse's frame: ``q.real`` along the
    major axis, ``q.imag`` along the minor one. Arrays ``(ne, P)`` hold one column per problem
    of ``ellipse_distance_bounds`` (``P = 1`` when every ellipse is a keep-in set: only the
    distance to the boundary is needed; ``P = 2`` adds the farthest point).
    """

    center: NDArray[np.complex128]  # (ne,)
    rot: NDArray[np.complex128]  # (ne,) conjugate of the major-axis direction
    inv_a2: tuple[Array, Array]  # (ne,) 1 / a_major^2, 1 / a_minor^2
    axes: tuple[Array, Array]  # (ne,) a_major, a_minor
    keep_in: NDArray[np.bool_]  # (ne,)
    any_keep_out: bool
    sa2: tuple[Array, Array]  # (ne, P) sigma a_major^2, sigma a_minor^2
    lo: Array  # (ne, P) left end of each domain, nudged inside by a few ulps
    sigma: Array  # (P,) +1 (distance to the boundary), -1 (farthest point)


@kernel
def ellipse_axes(e11: float, e12: float, e21: float, e22: float) -> tuple[float, float, float]:
    """``(lam_lo, lam_hi, phi)`` of the 2x2 shape matrix ``[[e11, e12], [e21, e22]]``
    (symmetrised) in closed form: its eigenvalues ``1 / a_major^2 <= 1 / a_minor^2`` (``lam_lo``
    without cancellation; 0 when ``lam_hi <= 0``) and the direction ``phi`` of the ``lam_hi``
    (minor) axis, which is ``(cos phi, sin phi)``."""
    e12 = 0.5 * (e12 + e21)
    lam_hi = 0.5 * (e11 + e22) + math.hypot(0.5 * (e11 - e22), e12)
    lam_lo = (e11 * e22 - e12 * e12) / lam_hi if lam_hi > 0.0 else 0.0
    return lam_lo, lam_hi, 0.5 * math.atan2(2.0 * e12, e11 - e22)


def check_axes(lam_lo: float, lam_hi: float, what: str) -> None:
    """Refuse the eigenvalues ``ellipse_axes`` gave for a shape matrix the bounds cannot take.

    Raises:
        TypeError: not positive definite: the region is unbounded (``what`` names the barrier
            and its user).
        ValueError: positive definite but thinner than ``MIN_EIGENVALUE_RATIO``.
    """
    if not (lam_hi > 0.0 and lam_lo > 0.0):
        raise ArgumentTypeError(
            f"{what}: its planar shape matrix is not positive definite (eigenvalues "
            f"{lam_lo:.3g}, {lam_hi:.3g}), so the region is unbounded"
        )
    if not lam_lo > MIN_EIGENVALUE_RATIO * lam_hi:
        raise InvalidArgumentError(
            f"{what}: its minor/major semi-axis ratio {math.sqrt(lam_lo / lam_hi):.3g} is below "
            f"{math.sqrt(MIN_EIGENVALUE_RATIO):g}, the thinnest ellipse the backup certificate's "
            "distance bounds support"
        )


def ellipse_row(center: Array, E: ArrayLike, keep_in: bool, what: str) -> tuple[float, ...]:
    """One ellipse's constants, from the closed-form eigensystem of its 2x2 shape matrix.

    Returns ``(cx, cy, rot.real, rot.imag, a_major, a_minor, 1/a_major^2, 1/a_minor^2, keep_in,
    a_major^2, -a_major^2, a_minor^2, -a_minor^2, lo_0, lo_1)``, the last six being the columns
    ``(problem 0, problem 1)`` of ``sigma a_major^2``, ``sigma a_minor^2`` and the domain ends.

    Raises:
        TypeError: ``E`` is not positive definite: the region is unbounded (``what`` names
            the barrier and its user).
        ValueError: ``E`` is positive definite but thinner than ``MIN_EIGENVALUE_RATIO``.
    """
    E = np.asarray(E, float)
    lam_lo, lam_hi, phi = ellipse_axes(
        float(E[0, 0]), float(E[0, 1]), float(E[1, 0]), float(E[1, 1])
    )
    check_axes(lam_lo, lam_hi, what)
    a_maj2, a_min2 = 1.0 / lam_lo, 1.0 / lam_hi
    return (
        float(center[0]),
        float(center[1]),
        -math.sin(phi),  # the major axis is (-sin phi, cos phi); rot is its conjugate
        -math.cos(phi),
        math.sqrt(a_maj2),
        math.sqrt(a_min2),
        lam_lo,
        lam_hi,
        float(keep_in),
        a_maj2,
        -a_maj2,
        a_min2,
        -a_min2,
        -a_min2 * (1.0 - NUDGE),  # problem 0: nu >= -a_minor^2, nudged inside
        a_maj2 * (1.0 + NUDGE),  # problem 1: nu >= a_major^2, nudged inside
    )


def ellipse_frames(rows: list[tuple[float, ...]]) -> EllipseFrames:
    """Stack ``ellipse_row`` results (at least one) for vectorised bounds."""
    M = np.array(rows, float)
    any_keep_out = not all(row[8] for row in rows)
    P = 2 if any_keep_out else 1
    return EllipseFrames(
        center=M[:, 0] + 1j * M[:, 1],
        rot=M[:, 2] + 1j * M[:, 3],
        axes=(M[:, 4], M[:, 5]),
        inv_a2=(M[:, 6], M[:, 7]),
        keep_in=M[:, 8] > 0.5,
        any_keep_out=any_keep_out,
        sa2=(M[:, 9 : 9 + P], M[:, 11 : 11 + P]),
        lo=M[:, 13 : 13 + P],
        sigma=_SIGMA[:P],
    )


@kernel
def dual_bound(
    q0: float, q1: float, a0: float, a1: float, sa0: float, sa1: float, lo: float, sigma: float
) -> float:
    """One bound of ``ellipse_distance_bounds`` (its docstring): the point ``(q0, q1) >= 0`` in
    the frame of an ellipse of semi-axes ``a0 >= a1``, problem ``sigma`` (+1: a lower bound on
    the distance to the boundary; -1: an upper bound on the distance to the farthest point),
    ``sa_i = sigma a_i^2``, ``lo`` the nudged left end of the domain."""
    w0 = q0 * a0
    w1 = q1 * a1
    # At the root every term of S is at most 1, and S >= |w|^2 / u_max^2 with u_max the largest
    # u_i, so the root lies right of each of these points: S >= 1 at their maximum.
    nu = max(max(w0 - sa0, w1 - sa1), math.hypot(w0, w1) - max(sa0, sa1))
    nu = max(nu, lo)
    for _ in range(NEWTON_MAX_ITER):
        i0 = 1.0 / (nu + sa0)
        i1 = 1.0 / (nu + sa1)
        r0 = w0 * i0
        r0 *= r0
        r1 = w1 * i1
        r1 *= r1
        S = r0 + r1
        if S <= 1.0 + NEWTON_TOL:
            break
        T = r0 * i0 + r1 * i1
        nxt = nu + (S * math.sqrt(S) - S) / (T + 1e-300)
        nu = nxt if nxt >= lo else lo  # also drops a NaN step
    t0, t1 = w0 * w0 / (nu + sa0), w1 * w1 / (nu + sa1)
    phi = q0 * q0 + q1 * q1 - sigma * (nu + t0 + t1)
    # any nu bounds the problem (weak duality); what can break the bound is the rounding of phi,
    # at most a few eps of its terms' magnitudes: moved against the bound's side
    err = ROUNDING * (q0 * q0 + q1 * q1 + abs(nu) + abs(t0) + abs(t1))
    return math.sqrt(max(phi - sigma * err, 0.0))


@kernel
def _dual_bounds(
    q0: Array, q1: Array, a0: Array, a1: Array, sa0: Array, sa1: Array, lo: Array, sigma: Array
) -> Array:
    """``dual_bound`` of each point ``(M, ne)`` and problem ``(P,)``: ``(M, ne, P)``."""
    M, ne = q0.shape
    P = sigma.size
    out = np.empty((M, ne, P))
    for i in range(M):
        for j in range(ne):
            for k in range(P):
                out[i, j, k] = dual_bound(
                    q0[i, j], q1[i, j], a0[j], a1[j], sa0[j, k], sa1[j, k], lo[j, k], sigma[k]
                )
    return out


def ellipse_distance_bounds(g: EllipseFrames, q0: Array, q1: Array) -> Array:
    """Dual bounds of the module docstring for points ``(q0, q1)`` in the ellipses' frames.

    Args:
        g: the ellipses.
        q0, q1: ``|q|`` along the major and minor axes, shape ``(..., ne)``.

    Returns:
        Shape ``(..., ne, P)``: ``[..., 0]`` a lower bound on the distance from ``q`` to each
        ellipse's boundary; ``[..., 1]`` (when ``P = 2``) an upper bound on the distance to its
        farthest point.

    One monotone Newton solve of the secular equation per point and problem (``dual_bound``,
    compiled): problem 0 maximises the concave ``Phi`` over ``t >= -a_minor^2`` (distance to
    the boundary), problem 1 minimises the convex ``Phi`` over ``t <= -a_major^2``, written
    ``t = -nu`` (farthest point). With ``sigma = +1, -1`` and ``u_i = nu + sigma a_i^2`` both
    read ``S(nu) = sum w_i^2 / u_i^2 = 1``, ``w_i = a_i |q_i|``, on ``nu >= max_i(-sigma
    a_i^2)``, and the bounds are ``|q|^2 - sigma (nu + sum w_i^2 / u_i)``. Newton's step on
    ``psi = 1 - S^(-1/2)`` is ``(S^(3/2) - S) / T`` with ``T = sum w_i^2 / u_i^3``; it starts at
    the largest of ``w_i - sigma a_i^2`` and ``|w| - max_i(sigma a_i^2)``, where ``S >= 1``
    (left of the root; exact for a circle), and stops once ``S <= 1 + 1e-8``. The left ends are
    nudged inside the domain by a few ulps, so every ``u_i > 0`` even in the hard case
    (``w_i = 0`` for the axis that bounds the domain, where the optimum may sit at the domain's
    end and ``S < 1`` there): no division by zero, and the bound at the nudged end differs from
    the one at the end by rounding only.
    """
    q0, q1 = np.broadcast_arrays(np.asarray(q0, float), np.asarray(q1, float))
    shape = q0.shape
    ne = shape[-1]
    flat0 = np.ascontiguousarray(q0.reshape(-1, ne))
    flat1 = np.ascontiguousarray(q1.reshape(-1, ne))
    sa0, sa1 = g.sa2
    out = _dual_bounds(flat0, flat1, g.axes[0], g.axes[1], sa0, sa1, g.lo, g.sigma)
    return out.reshape(*shape, g.sigma.size)

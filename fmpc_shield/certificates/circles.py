"""Backup circles: the Ackermann car's backup certificate (``docs/design/safety.md``).

**Backup circles.** In the Ackermann model (paper eq. 13) the heading obeys
``theta' = s kappa_c``, so the path curvature ``d theta / d(arc length)`` equals the commanded
curvature exactly, whatever the speed ``s`` does. Holding ``kappa_c = kappa`` (any speed command
in the box) therefore drives the car, forever, around the circle of radius ``R = 1 / |kappa|``
tangent to its heading, centred at ``p + n / kappa`` (``n = (-sin theta, cos theta)`` the left
normal). ``BackupCircles`` offers two such maneuvers, the tightest left turn
(``kappa = kappa_max``, centre ``p + R n``) and the tightest right turn (``kappa = kappa_min``,
centre ``p - R n``); with the paper's box both rings have radius 10 m.

**Certificate.** An option is *certified* when its whole ring keeps ``margin`` metres from every
keep-out barrier and lies ``margin`` metres inside every keep-in set. Its *clearance* (metres)
is the distance from the ring to the barrier (or the ring's depth inside the keep-in set)
minus ``margin``, minimised over the barriers (barriers in the sense of eq. 7, 8, 17; the
moving ones replaced by the regions they can occupy, e.g. ``MovingBarrier.envelope()``). For a
ring of centre ``O`` and radius ``R``:

* keep-out disc ``(c, r)``: ``| |O - c| - R | - r - margin``;
* keep-out ellipse ``K`` (any ``QuadraticKeepOut``): the ring misses ``K`` inflated by the margin
  iff it passes outside it, ``sd(O, K) - R - margin >= 0``, or encloses it,
  ``R - margin - d_max(O, K) >= 0``; the clearance is the larger of the two. ``sd`` is the
  signed distance from ``O`` to the ellipse boundary (negative inside) and ``d_max`` the distance
  to its farthest point; ``O`` inside ``K`` leaves only the enclosing case;
* keep-out capsule (segment ``[a, b]``, radius ``r``):
  ``max(d_seg - r - R - margin, R - margin - r - max(|O - a|, |O - b|))``;
* keep-in ellipse: ``-sd(O, K) - R - margin`` (the ring's depth inside the boundary).

The ellipse distances are bounds in the safe direction, by duality
(``fmpc_shield.barriers.ellipse_distance``), tight at convergence. Before the solve, cheap bounds
(the circumscribed disc of a keep-out ellipse; ``(1 - rho) a_minor`` for the depth inside a keep-in
one) skip it when no ellipse can lower the minimum over the barriers, which stays exact. Each
barrier kind enters the compiled scene through one ``barrier_capability`` ("ring clearance").

**Between samples.** A step applies a held input: its path is an arc of the commanded
curvature, tangent at each end to the rings there; within a step of arc length ``l`` every
point of it is within ``(kappa_max - kappa_min) l^2 / 8`` of the ring certified at one end or
the other (``step_deviation``; proof in safety.md), so ``margin`` must cover it.

**Compiled.** The barriers are grouped by kind and stacked on each call (``_compile``; no
memo, so no fingerprint of the scene is taken), and one compiled kernel (``fmpc_shield._jit``)
computes every state's clearance: rings, the cheap bounds and the dual Newton solves of
``fmpc_shield.barriers.ellipse_distance.dual_bound``, each ellipse's axes by
``fmpc_shield.barriers.ellipse_distance.ellipse_axes``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._jit import kernel
from fmpc_shield._validate import finite_array, nonnegative_float, positive_float
from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    Circle,
    KeepInEllipse,
    KeepInEllipsoid,
    QuadraticKeepOut,
)
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.barriers.ellipse_distance import (
    MIN_EIGENVALUE_RATIO,
    NUDGE,
    check_axes,
    dual_bound,
    ellipse_axes,
)
from fmpc_shield.certificates.backup import BackupPolicy, check_option, default_backup
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.models.ackermann import Ackermann

__all__ = ["BackupCircles"]

Array = NDArray[np.float64]


class _Parts:
    """The barriers of a scene being compiled, per kind the numbers of each barrier in one
    flat list: circles ``(cx, cy, r)``, capsules ``(ax, ay, bx, by, r)``, ellipses ``(cx, cy,
    E00, E01, E10, E11, keep_in)`` (``ellipse_where``: the list index and barrier, for
    errors)."""

    __slots__ = ("capsules", "circles", "ellipse_where", "ellipses", "flat_dim")

    def __init__(self, flat_dim: int) -> None:
        self.flat_dim = flat_dim
        self.circles: list[float] = []
        self.capsules: list[float] = []
        self.ellipses: list[float] = []
        self.ellipse_where: list[tuple[int, Barrier]] = []

    def ellipse(self, center: Array, E: Array, keep_in: bool, i: int, bar: Barrier) -> None:
        self.ellipses += [*center.tolist(), *E.ravel().tolist(), float(keep_in)]
        self.ellipse_where.append((i, bar))

    def arrays(self) -> tuple[Array, Array, Array]:
        """The rows stacked, ``(nc, 3)``, ``(nk, 5)``, ``(ne, 7)``."""
        return _rows(self.circles, 3), _rows(self.capsules, 5), _rows(self.ellipses, 7)


def _rows(flat: list[float], width: int) -> Array:
    return np.array(flat).reshape(-1, width) if flat else np.empty((0, width))


def _planar(barrier: Barrier, points: Array, i: int) -> None:
    if points.shape[-1] != 2:
        raise ArgumentTypeError(
            f"BackupCircles cannot certify barriers[{i}] ({type(barrier).__name__}): it lives in "
            f"{points.shape[-1]} dimensions and the backup circles are planar"
        )


@barrier_capability("ring clearance")
def _add_barrier(barrier: Barrier, parts: _Parts, i: int) -> None:
    """Add ``barrier`` (``barriers[i]``, for errors) to the scene's parts."""


@_add_barrier.register(Circle)
def _(barrier: Circle, parts: _Parts, i: int) -> None:
    parts.circles += [*barrier.center.tolist(), barrier.radius]


@_add_barrier.register(QuadraticKeepOut)
def _(barrier: QuadraticKeepOut, parts: _Parts, i: int) -> None:
    _planar(barrier, barrier.center, i)
    parts.ellipse(barrier.center, barrier.E, False, i, barrier)


@_add_barrier.register(Capsule)
def _(barrier: Capsule, parts: _Parts, i: int) -> None:
    _planar(barrier, barrier.start, i)
    parts.capsules += [*barrier.start.tolist(), *barrier.end.tolist(), barrier.radius]


@_add_barrier.register(KeepInEllipse)
def _(barrier: KeepInEllipse, parts: _Parts, i: int) -> None:
    parts.ellipse(barrier.center, barrier.E, True, i, barrier)


@_add_barrier.register(KeepInEllipsoid)
def _(barrier: KeepInEllipsoid, parts: _Parts, i: int) -> None:
    # the speed is not fixed along a backup circle: only keep-in sets of the position qualify
    center, E = barrier.position_block(
        parts.flat_dim, 2, f"BackupCircles cannot certify barriers[{i}]"
    )
    parts.ellipse(center, E, True, i, barrier)


def _compile(barriers: tuple[Barrier, ...], flat_dim: int) -> _Parts:
    """Group the barriers by kind, rejecting the kinds the certificate cannot handle."""
    parts = _Parts(flat_dim)
    for i, b in enumerate(barriers):
        _add_barrier(b, parts, i)
    return parts


@kernel
def _ring_clearance(
    X: Array,
    inv_curvature: Array,
    radius: Array,
    margin: float,
    circles: Array,
    capsules: Array,
    ellipses: Array,
) -> tuple[Array, int]:
    """The clearance ``(M, 2)`` of each option at the states ``X (M, 4)`` (module docstring)
    from the rows of ``_Parts``; the second output is the first ellipse ``ellipse_axes``
    refuses (``-1``: none; the clearance is then meaningless)."""
    ne = ellipses.shape[0]
    consts = np.empty((ne, 6))  # 1/a_maj^2, 1/a_min^2, a_maj^2, a_min^2, rot (re, im)
    for j in range(ne):
        e = ellipses[j]
        lam_lo, lam_hi, phi = ellipse_axes(e[2], e[3], e[4], e[5])
        if not (lam_hi > 0.0 and lam_lo > MIN_EIGENVALUE_RATIO * lam_hi):
            return np.empty((0, 2)), j
        consts[j, 0], consts[j, 1] = lam_lo, lam_hi
        consts[j, 2], consts[j, 3] = 1.0 / lam_lo, 1.0 / lam_hi
        consts[j, 4], consts[j, 5] = -math.sin(phi), -math.cos(phi)  # the major axis, conjugated
    M = X.shape[0]
    out = np.empty((M, 2))
    for i in range(M):
        sin_t, cos_t = math.sin(X[i, 2]), math.cos(X[i, 2])
        for o in range(2):
            # the ring's centre p + n / kappa, n = (-sin theta, cos theta)
            ox = X[i, 0] - sin_t * inv_curvature[o]
            oy = X[i, 1] + cos_t * inv_curvature[o]
            R = radius[o]
            r_out, r_in = R + margin, R - margin
            best = math.inf
            for j in range(circles.shape[0]):
                d = math.hypot(ox - circles[j, 0], oy - circles[j, 1])
                best = min(best, abs(d - R) - (circles[j, 2] + margin))
            for j in range(capsules.shape[0]):
                ax, ay, bx, by, kr = (
                    capsules[j, 0],
                    capsules[j, 1],
                    capsules[j, 2],
                    capsules[j, 3],
                    capsules[j, 4],
                )
                rx, ry = ox - ax, oy - ay
                sx, sy = bx - ax, by - ay
                len2 = sx * sx + sy * sy
                t = (rx * sx + ry * sy) * (1.0 / len2 if len2 > 0.0 else 0.0)
                t = min(max(t, 0.0), 1.0)
                d_seg = math.hypot(rx - t * sx, ry - t * sy)
                d_far = max(math.hypot(rx, ry), math.hypot(ox - bx, oy - by))
                best = min(best, max(d_seg - kr - r_out, r_in - kr - d_far))
            for j in range(ne):
                inv_maj2, inv_min2, a_maj2, a_min2 = (
                    consts[j, 0],
                    consts[j, 1],
                    consts[j, 2],
                    consts[j, 3],
                )
                rot_re, rot_im = consts[j, 4], consts[j, 5]
                rx, ry = ox - ellipses[j, 0], oy - ellipses[j, 1]
                keep_in = ellipses[j, 6] > 0.5
                q0 = abs(rx * rot_re - ry * rot_im)  # q = (O - c) * rot in the ellipse's frame
                q1 = abs(rx * rot_im + ry * rot_re)
                rho2 = q0 * q0 * inv_maj2 + q1 * q1 * inv_min2
                inside = rho2 < 1.0
                a_maj, a_min = math.sqrt(a_maj2), math.sqrt(a_min2)
                if keep_in:  # depth bound (1 - rho) a_minor inside, (1 - rho) a_major outside
                    low = (1.0 - math.sqrt(rho2)) * (a_min if inside else a_maj) - r_out
                else:  # the circumscribed disc
                    low = abs(math.hypot(rx, ry) - R) - (a_maj + margin)
                if low >= best:  # this ellipse cannot lower the minimum: no solve
                    continue
                lo0 = -a_min2 * (1.0 - NUDGE)
                d0 = dual_bound(q0, q1, a_maj, a_min, a_maj2, a_min2, lo0, 1.0)
                sd = -d0 if inside else d0  # signed distance to the boundary
                if keep_in:
                    clr = -sd - r_out  # depth of the ring inside the boundary
                else:
                    lo1 = a_maj2 * (1.0 + NUDGE)
                    d1 = dual_bound(q0, q1, a_maj, a_min, -a_maj2, -a_min2, lo1, -1.0)
                    clr = max(sd - r_out, r_in - d1)  # passes outside, or encloses it
                best = min(best, clr)
            out[i, o] = best
    return out, -1


@dataclass(frozen=True)
class BackupCircles:
    """Backup circles of the Ackermann car: the tightest left and right turns (safety.md).

    Option 0 commands ``kappa = kappa_max`` (left turn, ring centre ``p + R n``), option 1
    ``kappa = kappa_min`` (right turn, centre ``p - R n``), ``R = 1 / |kappa|`` (10 m in the paper's
    box), ``n = (-sin theta, cos theta)``. See the module docstring for the clearance of each
    barrier kind; an option's clearance is the minimum over the barriers (``+inf`` with none).
    Supported barriers: ``Circle``, any ``QuadraticKeepOut`` (``Ellipse``), ``Capsule`` (the
    envelope of a ``MovingBarrier``), ``KeepInEllipse`` and a ``KeepInEllipsoid`` whose ``W``
    acts on the position only; anything else raises ``TypeError``.

    ``clearance``, ``certify`` and ``circles`` accept one state ``(4,)`` or a batch ``(..., 4)``
    (each state's clearance is computed on its own: a batch gives each row's bits alone).

    Attributes:
        model: the car.
        margin: clearance (m) every ring keeps from every barrier, ``>= 0``.
    """

    model: Ackermann
    margin: float = 0.2
    num_options: ClassVar[int] = 2
    _curvature: Array = field(init=False, repr=False, compare=False)
    _inv_curvature: Array = field(init=False, repr=False, compare=False)
    _radius: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.model, Ackermann):
            raise ArgumentTypeError(
                f"BackupCircles: model must be an Ackermann car, got {type(self.model).__name__}"
            )
        object.__setattr__(self, "margin", nonnegative_float(self.margin, "BackupCircles: margin"))
        k_lo, k_hi = self.model.curvature_range
        if k_lo == 0.0 or k_hi == 0.0:
            raise InvalidArgumentError(
                "BackupCircles: the model's curvature bounds must both be nonzero (a zero "
                f"curvature flies a straight line, not a circle), got {self.model.curvature_range}"
            )
        curvature = np.array([k_hi, k_lo])
        object.__setattr__(self, "_curvature", curvature)
        object.__setattr__(self, "_inv_curvature", 1.0 / curvature)
        object.__setattr__(self, "_radius", 1.0 / np.abs(curvature))

    @property
    def curvatures(self) -> Array:
        """Commanded curvature of each option (1/m): ``(kappa_max, kappa_min)``."""
        return self._curvature.copy()

    @property
    def radii(self) -> Array:
        """Ring radius of each option (m)."""
        return self._radius.copy()

    def _centres(self, x: ArrayLike) -> NDArray[np.complex128]:
        """Ring centres as complex numbers ``px + i py``, shape ``(..., 2)``."""
        x = finite_array(x, "x", last_dim=4)
        # p + n / kappa with n = (-sin theta, cos theta), i.e. p + i e^(i theta) / kappa.
        turn = 1j * np.exp(1j * x[..., 2])
        return (x[..., 0] + 1j * x[..., 1])[..., None] + turn[..., None] * self._inv_curvature

    def circles(self, x: ArrayLike) -> tuple[Array, Array]:
        """Ring centres ``(..., 2, 2)`` (option, xy) and radii ``(2,)`` at state(s) ``x``."""
        c = self._centres(x)
        return np.stack([c.real, c.imag], axis=-1), self._radius.copy()

    def clearance(self, x: ArrayLike, barriers: Sequence[Barrier]) -> Array:
        """Signed clearance (m) of each option, shape ``(..., 2)``; ``>= 0`` is certified.

        Exact for discs and capsules. For ellipses every term that can be ``>= 0`` is a bound
        in the safe direction (module docstring), equal to the exact value up to rounding once
        the Newton solve has converged, so a nonnegative clearance is never above the true
        one. ``+inf`` without barriers.

        Raises:
            UnsupportedBarrierError: a barrier kind the certificate cannot handle.
            TypeError / ValueError: a keep-out or keep-in ellipse that is not positive definite
                (unbounded) or thinner than ``ellipse_distance.MIN_EIGENVALUE_RATIO``.
        """
        x = finite_array(x, "x", last_dim=4)
        parts = _compile(barrier_tuple(barriers), self.model.flat_dim)
        X = np.ascontiguousarray(x.reshape(-1, 4))
        out, bad = _ring_clearance(
            X, self._inv_curvature, self._radius, self.margin, *parts.arrays()
        )
        if bad >= 0:
            i, bar = parts.ellipse_where[bad]
            e = parts.ellipses[7 * bad : 7 * bad + 7]
            lam_lo, lam_hi, _ = ellipse_axes(e[2], e[3], e[4], e[5])
            check_axes(lam_lo, lam_hi, f"BackupCircles cannot certify barriers[{i}] "
                       f"({type(bar).__name__})")  # fmt: skip
        return out.reshape(*x.shape[:-1], 2)

    def step_deviation(self, dt: float) -> float:
        """``(kappa_max - kappa_min) l_max^2 / 8`` (m): how far the path of one step of ``dt``
        can stray from the rings certified at its ends; ``l_max = model.max_step_arc(dt)``, the
        longest arc of a step from the speeds the car can have (safety.md, "Between samples")."""
        k_lo, k_hi = self.model.curvature_range
        arc = self.model.max_step_arc(positive_float(dt, "dt"))
        return (k_hi - k_lo) * arc * arc / 8.0

    def certify(self, x: ArrayLike, barriers: Sequence[Barrier]) -> NDArray[np.bool_]:
        """``clearance(x, barriers) >= 0``, shape ``(..., 2)``."""
        return self.clearance(x, barriers) >= 0.0

    def best_option(self, x: ArrayLike, barriers: Sequence[Barrier]) -> int:
        """The option of largest clearance at the single state ``x`` (ties: option 0)."""
        x = finite_array(x, "x", shape=(4,))
        return int(np.argmax(self.clearance(x, barriers)))

    def command(self, x: ArrayLike, option: int, u_hint: ArrayLike | None = None) -> Array:
        """``[s_c, kappa]`` flying ``option``: ``kappa`` its extreme curvature; ``s_c`` the speed of
        ``u_hint`` clipped into the speed box, or ``s_min`` without a hint."""
        finite_array(x, "x", shape=(4,))
        check_option(option, self.num_options)
        if u_hint is None:
            speed = self.model.speed_range[0]
        else:
            speed = float(finite_array(u_hint, "u_hint", shape=(2,))[0])
        # the curvature is a bound of the box already: only the speed moves
        return self.model.clip_input(np.array([speed, self._curvature[option]]))


@default_backup.register(Ackermann)
def _(model: Ackermann, *, dt: float, margin: float = 0.2) -> BackupPolicy:
    return BackupCircles(model, margin=margin)  # continuous rings: independent of dt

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
* keep-in ellipse: ``-sd(O, K) - R - margin`` (the ring's depth inside the boundary);
* keep-out convex polygon ``Q`` (a moving one: its whole envelope): ``d - margin`` with ``d``
  the distance between the ring and ``Q``'s boundary when the ring lies outside ``Q``
  (``ring_kernels``, exact), negative when it meets or lies inside ``Q``;
* keep-in convex polygon ``{n_i . p <= c_i}``: ``min_i (c_i - n_i . O) - R - margin``.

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
from fmpc_shield.barriers import Barrier
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.certificates.backup import check_option
from fmpc_shield.certificates.planar_scene import compile_planar, refuse_ellipse
from fmpc_shield.certificates.ring_kernels import ellipse_consts, pose_ring
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.models.ackermann import Ackermann

__all__ = ["BackupCircles"]

Array = NDArray[np.float64]


@kernel
def _ring_clearance(
    X: Array, curvature: Array, margin: float, circles: Array, capsules: Array,
    ellipses: Array, timed: Array, verts: Array, polys: Array,
) -> tuple[Array, int]:  # fmt: skip
    """The clearance ``(M, 2)`` of each option at the states ``X (M, 4)`` (module docstring)
    from the rows of ``PlanarParts``; the second output is the first ellipse ``ellipse_axes``
    refuses (``-1``: none; the clearance is then meaningless)."""
    consts, bad = ellipse_consts(ellipses)
    if bad >= 0:
        return np.empty((0, 2)), bad
    M = X.shape[0]
    out = np.empty((M, 2))
    for i in range(M):
        for o in range(2):
            out[i, o] = pose_ring(X[i, 0], X[i, 1], X[i, 2], curvature[o], margin, circles,
                                  capsules, ellipses, consts, timed, verts, polys,
                                  math.inf)  # fmt: skip
    return out, -1


@dataclass(frozen=True)
class BackupCircles:
    """Backup circles of the Ackermann car: the tightest left and right turns (safety.md).

    Option 0 commands ``kappa = kappa_max`` (left turn, ring centre ``p + R n``), option 1
    ``kappa = kappa_min`` (right turn, centre ``p - R n``), ``R = 1 / |kappa|`` (10 m in the paper's
    box), ``n = (-sin theta, cos theta)``. See the module docstring for the clearance of each
    barrier kind; an option's clearance is the minimum over the barriers (``+inf`` with none).
    Supported barriers: ``Circle``, any ``QuadraticKeepOut`` (``Ellipse``), ``Capsule`` (the
    envelope of a ``MovingBarrier``), ``ConvexPolygon``, ``KeepInPolygon``, ``KeepInEllipse``,
    a ``KeepInEllipsoid`` whose ``W`` acts on the position only, and the planar barriers in
    time (``fmpc_shield.barriers.timed``, by their envelopes); anything else raises
    ``TypeError``.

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

        Exact for discs, capsules and polygons. For ellipses every term that can be ``>= 0``
        is a bound in the safe direction (module docstring), equal to the exact value up to
        rounding once the Newton solve has converged, so a nonnegative clearance is never
        above the true one. ``+inf`` without barriers.

        Raises:
            UnsupportedBarrierError: a barrier kind the certificate cannot handle.
            TypeError / ValueError: a keep-out or keep-in ellipse that is not positive definite
                (unbounded) or thinner than ``ellipse_distance.MIN_EIGENVALUE_RATIO``.
        """
        x = finite_array(x, "x", last_dim=4)
        parts = compile_planar(
            barrier_tuple(barriers, allow_timed=True), self.model.flat_dim, "BackupCircles"
        )
        X = np.ascontiguousarray(x.reshape(-1, 4))
        out, bad = _ring_clearance(
            X, self._curvature, self.margin, *parts.arrays(), *parts.polygon_arrays()
        )
        if bad >= 0:
            refuse_ellipse(parts, bad)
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

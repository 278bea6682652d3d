"""The planar barriers the baseline filters take, as the numbers both of them compute with.

Each supported barrier becomes one of two shapes on the car's position ``p = z[:2]``, with
its own ``h`` (``fmpc_shield.barriers``) unchanged when ``margin = 0``:

* ``QuadraticSpec``: ``h = scale ((p - c)^T E (p - c) - 1)``: a ``Circle`` (``scale = r^2``),
  an ``Ellipse`` (``scale = 1``) and, with ``scale = -1``, a ``KeepInEllipse`` or a
  ``KeepInEllipsoid`` whose ``W`` acts on the position only (``h = 1 - (p - c)^T E (p - c)``);
* ``CapsuleSpec``: ``h = dist(p, [a, b])^2 - r^2``, a planar ``Capsule``.

A margin ``m >= 0`` grows each keep-out and shrinks each keep-in by a factor about its
centre: ``E / f^2`` with ``f = 1 + m / b`` (keep-out) or ``f = 1 - m / b`` (keep-in, ``m < b``),
``b`` the smallest semi-axis, and ``scale f^2`` for a keep-out (so that a circle gets exactly
``h = |p - c|^2 - (r + m)^2``); a capsule's radius grows to ``r + m``. Since the ellipse holds
the disc of radius ``b``, the grown ellipse ``(1 + m / b) E`` holds every point within ``m``
of the ellipse, and the shrunk keep-in's points lie at least ``m`` inside it (the Minkowski sum
with a disc of radius ``m`` stays in ``(1 - m / b) E + (m / b) E = E``); exact for circles,
conservative for long ellipses (tests/filters/baselines/test_planar_specs.py checks both).

Any other kind (a 3-D barrier, a general ``KeepOut`` given by callables, a keep-in that couples
the velocity) is refused with ``UnsupportedBarrierError`` naming its type, or with the keep-in's
own check (``KeepInEllipsoid.position_block``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
)
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.errors import InvalidArgumentError, UnsupportedBarrierError

__all__ = ["CAPABILITY", "CapsuleSpec", "PlanarSpec", "QuadraticSpec", "planar_specs"]

Array = NDArray[np.float64]

#: The capability's name in ``UnsupportedBarrierError`` messages.
CAPABILITY = "baseline filters (NMPC-CBF, CBF-QP)"


@dataclass(frozen=True)
class QuadraticSpec:
    """``h = scale ((p - c)^T E (p - c) - 1)``: a keep-out for ``scale > 0``, else a keep-in.

    Attributes:
        center: ``c`` (m), shape ``(2,)``.
        E: symmetric positive definite shape matrix (1/m^2), shape ``(2, 2)``.
        scale: the factor on ``h`` (``r^2`` for a circle, 1 for an ellipse, -1 for a keep-in).
    """

    center: Array
    E: Array
    scale: float

    def h(self, p: Array) -> float:
        d = p - self.center
        return float(self.scale * (d @ self.E @ d - 1.0))

    def grad_hess(self, p: Array) -> tuple[Array, Array]:
        """``(grad_p h, Hess_p h)`` at ``p``."""
        H = 2.0 * self.scale * self.E
        return H @ (p - self.center), H


@dataclass(frozen=True)
class CapsuleSpec:
    """``h = dist(p, [start, end])^2 - radius^2``.

    Attributes:
        start, end: the segment's end points (m), shape ``(2,)``.
        radius: ``> 0`` (m).
    """

    start: Array
    end: Array
    radius: float

    def _offset(self, p: Array) -> tuple[Array, float]:
        seg = self.end - self.start
        length2 = float(seg @ seg)
        t = 0.0 if length2 == 0.0 else min(max(float((p - self.start) @ seg) / length2, 0.0), 1.0)
        return p - (self.start + t * seg), t

    def h(self, p: Array) -> float:
        d, _ = self._offset(p)
        return float(d @ d - self.radius**2)

    def grad_hess(self, p: Array) -> tuple[Array, Array]:
        """``(grad_p h, Hess_p h)`` at ``p`` (the Hessian of the part of the boundary ``p`` is
        nearest: the side's ``2 (I - u u^T)`` or an end's ``2 I``)."""
        d, t = self._offset(p)
        seg = self.end - self.start
        length2 = float(seg @ seg)
        if 0.0 < t < 1.0 and length2 > 0.0:
            u = seg / np.sqrt(length2)
            return 2.0 * d, 2.0 * (np.eye(2) - np.outer(u, u))
        return 2.0 * d, 2.0 * np.eye(2)


PlanarSpec = QuadraticSpec | CapsuleSpec


@barrier_capability(CAPABILITY)
def _spec(barrier: Barrier, margin: float, where: str) -> PlanarSpec:
    """The spec of one barrier (registered per kind; any other kind is refused)."""


@_spec.register(Circle)
@_spec.register(Ellipse)
def _keep_out(barrier: Circle | Ellipse, margin: float, where: str) -> QuadraticSpec:
    E, scale = np.asarray(barrier.E, float), float(barrier.scale)
    if margin > 0.0:
        E, grow = _resized(E, margin, where)
        scale *= grow
    return QuadraticSpec(np.asarray(barrier.center, float), E, scale)


@_spec.register(KeepInEllipsoid)  # KeepInEllipse too (a subclass)
def _keep_in(barrier: KeepInEllipsoid, margin: float, where: str) -> QuadraticSpec:
    if isinstance(barrier, KeepInEllipse):
        center, E = np.asarray(barrier.center, float), np.asarray(barrier.E, float)
    else:  # a keep-in of the car's flat state, acting on the position only
        center, E = barrier.position_block(4, 2, f"{CAPABILITY} cannot take {where}")
    if margin > 0.0:
        E, _ = _resized(np.asarray(E, float), -margin, where)
    return QuadraticSpec(np.asarray(center, float), np.asarray(E, float), -1.0)


@_spec.register(Capsule)
def _capsule(barrier: Capsule, margin: float, where: str) -> CapsuleSpec:
    if barrier.start.shape != (2,):
        raise UnsupportedBarrierError(
            f"{CAPABILITY} ({where}: a capsule in {barrier.start.shape[0]}-D, not the plane)",
            type(barrier),
            _SUPPORTED,
        )
    return CapsuleSpec(barrier.start, barrier.end, float(barrier.radius) + margin)


_SUPPORTED = ("Capsule (planar)", "Circle", "Ellipse", "KeepInEllipse", "KeepInEllipsoid")


def _resized(E: Array, delta: float, where: str) -> tuple[Array, float]:
    """``E / f^2`` with ``f = 1 + delta / b`` (``b`` the smallest semi-axis, over the bounded
    directions of a keep-in), and ``f^2``."""
    lam = np.linalg.eigvalsh(E)
    b = 1.0 / math.sqrt(float(lam[-1]))
    factor = 1.0 + delta / b
    if factor <= 0.0:
        raise InvalidArgumentError(
            f"margin {abs(delta)} m must be smaller than the smallest semi-axis {b:.6g} m of "
            f"the keep-in at {where}"
        )
    return E / factor**2, factor**2


def planar_specs(barriers: tuple[Barrier, ...], margin: float) -> tuple[PlanarSpec, ...]:
    """The spec of every barrier, in order.

    Raises:
        UnsupportedBarrierError: a kind the baseline filters have no code for (the message
            names its type and the supported ones).
        InvalidArgumentError: a margin that leaves nothing of a keep-in.
        ArgumentTypeError: a ``KeepInEllipsoid`` whose ``W`` couples the velocity.
    """
    return tuple(_spec(b, margin, f"barriers[{i}]") for i, b in enumerate(barriers))

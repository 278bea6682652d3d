"""Barriers in 3-D on the position ``p = z[..., :3]`` of a flat state (the quadrotor's).

* ``Sphere`` and the rotated ``Ellipsoid`` are keep-outs of the form of
  ``fmpc_shield.barriers.QuadraticKeepOut`` with ``d = 3``, so the safe set's batched contact
  solver (eq. 9) and every capability registered for ``QuadraticKeepOut`` serve them.
* ``KeepInBox`` is an axis-aligned keep-in box (the arena), ``lower <= p <= upper``; its
  polytope in the safe set is exactly its ``2 d`` faces (``facets``), no hull needed.

A planar barrier in a 3-D flat state reads ``z[..., :2]`` only: a ``Circle`` is a vertical
cylinder, a ``KeepInEllipse`` an elliptic wall. A ``MovingBarrier`` whose base is a
``Sphere`` sweeps the 3-D ``Capsule`` its ``envelope()`` returns.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array
from fmpc_shield.barriers.base import Barrier, QuadraticKeepOut, _ball
from fmpc_shield.errors import InvalidArgumentError

__all__ = ["Ellipsoid", "KeepInBox", "Sphere", "rotation_zyx"]

Array = NDArray[np.float64]

#: A rotation matrix is accepted when ``|R^T R - I|`` is below this (entrywise).
_ORTHONORMAL_TOL = 1e-9


def rotation_zyx(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> Array:
    """The rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` (rad), ``(3, 3)``: its columns are the axes of
    a body turned by yaw about z, then pitch about the new y, then roll about the new x."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Ry @ Rx


def _point3(value: ArrayLike, name: str) -> Array:
    return finite_array(value, name, shape=(3,))


@dataclass(frozen=True, eq=False)
class Sphere(QuadraticKeepOut):
    """Keep-out ball ``h = |p - c|^2 - r^2`` on ``p = z[:3]``.

    Attributes:
        center: centre (m), shape ``(3,)``.
        radius: radius (m), ``> 0``.
    """

    center: Array
    radius: float
    E: Array = field(init=False, repr=False)
    scale: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        _ball(self, 3)

    def translated(self, offset: ArrayLike) -> Sphere:
        return Sphere(self.center + np.asarray(offset, float), self.radius)


@dataclass(frozen=True, eq=False)
class Ellipsoid(QuadraticKeepOut):
    """Rotated keep-out ellipsoid ``h = (p - c)^T E (p - c) - 1`` on ``p = z[:3]``, with
    ``E = R diag(1 / a_i^2) R^T``.

    Attributes:
        center: centre (m), shape ``(3,)``.
        semi_axes: the three semi-axes (m), each ``> 0``; ``semi_axes[i]`` lies along column
            ``i`` of ``rotation``.
        rotation: a rotation matrix ``(3, 3)`` (orthonormal, determinant ``+1``; e.g.
            ``rotation_zyx``), the identity by default.
    """

    center: Array
    semi_axes: Array
    rotation: Array = field(default_factory=lambda: np.eye(3))
    E: Array = field(init=False, repr=False)
    scale: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _point3(self.center, "Ellipsoid: center"))
        axes = _point3(self.semi_axes, "Ellipsoid: semi_axes")
        if np.any(axes <= 0.0):
            raise InvalidArgumentError(f"Ellipsoid: semi_axes must be > 0, got {axes}")
        R = finite_array(self.rotation, "Ellipsoid: rotation", shape=(3, 3))
        if np.abs(R.T @ R - np.eye(3)).max() > _ORTHONORMAL_TOL or np.linalg.det(R) <= 0.0:
            raise InvalidArgumentError(
                "Ellipsoid: rotation must be a rotation matrix (orthonormal, determinant +1)"
            )
        object.__setattr__(self, "semi_axes", axes)
        object.__setattr__(self, "rotation", R)
        E = R @ np.diag(1.0 / axes**2) @ R.T
        object.__setattr__(self, "E", 0.5 * (E + E.T))
        object.__setattr__(self, "scale", 1.0)

    def translated(self, offset: ArrayLike) -> Ellipsoid:
        return Ellipsoid(self.center + np.asarray(offset, float), self.semi_axes, self.rotation)


@dataclass(frozen=True, eq=False)
class KeepInBox(Barrier):
    """Axis-aligned keep-in box ``lower <= p <= upper`` on the position ``p = z[:d]``,
    ``d = len(lower)`` (3 for an arena of the quadrotor).

    ``h(z) = min_i min(p_i - lower_i, upper_i - p_i)``: inside, the distance (m) to the nearest
    face, hence to the boundary; outside, negative. Its gradient is that of the nearest face
    (a subgradient on edges), its Hessian zero.

    Attributes:
        lower, upper: opposite corners (m), shape ``(d,)``, ``lower < upper``.
    """

    lower: Array
    upper: Array
    keep_in = True
    min_flat_dim = property(lambda self: self.lower.shape[0])  # type: ignore[assignment]

    def __post_init__(self) -> None:
        lo = finite_array(self.lower, "KeepInBox: lower")
        if lo.ndim != 1 or lo.size < 1:
            raise InvalidArgumentError(f"KeepInBox: lower must have shape (d,), got {lo.shape}")
        hi = finite_array(self.upper, "KeepInBox: upper", shape=lo.shape)
        if np.any(lo >= hi):
            raise InvalidArgumentError(
                f"KeepInBox: lower must be < upper on every axis, got {lo}, {hi}"
            )
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    def _gaps(self, z: ArrayLike) -> Array:
        """``(..., 2 d)``: ``p - lower`` then ``upper - p``."""
        p = np.asarray(z, float)[..., : self.lower.shape[0]]
        return np.concatenate([p - self.lower, self.upper - p], axis=-1)

    def h(self, z: ArrayLike) -> Array:
        return self._gaps(z).min(axis=-1)

    def grad(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        d = self.lower.shape[0]
        face = self._gaps(z).argmin(axis=-1)
        out = np.zeros(z.shape)
        np.put_along_axis(out, (face % d)[..., None], np.where(face < d, 1.0, -1.0)[..., None], -1)
        return out

    def hess(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        return np.zeros(z.shape + (z.shape[-1],))

    def facets(self, n: int) -> tuple[Array, Array]:
        """The faces as unit rows ``A z <= b`` in a flat space of dimension ``n >= d``:
        ``p_i <= upper_i`` then ``-p_i <= -lower_i``, shapes ``(2 d, n)`` and ``(2 d,)``."""
        d = self.lower.shape[0]
        if n < d:
            raise InvalidArgumentError(f"KeepInBox needs a flat state of dimension >= {d}, got {n}")
        A = np.zeros((2 * d, n))
        A[:d, :d] = np.eye(d)
        A[d:, :d] = -np.eye(d)
        return A, np.concatenate([self.upper, -self.lower])

"""Planar barriers on the position ``p = z[..., :2]`` (paper eq. 8, 17): the keep-out
``Circle`` and rotated ``Ellipse``, and the keep-in ``KeepInEllipse`` (the paper's arena).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, real_float
from fmpc_shield.barriers.base import (
    KeepInEllipsoid,
    QuadraticKeepOut,
    _ball,
    _ellipse_matrix,
    _embed,
    _semi_axes,
)
from fmpc_shield.errors import InvalidArgumentError

__all__ = ["Circle", "Ellipse", "KeepInEllipse"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Circle(QuadraticKeepOut):
    """Keep-out disc ``h = |p - c|^2 - r^2``.

    Attributes:
        center: centre (m), shape ``(2,)``.
        radius: radius (m), ``> 0``.
    """

    center: Array
    radius: float
    E: Array = field(init=False, repr=False)
    scale: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        _ball(self, 2)

    def translated(self, offset: ArrayLike) -> Circle:
        return Circle(self.center + np.asarray(offset, float), self.radius)


@dataclass(frozen=True, eq=False)
class Ellipse(QuadraticKeepOut):
    """Rotated keep-out ellipse ``h = (p - c)^T E (p - c) - 1``.

    Attributes:
        center: centre (m), shape ``(2,)``.
        semi_axes: ``(a, b)`` semi-axes (m), both ``> 0``, ``a`` along the rotated x-axis.
        angle: rotation of the ``a`` axis from the x-axis (rad).
    """

    center: Array
    semi_axes: Array
    angle: float = 0.0
    E: Array = field(init=False, repr=False)
    scale: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", finite_array(self.center, "Ellipse: center", shape=(2,)))
        axes = _semi_axes(self.semi_axes, "Ellipse")
        angle = real_float(self.angle, "Ellipse: angle")
        object.__setattr__(self, "semi_axes", axes)
        object.__setattr__(self, "angle", angle)
        object.__setattr__(self, "E", _ellipse_matrix(axes, angle))
        object.__setattr__(self, "scale", 1.0)

    def translated(self, offset: ArrayLike) -> Ellipse:
        return Ellipse(self.center + np.asarray(offset, float), self.semi_axes, self.angle)


@dataclass(frozen=True, eq=False)
class KeepInEllipse(KeepInEllipsoid):
    """Planar keep-in ellipse on the position: ``h = 1 - (p - c)^T E (p - c)``.

    In a flat space of dimension ``n`` it is the rank-2 ellipsoid ``W = diag(E, 0)``; the paper's
    arena is ``KeepInEllipse((40, 0), (60, 45))``.

    Attributes:
        center: centre (m), shape ``(2,)``.
        semi_axes: ``(a, b)`` semi-axes (m), both ``> 0``.
        angle: rotation of the ``a`` axis from the x-axis (rad).
    """

    center: Array = field(default=None)  # type: ignore[assignment]
    semi_axes: Array = field(default=None)  # type: ignore[assignment]
    angle: float = 0.0
    W: Array = field(init=False, repr=False)
    p: Array = field(init=False, repr=False)
    min_flat_dim = 2

    def __post_init__(self) -> None:
        center = finite_array(self.center, "KeepInEllipse: center", shape=(2,))
        axes = _semi_axes(self.semi_axes, "KeepInEllipse")
        angle = real_float(self.angle, "KeepInEllipse: angle")
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "semi_axes", axes)
        object.__setattr__(self, "angle", angle)
        object.__setattr__(self, "W", _ellipse_matrix(axes, angle))
        object.__setattr__(self, "p", center)

    @property
    def E(self) -> Array:
        """Planar shape matrix (1/m^2)."""
        return self.W

    def ellipsoid(self, n: int) -> tuple[Array, Array]:
        if n < 2:
            raise InvalidArgumentError(
                f"KeepInEllipse needs a flat state of dimension >= 2, got {n}"
            )
        W = np.zeros((n, n))
        W[:2, :2] = self.W
        p = np.zeros(n)
        p[:2] = self.center
        return W, p

    def h(self, z: ArrayLike) -> Array:
        d = np.asarray(z, float)[..., :2] - self.center
        return 1.0 - np.einsum("...i,ij,...j->...", d, self.W, d)

    def grad(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        return _embed(-2.0 * (z[..., :2] - self.center) @ self.W, z)

    def hess(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        out = np.zeros(z.shape + (z.shape[-1],))
        out[..., :2, :2] = -2.0 * self.W
        return out

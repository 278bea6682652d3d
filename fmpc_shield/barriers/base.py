"""The barrier base classes and the kinds of any dimension (paper eq. 7, 8, 17).

A barrier ``h(z) >= 0`` means safe. All barriers act on the flat state ``z``; the position
barriers read only ``p = z[..., :d]`` (``min_flat_dim = d``: 2 for the planar ones; a
``QuadraticKeepOut`` or ``Capsule`` has ``d = len(center)``, so the planar and the 3-D kinds
share the code). Every method is vectorised over leading axes: ``h`` maps ``(..., n) -> (...)``,
``grad`` ``(..., n) -> (..., n)``, ``hess`` ``(..., n) -> (..., n, n)``.

Kinds (math.md section 4): keep-out, the unsafe region ``{h < 0}`` convex (``QuadraticKeepOut``,
its planar and 3-D balls and ellipsoids in ``planar`` and ``spatial``; ``Capsule``; ``KeepOut``
given by ``h``, its gradient and Hessian; the paper calls these "concave"); keep-in,
``h = 1 - (z - p)^T W (z - p)`` with ``W`` PSD of any rank (``KeepInEllipsoid``, eq. 8).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, positive_float
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = [
    "Barrier",
    "Capsule",
    "KeepInEllipsoid",
    "KeepOut",
    "QuadraticKeepOut",
    "rotation",
]

Array = NDArray[np.float64]


def rotation(angle: float) -> Array:
    """2-D rotation matrix by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def _ellipse_matrix(semi_axes: Array, angle: float) -> Array:
    """``E = R diag(1/a^2, 1/b^2) R^T`` so that ``(p - c)^T E (p - c) = 1`` is the ellipse."""
    R = rotation(angle)
    return R @ np.diag(1.0 / semi_axes**2) @ R.T


def _semi_axes(value: ArrayLike, owner: str) -> Array:
    axes = finite_array(value, f"{owner}: semi_axes", shape=(2,))
    if np.any(axes <= 0.0):
        raise InvalidArgumentError(f"{owner}: semi_axes must be > 0, got {axes}")
    return axes


def _embed(grad_p: Array, z: Array) -> Array:
    """Pad a position gradient ``(..., d)`` with zeros to the flat dimension of ``z``."""
    out = np.zeros(z.shape, dtype=float)
    out[..., : grad_p.shape[-1]] = grad_p
    return out


class Barrier(ABC):
    """A barrier ``h(z)`` on the flat state; ``h >= 0`` is safe."""

    #: True for keep-in sets (convex safe region), False for keep-out (convex unsafe region).
    keep_in: bool = False
    #: Smallest flat dimension it acts on (a position barrier reads ``z[..., :d]``).
    min_flat_dim: int = 1

    @abstractmethod
    def h(self, z: ArrayLike) -> Array:
        """Barrier value(s) at ``z``."""

    @abstractmethod
    def grad(self, z: ArrayLike) -> Array:
        """Gradient of ``h`` with respect to ``z``."""

    @abstractmethod
    def hess(self, z: ArrayLike) -> Array:
        """Hessian of ``h`` with respect to ``z``."""

    def is_safe(self, z: ArrayLike) -> Array:
        """``h(z) >= 0``."""
        return self.h(z) >= 0.0


class QuadraticKeepOut(Barrier):
    """Keep-out ellipsoid ``h = scale ((p - c)^T E (p - c) - 1)`` on ``p = z[:d]``, ``d = len(c)``:
    circles and ellipses (``d = 2``), spheres and ellipsoids (``d = 3``), batched by the safe set.

    Attributes:
        center: ``c`` (m), shape ``(d,)``.
        E: shape matrix (1/m^2), symmetric positive definite ``(d, d)``.
        scale: positive factor on ``h`` (``r^2`` for a circle, so ``h = |p - c|^2 - r^2``).
    """

    center: Array
    E: Array
    scale: float
    min_flat_dim = property(lambda self: self.center.shape[0])  # type: ignore[assignment]

    def h(self, z: ArrayLike) -> Array:
        d = np.asarray(z, float)[..., : self.center.shape[0]] - self.center
        return self.scale * (np.einsum("...i,ij,...j->...", d, self.E, d) - 1.0)

    def grad(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        d = z[..., : self.center.shape[0]] - self.center
        return _embed(2.0 * self.scale * d @ self.E, z)

    def hess(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        out = np.zeros(z.shape + (z.shape[-1],))
        out[..., : self.E.shape[0], : self.E.shape[1]] = 2.0 * self.scale * self.E
        return out

    @property
    def bounding_radius(self) -> float:
        """Radius (m) of the smallest circle about ``center`` that contains the region."""
        return float(1.0 / np.sqrt(np.linalg.eigvalsh(self.E)[0]))

    @abstractmethod
    def translated(self, offset: ArrayLike) -> QuadraticKeepOut:
        """The same region moved by ``offset`` (m)."""

    def sweep(self, a: ArrayLike, b: ArrayLike) -> Capsule:
        """A region holding it translated by every offset of ``[a, b]`` (m): the capsule of
        its bounding circle (ball) along the moved centres."""
        a = finite_array(a, "a", shape=self.center.shape)
        b = finite_array(b, "b", shape=self.center.shape)
        return Capsule(self.center + a, self.center + b, self.bounding_radius)


def _ball(barrier: QuadraticKeepOut, dim: int) -> None:
    """Validate and complete a ball of dimension ``dim`` (``Circle``, ``Sphere``): its centre
    of shape ``(dim,)``, its radius ``> 0``, ``E = I / r^2`` and ``scale = r^2``."""
    owner = type(barrier).__name__
    center = finite_array(barrier.center, f"{owner}: center", shape=(dim,))
    r = positive_float(barrier.radius, f"{owner}: radius")  # type: ignore[attr-defined]
    object.__setattr__(barrier, "center", center)
    object.__setattr__(barrier, "radius", r)
    object.__setattr__(barrier, "E", np.eye(dim) / r**2)
    object.__setattr__(barrier, "scale", r**2)


@dataclass(frozen=True, eq=False)
class Capsule(Barrier):
    """Keep-out capsule: points within ``radius`` of the segment ``[start, end]``.

    ``h = dist(p, segment)^2 - radius^2`` on ``p = z[:d]``, ``d = len(start)``: the region swept
    by a disc (a ball in 3-D) moving along the segment, the envelope of a moving barrier.

    Attributes:
        start, end: segment end points (m), shape ``(d,)``, ``d >= 2``.
        radius: radius (m), ``> 0``.
    """

    start: Array
    end: Array
    radius: float
    min_flat_dim = property(lambda self: self.start.shape[0])  # type: ignore[assignment]

    def __post_init__(self) -> None:
        start = finite_array(self.start, "Capsule: start")
        if start.ndim != 1 or start.size < 2:
            raise InvalidArgumentError(
                f"Capsule: start must have shape (d,) with d >= 2, got {start.shape}"
            )
        object.__setattr__(self, "start", start)
        object.__setattr__(self, "end", finite_array(self.end, "Capsule: end", shape=start.shape))
        object.__setattr__(self, "radius", positive_float(self.radius, "Capsule: radius"))

    def _offset(self, p: Array) -> tuple[Array, Array]:
        """Vector from the closest segment point to ``p``, and the clamped parameter."""
        seg = self.end - self.start
        length2 = float(seg @ seg)
        t = np.zeros(p.shape[:-1]) if length2 == 0.0 else ((p - self.start) @ seg) / length2
        t = np.clip(t, 0.0, 1.0)
        return p - (self.start + t[..., None] * seg), t

    def h(self, z: ArrayLike) -> Array:
        d, _ = self._offset(np.asarray(z, float)[..., : self.start.shape[0]])
        return np.einsum("...i,...i->...", d, d) - self.radius**2

    def grad(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        d, _ = self._offset(z[..., : self.start.shape[0]])
        return _embed(2.0 * d, z)

    def hess(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        n = self.start.shape[0]
        _, t = self._offset(z[..., :n])
        seg = self.end - self.start
        length2 = float(seg @ seg)
        u = seg / np.sqrt(length2) if length2 > 0.0 else np.zeros(n)
        interior = ((t > 0.0) & (t < 1.0))[..., None, None]
        block = np.where(interior, 2.0 * (np.eye(n) - np.outer(u, u)), 2.0 * np.eye(n))
        out = np.zeros(z.shape + (z.shape[-1],))
        out[..., :n, :n] = block
        return out


@dataclass(frozen=True, eq=False)
class KeepOut(Barrier):
    """General keep-out barrier given by callables on a single flat state ``z`` of shape ``(n,)``.

    The unsafe region ``{h < 0}`` must be convex (``h`` quasi-convex near it) so that the
    contact-point problem (eq. 9) has a unique solution.

    Attributes:
        h_fn, grad_fn, hess_fn: ``z -> float``, ``z -> (n,)`` and ``z -> (n, n)``.
        name: label used in reports.
    """

    h_fn: Callable[[Array], float]
    grad_fn: Callable[[Array], Array]
    hess_fn: Callable[[Array], Array]
    name: str = "keep-out"

    def __post_init__(self) -> None:
        for attr in ("h_fn", "grad_fn", "hess_fn"):
            if not callable(getattr(self, attr)):
                raise ArgumentTypeError(
                    f"KeepOut: {attr} must be callable, got {getattr(self, attr)!r}"
                )

    def _map(self, fn: Callable[[Array], object], z: ArrayLike, tail: tuple[int, ...]) -> Array:
        z = np.asarray(z, float)
        flat = z.reshape(-1, z.shape[-1])
        out = np.array([np.asarray(fn(zi), float).reshape(tail) for zi in flat])
        return out.reshape(z.shape[:-1] + tail)

    def h(self, z: ArrayLike) -> Array:
        return self._map(self.h_fn, z, ())

    def grad(self, z: ArrayLike) -> Array:
        return self._map(self.grad_fn, z, np.shape(z)[-1:])

    def hess(self, z: ArrayLike) -> Array:
        n = np.shape(z)[-1]
        return self._map(self.hess_fn, z, (n, n))


@dataclass(frozen=True, eq=False)
class KeepInEllipsoid(Barrier):
    """Keep-in ellipsoid ``h = 1 - (z - p)^T W (z - p)`` (eq. 8), ``W`` symmetric PSD of any rank.

    Attributes:
        W: symmetric positive semi-definite ``(n, n)``; a rank-deficient ``W`` leaves the
            directions of its null space unconstrained.
        p: centre, shape ``(n,)``.
    """

    W: Array
    p: Array
    keep_in = True

    def __post_init__(self) -> None:
        W = finite_array(self.W, "KeepInEllipsoid: W")
        if W.ndim != 2 or W.shape[0] != W.shape[1]:
            raise InvalidArgumentError(
                f"KeepInEllipsoid: W must be a square matrix, got shape {W.shape}"
            )
        if not np.allclose(W, W.T, rtol=1e-10, atol=1e-12):
            raise InvalidArgumentError("KeepInEllipsoid: W must be symmetric")
        eig = np.linalg.eigvalsh(W)
        if eig[0] < -1e-10 * max(1.0, eig[-1]):
            raise InvalidArgumentError(
                "KeepInEllipsoid: W must be positive semi-definite, "
                f"smallest eigenvalue {eig[0]:.3g}"
            )
        if eig[-1] <= 0.0:
            raise InvalidArgumentError(
                "KeepInEllipsoid: W must not be zero (it would constrain nothing)"
            )
        p = finite_array(self.p, "KeepInEllipsoid: p", shape=(W.shape[0],))
        object.__setattr__(self, "W", 0.5 * (W + W.T))
        object.__setattr__(self, "p", p)

    def ellipsoid(self, n: int) -> tuple[Array, Array]:
        """``(W, p)`` in a flat space of dimension ``n``."""
        if n != self.W.shape[0]:
            raise InvalidArgumentError(
                f"KeepInEllipsoid: W is {self.W.shape[0]}x{self.W.shape[0]} but the flat state "
                f"has dimension {n}"
            )
        return self.W, self.p

    def position_block(self, flat_dim: int, dim: int, who: str) -> tuple[Array, Array]:
        """``(p[:dim], W[:dim, :dim])``, the ellipsoid on the position, for a consumer that
        handles keep-in sets of the position only (the backup certificates).

        Args:
            flat_dim: the model's flat dimension, which ``W`` must have.
            dim: the position's dimension (the leading entries of ``z``).
            who: the consumer and the barrier's place, for errors (``"BackupCircles cannot
                certify barriers[3]"``).

        Raises:
            InvalidArgumentError: ``W`` is not ``flat_dim x flat_dim``.
            ArgumentTypeError: ``W`` couples ``z[dim:]`` (its rows and columns beyond the
                position must be zero).
        """
        W = self.W
        if W.shape != (flat_dim, flat_dim):
            raise InvalidArgumentError(
                f"{who} (KeepInEllipsoid): W must be {flat_dim}x{flat_dim} for this model's "
                f"flat state, got {W.shape}"
            )
        if np.any(W[dim:, :] != 0.0) or np.any(W[:, dim:] != 0.0):
            raise ArgumentTypeError(
                f"{who} (KeepInEllipsoid): W couples z[{dim}:], the velocity and higher "
                "derivatives (its rows/columns beyond the position must be zero)"
            )
        return self.p[:dim], W[:dim, :dim]

    def h(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        W, p = self.ellipsoid(z.shape[-1])
        d = z - p
        return 1.0 - np.einsum("...i,ij,...j->...", d, W, d)

    def grad(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        W, p = self.ellipsoid(z.shape[-1])
        return -2.0 * (z - p) @ W

    def hess(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        W, _ = self.ellipsoid(z.shape[-1])
        return np.broadcast_to(-2.0 * W, z.shape + (z.shape[-1],)).copy()

"""``Box``: a keep-out box in 3-D on the position ``p = z[..., :3]`` (a building, a shelf, a
container), axis-aligned or rotated.

In the box's frame, ``q = R^T (p - c)``, the box is ``|q_i| <= s_i / 2``. ``h`` is the signed
distance to it: ``|max(|q| - s / 2, 0)|`` outside, ``max_i (|q_i| - s_i / 2)`` inside (minus the
depth). Its faces are the unit outward half-planes ``n_i . p <= c_i`` (``normals``,
``offsets``: ``+R e_i`` then ``-R e_i``) and its corners ``vertices``. A keep-in box (the
quadrotor's arena) is ``fmpc_shield.barriers.KeepInBox``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import product

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array
from fmpc_shield.barriers.base import Barrier, Capsule, _embed
from fmpc_shield.barriers.spatial import _ORTHONORMAL_TOL
from fmpc_shield.errors import InvalidArgumentError

__all__ = ["Box"]

Array = NDArray[np.float64]

#: Shortest side (m) a box may have.
MIN_SIDE = 1e-6


@dataclass(frozen=True, eq=False)
class Box(Barrier):
    """Keep-out box ``|R^T (p - c)|_i <= size_i / 2`` on ``p = z[:3]``.

    Attributes:
        center: centre (m), ``(3,)``.
        size: side lengths (m) along the box's own axes, ``(3,)``, each ``>= MIN_SIDE``.
        rotation: ``(3, 3)`` rotation whose columns are the box's axes (identity: axis-aligned;
            ``fmpc_shield.barriers.rotation_zyx(yaw)`` for a building turned about z).
        normals, offsets: the six faces' unit outward half-planes ``n_i . p <= c_i``.
        vertices: the eight corners, ``(8, 3)``.
    """

    center: Array
    size: Array
    rotation: Array = field(default_factory=lambda: np.eye(3))
    normals: Array = field(init=False, repr=False)
    offsets: Array = field(init=False, repr=False)
    vertices: Array = field(init=False, repr=False)
    min_flat_dim = 3

    def __post_init__(self) -> None:
        c = finite_array(self.center, "Box: center", shape=(3,))
        s = finite_array(self.size, "Box: size", shape=(3,))
        if np.any(s < MIN_SIDE):
            raise InvalidArgumentError(f"Box: size must be >= {MIN_SIDE} m on every axis, got {s}")
        R = finite_array(self.rotation, "Box: rotation", shape=(3, 3))
        if np.abs(R.T @ R - np.eye(3)).max() > _ORTHONORMAL_TOL or np.linalg.det(R) <= 0.0:
            raise InvalidArgumentError(
                "Box: rotation must be a rotation matrix (orthonormal, determinant +1)"
            )
        self._set(c, s, R)

    def _set(self, c: Array, s: Array, R: Array) -> None:
        half = 0.5 * s
        normals = np.vstack([R.T, -R.T])
        offsets = normals @ c + np.concatenate([half, half])
        corners = np.array(list(product((-1.0, 1.0), repeat=3))) * half
        for name, value in (
            ("center", c), ("size", s), ("rotation", R), ("normals", normals),
            ("offsets", offsets), ("vertices", c + corners @ R.T),
        ):  # fmt: skip
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def half(self) -> Array:
        """Half side lengths (m)."""
        return 0.5 * self.size

    @property
    def bounding_radius(self) -> float:
        """Radius (m) of the smallest ball about ``center`` that contains it."""
        return float(np.linalg.norm(self.half))

    def translated(self, offset: ArrayLike) -> Box:
        """The same box moved by ``offset`` (m)."""
        out = object.__new__(type(self))
        off = finite_array(offset, "offset", shape=(3,))
        out._set(self.center + off, self.size.copy(), self.rotation.copy())
        return out

    def sweep(self, a: ArrayLike, b: ArrayLike) -> Capsule:
        """A region holding the box translated by every offset of ``[a, b]`` (m): the capsule
        of its bounding ball (a conservative envelope for a moving box)."""
        a = finite_array(a, "a", shape=(3,))
        b = finite_array(b, "b", shape=(3,))
        return Capsule(self.center + a, self.center + b, self.bounding_radius)

    def _local(self, z: ArrayLike) -> tuple[Array, Array]:
        """``q = R^T (p - c)`` and the excess ``|q| - s / 2``, per point."""
        p = np.asarray(z, float)[..., :3]
        q = (p - self.center) @ self.rotation
        return q, np.abs(q) - self.half

    def h(self, z: ArrayLike) -> Array:
        _, ex = self._local(z)
        out = np.sqrt((np.maximum(ex, 0.0) ** 2).sum(-1))
        return np.where(ex.max(-1) > 0.0, out, ex.max(-1))

    def grad(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        q, ex = self._local(z)
        w = np.sign(q) * np.maximum(ex, 0.0)
        dist = np.sqrt((w**2).sum(-1, keepdims=True))
        face = ex.argmax(-1)
        inner = np.sign(np.take_along_axis(q, face[..., None], -1)) * np.eye(3)[face]
        inner = np.where(inner == 0.0, np.eye(3)[face], inner)  # at the centre: any face
        with np.errstate(invalid="ignore", divide="ignore"):
            local = np.where(dist > 0.0, w / dist, inner)
        return _embed(local @ self.rotation.T, z)

    def hess(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        q, ex = self._local(z)
        active = (ex > 0.0).astype(float)
        w = np.sign(q) * np.maximum(ex, 0.0)
        dist = np.sqrt((w**2).sum(-1))
        with np.errstate(invalid="ignore", divide="ignore"):
            u = w / dist[..., None]
            P = active[..., :, None] * np.eye(3) * active[..., None, :]
            local = (P - u[..., :, None] * u[..., None, :]) / dist[..., None, None]
        local = np.where((dist > 0.0)[..., None, None], local, 0.0)
        R = self.rotation
        out = np.zeros(z.shape + (z.shape[-1],))
        out[..., :3, :3] = R @ local @ R.T
        return out

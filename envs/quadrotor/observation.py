"""The quadrotor env's observation: its space, its entries and the 3-D range finder.

``QuadrotorObserver`` builds the ``Box`` of size ``13 + n_rays`` and the observation of a state
(the table in ``fmpc_shield.envs.quadrotor.env``): the goal relative to the quadrotor, the
velocity, the thrust axis and thrust, the previous action, and the exact range along each
ray (``ray_ranges_3d``). The rays point along a Fibonacci lattice of the sphere
(``ray_directions``), fixed in the world frame: with its heading held (``b2 . e1 = 0``) the
quadrotor has no yaw of its own to turn them with.

**Ranges.** A ray ``o + t d`` (``|d| = 1``, ``t >= 0``) meets a quadric ``(p - c)^T E (p - c) = 1``
on ``p = z[:k]`` (a sphere or an ellipsoid, ``k = 3``; a planar one, ``k = 2``, is a vertical
cylinder: the ray's first ``k`` coordinates) where ``A t^2 + 2 B t + C = 0``, ``A = d^T E d``,
``B = d^T E (o - c)``, ``C = (o - c)^T E (o - c) - 1`` (the first ``k`` coordinates of ``d`` and
``o``): from outside (``C > 0``) the smaller root ``C / (-B + sqrt(B^2 - A C))`` when ``B < 0``
and ``B^2 >= A C``, else no hit; from inside, 0. The keep-in box seen from inside is left at
``min_i (bound_i - o_i) / d_i`` over the faces ahead (``bound_i`` the upper face where
``d_i > 0``, the lower where ``d_i < 0``); from outside, 0. Each barrier kind is read by one
``barrier_capability``, ``ray_shape_3d``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from fmpc_shield.barriers import Barrier, KeepInBox, QuadraticKeepOut
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.models.quadrotor import Quadrotor

__all__ = ["QuadrotorObserver", "RayShape", "ray_directions", "ray_ranges_3d", "ray_shape_3d"]

Array = NDArray[np.float64]

#: Entries before the rays.
N_STATE = 13


def ray_directions(n: int) -> Array:
    """``(n, 3)`` unit vectors of the Fibonacci lattice: ray ``k`` at height
    ``z_k = 1 - (2 k + 1) / n`` and azimuth ``k pi (3 - sqrt(5))`` (the golden angle)."""
    k = np.arange(n)
    z = 1.0 - (2.0 * k + 1.0) / n
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


class RayShape(NamedTuple):
    """What a ray meets: a quadric ``(kind="quadric", center (k,), E (k, k))`` or a keep-in
    box ``(kind="box", lower (3,), upper (3,))``."""

    kind: str
    first: Array
    second: Array


@barrier_capability("3-D ray hits")
def ray_shape_3d(barrier: Barrier) -> RayShape:
    """The surface a ray meets ``barrier`` on (``ray_ranges_3d``)."""


@ray_shape_3d.register
def _(barrier: QuadraticKeepOut) -> RayShape:
    return RayShape("quadric", barrier.center, barrier.E)


@ray_shape_3d.register
def _(barrier: KeepInBox) -> RayShape:
    return RayShape("box", barrier.lower, barrier.upper)


def ray_ranges_3d(
    origin: Array, directions: Array, barriers: Sequence[Barrier], max_range: float
) -> Array:
    """Exact range (m) along each ray ``(n, 3)`` from ``origin`` ``(3,)`` to the first barrier
    surface, capped at ``max_range`` (module docstring); trusts its arguments. Vectorised over
    rays x quadrics of one dimension. Raises ``UnsupportedBarrierError`` for a barrier with no
    ``ray_shape_3d``."""
    best = np.full(directions.shape[0], max_range)
    quadrics: dict[int, list[RayShape]] = {}
    for shape in (ray_shape_3d(b) for b in barriers):
        if shape.kind == "quadric":
            quadrics.setdefault(shape.first.shape[0], []).append(shape)
            continue
        lo, hi = shape.first, shape.second
        if not (np.all(origin > lo) and np.all(origin < hi)):
            return np.zeros_like(best)  # outside the box
        with np.errstate(divide="ignore"):
            t = np.where(directions > 0.0, hi - origin, lo - origin) / directions
        best = np.minimum(best, np.where(directions != 0.0, t, np.inf).min(axis=1))
    for k, group in quadrics.items():
        d = directions[:, :k]
        w = origin[:k] - np.stack([q.first for q in group])  # (K, k)
        E = np.stack([q.second for q in group])  # (K, k, k)
        Ew = np.einsum("kij,kj->ki", E, w)
        C = np.einsum("ki,ki->k", w, Ew) - 1.0
        if np.any(C <= 0.0):
            return np.zeros_like(best)  # inside a keep-out region
        A = np.einsum("ni,kij,nj->nk", d, E, d)
        B = d @ Ew.T
        disc = B * B - A * C
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where((B < 0.0) & (disc >= 0.0), C / (-B + np.sqrt(np.abs(disc))), np.inf)
        best = np.minimum(best, t.min(axis=1))
    return np.clip(best, 0.0, max_range)


class QuadrotorObserver:
    """The observation of the quadrotor among barriers.

    Args:
        model: the quadrotor (its thrust range sets the thrust's scale).
        n_rays: range-finder rays (``ray_directions``).
        ray_range: range cap (m).
        speed_scale: the speed (m/s) that maps to 1.
        goal_scale: the goal distance (m) that maps to a unit vector (nearer: in proportion).

    Attributes:
        space: the observation space, ``Box(float32)`` of size ``13 + n_rays``.
        directions: the rays' world-frame directions, ``(n_rays, 3)``.
    """

    def __init__(
        self,
        model: Quadrotor,
        n_rays: int,
        ray_range: float,
        speed_scale: float,
        goal_scale: float,
    ) -> None:
        self.model = model
        self.ray_range = ray_range
        self.speed_scale = speed_scale
        self.goal_scale = goal_scale
        self.directions = ray_directions(n_rays)
        size = N_STATE + n_rays
        low = np.full(size, -1.0, dtype=np.float32)
        low[9] = 0.0  # the thrust
        low[N_STATE:] = 0.0  # the ranges
        self.space = spaces.Box(low, np.ones(size, dtype=np.float32), dtype=np.float32)

    def rays(self, x: Array, barriers: Sequence[Barrier]) -> Array:
        """Range (m) along each ray from the quadrotor at ``x``."""
        return ray_ranges_3d(x[:3], self.directions, barriers, self.ray_range)

    def __call__(
        self,
        x: Array,
        goal: Array,
        barriers: Sequence[Barrier],
        prev_action: Array,
    ) -> NDArray[np.float32]:
        """The observation at state ``x`` (the env's table), clipped into ``space``."""
        alpha, beta = float(x[6]), float(x[7])
        e = goal - x[:3]
        e = e / max(self.goal_scale, float(np.linalg.norm(e)))  # clipped to goal_scale, over it
        b3 = [np.sin(beta), -np.sin(alpha) * np.cos(beta), np.cos(alpha) * np.cos(beta)]
        obs = np.concatenate(
            [
                e,
                x[3:6] / self.speed_scale,
                b3,
                [x[8] / self.model.thrust_range[1]],
                prev_action,
                self.rays(x, barriers) / self.ray_range,
            ]
        ).astype(np.float32)
        return np.clip(obs, self.space.low, self.space.high)

"""The Ackermann barrier env's observation: its space and its entries.

``Observer`` builds the ``Box`` of size ``8 + n_rays`` and the observation of a state (the
table in ``fmpc_shield.envs.car.env``): speed, heading, goal distance and bearing, the
previous action, and the exact range along each ray (``fmpc_shield.envs.rays``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from fmpc_shield.barriers import Barrier
from fmpc_shield.envs.car.scenes import Scene
from fmpc_shield.envs.rays import ray_distances_unchecked

__all__ = ["Observer"]

Array = NDArray[np.float64]


class Observer:
    """The observation of the car among barriers.

    Args:
        n_rays: range-finder rays, evenly spaced from the heading (counter-clockwise).
        ray_range: range cap (m).
        speed_max: the speed (m/s) that maps to 1.

    Attributes:
        space: the observation space, ``Box(float32)`` of size ``8 + n_rays``.
    """

    def __init__(self, n_rays: int, ray_range: float, speed_max: float) -> None:
        self.ray_range = ray_range
        self.speed_max = speed_max
        self.offsets = 2.0 * np.pi * np.arange(n_rays) / n_rays
        size = 8 + n_rays  # eight entries before the rays
        low = np.zeros(size, dtype=np.float32)
        low[[1, 2, 4, 5, 6, 7]] = -1.0
        self.space = spaces.Box(low, np.ones(size, dtype=np.float32), dtype=np.float32)

    def rays(self, x: Array, angles: Array, barriers: Sequence[Barrier]) -> Array:
        """Range (m) along each ray from the car at ``x`` (world-frame ``angles``)."""
        return ray_distances_unchecked(x[:2], angles, barriers, self.ray_range)

    def __call__(
        self, x: Array, scene: Scene, barriers: Sequence[Barrier], prev_action: Array
    ) -> NDArray[np.float32]:
        """The observation at state ``x`` (the env's table), clipped into ``space``."""
        p, theta, s = x[:2], float(x[2]), float(x[3])
        to_goal = scene.goal - p
        distance = float(np.hypot(*to_goal))
        bearing = float(np.arctan2(to_goal[1], to_goal[0])) - theta if distance > 0 else 0.0
        diameter = 2.0 * float(np.max(scene.arena.semi_axes))
        rays = self.rays(x, theta + self.offsets, barriers)
        obs = np.concatenate(
            [
                [s / self.speed_max, np.sin(theta), np.cos(theta)],
                [distance / diameter, np.sin(bearing), np.cos(bearing)],
                prev_action,
                rays / self.ray_range,
            ]
        ).astype(np.float32)
        return np.clip(obs, self.space.low, self.space.high)

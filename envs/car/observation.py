"""The Ackermann barrier env's observation: its space and its entries.

``Observer`` builds the ``Box`` of size ``8 + n_rays`` and the observation of a state (the
table in ``fmpc_shield.envs.car.env``): speed, heading, goal distance (over the arena's
diameter, ``fmpc_shield.envs.car.arena.arena_diameter``) and bearing, the previous action,
and the exact range along each ray (``fmpc_shield.envs.rays``).

With ``observe_certificate`` it appends ``2 + n_rays`` entries, the view of what blocks the
car: the clearance (m) of the certificate's best option at the state (``max`` of
``certificate.clearance(x, certification_barriers)``), the committed trajectory's clearance
(``InputHandoff.committed_clearance`` on a shielded step that has one, else the first entry
again), both over ``ray_range`` and clipped to ``[-1, 1]``, and the same rays against the
certification barriers, where each moving barrier fills the capsule it sweeps.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from fmpc_shield.barriers import Barrier
from fmpc_shield.certificates.backup import BackupPolicy
from fmpc_shield.envs.car.arena import arena_diameter
from fmpc_shield.envs.car.scenes import Scene
from fmpc_shield.envs.rays import Sweeps, ray_distances_unchecked
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.interface import InputHandoff

__all__ = ["Observer"]

Array = NDArray[np.float64]


class Observer:
    """The observation of the car among barriers.

    Args:
        n_rays: range-finder rays, evenly spaced from the heading (counter-clockwise).
        ray_range: range cap (m).
        speed_max: the speed (m/s) that maps to 1.
        observe_certificate: append the certificate's view (module docstring).

    Attributes:
        space: the observation space, ``Box(float32)`` of size ``8 + n_rays`` (``10 + 2
            n_rays`` with ``observe_certificate``).
    """

    def __init__(
        self, n_rays: int, ray_range: float, speed_max: float, observe_certificate: bool = False
    ) -> None:
        self.ray_range = ray_range
        self.speed_max = speed_max
        self.observe_certificate = observe_certificate
        self.sweeps = Sweeps()  # the certification barriers, moving ones filling their sweeps
        self.offsets = 2.0 * np.pi * np.arange(n_rays) / n_rays
        size = 8 + n_rays  # eight entries before the rays
        low = np.zeros(size, dtype=np.float32)
        low[[1, 2, 4, 5, 6, 7]] = -1.0
        high = np.ones(size, dtype=np.float32)
        if observe_certificate:  # two clearances in [-1, 1], the envelope rays in [0, 1]
            low = np.concatenate([low, [-1.0, -1.0], np.zeros(n_rays)]).astype(np.float32)
            high = np.ones(low.shape, dtype=np.float32)
        self.space = spaces.Box(low, high, dtype=np.float32)

    def rays(self, x: Array, angles: Array, barriers: Sequence[Barrier]) -> Array:
        """Range (m) along each ray from the car at ``x`` (world-frame ``angles``)."""
        return ray_distances_unchecked(x[:2], angles, barriers, self.ray_range)

    def __call__(
        self,
        x: Array,
        scene: Scene,
        barriers: Sequence[Barrier],
        prev_action: Array,
        certificate: BackupPolicy | None = None,
        certification_barriers: Sequence[Barrier] = (),
        handoff: InputHandoff | None = None,
    ) -> NDArray[np.float32]:
        """The observation at state ``x`` (the env's table), clipped into ``space``; the last
        three arguments are read only with ``observe_certificate``."""
        p, theta, s = x[:2], float(x[2]), float(x[3])
        to_goal = scene.goal - p
        distance = float(np.hypot(*to_goal))
        bearing = float(np.arctan2(to_goal[1], to_goal[0])) - theta if distance > 0 else 0.0
        diameter = arena_diameter(scene.arena)  # an ellipse's 2 max(semi-axes)
        angles = theta + self.offsets
        parts = [
            [s / self.speed_max, np.sin(theta), np.cos(theta)],
            [distance / diameter, np.sin(bearing), np.cos(bearing)],
            prev_action,
            self.rays(x, angles, barriers) / self.ray_range,
        ]
        if self.observe_certificate:
            if certificate is None:
                raise InvalidArgumentError("Observer: observe_certificate needs the certificate")
            best = float(np.max(certificate.clearance(x, certification_barriers)))
            committed = None if handoff is None else handoff.committed_clearance
            own = best if committed is None else float(committed)
            parts.append([best / self.ray_range, own / self.ray_range])
            parts.append(self.rays(x, angles, self.sweeps(certification_barriers)) / self.ray_range)
        obs = np.concatenate(parts).astype(np.float32)
        return np.clip(obs, self.space.low, self.space.high)

"""The quadrotor env's observation: its space, its entries and the 3-D range finder.

``QuadrotorObserver`` builds the ``Box`` of size ``13 + n_rays`` and the observation of a state
(the table in ``fmpc_shield.envs.quadrotor.env``): the goal relative to the quadrotor, the
velocity, the thrust axis and thrust, the previous action, and the exact range along each
ray (``fmpc_shield.envs.rays.ray_ranges``, the car's intersection in three dimensions: spheres
and ellipsoids, a planar quadric as a vertical cylinder, rotated boxes and convex polygons (as
vertical prisms) by their faces' slabs, the keep-in box's faces). The rays
point along a Fibonacci lattice of the sphere (``ray_directions``), fixed in the world frame:
with its heading held (``b2 . e1 = 0``) the quadrotor has no yaw of its own to turn them with.

With ``observe_certificate`` it appends ``2 + n_rays`` entries, the view of what blocks the
quadrotor: the clearance (m) of the certificate's best option at the state (``max`` of
``certificate.clearance(x, certification_barriers)``), the committed trajectory's clearance
(``InputHandoff.committed_clearance`` on a shielded step that has one, else the first entry
again), both over ``ray_range`` and clipped to ``[-1, 1]``, and the same rays against the
certification barriers, where each moving sphere fills the capsule it sweeps.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from fmpc_shield.barriers import Barrier
from fmpc_shield.certificates.backup import BackupPolicy
from fmpc_shield.envs.rays import Sweeps, ray_ranges
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.interface import InputHandoff
from fmpc_shield.models.quadrotor import Quadrotor

__all__ = ["QuadrotorObserver", "ray_directions"]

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


class QuadrotorObserver:
    """The observation of the quadrotor among barriers.

    Args:
        model: the quadrotor (its thrust range sets the thrust's scale).
        n_rays: range-finder rays (``ray_directions``).
        ray_range: range cap (m).
        speed_scale: the speed (m/s) that maps to 1.
        goal_scale: the goal distance (m) that maps to a unit vector (nearer: in proportion).
        observe_certificate: append the certificate's view (module docstring).

    Attributes:
        space: the observation space, ``Box(float32)`` of size ``13 + n_rays`` (``15 + 2
            n_rays`` with ``observe_certificate``).
        directions: the rays' world-frame directions, ``(n_rays, 3)``.
    """

    def __init__(
        self,
        model: Quadrotor,
        n_rays: int,
        ray_range: float,
        speed_scale: float,
        goal_scale: float,
        observe_certificate: bool = False,
    ) -> None:
        self.model = model
        self.observe_certificate = observe_certificate
        self.sweeps = Sweeps()  # the certification barriers, moving ones filling their sweeps
        self.ray_range = ray_range
        self.speed_scale = speed_scale
        self.goal_scale = goal_scale
        self.directions = ray_directions(n_rays)
        size = N_STATE + n_rays
        low = np.full(size, -1.0, dtype=np.float32)
        low[9] = 0.0  # the thrust
        low[N_STATE:] = 0.0  # the ranges
        if observe_certificate:  # two clearances in [-1, 1], the envelope rays in [0, 1]
            low = np.concatenate([low, [-1.0, -1.0], np.zeros(n_rays)]).astype(np.float32)
        self.space = spaces.Box(low, np.ones(low.shape, dtype=np.float32), dtype=np.float32)

    def rays(self, x: Array, barriers: Sequence[Barrier]) -> Array:
        """Range (m) along each ray from the quadrotor at ``x``."""
        return ray_ranges(x[:3], self.directions, barriers, self.ray_range)

    def __call__(
        self,
        x: Array,
        goal: Array,
        barriers: Sequence[Barrier],
        prev_action: Array,
        certificate: BackupPolicy | None = None,
        certification_barriers: Sequence[Barrier] = (),
        handoff: InputHandoff | None = None,
    ) -> NDArray[np.float32]:
        """The observation at state ``x`` (the env's table), clipped into ``space``; the last
        three arguments are read only with ``observe_certificate``."""
        alpha, beta = float(x[6]), float(x[7])
        e = goal - x[:3]
        e = e / max(self.goal_scale, float(np.linalg.norm(e)))  # clipped to goal_scale, over it
        b3 = [np.sin(beta), -np.sin(alpha) * np.cos(beta), np.cos(alpha) * np.cos(beta)]
        parts = [
            e,
            x[3:6] / self.speed_scale,
            b3,
            [x[8] / self.model.thrust_range[1]],
            prev_action,
            self.rays(x, barriers) / self.ray_range,
        ]
        if self.observe_certificate:
            if certificate is None:
                raise InvalidArgumentError(
                    "QuadrotorObserver: observe_certificate needs the certificate"
                )
            best = float(np.max(certificate.clearance(x, certification_barriers)))
            committed = None if handoff is None else handoff.committed_clearance
            own = best if committed is None else float(committed)
            parts.append([best / self.ray_range, own / self.ray_range])
            parts.append(self.rays(x, self.sweeps(certification_barriers)) / self.ray_range)
        obs = np.concatenate(parts).astype(np.float32)
        return np.clip(obs, self.space.low, self.space.high)

"""A planar point mass (double integrator) as a differentially flat system.

The second model of the library, next to the paper's car (``fmpc_shield.models.ackermann``): its
state is already the flat state, so every flat map is the identity and the input box is the
input polytope (paper eq. 5, 6 hold with ``F_d``, ``G_d`` its own exact discretisation). Its
backup maneuver is braking to rest, ``fmpc_shield.certificates.braking.BrakingBackup``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, positive_float
from fmpc_shield.models.flat import FlatSystem

__all__ = ["DoubleIntegrator"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class DoubleIntegrator(FlatSystem):
    """Point mass ``p'' = u`` in the plane with a box on the acceleration.

    State ``x = [px, py, vx, vy]`` (m, m/s); input ``u = [ax, ay]`` (m/s^2) with
    ``|a_i| <= accel_max``. Flat output ``y = p`` (``q = 2``): ``z = x`` and ``v = u``.
    No angle and no state range: the braking bound (``BrakingBackup.step_deviation``) holds
    from every state, so ``normalized_state`` and ``state_range_violation`` are
    ``FlatSystem``'s defaults (the identity, no range).

    Attributes:
        accel_max: the acceleration bound per axis (m/s^2), ``> 0``.
    """

    accel_max: float = 2.0

    state_dim = 4
    input_dim = 2
    output_dim = 2
    order = 2

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "accel_max", positive_float(self.accel_max, "DoubleIntegrator: accel_max")
        )

    @property
    def input_lower(self) -> Array:
        return np.full(2, -self.accel_max)

    @property
    def input_upper(self) -> Array:
        return np.full(2, self.accel_max)

    def dynamics(self, x: Array, u: Array) -> Array:
        return np.concatenate([x[..., 2:4], u], axis=-1)

    def step(self, x: ArrayLike, u: ArrayLike, dt: float) -> Array:
        """Exact state after holding ``u`` for ``dt``: ``p + v dt + u dt^2 / 2``, ``v + u dt``."""
        x = np.asarray(x, float)
        u = np.asarray(u, float)
        p, v = x[..., :2], x[..., 2:4]
        return np.concatenate([p + v * dt + (0.5 * dt * dt) * u, v + dt * u], axis=-1)

    def to_flat(self, x: ArrayLike) -> Array:
        return np.array(finite_array(x, "x", last_dim=4))

    def from_flat(self, z: ArrayLike) -> Array:
        return np.array(finite_array(z, "z", last_dim=4))

    def flat_input(self, x: ArrayLike, u: ArrayLike) -> Array:
        finite_array(x, "x", last_dim=4)
        return np.array(finite_array(u, "u", last_dim=2))

    def physical_input(self, z: ArrayLike, v: ArrayLike) -> Array:
        finite_array(z, "z", last_dim=4)
        return np.array(finite_array(v, "v", last_dim=2))

    def input_polytope(self, z: ArrayLike) -> tuple[Array, Array]:
        """The input box itself: ``H = [I; -I]``, ``g = accel_max (1, 1, 1, 1)``."""
        finite_array(z, "z", shape=(4,))
        return np.vstack([np.eye(2), -np.eye(2)]), np.full(4, self.accel_max)

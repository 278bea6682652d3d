"""Differentially flat models and the exact discretisation of their integrator chains.

A flat system with flat output ``y in R^m`` of order ``q`` has flat state
``z = [y, y', ..., y^(q-1)]`` (dimension ``m q``) and flat input ``v = y^(q)``; in these
coordinates the dynamics are the chain of integrators ``z' = F z + G v`` (paper eq. 5), whose
zero-order-hold discretisation ``z+ = F_d z + G_d v`` (eq. 6) is exact.

The Ackermann vehicle (eq. 13) is flat with ``y = [px, py]``, ``q = 2`` (eq. 14, 15, corrected
in ``docs/design/math.md`` section 2); its input box becomes, at the current flat state,
an exact polytope in ``v`` (eq. 16, corrected in math.md section 3).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from math import factorial

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, positive_float

__all__ = [
    "Ackermann",
    "FlatSystem",
    "discretize_chain",
    "integrator_chain",
    "rk4_step",
]

Array = NDArray[np.float64]


def integrator_chain(m: int, q: int) -> tuple[Array, Array]:
    """Continuous chain of ``q`` integrators on ``m`` outputs: ``z' = F z + G v`` (eq. 5).

    ``F`` has identity blocks on its first block super-diagonal; ``G`` is the last block column.
    """
    if m < 1 or q < 1:
        raise ValueError(f"integrator_chain: m and q must be >= 1, got m={m}, q={q}")
    n = m * q
    F = np.zeros((n, n))
    F[: n - m, m:] = np.eye(n - m)
    G = np.zeros((n, m))
    G[n - m :, :] = np.eye(m)
    return F, G


def discretize_chain(m: int, q: int, dt: float) -> tuple[Array, Array]:
    """Exact zero-order-hold discretisation of the integrator chain (eq. 6).

    ``F`` is nilpotent, so ``F_d = exp(F dt) = sum_k (F dt)^k / k!`` has the block ``dt^j / j! I``
    on its ``j``-th block super-diagonal, and ``G_d = int_0^dt exp(F s) ds G`` has the block
    ``dt^(q-i) / (q-i)! I`` in block row ``i`` (``i = 0..q-1``).
    """
    dt = positive_float(dt, "dt")
    if m < 1 or q < 1:
        raise ValueError(f"discretize_chain: m and q must be >= 1, got m={m}, q={q}")
    n = m * q
    Fd = np.zeros((n, n))
    Gd = np.zeros((n, m))
    eye = np.eye(m)
    for i in range(q):
        for j in range(i, q):
            Fd[i * m : (i + 1) * m, j * m : (j + 1) * m] = dt ** (j - i) / factorial(j - i) * eye
        Gd[i * m : (i + 1) * m, :] = dt ** (q - i) / factorial(q - i) * eye
    return Fd, Gd


def rk4_step(f, x: Array, u: Array, dt: float) -> Array:
    """One classic Runge-Kutta 4 step of ``x' = f(x, u)`` with ``u`` held over the step."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


class FlatSystem(ABC):
    """A differentially flat, input-box-constrained system.

    Subclasses give the physical dynamics, the flat maps and the input polytope. The maps act
    on the last axis, so they accept a single vector or a batch ``(..., dim)``.

    Attributes:
        state_dim: physical state dimension ``n_x``.
        input_dim: physical input dimension ``n_u``.
        output_dim: flat output dimension ``m``.
        order: integrator-chain order ``q`` (flat state dimension is ``m q``).
        input_lower, input_upper: the physical input box.
    """

    state_dim: int
    input_dim: int
    output_dim: int
    order: int

    @property
    def flat_dim(self) -> int:
        """Dimension ``m q`` of the flat state ``z``."""
        return self.output_dim * self.order

    @property
    @abstractmethod
    def input_lower(self) -> Array: ...

    @property
    @abstractmethod
    def input_upper(self) -> Array: ...

    @abstractmethod
    def dynamics(self, x: Array, u: Array) -> Array:
        """Physical dynamics ``x' = f(x, u)``."""

    @abstractmethod
    def to_flat(self, x: ArrayLike) -> Array:
        """``phi^-1``: physical state to flat state."""

    @abstractmethod
    def from_flat(self, z: ArrayLike) -> Array:
        """``phi``: flat state to physical state."""

    @abstractmethod
    def flat_input(self, x: ArrayLike, u: ArrayLike) -> Array:
        """``psi``: physical state and input to flat input."""

    @abstractmethod
    def physical_input(self, z: ArrayLike, v: ArrayLike) -> Array:
        """``psi^-1``: flat state and flat input to physical input."""

    @abstractmethod
    def input_polytope(self, z: ArrayLike) -> tuple[Array, Array]:
        """``V(z) = {v : H v <= g}``, the image of the input box at flat state ``z``."""

    def discretization(self, dt: float) -> tuple[Array, Array]:
        """Exact ZOH ``(F_d, G_d)`` of this system's integrator chain."""
        return discretize_chain(self.output_dim, self.order, dt)

    def step(self, x: ArrayLike, u: ArrayLike, dt: float) -> Array:
        """Advance the physical state one RK4 step of ``dt`` with ``u`` held."""
        return rk4_step(self.dynamics, np.asarray(x, float), np.asarray(u, float), dt)

    def clip_input(self, u: ArrayLike) -> Array:
        """Project ``u`` onto the input box."""
        return np.clip(np.asarray(u, float), self.input_lower, self.input_upper)

    def input_violation(self, u: ArrayLike) -> float:
        """Largest excess of ``u`` over its box (0 when inside)."""
        u = np.asarray(u, float)
        return float(max(0.0, np.max(u - self.input_upper), np.max(self.input_lower - u)))


@dataclass(frozen=True)
class Ackermann(FlatSystem):
    """Kinematic car with a first-order speed loop (eq. 13).

    State ``x = [px (m), py (m), theta (rad), s (m/s)]``; input ``u = [s_c (m/s), kappa_c (1/m)]``:

        px' = s cos(theta),  py' = s sin(theta),  theta' = s kappa_c,  s' = a_s s + b_s s_c

    Flat output ``y = [px, py]`` (``q = 2``), so ``z = [px, py, px', py']`` and
    ``v = [px'', py'']``.
    The flat maps are singular at ``s = 0``; ``speed_range[0] > 0`` keeps the car away from it.

    Attributes:
        a_s: speed-loop pole (1/s), paper -1.2.
        b_s: speed-loop gain (1/s), paper 1.2; must be positive.
        speed_range: ``(s_min, s_max)`` commanded speed box (m/s), paper (3, 12).
        curvature_range: ``(kappa_min, kappa_max)`` commanded curvature box (1/m), paper +-0.1.
    """

    a_s: float = -1.2
    b_s: float = 1.2
    speed_range: tuple[float, float] = (3.0, 12.0)
    curvature_range: tuple[float, float] = (-0.1, 0.1)

    state_dim = 4
    input_dim = 2
    output_dim = 2
    order = 2

    def __post_init__(self) -> None:
        if not np.isfinite(self.a_s):
            raise ValueError(f"Ackermann: a_s must be finite, got {self.a_s}")
        positive_float(self.b_s, "b_s")
        s_lo, s_hi = (float(s) for s in self.speed_range)
        k_lo, k_hi = (float(k) for k in self.curvature_range)
        if not (np.isfinite(s_lo) and np.isfinite(s_hi) and 0.0 < s_lo < s_hi):
            raise ValueError(
                f"Ackermann: speed_range must satisfy 0 < s_min < s_max (finite), "
                f"got {self.speed_range}"
            )
        if not (np.isfinite(k_lo) and np.isfinite(k_hi) and k_lo < k_hi):
            raise ValueError(
                f"Ackermann: curvature_range must satisfy kappa_min < kappa_max (finite), "
                f"got {self.curvature_range}"
            )
        object.__setattr__(self, "speed_range", (s_lo, s_hi))
        object.__setattr__(self, "curvature_range", (k_lo, k_hi))

    @property
    def input_lower(self) -> Array:
        return np.array([self.speed_range[0], self.curvature_range[0]])

    @property
    def input_upper(self) -> Array:
        return np.array([self.speed_range[1], self.curvature_range[1]])

    @property
    def min_turn_radius(self) -> float:
        """Radius (m) of the tightest turn, ``1 / max |kappa|``."""
        return 1.0 / max(abs(self.curvature_range[0]), abs(self.curvature_range[1]))

    def dynamics(self, x: Array, u: Array) -> Array:
        theta, s = x[..., 2], x[..., 3]
        s_c, kappa = u[..., 0], u[..., 1]
        return np.stack(
            [s * np.cos(theta), s * np.sin(theta), s * kappa, self.a_s * s + self.b_s * s_c],
            axis=-1,
        )

    def to_flat(self, x: ArrayLike) -> Array:
        x = finite_array(x, "x", last_dim=4)
        theta, s = x[..., 2], x[..., 3]
        return np.stack([x[..., 0], x[..., 1], s * np.cos(theta), s * np.sin(theta)], axis=-1)

    def from_flat(self, z: ArrayLike) -> Array:
        z = finite_array(z, "z", last_dim=4)
        return np.stack(
            [
                z[..., 0],
                z[..., 1],
                np.arctan2(z[..., 3], z[..., 2]),
                np.hypot(z[..., 2], z[..., 3]),
            ],
            axis=-1,
        )

    def flat_input(self, x: ArrayLike, u: ArrayLike) -> Array:
        x = finite_array(x, "x", last_dim=4)
        u = finite_array(u, "u", last_dim=2)
        theta, s = x[..., 2], x[..., 3]
        s_c, kappa = u[..., 0], u[..., 1]
        along = self.a_s * s + self.b_s * s_c
        lateral = kappa * s**2
        c, si = np.cos(theta), np.sin(theta)
        return np.stack([c * along - si * lateral, si * along + c * lateral], axis=-1)

    def physical_input(self, z: ArrayLike, v: ArrayLike) -> Array:
        z = finite_array(z, "z", last_dim=4)
        v = finite_array(v, "v", last_dim=2)
        z3, z4 = z[..., 2], z[..., 3]
        s = np.hypot(z3, z4)
        if np.any(s <= 0.0):
            raise ValueError(
                "physical_input: the flat map is singular at zero speed (|z[2:4]| = 0)"
            )
        v1, v2 = v[..., 0], v[..., 1]
        s_c = (z3 * v1 + z4 * v2 - self.a_s * s**2) / (self.b_s * s)
        kappa = (z3 * v2 - z4 * v1) / s**3
        return np.stack([s_c, kappa], axis=-1)

    def input_polytope(self, z: ArrayLike) -> tuple[Array, Array]:
        """Exact image of the input box at ``z`` (math.md eq. 16, corrected).

        With ``w = z[2:4]`` and ``s = |w|``:
        ``(s_min b_s + a_s s) s <= w.v <= (s_max b_s + a_s s) s`` and
        ``kappa_min s^3 <= z3 v2 - z4 v1 <= kappa_max s^3``. Returns ``H (4x2)``, ``g (4,)``
        with ``H v <= g``.
        """
        z = finite_array(z, "z", shape=(4,))
        w = z[2:4]
        s = float(np.hypot(w[0], w[1]))
        if s <= 0.0:
            raise ValueError("input_polytope: the flat map is singular at zero speed")
        perp = np.array([-w[1], w[0]])  # z3 v2 - z4 v1 = perp . v
        (s_lo, s_hi), (k_lo, k_hi) = self.speed_range, self.curvature_range
        H = np.stack([w, -w, perp, -perp])
        g = np.array(
            [
                (s_hi * self.b_s + self.a_s * s) * s,
                -(s_lo * self.b_s + self.a_s * s) * s,
                k_hi * s**3,
                -k_lo * s**3,
            ]
        )
        return H, g

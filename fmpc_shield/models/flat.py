"""Differentially flat models and the exact discretisation of their integrator chains.

A flat system with flat output ``y in R^m`` of order ``q`` has flat state
``z = [y, y', ..., y^(q-1)]`` (dimension ``m q``) and flat input ``v = y^(q)``; in these
coordinates the dynamics are the chain of integrators ``z' = F z + G v`` (paper eq. 5), whose
zero-order-hold discretisation ``z+ = F_d z + G_d v`` (eq. 6) is exact.

The models: ``fmpc_shield.models.ackermann.Ackermann`` (the paper's car, eq. 13-16),
``fmpc_shield.models.double_integrator.DoubleIntegrator`` (a planar point mass) and
``fmpc_shield.models.quadrotor.Quadrotor`` (order 3). A model may also bound its flat state
(``state_constraints``: the quadrotor's thrust, tilt and speed, ``docs/design/quadrotor.md``
section 11); the filters impose those rows on every predicted state.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from math import factorial

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import positive_float
from fmpc_shield.errors import FMPCShieldError, InvalidArgumentError

__all__ = [
    "FlatSystem",
    "StateConstraints",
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
        raise InvalidArgumentError(f"integrator_chain: m and q must be >= 1, got m={m}, q={q}")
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
        raise InvalidArgumentError(f"discretize_chain: m and q must be >= 1, got m={m}, q={q}")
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


@dataclass(frozen=True, eq=False)
class StateConstraints:
    """Rows ``G z <= h`` that the FMPC QP imposes, hard, on every predicted flat state
    ``z_1..z_N`` (the model's limits on its state), and the speed they bound.

    Attributes:
        G: ``(r, n)``; h: ``(r,)``.
        speed: an upper bound on ``|y'|`` (the block ``z[m:2m]``) over ``{G z <= h}``, or None
            when the rows do not bound it (the row pruner's reach uses it:
            ``fmpc_shield.qp.pruning.RowPruner.position_reach``).
    """

    G: Array
    h: Array
    speed: float | None = None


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

    def plan_inputs(self, z: Array, v: Array) -> Array | None:
        """The physical inputs ``clip(psi^-1(z_k, v_k))`` of a plan's rows (what a gatekeeper
        flies of a filter's plan), or None when ``psi^-1`` is singular at some ``z_k`` (no
        plan). Trusts its arguments: finite float64 ``(k, flat_dim)`` and ``(k, input_dim)``.
        The default composes ``physical_input`` and ``clip_input``; a model may give the same
        operations without their checks."""
        try:
            return self.clip_input(self.physical_input(z, v))
        except FMPCShieldError:
            return None

    @abstractmethod
    def input_polytope(self, z: ArrayLike) -> tuple[Array, Array]:
        """``V(z) = {v : H v <= g}``, the image of the input box at flat state ``z``."""

    def normalized_state(self, x: Array) -> Array:
        """``x`` with every angle that accumulates wrapped into one period: the same physical
        state. The public entries apply it once (``Shield.step``, ``Gatekeeper.step``, the
        env's reset), never the maps: a state already in range comes back bit for bit (the
        same array), so rollouts keep their bits. Why: at a heading of 1e15 rad the float
        spacing (0.125 rad) exceeds one step's turn, so the plant cannot turn while the
        certificate (exact sine and cosine) certifies turns. The default is the identity (a
        model without such an angle). Trusts ``x``: a finite float64 ``(state_dim,)``."""
        return x

    def state_range_violation(self, x: Array) -> str | None:
        """None when ``x`` lies in the range of states this model's certificates and their
        between-samples bounds assume; else a sentence naming the entry, its value, the
        range and why it is needed (``checked_state`` raises it). The default has no range
        (None). Trusts ``x``: a finite float64 ``(state_dim,)``."""
        return None

    def checked_state(self, x: Array, name: str = "x") -> Array:
        """``normalized_state(x)``, refused unless it lies in the model's range: what a public
        entry takes as its state (``Shield.step``, ``Gatekeeper.step``), once, at the front
        door; the trusted inner paths skip it. Trusts ``x``: a finite float64 ``(state_dim,)``.

        Raises:
            InvalidArgumentError: ``state_range_violation`` names a violation (the message
                names ``name``, the rule and the allowed range).
        """
        x = self.normalized_state(x)
        problem = self.state_range_violation(x)
        if problem is not None:
            raise InvalidArgumentError(f"{name}: {problem}")
        return x

    def state_constraints(self, z: Array) -> StateConstraints | None:
        """Limits on the flat state, imposed on every predicted state from the current flat
        state ``z`` (trusted: shape ``(n,)``); None (the default) when there are none."""
        return None

    def discretization(self, dt: float) -> tuple[Array, Array]:
        """Exact ZOH ``(F_d, G_d)`` of this system's integrator chain."""
        return discretize_chain(self.output_dim, self.order, dt)

    def step(self, x: ArrayLike, u: ArrayLike, dt: float) -> Array:
        """Advance the physical state by ``dt`` with ``u`` held: one RK4 step here; a model
        whose held-input motion is known in closed form overrides it with the exact map (the
        backup certificates are exact only for an exact step: ``Ackermann``,
        ``DoubleIntegrator``)."""
        return rk4_step(self.dynamics, np.asarray(x, float), np.asarray(u, float), dt)

    def clip_input(self, u: ArrayLike) -> Array:
        """Project ``u`` onto the input box."""
        return np.clip(np.asarray(u, float), self.input_lower, self.input_upper)

    def input_violation(self, u: ArrayLike) -> float:
        """Largest excess of ``u`` over its box (0 when inside)."""
        u = np.asarray(u, float)
        return float(max(0.0, np.max(u - self.input_upper), np.max(self.input_lower - u)))

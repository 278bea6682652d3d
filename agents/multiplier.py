"""The Lagrange multiplier of PPO-Lagrangian: a PID controller on the episode cost.

For the CMDP ``max E[sum r]  s.t.  E[sum c] <= d`` (``fmpc_shield.envs.cmdp``), Lagrangian
methods train on ``r - lambda c`` and raise ``lambda >= 0`` while the constraint is broken.
``PIDLagrangian`` is Algorithm 2 of Stooke, Achiam and Abbeel, "Responsive Safety in
Reinforcement Learning by PID Lagrangian Methods" (ICML 2020): once per PPO rollout ``k``,
with ``J_k`` the mean cost of the episodes that ended in it,

    Delta_k   = J_k - d
    D_k       = max(0, J_k - J_{k-1})                          (J_0 = 0, as in the paper)
    I_k       = clip(I_{k-1} + Delta_k, 0, lambda_max / K_I)
    lambda_k  = clip(K_P Delta_k + K_I I_k + K_D D_k, 0, lambda_max)

Two choices beyond the paper's ``(.)+``, both stated: the multiplier is capped at
``lambda_max``, and the integral is capped at ``lambda_max / K_I`` (anti-windup: a long
violation cannot store more than the cap, so ``lambda`` comes down as soon as the cost does).

Plain gradient ascent on the multiplier, ``lambda_k = clip(lambda_{k-1} + eta (J_k - d), 0,
lambda_max)``, is the special case ``K_P = K_D = 0``, ``K_I = eta`` (then ``lambda_k = K_I I_k``).

Default gains: ``K_P = 0.1``, ``K_I = 0.01``, ``K_D = 0.01`` and ``lambda_max = 100``, OmniSafe
0.5's defaults for its PID-Lagrangian PPO (``CPPOPID``, made for Safety-Gymnasium's episode
costs, limit 25 per 1000-step episode). They are a starting point, not tuned for the car,
whose constrained-view episode costs range from a few steps in a barrier to hundreds (a car
that leaves the arena pays every step until the episode is truncated).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import nonnegative_float, positive_float
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = ["LAGRANGIAN_OPTION_KEYS", "LagrangianParams", "PIDLagrangian", "penalised_reward"]

#: The ``LagrangianParams`` fields ``TrainConfig.lagrangian_options`` may set (all but
#: ``cost_limit``, which is ``TrainConfig.cost_limit``).
LAGRANGIAN_OPTION_KEYS = ("kp", "ki", "kd", "multiplier_max", "multiplier_init")


@dataclass(frozen=True)
class LagrangianParams:
    """The multiplier's update (module doc).

    Attributes:
        cost_limit: ``d``, the bound on the mean episode cost, ``>= 0``.
        kp: proportional gain ``K_P``, ``>= 0``.
        ki: integral gain ``K_I``, ``>= 0`` (gradient ascent's step size when ``kp = kd = 0``).
        kd: derivative gain ``K_D``, ``>= 0``.
        multiplier_max: the cap ``lambda_max``, ``> 0``.
        multiplier_init: ``lambda`` before the first update, in ``[0, multiplier_max]``; with
            ``ki > 0`` the integral starts at ``multiplier_init / ki``.
    """

    cost_limit: float
    kp: float = 0.1
    ki: float = 0.01
    kd: float = 0.01
    multiplier_max: float = 100.0
    multiplier_init: float = 0.0

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "cost_limit", nonnegative_float(self.cost_limit, "cost_limit"))
        for name in ("kp", "ki", "kd", "multiplier_init"):
            put(self, name, nonnegative_float(getattr(self, name), name))
        put(self, "multiplier_max", positive_float(self.multiplier_max, "multiplier_max"))
        if max(self.kp, self.ki, self.kd) == 0.0:
            raise InvalidArgumentError(
                "kp, ki, kd: at least one gain must be > 0 (else lambda stays 0)"
            )
        if self.multiplier_init > self.multiplier_max:
            raise InvalidArgumentError(
                f"multiplier_init must be <= multiplier_max = {self.multiplier_max}, "
                f"got {self.multiplier_init}"
            )


class PIDLagrangian:
    """The multiplier and the controller's state; ``update`` takes one rollout's cost."""

    def __init__(self, params: LagrangianParams) -> None:
        if not isinstance(params, LagrangianParams):
            raise ArgumentTypeError(f"params must be LagrangianParams, got {type(params).__name__}")
        self.params = params
        self._integral_max = params.multiplier_max / params.ki if params.ki > 0 else 0.0
        self._integral = params.multiplier_init / params.ki if params.ki > 0 else 0.0
        self._previous_cost = 0.0
        self._multiplier = params.multiplier_init
        self.updates = 0

    @property
    def multiplier(self) -> float:
        """``lambda``, the weight of the cost in the penalised reward."""
        return self._multiplier

    @property
    def integral(self) -> float:
        """``I``, the clipped sum of the constraint errors."""
        return self._integral

    def update(self, episode_cost: float) -> float:
        """One step of the module doc's update from ``J_k = episode_cost``; the new ``lambda``."""
        cost = nonnegative_float(episode_cost, "episode_cost")
        p = self.params
        error = cost - p.cost_limit
        rise = max(0.0, cost - self._previous_cost)
        if p.ki > 0:
            self._integral = min(max(self._integral + error, 0.0), self._integral_max)
        raw = p.kp * error + p.ki * self._integral + p.kd * rise
        self._multiplier = min(max(raw, 0.0), p.multiplier_max)
        self._previous_cost = cost
        self.updates += 1
        return self._multiplier

    def __repr__(self) -> str:
        return f"PIDLagrangian(multiplier={self._multiplier!r}, params={self.params!r})"


def penalised_reward(reward: ArrayLike, cost: ArrayLike, multiplier: float) -> NDArray[Any]:
    """``(reward - lambda cost) / (1 + lambda)``, elementwise: the Lagrangian of the step,
    scaled by ``1 / (1 + lambda)`` (the normalisation Stooke et al. use, OmniSafe's
    ``sum_norm``) so that its size stays the reward's as ``lambda`` grows: PPO's value targets
    and advantages keep their scale, and a large ``lambda`` tends to ``-cost``, not to a huge
    negative number."""
    lam = float(multiplier)
    return (np.asarray(reward, dtype=np.float64) - lam * np.asarray(cost, dtype=np.float64)) / (
        1.0 + lam
    )

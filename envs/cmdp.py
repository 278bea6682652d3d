"""The constrained (CMDP) view of the environments: a cost signal kept apart from the reward.

## The cost convention

Every step of every environment of this package reports its cost in ``info["cost"]``: an
``np.float32`` ``>= 0`` that is ``> 0`` exactly on a step that violated a barrier (what it
measures within the step: ``AckermannBarrierEnv``'s Info table), of that one dtype at reset
too (0), so that readers which take a dtype from the first value (TorchRL's info readers) see
the same one on every step; the wrappers here write their costs (``info["cost"]``,
``episode_cost``, ``intervention_cost``) as ``np.float32`` too. The constrained problem is the
CMDP

    max_pi  E[sum_t r_t]   subject to   E[sum_t c_t] <= d

with ``c_t = info["cost"]`` and ``d`` a cost limit on the expected episode cost.

By default a violation also ends the episode and costs ``violation_penalty = 50`` in the
reward, so reward and cost are mixed. ``CONSTRAINED_CONFIG`` separates them: no termination
on a violation and no penalty in the reward; the cost is then the constraint alone. The
registered constrained ids (``fmpc_shield/AckermannBarriersConstrained-v0``,
``fmpc_shield/QuadrotorBarriersConstrained-v0`` and their shielded twins; their entry points
are each platform's ``ids`` module, ``fmpc_shield.envs.car.ids`` and
``fmpc_shield.envs.quadrotor.ids``) apply it, ``constrained_config``, under any ``config`` the
caller passes; they take every keyword of the unconstrained id, except that the keys the view
fixes may only be given with its values (any other value is refused, with the rule).

## Wrappers

* ``Gymnasium2SafetyGymnasium``: ``step`` returns Safety-Gymnasium's 6-tuple
  ``(obs, reward, cost, terminated, truncated, info)``, the cost read from ``info[cost_key]``.
* ``SafetyGymnasium2Gymnasium``: the reverse, a 6-tuple env back to Gymnasium's 5-tuple with
  the cost written to ``info["cost"]``.
* ``EpisodeCostStatistics``: ``RecordEpisodeStatistics`` for the cost, ``info["episode_cost"]``
  at each episode's last step and ``cost_queue`` of recent episodes.
* ``InterventionCost``: the shield's interventions as a second cost,
  ``info["intervention_cost"]``.

The names and semantics of the two converters are Safety-Gymnasium 1.0's
(``safety_gymnasium.wrappers``), which cannot be installed beside this package (it pins
gymnasium 0.28.1), so code written against that API runs on these environments unchanged.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from fmpc_shield._validate import positive_int
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = [
    "CONSTRAINED_CONFIG",
    "EpisodeCostStatistics",
    "Gymnasium2SafetyGymnasium",
    "InterventionCost",
    "SafetyGymnasium2Gymnasium",
    "constrained_config",
]

#: The environment keys of the constrained view: a violation neither ends the episode nor
#: enters the reward; it is only a cost.
CONSTRAINED_CONFIG: dict[str, Any] = {"terminate_on_violation": False, "violation_penalty": 0.0}


def _cost(info: Mapping[str, Any], key: str, who: str) -> float:
    try:
        return float(info[key])
    except KeyError:
        raise KeyError(
            f"{who} needs info[{key!r}] on every step (the package's cost convention: "
            "fmpc_shield.envs.cmdp); the wrapped environment's info has none"
        ) from None


def constrained_config(
    config: Mapping[str, Any] | None = None,
    keywords: Mapping[str, Any] | None = None,
    *,
    owner: str = "the constrained view",
) -> dict[str, Any]:
    """``CONSTRAINED_CONFIG`` updated by ``config``, whose other keys are kept.

    The keys the view fixes may be given, in ``config`` or in ``keywords`` (the env keywords a
    constrained id received, passed on to the env as they are), only with the view's values.

    Raises:
        InvalidArgumentError: a key of ``CONSTRAINED_CONFIG`` with another value; ``owner``
            (the id) heads the message, which states the rule.
        ArgumentTypeError: ``config`` is not a mapping.
    """
    if config is not None and not isinstance(config, Mapping):
        raise ArgumentTypeError(f"config must be a mapping or None, got {type(config).__name__}")
    for where, given in (("config", config or {}), ("keyword", keywords or {})):
        for key, fixed in CONSTRAINED_CONFIG.items():
            if key in given and not _keeps(given[key], fixed):
                fixes = ", ".join(f"{k}={v!r}" for k, v in CONSTRAINED_CONFIG.items())
                raise InvalidArgumentError(
                    f"{owner}: {where} {key}={given[key]!r} is refused: the constrained view "
                    f"fixes {fixes}, so that a violation is a cost only (info['cost']), never "
                    "an episode end or a reward penalty (fmpc_shield.envs.cmdp."
                    "CONSTRAINED_CONFIG); for other values make the unconstrained id (the same "
                    "id without 'Constrained') with the keys you want"
                )
    return {**CONSTRAINED_CONFIG, **(config or {})}


def _keeps(value: object, fixed: object) -> bool:
    """``value`` is the view's ``fixed`` value (a bool for a bool, a number for a number)."""
    if isinstance(fixed, bool):
        return isinstance(value, (bool, np.bool_)) and bool(value) is fixed
    if isinstance(value, (bool, np.bool_)):
        return False
    return isinstance(value, (int, float, np.integer, np.floating)) and value == fixed


class Gymnasium2SafetyGymnasium(gym.Wrapper, RecordConstructorArgs):
    """Return Safety-Gymnasium's 6-tuple from ``step``: ``(obs, reward, cost, terminated,
    truncated, info)`` with ``cost = float(info[cost_key])`` (``info`` is passed on as is).

    ``reset`` is Gymnasium's. The result is no longer a Gymnasium environment (its ``step``
    has six entries); ``SafetyGymnasium2Gymnasium`` turns it back into one.

    Args:
        env: an environment that reports ``info[cost_key]`` on every step.
        cost_key: the info key of the cost (``"cost"``; ``"intervention_cost"`` after
            ``InterventionCost``).
    """

    def __init__(self, env: gym.Env, cost_key: str = "cost") -> None:
        if not isinstance(cost_key, str) or not cost_key:
            raise ArgumentTypeError(f"cost_key must be a non-empty string, got {cost_key!r}")
        RecordConstructorArgs.__init__(self, cost_key=cost_key)
        gym.Wrapper.__init__(self, env)
        self.cost_key = cost_key

    def step(self, action):  # type: ignore[override]
        obs, reward, terminated, truncated, info = self.env.step(action)
        cost = _cost(info, self.cost_key, type(self).__name__)
        return obs, reward, cost, terminated, truncated, info


class SafetyGymnasium2Gymnasium(gym.Wrapper, RecordConstructorArgs):
    """Turn an environment whose ``step`` returns the 6-tuple ``(obs, reward, cost,
    terminated, truncated, info)`` back into a Gymnasium one: ``(obs, reward, terminated,
    truncated, info)`` with ``info["cost"] = np.float32(cost)`` (a copy of ``info``; the cost
    convention's dtype)."""

    def __init__(self, env: gym.Env) -> None:
        RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    def step(self, action):
        obs, reward, cost, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["cost"] = np.float32(cost)
        return obs, reward, terminated, truncated, info


class EpisodeCostStatistics(gym.Wrapper, RecordConstructorArgs):
    """Sum ``info["cost"]`` over each episode, as ``RecordEpisodeStatistics`` sums the reward.

    On the step that ends an episode (terminated or truncated) ``info["episode_cost"]`` holds
    the episode's total cost (an ``np.float32``, the cost convention's dtype); ``cost_queue``
    keeps the last ``buffer_length`` totals and ``episode_count`` counts the episodes. SB3's
    ``Monitor(info_keywords=("episode_cost",))`` outside it writes the total to its CSV and to
    ``model.ep_info_buffer``.

    Args:
        env: an environment following the cost convention.
        buffer_length: how many episode totals ``cost_queue`` keeps, ``>= 1``.
    """

    def __init__(self, env: gym.Env, buffer_length: int = 100) -> None:
        buffer_length = positive_int(buffer_length, "buffer_length")
        RecordConstructorArgs.__init__(self, buffer_length=buffer_length)
        gym.Wrapper.__init__(self, env)
        self.cost_queue: deque[float] = deque(maxlen=buffer_length)
        self.episode_count = 0
        self._cost = 0.0

    @property
    def episode_cost(self) -> float:
        """The cost of the current episode so far."""
        return self._cost

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._cost = 0.0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._cost += _cost(info, "cost", type(self).__name__)
        if terminated or truncated:
            info = dict(info)
            info["episode_cost"] = np.float32(self._cost)
            self.cost_queue.append(self._cost)
            self.episode_count += 1
        return obs, reward, terminated, truncated, info


class InterventionCost(gym.Wrapper, RecordConstructorArgs):
    """The shield's interventions as a second cost: ``info["intervention_cost"]`` is 1.0 on a
    step whose action the shield changed (``info["shield"]["intervened"]``), else 0.0.

    Needs ``fmpc_shield.wrappers.FMPCShield`` inside ``env``. For a CMDP on interventions,
    ``Gymnasium2SafetyGymnasium(InterventionCost(env), cost_key="intervention_cost")``.
    """

    def __init__(self, env: gym.Env) -> None:
        RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "shield" not in info:
            raise KeyError(
                "InterventionCost needs info['shield'] (an FMPCShield inside the wrapped "
                "environment); found none"
            )
        info = dict(info)
        info["intervention_cost"] = np.float32(bool(info["shield"]["intervened"]))
        return obs, reward, terminated, truncated, info

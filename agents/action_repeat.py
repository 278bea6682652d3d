"""``ActionRepeat``: the agent decides every ``repeat`` env steps; the env (and a shield inside
it) still steps at its own period.

A policy that commands a chain of integrators (the quadrotor's body rates drive its tilt,
which drives its acceleration) explores poorly with noise drawn afresh every 0.05 s: the
noise averages out before it moves anything, and the credit for a move lies many steps back.
Holding each action for ``repeat`` steps (frame skip) gives the agent a period of
``repeat * dt`` while the shield, inside the wrapper, filters and certifies every env step:
the guarantee is that of the env underneath, unchanged.

One wrapper step returns the summed reward, the last step's observation, flags and info, in
which ``cost`` is the sum of the held steps' costs (what a Lagrangian penalty charges for the
decision) and ``substeps`` their infos, in order, so that ``SafetyCounters.of_step`` counts
every env step (steps, violations, interventions) and not only the last.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from fmpc_shield._validate import positive_int

__all__ = ["ActionRepeat"]


class ActionRepeat(gym.Wrapper, RecordConstructorArgs):
    """Hold each action for ``repeat`` env steps, stopping early when an episode ends.

    Args:
        env: the environment (anything below it, a shield included, sees every step).
        repeat: env steps per action, ``>= 1`` (1: every step, an identity wrapper).
    """

    def __init__(self, env: gym.Env, repeat: int) -> None:
        RecordConstructorArgs.__init__(self, repeat=repeat)
        gym.Wrapper.__init__(self, env)
        self.repeat = positive_int(repeat, "repeat")

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        total, infos = 0.0, []
        for _ in range(self.repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            infos.append(info)
            if terminated or truncated:
                break
        info = dict(infos[-1])
        # the cost convention's dtype (fmpc_shield.envs.cmdp), as the held steps report it
        info["cost"] = np.float32(sum(float(i.get("cost", 0.0)) for i in infos))
        info["substeps"] = infos
        return obs, total, terminated, truncated, info

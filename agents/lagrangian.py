"""PPO-Lagrangian on stable-baselines3: a penalised reward and a multiplier updated per rollout.

The method (``TrainConfig.cost_limit`` set; ``fmpc_shield.agents.train`` wires it up):

* PPO trains on the constrained view of the environment
  (``fmpc_shield/AckermannBarriersConstrained-v0``: a violation is a cost only), each
  training env inside SB3's ``Monitor``, which so records the unpenalised reward.
* ``LagrangianPenalty``, a ``VecEnvWrapper`` in the main process (so it works the same over
  ``DummyVecEnv`` and ``SubprocVecEnv``), hands PPO the penalised reward
  ``(r - lambda c) / (1 + lambda)`` with ``c = info["cost"]``
  (``fmpc_shield.agents.multiplier.penalised_reward``). This is the penalised-reward form of
  the Lagrangian with one critic (no separate cost critic): the value function learns the
  penalised return, and its target moves as ``lambda`` does, which the ``1 / (1 + lambda)``
  scaling keeps at the reward's size.
* ``LagrangianCallback``, a ``SafetyCallback``, updates ``lambda`` at the end of each rollout
  from the mean cost of the episodes that ended in it (``PIDLagrangian``: the PID update of
  Stooke, Achiam and Abbeel 2020, gradient ascent as its special case); the new ``lambda``
  penalises the next rollout (the one just collected was penalised with the old one). A
  rollout in which no episode ended leaves ``lambda`` as it is. It logs ``lagrangian/multiplier``,
  ``lagrangian/episode_cost`` and ``lagrangian/cost_limit`` (CSV and TensorBoard) and keeps
  ``multipliers``, one per rollout, for the learning curves.

Evaluation does not see any of this: it runs on the default environment with its own reward
(``env_spec(config, evaluation=True)``), like every other variant.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from fmpc_shield.agents.callbacks import SafetyCallback
from fmpc_shield.agents.multiplier import PIDLagrangian, penalised_reward
from fmpc_shield.errors import ArgumentTypeError

__all__ = ["LagrangianCallback", "LagrangianPenalty"]


class LagrangianPenalty(VecEnvWrapper):
    """Replace each step's reward by ``(r - lambda c) / (1 + lambda)``, ``c = info["cost"]``.

    ``lambda`` is ``controller.multiplier`` at the time of the step. ``info`` is passed on
    unchanged; ``Monitor`` inside the vectorised environment keeps recording ``r``.

    Args:
        venv: the training environments; every step's info must hold ``"cost"``.
        controller: the multiplier (``LagrangianCallback`` updates it).
    """

    def __init__(self, venv: VecEnv, controller: PIDLagrangian) -> None:
        if not isinstance(controller, PIDLagrangian):
            raise ArgumentTypeError(
                f"controller must be a PIDLagrangian, got {type(controller).__name__}"
            )
        super().__init__(venv)
        self.controller = controller

    def reset(self) -> VecEnvObs:
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        try:
            costs = [info["cost"] for info in infos]
        except KeyError:
            raise KeyError(
                "LagrangianPenalty needs info['cost'] on every step (the cost convention of "
                "fmpc_shield.envs.cmdp)"
            ) from None
        penalised = penalised_reward(rewards, costs, self.controller.multiplier)
        return obs, penalised.astype(np.float32), dones, infos


class LagrangianCallback(SafetyCallback):
    """A ``SafetyCallback`` that also updates the multiplier after each rollout.

    Args:
        penalty: the ``LagrangianPenalty`` around the training environments; its
            ``controller`` is the multiplier updated.
    """

    def __init__(
        self, penalty: LagrangianPenalty, verbose: int = 0, action_repeat: int = 1
    ) -> None:
        if not isinstance(penalty, LagrangianPenalty):
            raise ArgumentTypeError(
                f"penalty must be a LagrangianPenalty, got {type(penalty).__name__}"
            )
        super().__init__(verbose, action_repeat)
        self.penalty = penalty
        #: ``lambda`` after each rollout's update (the one the next rollout is penalised with).
        self.multipliers: list[float] = []

    @property
    def controller(self) -> PIDLagrangian:
        return self.penalty.controller

    def _on_rollout_end(self) -> None:
        super()._on_rollout_end()
        rollout = self.history[-1][1]
        controller = self.controller
        if rollout.episodes > 0:
            episode_cost = rollout.episode_cost / rollout.episodes
            controller.update(episode_cost)
            self.logger.record("lagrangian/episode_cost", episode_cost)
        self.multipliers.append(controller.multiplier)
        self.logger.record("lagrangian/multiplier", controller.multiplier)
        self.logger.record("lagrangian/cost_limit", controller.params.cost_limit)

    def state(self) -> dict[str, Any]:
        """The controller's state, JSON-ready."""
        c = self.controller
        return {"multiplier": c.multiplier, "integral": c.integral, "updates": c.updates}

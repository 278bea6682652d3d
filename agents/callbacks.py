"""stable-baselines3 callbacks: safety counters, periodic evaluation, a tqdm progress bar.

* ``SafetyCallback`` counts (``fmpc_shield.agents.counters.SafetyCounters``), per rollout and
  in total, the training steps that violated a barrier (``info["cost"] > 0``), their cost, the
  episodes that violated and their costs, the shield's interventions, backups, unsolved filter
  QPs and uncertified states (``info["shield"]``), and the episodes that ended and succeeded;
  it records the counts and their rates under ``safety/`` in SB3's logger (CSV and
  TensorBoard), with ``rollout/ep_cost_mean`` beside SB3's ``rollout/ep_rew_mean`` (the same
  window of the last 100 episodes, from ``Monitor``'s ``episode_cost``), and keeps the history
  for learning curves.
* ``EvaluationCallback`` evaluates the current policy with
  ``fmpc_shield.agents.evaluate.evaluate`` every ``eval_freq`` environment steps, on the same
  episode seeds each time, and records ``eval/`` statistics; ``evaluate_now`` runs one more
  (after training).
* ``TqdmCallback`` is a progress bar that needs only tqdm (SB3's own needs rich as well).
"""

from __future__ import annotations

from collections.abc import Mapping
from time import perf_counter
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from tqdm.auto import tqdm

from fmpc_shield._validate import positive_int
from fmpc_shield.agents.counters import SafetyCounters
from fmpc_shield.agents.evaluate import EvalResult, evaluate
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = ["EvaluationCallback", "SafetyCallback", "TqdmCallback"]


class SafetyCallback(BaseCallback):
    """Count violations, shield activity and successes during training (see module doc).

    Each rollout's ``SafetyCounters`` count its steps, and the episodes that ended in it (an
    episode that began in an earlier rollout counts as violating if any of its steps did, and
    its cost is that of all its steps). After training, ``history`` holds ``(timesteps at the
    rollout's end, its counters)`` per rollout and ``totals`` their sum
    (``totals.violation_steps`` is the cumulative training violation count, ``totals.cost``
    the cumulative training cost). Timesteps are env steps: the agent's steps times
    ``action_repeat`` (``fmpc_shield.agents.action_repeat``; the counters count every env step).
    """

    def __init__(self, verbose: int = 0, action_repeat: int = 1) -> None:
        super().__init__(verbose)
        self.action_repeat = positive_int(action_repeat, "action_repeat")
        self.history: list[tuple[int, SafetyCounters]] = []
        self.totals = SafetyCounters()
        self._rollout = SafetyCounters()
        self._episode_violated: np.ndarray = np.zeros(0, dtype=bool)
        self._episode_cost: np.ndarray = np.zeros(0)

    def _on_training_start(self) -> None:
        self._episode_violated = np.zeros(self.training_env.num_envs, dtype=bool)
        self._episode_cost = np.zeros(self.training_env.num_envs)

    def _on_rollout_start(self) -> None:
        self._rollout = SafetyCounters()

    def _on_step(self) -> bool:
        infos: list[dict[str, Any]] = self.locals["infos"]
        dones = np.asarray(self.locals["dones"], dtype=bool)
        for i, (info, done) in enumerate(zip(infos, dones, strict=True)):
            step = SafetyCounters.of_step(info)
            self._rollout += step
            self._episode_violated[i] |= step.violation_steps > 0
            self._episode_cost[i] += step.cost
            if done:  # SB3 hands over the ended episode's last info before the auto-reset
                violated, cost = bool(self._episode_violated[i]), float(self._episode_cost[i])
                self._rollout = self._rollout.end_episode(info, violated=violated, cost=cost)
                self._episode_violated[i] = False
                self._episode_cost[i] = 0.0
        return True

    def _on_rollout_end(self) -> None:
        self.totals += self._rollout
        self.history.append((self.action_repeat * int(self.model.num_timesteps), self._rollout))
        for key, value in self._rollout.summary().items():
            if value is not None:
                self.logger.record(f"safety/{key}", value)
        self.logger.record("safety/cumulative_violation_steps", self.totals.violation_steps)
        self.logger.record("safety/cumulative_cost", self.totals.cost)
        costs = [e["episode_cost"] for e in self.model.ep_info_buffer if "episode_cost" in e]
        if costs:
            # in float64: Monitor keeps the np.float32 of info["episode_cost"] as it is
            self.logger.record("rollout/ep_cost_mean", float(np.mean(costs, dtype=np.float64)))


class EvaluationCallback(BaseCallback):
    """Evaluate the policy every ``eval_freq`` environment steps (an ``EvalCallback`` analogue).

    The check runs when a rollout starts, i.e. right after each PPO update, so the policy
    evaluated at ``timesteps`` is the one trained on exactly those steps; the first check is
    at 0 steps (the initial policy). ``eval_freq = 0`` leaves only ``evaluate_now``.

    Args:
        env_id, env_kwargs, observe_correction, action_repeat: the evaluation environment
            (``evaluate``'s); env steps are the agent's steps times ``action_repeat``.
        eval_freq: environment steps between evaluations, ``>= 0``.
        n_episodes: episodes per evaluation, ``>= 1``.
        seed: episode ``k`` is reset with ``seed + k``, at every evaluation.
        deterministic: evaluate the policy's mode action.
    """

    def __init__(
        self,
        env_id: str,
        env_kwargs: Mapping[str, Any] | None,
        *,
        eval_freq: int,
        n_episodes: int,
        seed: int,
        observe_correction: bool = False,
        deterministic: bool = True,
        action_repeat: int = 1,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.action_repeat = positive_int(action_repeat, "action_repeat")
        if isinstance(eval_freq, bool) or not isinstance(eval_freq, (int, np.integer)):
            raise ArgumentTypeError(f"eval_freq must be an integer, got {eval_freq!r}")
        if eval_freq < 0:
            raise InvalidArgumentError(f"eval_freq must be >= 0, got {eval_freq}")
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs or {})
        self.eval_freq = int(eval_freq)
        self.n_episodes = positive_int(n_episodes, "n_episodes")
        self.seed = seed
        self.observe_correction = observe_correction
        self.deterministic = deterministic
        #: ``(timesteps, result)`` of every evaluation, in order.
        self.history: list[tuple[int, EvalResult]] = []
        #: Wall time spent evaluating (s), to separate it from training throughput.
        self.eval_wall_s = 0.0
        self._next_eval = 0

    def _on_step(self) -> bool:
        return True

    @property
    def env_steps(self) -> int:
        """The env steps trained so far: the model's steps times ``action_repeat``."""
        return self.action_repeat * int(self.model.num_timesteps)

    def _on_rollout_start(self) -> None:
        steps = self.env_steps
        if self.eval_freq > 0 and steps >= self._next_eval:
            self.evaluate_now()
            self._next_eval = (steps // self.eval_freq + 1) * self.eval_freq

    def evaluate_now(self) -> EvalResult:
        """Evaluate the current policy at the model's current step count and record it."""
        steps = self.env_steps
        if self.history and self.history[-1][0] == steps:
            return self.history[-1][1]
        start = perf_counter()
        result = evaluate(
            self.model,
            self.env_id,
            self.n_episodes,
            self.seed,
            self.env_kwargs,
            observe_correction=self.observe_correction,
            deterministic=self.deterministic,
            action_repeat=self.action_repeat,
        )
        self.eval_wall_s += perf_counter() - start
        self.history.append((steps, result))
        self.logger.record("eval/timesteps", steps)
        for key, value in result.summary().items():
            if key not in ("episodes", "seed"):
                self.logger.record(f"eval/{key}", value)
        return result


class TqdmCallback(BaseCallback):
    """A tqdm progress bar over environment steps (written to stderr)."""

    def __init__(self, description: str | None = None) -> None:
        super().__init__(0)
        self.description = description
        self._bar: Any = None

    def _on_training_start(self) -> None:
        total = int(self.locals["total_timesteps"]) - int(self.model.num_timesteps)
        self._bar = tqdm(total=total, desc=self.description, unit="step", dynamic_ncols=True)

    def _on_step(self) -> bool:
        if self._bar is not None:
            self._bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.refresh()
            self._bar.close()
            self._bar = None

"""What a training run produced and measured: ``TrainResult`` and its ``LearningCurves``
(``fmpc_shield.agents.train`` writes them to ``result.json``; ``load_result`` reads them)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from itertools import accumulate
from typing import Any

from fmpc_shield.agents.config import TrainConfig
from fmpc_shield.agents.counters import COUNTER_FIELDS, SafetyCounters
from fmpc_shield.agents.evaluate import EvalResult

__all__ = ["LearningCurves", "TrainResult"]


@dataclass(frozen=True)
class LearningCurves:
    """Evaluation and training-safety curves against environment steps.

    Attributes:
        eval_timesteps: the step count of each evaluation.
        evals: each evaluation's ``EvalResult.summary()`` (without ``seed``).
        rollout_timesteps: the step count at the end of each PPO rollout.
        rollouts: each rollout's ``SafetyCounters``.
        multipliers: PPO-Lagrangian's ``lambda`` after each rollout's update (empty for PPO).
    """

    eval_timesteps: tuple[int, ...]
    evals: tuple[Mapping[str, Any], ...]
    rollout_timesteps: tuple[int, ...]
    rollouts: tuple[SafetyCounters, ...]
    multipliers: tuple[float, ...] = ()

    @classmethod
    def from_history(
        cls,
        evals: list[tuple[int, EvalResult]],
        rollouts: list[tuple[int, SafetyCounters]],
        multipliers: list[float] | tuple[float, ...] = (),
    ) -> LearningCurves:
        """From the callbacks' ``history`` lists (and ``LagrangianCallback.multipliers``)."""
        return cls(
            eval_timesteps=tuple(t for t, _ in evals),
            evals=tuple({k: v for k, v in r.summary().items() if k != "seed"} for _, r in evals),
            rollout_timesteps=tuple(t for t, _ in rollouts),
            rollouts=tuple(c for _, c in rollouts),
            multipliers=tuple(float(m) for m in multipliers),
        )

    def eval_curve(self, key: str) -> tuple[Any, ...]:
        """One ``EvalResult.summary()`` entry (``return_mean``, ``success_rate``, ...) of each
        evaluation."""
        return tuple(e[key] for e in self.evals)

    def rollout_curve(self, key: str) -> tuple[int | float, ...]:
        """One counter (a ``COUNTER_FIELDS`` name) of each rollout."""
        return tuple(getattr(c, key) for c in self.rollouts)

    @property
    def cumulative_violation_steps(self) -> tuple[int, ...]:
        """Violating training steps up to the end of each rollout."""
        return tuple(accumulate(self.rollout_curve("violation_steps")))

    @property
    def cumulative_cost(self) -> tuple[float, ...]:
        """Training cost (``info["cost"]`` summed) up to the end of each rollout."""
        return tuple(accumulate(float(c) for c in self.rollout_curve("cost")))

    def to_dict(self) -> dict[str, list[Any]]:
        """Flat columns: ``eval_timesteps``, ``eval_<summary key>``, ``rollout_timesteps``,
        ``rollout_<counter>``, ``rollout_multiplier``, ``cumulative_violation_steps`` and
        ``cumulative_cost``."""
        keys = list(dict.fromkeys(k for e in self.evals for k in e))
        return {
            "eval_timesteps": list(self.eval_timesteps),
            **{f"eval_{key}": list(self.eval_curve(key)) for key in keys},
            "rollout_timesteps": list(self.rollout_timesteps),
            **{f"rollout_{name}": list(self.rollout_curve(name)) for name in COUNTER_FIELDS},
            "rollout_multiplier": list(self.multipliers),
            "cumulative_violation_steps": list(self.cumulative_violation_steps),
            "cumulative_cost": list(self.cumulative_cost),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> LearningCurves:
        """Inverse of ``to_dict`` (a column an older file lacks reads as absent, or 0)."""
        evals = [key for key in data if key.startswith("eval_") and key != "eval_timesteps"]
        counters = [name for name in COUNTER_FIELDS if f"rollout_{name}" in data]
        return cls(
            eval_timesteps=tuple(data["eval_timesteps"]),
            evals=tuple(
                {key[len("eval_") :]: data[key][k] for key in evals}
                for k in range(len(data["eval_timesteps"]))
            ),
            rollout_timesteps=tuple(data["rollout_timesteps"]),
            rollouts=tuple(
                SafetyCounters.from_dict({name: data[f"rollout_{name}"][k] for name in counters})
                for k in range(len(data["rollout_timesteps"]))
            ),
            multipliers=tuple(data.get("rollout_multiplier", ())),
        )


@dataclass(frozen=True)
class TrainResult:
    """What ``train`` produced and measured.

    Attributes:
        config: the run's configuration.
        model_path, config_path, result_path: the files written (``model.zip``,
            ``config.json``, ``result.json``).
        timesteps: environment steps taken (``config.effective_timesteps``).
        wall_s: wall time of the whole run (set-up, training, evaluations, saving).
        eval_wall_s: of which evaluating.
        env_steps_per_s: training throughput, ``timesteps`` over the time in
            ``PPO.learn`` less the evaluations inside it (rollouts and updates).
        training: the safety counters of all training steps (``training.violation_steps``:
            violating training steps; ``result.json`` holds them as ``train_<counter>``).
        final_eval: the evaluation after training.
        curves: the learning curves.
    """

    config: TrainConfig
    model_path: str
    config_path: str
    result_path: str
    timesteps: int
    wall_s: float
    eval_wall_s: float
    env_steps_per_s: float
    training: SafetyCounters
    final_eval: EvalResult
    curves: LearningCurves

    def to_dict(self) -> dict[str, Any]:
        nested = ("config", "training", "final_eval", "curves")
        data: dict[str, Any] = {
            name: getattr(self, name) for name in self.__dataclass_fields__ if name not in nested
        }
        data.update({f"train_{k}": v for k, v in self.training.to_dict().items()})
        data["config"] = self.config.to_dict()
        data["final_eval"] = self.final_eval.to_dict()
        data["curves"] = self.curves.to_dict()
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainResult:
        """Inverse of ``to_dict``."""
        nested = ("config", "training", "final_eval", "curves")
        return cls(
            config=TrainConfig.from_dict(data["config"]),
            training=SafetyCounters.from_dict(
                {k[len("train_") :]: v for k, v in data.items() if k.startswith("train_")}
            ),
            final_eval=EvalResult.from_dict(data["final_eval"]),
            curves=LearningCurves.from_dict(data["curves"]),
            **{name: data[name] for name in cls.__dataclass_fields__ if name not in nested},
        )

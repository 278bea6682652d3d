"""PPO agents with and without the FMPC-CBF shield (stable-baselines3).

``TrainConfig`` describes a run, ``train`` runs it (``TrainResult``), ``load`` reads the saved
model back and ``load_result`` its ``TrainResult``, and ``evaluate`` scores any policy on
fixed episode seeds (``EvalResult``); ``RandomPolicy`` is the uniform reference. See
``scripts/train_ppo.py`` and ``scripts/compare_shield.py`` for the command lines.
"""

from agents.callbacks import EvaluationCallback, RolloutSafety, SafetyCallback, TqdmCallback
from agents.config import SHIELDS, VEC_ENVS, TrainConfig
from agents.evaluate import CorrectionObservation, EvalResult, RandomPolicy, evaluate, make_env
from agents.train import LearningCurves, TrainResult, env_spec, load, load_result, train

__all__ = [
    "SHIELDS",
    "VEC_ENVS",
    "CorrectionObservation",
    "EvalResult",
    "EvaluationCallback",
    "LearningCurves",
    "RandomPolicy",
    "RolloutSafety",
    "SafetyCallback",
    "TqdmCallback",
    "TrainConfig",
    "TrainResult",
    "env_spec",
    "evaluate",
    "load",
    "load_result",
    "make_env",
    "train",
]

"""PPO agents with and without the FMPC-CBF shield (stable-baselines3; the ``rl`` extra).

``TrainConfig`` describes a run, ``train`` runs it (``TrainResult``), ``load`` reads the saved
model back and ``load_result`` its ``TrainResult``, and ``evaluate`` scores any policy on
fixed episode seeds (``EvalResult``); ``RandomPolicy`` is the uniform reference.
``SafetyCounters`` is what every part counts. PPO-Lagrangian (``TrainConfig.cost_limit``)
trains on the constrained view of the environment (``fmpc_shield.envs.cmdp``) with the PID
multiplier of ``fmpc_shield.agents.multiplier`` (``fmpc_shield.agents.lagrangian``).
Sweeps (``fmpc_shield.agents.sweep``) and comparisons (``fmpc_shield.agents.compare``) run
training runs through one runner (``fmpc_shield.agents.runner``: local processes, or Ray with
the ``cluster`` extra). See
``scripts/train_ppo.py``, ``scripts/compare_shield.py`` and ``scripts/sweep.py`` for the
command lines.
"""

if __name__ != "fmpc_shield.agents":  # the repository folder imported under its bare name
    raise ImportError(
        "this folder installs as fmpc_shield.agents; import fmpc_shield.agents (a bare "
        "`import agents` from the repository root would load a second copy of every class)"
    )

from fmpc_shield.agents.extras import RL_MODULES, missing_extra

try:
    from fmpc_shield.agents.action_repeat import ActionRepeat
    from fmpc_shield.agents.callbacks import EvaluationCallback, SafetyCallback, TqdmCallback
    from fmpc_shield.agents.config import SHIELDS, VEC_ENVS, TrainConfig
    from fmpc_shield.agents.counters import COUNTER_FIELDS, SafetyCounters
    from fmpc_shield.agents.evaluate import (
        CorrectionObservation,
        EvalResult,
        RandomPolicy,
        evaluate,
        make_env,
    )
    from fmpc_shield.agents.lagrangian import LagrangianCallback, LagrangianPenalty
    from fmpc_shield.agents.multiplier import LagrangianParams, PIDLagrangian
    from fmpc_shield.agents.run_dir import RunExistsError
    from fmpc_shield.agents.train import env_spec, evaluate_variant, load, load_result, train
    from fmpc_shield.agents.train_result import LearningCurves, TrainResult
except ImportError as exc:  # name the extra that installs what is missing
    _missing = (exc.name or "").split(".")[0]
    if _missing not in RL_MODULES:
        raise
    raise missing_extra(_missing, "rl", "fmpc_shield.agents") from exc

__all__ = [
    "COUNTER_FIELDS",
    "SHIELDS",
    "VEC_ENVS",
    "ActionRepeat",
    "CorrectionObservation",
    "EvalResult",
    "EvaluationCallback",
    "LagrangianCallback",
    "LagrangianParams",
    "LagrangianPenalty",
    "LearningCurves",
    "PIDLagrangian",
    "RandomPolicy",
    "RunExistsError",
    "SafetyCallback",
    "SafetyCounters",
    "TqdmCallback",
    "TrainConfig",
    "TrainResult",
    "env_spec",
    "evaluate",
    "evaluate_variant",
    "load",
    "load_result",
    "make_env",
    "train",
]

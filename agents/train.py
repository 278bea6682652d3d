"""Train PPO (stable-baselines3, MLP policy, CPU) with or without the FMPC-CBF shield, or
PPO-Lagrangian.

``train(config)`` builds the training environments from the *registered* ids
(``fmpc_shield/AckermannBarriers-v0`` unshielded, ``fmpc_shield/AckermannBarriersShielded-v0``
shielded; their ``...Constrained...`` views for PPO-Lagrangian) through
``fmpc_shield.agents.evaluate.make_env``, so SB3's ``Monitor`` sits *outside* the shield and
records the reward the agent is trained on (the shield's correction penalty included);
``make_vec_env(wrapper_class=FMPCShield)`` would put the shield outside ``Monitor`` and hide
that penalty from its statistics. ``Monitor`` also records each episode's cost
(``info_keywords=("episode_cost",)``). With ``config.action_repeat > 1`` each action is held
for that many env steps (``fmpc_shield.agents.action_repeat``, outermost in ``make_env``):
``Monitor`` sees the agent's steps, the safety counters every env step, and every step count
(budget, evaluation schedule, curves) is in env steps. For PPO-Lagrangian
(``config.cost_limit`` set) the Lagrangian penalty wraps the vectorised environments, outside
``Monitor`` (``fmpc_shield.agents.lagrangian``).

Evaluation (``fmpc_shield.agents.callbacks.EvaluationCallback``) uses the same variant (same filter,
gatekeeper and observation) with the deterministic policy, on fixed episode seeds, and
*without* the correction penalty: the penalty shapes training, and leaving it out makes
evaluation returns comparable across variants.

Output directory ``config.out``:

| file          | content                                                          |
|---------------|------------------------------------------------------------------|
| `model.zip`   | the trained PPO model (``load(out)`` reads it)                   |
| `config.json` | the ``TrainConfig`` (``TrainConfig.from_json`` reads it)         |
| `result.json` | ``TrainResult.to_dict()``: timings, safety totals, curves, eval  |
| `progress.csv`| SB3's logger: ``rollout/``, ``train/``, ``safety/``, ``eval/``   |
| `monitor/`    | SB3 ``Monitor`` episode logs, one file per training environment   |
| `events.out.tfevents.*` | the same scalars for TensorBoard (``tensorboard --logdir``) |

A directory that already holds a run is refused unless ``overwrite=True``, which removes that
run's files first (``fmpc_shield.agents.run_dir``): two runs never share a TensorBoard log.
"""

from __future__ import annotations

import json
from pathlib import Path
from time import perf_counter
from typing import Any

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from fmpc_shield.agents.callbacks import EvaluationCallback, SafetyCallback, TqdmCallback
from fmpc_shield.agents.config import TrainConfig
from fmpc_shield.agents.evaluate import EvalResult, Policy, evaluate, make_env
from fmpc_shield.agents.lagrangian import LagrangianCallback, LagrangianPenalty
from fmpc_shield.agents.multiplier import PIDLagrangian
from fmpc_shield.agents.run_dir import prepare_run_dir
from fmpc_shield.agents.train_result import LearningCurves, TrainResult
from fmpc_shield.errors import ArgumentTypeError
from fmpc_shield.registration import (
    CONSTRAINED_ENV_ID,
    CONSTRAINED_SHIELDED_ENV_ID,
    ENV_ID,
    QUADROTOR_CONSTRAINED_ENV_ID,
    QUADROTOR_CONSTRAINED_SHIELDED_ENV_ID,
    QUADROTOR_ENV_ID,
    QUADROTOR_SHIELDED_ENV_ID,
    SHIELDED_ENV_ID,
)

__all__ = [
    "env_spec",
    "evaluate_variant",
    "load",
    "load_result",
    "train",
]

#: Each platform's ids: (bare, shielded, constrained, constrained and shielded).
_IDS = {
    "car": (ENV_ID, SHIELDED_ENV_ID, CONSTRAINED_ENV_ID, CONSTRAINED_SHIELDED_ENV_ID),
    "quadrotor": (
        QUADROTOR_ENV_ID,
        QUADROTOR_SHIELDED_ENV_ID,
        QUADROTOR_CONSTRAINED_ENV_ID,
        QUADROTOR_CONSTRAINED_SHIELDED_ENV_ID,
    ),
}


def env_spec(config: TrainConfig, *, evaluation: bool = False) -> tuple[str, dict[str, Any]]:
    """The registered id and ``gymnasium.make`` keyword arguments of ``config``'s variant.

    PPO-Lagrangian trains on the constrained view. ``evaluation=True`` drops the correction
    penalty and the constrained view: every variant is evaluated on the default environment
    with its default reward (see module doc).
    """
    if not isinstance(config, TrainConfig):
        raise ArgumentTypeError(f"config must be a TrainConfig, got {type(config).__name__}")
    env_config = dict(config.env_config) or None
    constrained = config.lagrangian and not evaluation
    bare, shielded, bare_constrained, shielded_constrained = _IDS[config.platform]
    if not config.shielded:
        return (bare_constrained if constrained else bare), {"config": env_config}
    kwargs: dict[str, Any] = {
        "config": env_config,
        "filter": config.shield,
        "certify": config.certify,
        "correction_penalty": 0.0 if evaluation else config.correction_penalty,
    }
    kwargs.update(config.shield_options)
    if config.shield == "fmpc_cbf":
        kwargs["weights"] = config.filter_weights
    return (shielded_constrained if constrained else shielded), kwargs


def evaluate_variant(
    model: Policy, config: TrainConfig, episodes: int, seed: int, *, deterministic: bool = True
) -> EvalResult:
    """``model`` evaluated the way ``config``'s variant is: on ``env_spec(config,
    evaluation=True)``, observing the shield's corrections and holding each action as it was
    trained to (``fmpc_shield.agents.evaluate.evaluate`` with ``config``'s settings)."""
    env_id, env_kwargs = env_spec(config, evaluation=True)
    return evaluate(
        model, env_id, episodes, seed, env_kwargs,
        observe_correction=config.observe_correction, deterministic=deterministic,
        action_repeat=config.action_repeat,
    )  # fmt: skip


def _logger_formats(verbose: bool) -> list[str]:
    return ["csv", "tensorboard", "stdout"] if verbose else ["csv", "tensorboard"]


def train(config: TrainConfig, *, overwrite: bool = False) -> TrainResult:
    """Train PPO on ``config``'s variant; save model, config and result in ``config.out``.

    Reproducible from ``config.seed``: it seeds Python, numpy and torch
    (``set_random_seed``), the action spaces, and training environment ``i`` with
    ``seed + i`` at its first reset; evaluations use the fixed seeds of ``config.eval_seed``.
    With ``torch_threads = 1`` on CPU two runs of one config give the same model.

    Raises:
        RunExistsError: ``config.out`` holds a training run and ``overwrite`` is False;
            ``overwrite=True`` removes that run's files first.
    """
    if not isinstance(config, TrainConfig):
        raise ArgumentTypeError(f"config must be a TrainConfig, got {type(config).__name__}")
    if not isinstance(overwrite, bool):
        raise ArgumentTypeError(f"overwrite must be a bool, got {overwrite!r}")
    start = perf_counter()
    out = prepare_run_dir(config.out, overwrite=overwrite)
    config_path = config.to_json(out / "config.json")
    torch.set_num_threads(config.torch_threads)
    set_random_seed(config.seed)

    env_id, env_kwargs = env_spec(config)
    vec_env = make_vec_env(
        make_env,
        n_envs=config.n_envs,
        seed=config.seed,
        monitor_dir=str(out / "monitor"),
        monitor_kwargs={"info_keywords": ("episode_cost",)},
        env_kwargs={
            "env_id": env_id,
            "env_kwargs": env_kwargs,
            "observe_correction": config.observe_correction,
            "action_repeat": config.action_repeat,
        },
        vec_env_cls=SubprocVecEnv if config.vec_env == "subproc" else DummyVecEnv,
        vec_env_kwargs={"start_method": "forkserver"} if config.vec_env == "subproc" else None,
    )
    repeat = config.action_repeat
    safety = SafetyCallback(action_repeat=repeat)
    multipliers: list[float] = []  # PPO-Lagrangian's, filled by its callback
    if config.lagrangian:
        vec_env = LagrangianPenalty(vec_env, PIDLagrangian(config.lagrangian_params()))
        lagrangian = LagrangianCallback(vec_env, action_repeat=repeat)
        safety, multipliers = lagrangian, lagrangian.multipliers
    try:
        model = PPO(
            "MlpPolicy",
            vec_env,
            **config.ppo_arguments(),
            policy_kwargs={"net_arch": list(config.net_arch), "log_std_init": config.log_std_init},
            seed=config.seed,
            device="cpu",
            verbose=0,
        )
        model.set_logger(configure(str(out), _logger_formats(config.verbose)))

        eval_id, eval_kwargs = env_spec(config, evaluation=True)
        evaluation = EvaluationCallback(
            eval_id,
            eval_kwargs,
            eval_freq=config.eval_freq,
            n_episodes=config.n_eval_episodes,
            seed=config.eval_seed,
            observe_correction=config.observe_correction,
            action_repeat=repeat,
        )
        callbacks: list[BaseCallback] = [safety, evaluation]
        if config.progress_bar:
            name = f"PPO-Lagrangian d={config.cost_limit:g}" if config.lagrangian else "PPO"
            callbacks.append(TqdmCallback(description=f"{name} {config.shield} seed {config.seed}"))

        learn_start = perf_counter()
        decisions = -(-config.total_timesteps // repeat)  # the agent's steps
        model.learn(total_timesteps=decisions, callback=CallbackList(callbacks))
        learn_s = perf_counter() - learn_start
        eval_in_learn_s = evaluation.eval_wall_s
        final_eval = evaluation.evaluate_now()
        model.logger.dump(step=model.num_timesteps)
        model_path = out / "model.zip"
        model.save(model_path)
        timesteps = repeat * int(model.num_timesteps)
    finally:
        vec_env.close()

    result_path = out / "result.json"
    result = TrainResult(
        config=config,
        model_path=str(model_path),
        config_path=str(config_path),
        result_path=str(result_path),
        timesteps=timesteps,
        wall_s=perf_counter() - start,
        eval_wall_s=evaluation.eval_wall_s,
        env_steps_per_s=timesteps / max(learn_s - eval_in_learn_s, 1e-9),
        training=safety.totals,
        final_eval=final_eval,
        curves=LearningCurves.from_history(evaluation.history, safety.history, multipliers),
    )
    result_path.write_text(json.dumps(result.to_dict(), indent=2) + "\n")
    return result


def _run_file(path: str | Path, name: str, what: str) -> Path:
    """``path`` itself, or ``path / name`` when ``path`` is a training output directory."""
    path = Path(path)
    if path.is_dir():
        path = path / name
    if not path.is_file():
        raise FileNotFoundError(f"path must be a training output directory or {what}: {path}")
    return path


def load_result(path: str | Path) -> TrainResult:
    """The ``TrainResult`` a finished run saved: ``path`` is its output directory or
    ``result.json``."""
    path = _run_file(path, "result.json", "result.json")
    return TrainResult.from_dict(json.loads(path.read_text()))


def load(path: str | Path) -> PPO:
    """Load a model saved by ``train``: ``path`` is its output directory or ``model.zip``."""
    return PPO.load(_run_file(path, "model.zip", "a model .zip"), device="cpu")

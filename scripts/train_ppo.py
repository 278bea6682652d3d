"""Train one PPO agent on the Ackermann barrier task, with or without the shield.

Example::

    .venv/bin/python scripts/train_ppo.py --shield fmpc_cbf --timesteps 200000 --seed 0 \\
        --n-envs 1 --out runs/ppo_fmpc

Writes ``model.zip``, ``config.json``, ``result.json``, ``progress.csv`` and ``monitor/`` in
``--out`` (see ``agents.train``) and prints a one-line JSON summary.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.config import SHIELDS, VEC_ENVS, TrainConfig
from agents.train import train
from fmpc_shield.mpc import FILTER_WEIGHTS


def build_parser() -> argparse.ArgumentParser:
    defaults = TrainConfig()
    p = argparse.ArgumentParser(
        description="Train PPO (stable-baselines3) with or without the FMPC-CBF safety shield.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--shield", choices=SHIELDS, default=defaults.shield, help="shield variant")
    p.add_argument("--timesteps", type=int, default=defaults.total_timesteps, help="env steps")
    p.add_argument("--seed", type=int, default=defaults.seed, help="training seed")
    p.add_argument("--n-envs", type=int, default=defaults.n_envs, help="parallel envs")
    p.add_argument("--vec-env", choices=VEC_ENVS, default=defaults.vec_env, help="VecEnv kind")
    p.add_argument("--out", type=str, default=defaults.out, help="output directory")
    p.add_argument(
        "--no-certify",
        action="store_true",
        help="run the filter without the backup-circle gatekeeper",
    )
    p.add_argument(
        "--correction-penalty",
        type=float,
        default=defaults.correction_penalty,
        help="training reward penalty per unit of shield correction",
    )
    p.add_argument(
        "--filter-weights",
        choices=tuple(FILTER_WEIGHTS),
        default=defaults.filter_weights,
        help="FMPC-CBF objective weights (fmpc_shield.mpc.FILTER_WEIGHTS): minimal intervention "
        "or the paper's eta and eps",
    )
    p.add_argument(
        "--observe-correction",
        action="store_true",
        help="append the shield's last action correction to the observation",
    )
    p.add_argument("--n-steps", type=int, default=defaults.n_steps, help="PPO rollout length")
    p.add_argument("--batch-size", type=int, default=defaults.batch_size, help="PPO minibatch")
    p.add_argument("--n-epochs", type=int, default=defaults.n_epochs, help="PPO epochs")
    p.add_argument("--learning-rate", type=float, default=defaults.learning_rate)
    p.add_argument("--gamma", type=float, default=defaults.gamma)
    p.add_argument("--ent-coef", type=float, default=defaults.ent_coef)
    p.add_argument("--eval-freq", type=int, default=defaults.eval_freq, help="0: only at end")
    p.add_argument("--eval-episodes", type=int, default=defaults.n_eval_episodes)
    p.add_argument("--eval-seed", type=int, default=defaults.eval_seed)
    p.add_argument(
        "--env-config",
        type=str,
        default=None,
        help="JSON object (or path to a JSON file) for the environment's config",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--verbose", action="store_true", help="print SB3's log table")
    return p


def parse_env_config(text: str | None) -> dict:
    """``--env-config``: inline JSON or a path to a JSON file."""
    if text is None:
        return {}
    path = Path(text)
    data = json.loads(path.read_text()) if path.is_file() else json.loads(text)
    if not isinstance(data, dict):
        raise ValueError(f"--env-config must be a JSON object, got {type(data).__name__}")
    return data


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config = TrainConfig(
        shield=args.shield,
        certify=not args.no_certify,
        correction_penalty=args.correction_penalty,
        observe_correction=args.observe_correction,
        filter_weights=args.filter_weights,
        env_config=parse_env_config(args.env_config),
        total_timesteps=args.timesteps,
        seed=args.seed,
        n_envs=args.n_envs,
        vec_env=args.vec_env,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        learning_rate=args.learning_rate,
        gamma=args.gamma,
        ent_coef=args.ent_coef,
        eval_freq=args.eval_freq,
        n_eval_episodes=args.eval_episodes,
        eval_seed=args.eval_seed,
        out=args.out,
        progress_bar=not args.no_progress,
        verbose=args.verbose,
    )
    result = train(config)
    summary = {
        "out": config.out,
        "shield": config.shield,
        "timesteps": result.timesteps,
        "wall_s": round(result.wall_s, 2),
        "env_steps_per_s": round(result.env_steps_per_s, 1),
        "train_violation_steps": result.train_violation_steps,
        "eval": result.final_eval.summary(),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())

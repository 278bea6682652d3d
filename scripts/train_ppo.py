"""Train one PPO agent on the Ackermann barrier task: with or without the shield, or
PPO-Lagrangian on the constrained view.

Examples::

    .venv/bin/python scripts/train_ppo.py --shield fmpc_cbf --timesteps 200000 --seed 0 \\
        --n-envs 1 --out runs/ppo_fmpc
    .venv/bin/python scripts/train_ppo.py --shield off --cost-limit 0 --timesteps 200000 \\
        --out runs/ppo_lagrangian

Writes ``model.zip``, ``config.json``, ``result.json``, ``progress.csv``, ``monitor/`` and
TensorBoard's event file in ``--out`` (see ``fmpc_shield.agents.train``), then
``learning_curves.png`` (evaluation return and success rate, cumulative training cost, and
the Lagrange multiplier with ``--cost-limit``), and prints a one-line JSON summary. An
``--out`` that already holds a run is refused (exit status 2) unless ``--overwrite``, which
replaces that run's files.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

from cli_checks import output_dir

from fmpc_shield.agents.cli import (
    add_env_config_argument,
    add_eval_arguments,
    add_lagrangian_arguments,
    add_ppo_arguments,
    add_shield_arguments,
    add_shield_choice,
    check_envs,
    config_fields,
)
from fmpc_shield.agents.config import PLATFORMS, VEC_ENVS, TrainConfig
from fmpc_shield.agents.figures import plot_learning_curves
from fmpc_shield.agents.run_dir import run_files
from fmpc_shield.agents.train import train
from fmpc_shield.agents.variants import variant_label, variant_of


def build_parser() -> argparse.ArgumentParser:
    defaults = TrainConfig()
    p = argparse.ArgumentParser(
        description="Train PPO (stable-baselines3) with or without the FMPC-CBF safety shield, "
        "or PPO-Lagrangian (--cost-limit).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_shield_choice(p)
    p.add_argument(
        "--platform", "--env", choices=PLATFORMS, default=defaults.platform, help="the env"
    )
    p.add_argument("--timesteps", type=int, default=defaults.total_timesteps, help="env steps")
    p.add_argument("--seed", type=int, default=defaults.seed, help="training seed")
    p.add_argument("--n-envs", type=int, default=defaults.n_envs, help="parallel envs")
    p.add_argument("--vec-env", choices=VEC_ENVS, default=defaults.vec_env, help="VecEnv kind")
    p.add_argument("--out", type=output_dir, default=defaults.out, help="output directory")
    p.add_argument(
        "--overwrite", action="store_true", help="replace the run --out holds (else refused)"
    )
    add_env_config_argument(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--verbose", action="store_true", help="print SB3's log table")
    add_shield_arguments(p)
    add_lagrangian_arguments(
        p,
        cost_limit=None,
        cost_limit_help="train PPO-Lagrangian on the constrained view (a violation is a cost, "
        "not the end of the episode) with this limit on the mean episode cost; none: PPO on "
        "the reward",
    )
    add_ppo_arguments(p)
    add_eval_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = TrainConfig(
            platform=args.platform,
            shield=args.shield,
            total_timesteps=args.timesteps,
            seed=args.seed,
            n_envs=args.n_envs,
            vec_env=args.vec_env,
            out=args.out,
            progress_bar=not args.no_progress,
            verbose=args.verbose,
            cost_limit=args.cost_limit,
            **config_fields(args),
        )
        check_envs([config])  # what the environment refuses, before training starts
    except (TypeError, ValueError) as exc:
        parser.error(str(exc))
    existing = run_files(config.out)
    if existing and not args.overwrite:
        names = ", ".join(p.name for p in existing)
        parser.error(
            f"--out {config.out} already holds a training run ({names}); choose another --out "
            "or pass --overwrite to replace it"
        )
    result = train(config, overwrite=args.overwrite)
    curves = plot_learning_curves(
        [result],
        Path(config.out) / "learning_curves.png",
        title=f"{variant_label(variant_of(config))}, seed {config.seed}",
    )
    summary = {
        "out": config.out,
        "shield": config.shield,
        "cost_limit": config.cost_limit,
        "timesteps": result.timesteps,
        "wall_s": round(result.wall_s, 2),
        "env_steps_per_s": round(result.env_steps_per_s, 1),
        "train_violation_steps": result.training.violation_steps,
        "train_cost": result.training.cost,
        "final_multiplier": result.curves.multipliers[-1] if result.curves.multipliers else None,
        "learning_curves": str(curves),
        "eval": result.final_eval.summary(),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Compare PPO without a shield, with the FMPC-CBF shield, with the ECBF shield, and
PPO-Lagrangian (the constrained-RL baseline).

Every variant trains for the same number of environment steps on the same seeds, and every
final evaluation uses the same episodes (seeds ``eval_seed, ..., eval_seed + episodes - 1``)
of the default environment, scored by the same metric (return under the default reward;
success = the goal reached with no violation). PPO-Lagrangian trains on the constrained view
(``fmpc_shield/AckermannBarriersConstrained-v0``: a violation is a cost, ``info["cost"]``,
neither the end of the episode nor a reward penalty), the others on the default environment.
A uniformly random policy on the unshielded environment, on the same episodes, is the
reference row ``random``. Example::

    .venv/bin/python scripts/compare_shield.py --timesteps 100000 --seeds 2 --jobs 2 \
        --variants off,fmpc_cbf,lagrangian_0,lagrangian_5 --out runs/compare

Variants (``fmpc_shield.agents.variants``): ``off``, ``fmpc_cbf``, ``ecbf``, and
``lagrangian_<d>`` for PPO-Lagrangian with cost limit ``d`` on the mean episode cost (several
limits are several variants); ``lagrangian`` alone takes ``--cost-limit``.

Budget (measured here, 2-core machine, two runs at a time, PPO defaults): about 770 env
steps/s unshielded, 120-170 with either shield (a shielded step is 3-7 ms of filter, QP and
certificate); each evaluation adds ``eval_episodes`` episodes of up to 500 steps at the same
per-step cost. 120k steps x 3 seeds x 3 variants take about 50 minutes with ``--jobs 2``.

Writes in ``--out``:

* ``summary.json``: ``{"settings": {...}, "variants": {name: {...}}}``; each variant has
  ``label``, ``seeds``, ``timesteps`` (per seed), ``train_violation_steps`` and
  ``train_cost`` (``total`` and ``per_seed``), ``eval`` (``return_mean``, ``return_std``,
  ``success_rate``, ``violation_rate``, ``episode_cost_mean``, ``interventions_per_episode``,
  ... pooled over all seeds' episodes, and per-seed lists), ``cost_limit`` and ``lagrangian``
  (the multiplier's parameters; None for PPO), ``final_multiplier_per_seed``, ``wall_s``,
  ``env_steps_per_s`` (mean over seeds) and ``runs`` (the run directories, each with
  ``model.zip`` and ``result.json``).
* ``learning_curves.png``: eval return, eval success rate, cumulative training cost (and the
  Lagrange multiplier) against environment steps; line = mean over seeds, band = min..max.
* ``table.md``: the summary as a Markdown table.
* ``<variant>/seed_<s>/``: each run's output (``fmpc_shield.agents.train``).

An ``--out`` that already holds runs is refused unless ``--resume``, which reads back the runs
that finished with the same config (their ``result.json``) and trains only the others (a
run's leftovers from an interrupted attempt are replaced), so an interrupted comparison, or
one given more seeds, loses nothing (a finished run of a different config there is an error);
``settings.resumed_runs`` counts them and ``settings.total_wall_s`` is this invocation's time
(each variant's ``wall_s`` still sums its runs' own). The runs go through the sweeps' runner
(``fmpc_shield.agents.compare``, ``fmpc_shield.agents.runner``): one after another, or in
``--jobs`` worker processes; no Ray. A run that raises leaves ``error.json`` in its directory
and the script stops with their list after the others finished.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from time import perf_counter
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

from cli_checks import output_dir, positive_int

from fmpc_shield.agents.cli import (
    add_env_config_argument,
    add_eval_arguments,
    add_lagrangian_arguments,
    add_ppo_arguments,
    add_shield_arguments,
    check_envs,
    config_fields,
)
from fmpc_shield.agents.compare import random_reference, run_comparison, summarise, write_table
from fmpc_shield.agents.config import PLATFORMS, SHIELDS, TrainConfig
from fmpc_shield.agents.figures import plot_learning_curves
from fmpc_shield.agents.run_dir import run_files
from fmpc_shield.agents.runner import LocalExecutor
from fmpc_shield.agents.variants import LAGRANGIAN, parse_variants, variant_fields

#: The variants compared unless ``--variants`` says otherwise.
DEFAULT_VARIANTS = (*SHIELDS, LAGRANGIAN)


def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    p = argparse.ArgumentParser(
        description="Train PPO with and without the shield on an equal budget over several "
        "seeds; write summary.json, learning_curves.png and table.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--timesteps", type=int, default=d.total_timesteps, help="env steps per run")
    p.add_argument(
        "--seeds", type=positive_int, default=3, help="number of seeds (first-seed, ...)"
    )
    p.add_argument("--first-seed", type=int, default=0, help="seed of the first run")
    p.add_argument("--out", type=output_dir, required=True, help="output directory")
    p.add_argument(
        "--variants",
        type=str,
        default=",".join(DEFAULT_VARIANTS),
        help="comma-separated: off (PPO, no shield), fmpc_cbf (PPO behind the FMPC-CBF shield), "
        "ecbf (PPO behind the ECBF shield), lagrangian_<d> (PPO-Lagrangian, cost limit d, e.g. "
        "lagrangian_0,lagrangian_5), lagrangian (cost limit --cost-limit)",
    )
    p.add_argument("--platform", "--env", choices=PLATFORMS, default=d.platform, help="the env")
    p.add_argument("--n-envs", type=int, default=d.n_envs, help="training envs per run")
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        help="runs in parallel processes (the machine has 2 cores: use at most 2 with n-envs 1)",
    )
    add_env_config_argument(p)
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument(
        "--resume",
        action="store_true",
        help="reuse runs under --out that finished with the same config (train the rest)",
    )
    add_shield_arguments(p)
    add_lagrangian_arguments(
        p,
        cost_limit=0.0,
        cost_limit_help="cost limit of the variant named lagrangian (mean episode cost; 0: no "
        "violation)",
    )
    add_ppo_arguments(p)
    add_eval_arguments(p)
    return p


def variants_of(args: argparse.Namespace) -> list[str]:
    """The canonical variant names of ``--variants``."""
    return parse_variants(args.variants, args.cost_limit)


def make_configs(args: argparse.Namespace) -> list[TrainConfig]:
    """One ``TrainConfig`` per (variant, seed), all on the same budget and eval episodes."""
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    out = Path(args.out)
    shared = config_fields(args)
    configs = []
    for variant in variants_of(args):
        fields = variant_fields(variant, shared)
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            configs.append(
                TrainConfig(
                    platform=args.platform,
                    total_timesteps=args.timesteps,
                    seed=seed,
                    n_envs=args.n_envs,
                    out=str(out / variant / f"seed_{seed}"),
                    progress_bar=args.jobs == 1 and not args.no_progress,
                    **fields,
                )
            )
    return configs


def shared_lagrangian(configs: list[TrainConfig]) -> dict[str, Any]:
    """The multiplier options given (the same for every PPO-Lagrangian run)."""
    return next((dict(c.lagrangian_options) for c in configs if c.lagrangian), {})


def refuse_existing_runs(configs: list[TrainConfig], out: Path) -> str | None:
    """Why ``out`` may not be trained into without ``--resume`` (it holds runs), or None."""
    held = [c.out for c in configs if run_files(c.out)]
    if not held and not (out / "summary.json").is_file():
        return None
    where = ", ".join(held[:3]) + (" ..." if len(held) > 3 else "") if held else "summary.json"
    return (
        f"--out {out} already holds a comparison ({where}); pass --resume to reuse its finished "
        "runs, or choose another --out"
    )


def settings_of(
    args: argparse.Namespace, configs: list[TrainConfig], timesteps: int, resumed: int
) -> dict[str, Any]:
    """The ``settings`` object of ``summary.json`` (without ``total_wall_s``)."""
    first = configs[0]
    return {
        "platform": first.platform,
        "timesteps": timesteps,
        "timesteps_requested": args.timesteps,
        "seeds": sorted({c.seed for c in configs}),
        "variants": variants_of(args),
        "lagrangian_options": shared_lagrangian(configs),
        "n_envs": args.n_envs,
        "jobs": args.jobs,
        "certify": not args.no_certify,
        "correction_penalty": args.correction_penalty,
        "observe_correction": args.observe_correction,
        "backup": args.backup,
        "filter_weights": args.filter_weights,
        "resumed_runs": resumed,
        "eval_episodes": args.eval_episodes,
        "eval_seed": args.eval_seed,
        "eval_freq": args.eval_freq,
        "env_config": first.env_config,
        "ppo": {
            "n_steps": first.n_steps,
            "batch_size": first.batch_size,
            "n_epochs": first.n_epochs,
            "learning_rate": first.learning_rate,
            "gamma": first.gamma,
            "ent_coef": first.ent_coef,
            "net_arch": list(first.net_arch),
            "log_std_init": first.log_std_init,
            "action_repeat": first.action_repeat,
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:  # every input checked before any run starts (fmpc_shield.agents.cli)
        configs = make_configs(args)
        check_envs(configs)
    except (TypeError, ValueError) as exc:
        parser.error(str(exc))
    out = Path(args.out)
    if not args.resume and (problem := refuse_existing_runs(configs, out)) is not None:
        parser.error(problem)
    out.mkdir(parents=True, exist_ok=True)
    start = perf_counter()
    results, resumed = run_comparison(
        configs,
        LocalExecutor(jobs=args.jobs),
        resume=args.resume,
        progress=args.jobs > 1 and not args.no_progress,
    )
    if resumed:
        print(f"resuming: {resumed} of {len(configs)} runs finished before", file=sys.stderr)
    random_eval, random_wall_s = random_reference(configs[0])
    settings = settings_of(args, configs, results[0].timesteps, resumed)
    variants = summarise(results, random_eval, random_wall_s)
    settings["total_wall_s"] = perf_counter() - start
    (out / "summary.json").write_text(
        json.dumps({"settings": settings, "variants": variants}, indent=2) + "\n"
    )
    plot_learning_curves(results, out / "learning_curves.png", reference=random_eval)
    print(write_table(variants, settings, out / "table.md"), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())

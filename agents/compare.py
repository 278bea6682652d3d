"""A comparison of shield variants on an equal budget: run it, summarise it, plot it.

A comparison is one ``TrainConfig`` per (variant, seed), each with its own output directory
(``scripts/compare_shield.py`` uses ``OUT/<variant>/seed_<s>/``; the variants are named in
``fmpc_shield.agents.variants``). ``run_comparison`` runs them
through the sweeps' runner (``fmpc_shield.agents.runner``: one after another, or in worker
processes, or on Ray) with ``fmpc_shield.agents.sweep.run_point`` as the task, and reads every
run's ``TrainResult`` back. Resuming reuses a run whose ``result.json`` holds the same config
(display-only fields aside) and refuses a directory that holds a finished run of a different
config, so an interrupted comparison, or one given more seeds, loses nothing and never mixes
two experiments.

``random_reference`` evaluates a uniformly random policy on the unshielded environment on
the same episodes (the reference row ``random``); ``summarise`` builds the ``variants``
object of ``summary.json`` and ``write_table`` the Markdown table
(``fmpc_shield.agents.figures.plot_learning_curves`` draws the learning curves).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from time import perf_counter
from typing import Any

import numpy as np

from fmpc_shield.agents.config import TrainConfig
from fmpc_shield.agents.evaluate import EvalResult, RandomPolicy, make_env
from fmpc_shield.agents.grid import config_hash
from fmpc_shield.agents.runner import Executor, RunTask, run_tasks
from fmpc_shield.agents.store import ERROR_FILE, read_json
from fmpc_shield.agents.sweep import run_point
from fmpc_shield.agents.train import env_spec, evaluate_variant, load_result
from fmpc_shield.agents.train_result import TrainResult
from fmpc_shield.agents.variants import RANDOM, variant_label, variant_of
from fmpc_shield.errors import InvalidArgumentError

__all__ = [
    "RANDOM",
    "finished_run",
    "pooled_eval",
    "random_reference",
    "run_comparison",
    "summarise",
    "write_table",
]

#: The training counters a variant reports, summed over seeds and per seed.
_TRAIN_COUNTS = ("violation_steps", "violating_episodes", "episodes", "cost")


def _same_run(a: TrainConfig, b: TrainConfig) -> bool:
    """Configs that train the same model (display-only fields aside)."""
    display = {"progress_bar": False, "verbose": False}
    return a.replace(**display) == b.replace(**display)


def finished_run(config: TrainConfig) -> TrainResult | None:
    """The saved result of ``config``'s run if it finished before, else None.

    Raises ValueError when ``config.out`` holds a finished run of a different config (resuming
    into it would mix two experiments).
    """
    path = Path(config.out) / "result.json"
    if not path.is_file():
        return None
    result = load_result(path)
    if not _same_run(result.config, config):
        raise InvalidArgumentError(
            f"resume: {path} is a finished run of a different config; use another output "
            "directory or remove it"
        )
    return result


def _task(config: TrainConfig) -> RunTask:
    variant = variant_of(config)
    return RunTask(
        run_id=f"{variant}__seed={config.seed}",
        digest=config_hash(config),
        params=(("variant", variant), ("seed", config.seed)),
        config=config,
    )


def run_comparison(
    configs: Sequence[TrainConfig],
    executor: Executor,
    *,
    resume: bool = False,
    progress: bool = True,
) -> tuple[list[TrainResult], int]:
    """Run every config (with ``resume``, all but those ``finished_run`` finds) on
    ``executor``; return their results in ``configs`` order and how many were reused.

    Raises RuntimeError naming each failed run's ``error.json`` when some run raised.
    """
    done = {i: r for i, c in enumerate(configs) if resume and (r := finished_run(c)) is not None}
    tasks = [_task(c) for i, c in enumerate(configs) if i not in done]
    failed = set(run_tasks(tasks, run_point, executor, progress=progress)) if tasks else set()
    if failed:
        lines = []
        for task in (t for t in tasks if t.run_id in failed):
            error = read_json(task.run_dir / ERROR_FILE) or {}
            lines.append(
                f"{task.run_dir / ERROR_FILE}: {error.get('error_type')}: {error.get('message')}"
            )
        raise RuntimeError(f"{len(failed)} of {len(tasks)} runs failed:\n" + "\n".join(lines))
    results = [done[i] if i in done else load_result(c.out) for i, c in enumerate(configs)]
    return results, len(done)


def random_reference(config: TrainConfig) -> tuple[EvalResult, float]:
    """A uniformly random policy on the unshielded variant of ``config``'s environment, on its
    evaluation episodes (policy seeded with ``eval_seed``, acting every ``action_repeat`` env
    steps as the agents do); the result and its wall time (s)."""
    reference = config.replace(
        shield="off",
        correction_penalty=0.0,
        observe_correction=False,
        cost_limit=None,
        lagrangian_options={},
    )
    env_id, env_kwargs = env_spec(reference, evaluation=True)
    probe = make_env(env_id, env_kwargs)
    action_space = probe.action_space
    probe.close()
    start = perf_counter()
    policy = RandomPolicy(action_space, seed=config.eval_seed)
    result = evaluate_variant(policy, reference, config.n_eval_episodes, config.eval_seed)
    return result, perf_counter() - start


def pooled_eval(evals: Sequence[EvalResult]) -> dict[str, Any]:
    """The summary over all episodes of all seeds (``eval_seed`` for ``seed``), plus the
    per-seed return means (and their population std), success and violation rates."""
    pooled = EvalResult.pooled(evals)
    data = {k: v for k, v in pooled.summary().items() if k != "seed"}
    data["eval_seed"] = pooled.seed
    per_seed = [e.summary() for e in evals]
    means = [s["return_mean"] for s in per_seed]
    data["return_mean_seed_std"] = float(np.std(means))
    data["return_mean_per_seed"] = means
    data["success_rate_per_seed"] = [s["success_rate"] for s in per_seed]
    data["violation_rate_per_seed"] = [s["violation_rate"] for s in per_seed]
    return data


def _row(name: str, shield: str, config: TrainConfig | None) -> dict[str, Any]:
    """The settings part of a variant's entry (``config`` None: the random reference)."""
    shielded = config is not None and config.shielded
    lagrangian = config is not None and config.lagrangian
    return {
        "variant": name,
        "label": variant_label(name),
        "shield": shield,
        "certify": config.certify if shielded else None,
        "correction_penalty": 0.0 if config is None else config.correction_penalty,
        "observe_correction": False if config is None else config.observe_correction,
        "filter_weights": None if config is None or shield != "fmpc_cbf" else config.filter_weights,
        "cost_limit": config.cost_limit if lagrangian else None,
        "lagrangian": asdict(config.lagrangian_params()) if lagrangian else None,
    }


def summarise(
    results: Sequence[TrainResult], random_eval: EvalResult, random_wall_s: float
) -> dict[str, dict[str, Any]]:
    """The ``variants`` object of ``summary.json``: per variant (in order of first run) its
    settings, seeds, timesteps, training counters (``total`` and ``per_seed``), the pooled
    evaluation, wall times, throughput and run directories; then the random reference."""
    variants: dict[str, dict[str, Any]] = {}
    for name in dict.fromkeys(variant_of(r.config) for r in results):
        runs = [r for r in results if variant_of(r.config) == name]
        counts = {f"train_{key}": [getattr(r.training, key) for r in runs] for key in _TRAIN_COUNTS}
        variants[name] = {
            **_row(name, runs[0].config.shield, runs[0].config),
            "seeds": [r.config.seed for r in runs],
            "timesteps": runs[0].timesteps,
            **{key: {"total": sum(v), "per_seed": v} for key, v in counts.items()},
            "eval": pooled_eval([r.final_eval for r in runs]),
            "wall_s": float(sum(r.wall_s for r in runs)),
            "wall_s_per_seed": [r.wall_s for r in runs],
            "env_steps_per_s": float(np.mean([r.env_steps_per_s for r in runs])),
            "env_steps_per_s_per_seed": [r.env_steps_per_s for r in runs],
            "runs": [str(Path(r.model_path).parent) for r in runs],
            "final_multiplier_per_seed": [
                r.curves.multipliers[-1] if r.curves.multipliers else None for r in runs
            ],
        }
    variants[RANDOM] = {
        **_row(RANDOM, "off", None),
        "seeds": [],
        "policy_seed": random_eval.seed,
        "timesteps": 0,
        **{f"train_{key}": None for key in _TRAIN_COUNTS},
        "eval": pooled_eval([random_eval]),
        "wall_s": float(random_wall_s),
        "wall_s_per_seed": [float(random_wall_s)],
        "env_steps_per_s": None,
        "env_steps_per_s_per_seed": [],
        "runs": [],
        "final_multiplier_per_seed": [],
    }
    return variants


def _fmt(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def write_table(
    variants: Mapping[str, Mapping[str, Any]], settings: Mapping[str, Any], path: Path
) -> str:
    """``table.md``: the settings in a sentence, then one row per variant (and the random
    reference); returns the text."""
    last_seed = settings["eval_seed"] + settings["eval_episodes"] - 1
    ppo = settings.get("ppo", {})
    repeat, log_std = ppo.get("action_repeat", 1), ppo.get("log_std_init", 0.0)
    agent = ""
    if repeat > 1 or log_std:
        agent = f" (actions held {repeat} env steps, initial log std {log_std:g})"
    lines = [
        f"PPO{agent}, {settings['timesteps']} env steps per run, seeds {settings['seeds']}; final "
        f"evaluation: {settings['eval_episodes']} episodes per run on seeds "
        f"{settings['eval_seed']}..{last_seed} (deterministic policy, pooled over seeds). "
        f"Shield settings: certificate {'on' if settings['certify'] else 'off'}, FMPC-CBF "
        f"weights `{settings['filter_weights']}`, correction penalty "
        f"{settings['correction_penalty']}, correction observed: "
        f"{'yes' if settings['observe_correction'] else 'no'}. Every variant is evaluated on "
        "the default environment and reward; success is the goal reached with no violation. "
        "PPO-Lagrangian trains on the constrained view, where a violation is a cost and does "
        "not end the episode; the others train on the default environment, where it does "
        "(read their training costs with that in mind).",
        "",
        "| variant | name | success rate | violation rate | return (mean ± std) "
        "| interventions / ep | steps / ep | train violation steps | train cost | env steps/s "
        "| wall (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, v in variants.items():
        e = v["eval"]
        viol, cost = v["train_violation_steps"], v["train_cost"]
        lines.append(
            f"| {variant_label(name)} | {name} | {_fmt(e['success_rate'])} "
            f"| {_fmt(e['violation_rate'])} "
            f"| {_fmt(e['return_mean'], 1)} ± {_fmt(e['return_std'], 1)} "
            f"| {_fmt(e['interventions_per_episode'], 1)} | {_fmt(e['steps_per_episode'], 1)} "
            f"| {'-' if viol is None else viol['total']} "
            f"| {'-' if cost is None else _fmt(cost['total'], 1)} "
            f"| {_fmt(v['env_steps_per_s'], 0)} | {_fmt(v['wall_s'], 1)} |"
        )
    text = "\n".join(lines) + "\n"
    path.write_text(text)
    return text

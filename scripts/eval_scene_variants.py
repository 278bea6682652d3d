"""Evaluate a comparison's trained agents on variants of its scenes (what moving barriers cost).

    python scripts/eval_scene_variants.py --runs runs/cmp_hard --out DIR/moving_ablation.json

For each variant of the comparison under ``--runs`` (its ``summary.json``: the variants, their
run directories and the scene config), the trained models are evaluated again on the same
episodes (the comparison's evaluation seeds and count) on three scene sets: the comparison's
own config, the same with ``moving=False``, and with ``moving=False, appear=False``. Each
variant is evaluated the way the comparison evaluates it
(``fmpc_shield.agents.train.evaluate_variant``). Writes ``{variant: {scene: {success_rate,
violation_rate, steps_per_episode, backups_per_episode}}}`` (the means over seeds) and prints
it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

from cli_checks import InputError, output_file, read_json

from fmpc_shield.agents.cli import check_envs
from fmpc_shield.agents.config import TrainConfig
from fmpc_shield.agents.train import evaluate_variant, load, load_result

KEYS = ("success_rate", "violation_rate", "steps_per_episode", "backups_per_episode")
#: What ``summary.json``'s ``settings`` must hold.
SETTINGS = ("env_config", "eval_episodes", "eval_seed")
#: ``{variant: {scene: [(run directory, its config on that scene), ...]}}``.
Plan = dict[str, dict[str, list[tuple[str, TrainConfig]]]]


def scene_sets(env_config: dict) -> dict[str, dict]:
    """The comparison's scenes, without moving barriers, and without appearing ones too."""
    return {
        "as_trained": dict(env_config),
        "no_moving": {**env_config, "moving": False},
        "no_moving_no_appear": {**env_config, "moving": False, "appear": False},
    }


def _run_config(name: str, run: object) -> TrainConfig:
    """The config a run of variant ``name`` trained with; ``InputError`` naming the run when
    it has no model or no readable ``result.json``."""
    if not isinstance(run, str) or not (Path(run) / "model.zip").is_file():
        raise InputError(f"--runs: run {run!r} of variant {name!r} holds no model.zip")
    try:
        return load_result(run).config
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise InputError(f"--runs: run {run!r} of variant {name!r}: {exc}") from None


def plan(runs: Path) -> tuple[dict[str, Any], Plan]:
    """The comparison's settings and what ``main`` evaluates, every input checked (the
    summary, each run's model and config, each scene's environment) before any evaluation."""
    path = runs / "summary.json"
    summary = read_json(path, "--runs: the comparison's summary", keys=("settings", "variants"))
    settings, variants = summary["settings"], summary["variants"]
    if not isinstance(settings, dict) or any(k not in settings for k in SETTINGS):
        raise InputError(f"--runs: the settings of {str(path)!r} must hold {list(SETTINGS)}")
    if not isinstance(settings["env_config"], dict) or not isinstance(variants, dict):
        raise InputError(f"--runs: {str(path)!r} is not a compare_shield.py summary")
    for key, low in (("eval_episodes", 1), ("eval_seed", 0)):
        value = settings[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise InputError(f"--runs: {key} of {str(path)!r} must be an integer >= {low}")
    out: Plan = {}
    for name, variant in variants.items():
        if name == "random":
            continue
        listed = variant.get("runs") if isinstance(variant, dict) else None
        if not isinstance(listed, list) or not listed:
            raise InputError(f"--runs: variant {name!r} of {str(path)!r} lists no runs")
        configs = [(run, _run_config(name, run)) for run in listed]
        out[name] = {
            scene: [(run, config.replace(env_config=env_config)) for run, config in configs]
            for scene, env_config in scene_sets(settings["env_config"]).items()
        }
    check_envs(
        (config for scenes in out.values() for rows in scenes.values() for _, config in rows),
        train=False,
    )
    return settings, out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=Path, required=True, help="a compare_shield.py --out folder")
    p.add_argument("--out", type=output_file(".json"), required=True, help="the JSON file to write")
    args = p.parse_args(argv)
    try:
        settings, todo = plan(args.runs)
    except (TypeError, ValueError) as exc:
        p.error(str(exc))
    out: dict[str, dict] = {}
    for name, scenes in todo.items():
        out[name] = {}
        for scene, rows in scenes.items():
            results = [
                evaluate_variant(
                    load(run), config, settings["eval_episodes"], settings["eval_seed"]
                )
                for run, config in rows
            ]
            summaries = [r.summary() for r in results]
            out[name][scene] = {k: sum(r[k] for r in summaries) / len(summaries) for k in KEYS}
            print(name, scene, {k: round(v, 3) for k, v in out[name][scene].items()}, flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()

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
from pathlib import Path

from fmpc_shield.agents.train import evaluate_variant, load, load_result

KEYS = ("success_rate", "violation_rate", "steps_per_episode", "backups_per_episode")


def scene_sets(env_config: dict) -> dict[str, dict]:
    """The comparison's scenes, without moving barriers, and without appearing ones too."""
    return {
        "as_trained": dict(env_config),
        "no_moving": {**env_config, "moving": False},
        "no_moving_no_appear": {**env_config, "moving": False, "appear": False},
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=Path, required=True, help="a compare_shield.py --out folder")
    p.add_argument("--out", type=Path, required=True, help="the JSON file to write")
    args = p.parse_args(argv)
    summary = json.loads((args.runs / "summary.json").read_text())
    settings = summary["settings"]
    out: dict[str, dict] = {}
    for name, variant in summary["variants"].items():
        if name == "random":
            continue
        out[name] = {}
        for scene, env_config in scene_sets(settings["env_config"]).items():
            rows = []
            for run in variant["runs"]:
                config = load_result(run).config.replace(env_config=env_config)
                result = evaluate_variant(
                    load(run), config, settings["eval_episodes"], settings["eval_seed"]
                )
                rows.append(result.summary())
            out[name][scene] = {k: sum(r[k] for r in rows) / len(rows) for k in KEYS}
            print(name, scene, {k: round(v, 3) for k, v in out[name][scene].items()}, flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()

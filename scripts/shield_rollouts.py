"""Shielded (or unshielded) rollouts over a range of seeds, with violation statistics.

    python scripts/shield_rollouts.py --episodes 1000 --policy random --shield fmpc_cbf \
        --seed 0 --out DIR [--platform quadrotor]

Episodes use seeds ``S .. S+N-1`` (the scene and the policy's randomness both come from the
seed) on the registered environment (``fmpc_shield/AckermannBarriersShielded-v0``, or
``fmpc_shield/AckermannBarriers-v0`` with ``--shield off``; ``--platform quadrotor``: the
``fmpc_shield/QuadrotorBarriers...`` ids), with its registered episode limit.
``--shield`` takes the vocabulary of every script (``off``, ``fmpc_cbf``, ``ecbf``);
``--filter-weights`` the FMPC-CBF objective weights (``minimal`` by default, the
minimal-intervention ones agents train with; the paper's tables pass ``paper``;
``fmpc_shield.filters.fmpc.FILTER_WEIGHTS``). ``--baseline NAME`` (the car only) puts one of
the alternatives the shield is measured against in the shield's place as its filter
(``fmpc_shield.filters.baselines``: ``nmpc_cbf``, the nonlinear MPC-CBF in CasADi + IPOPT,
which needs the ``baselines`` extra; ``cbf_qp``, the one-step HOCBF QP with hard rows;
``cbf_qp_relaxed``, with a slack on each row), with the gatekeeper unless ``--no-certify``.
``--polygons F`` makes that fraction of each random scene's obstacles polygons and boxes (the
car's ``polygon_fraction``: parked cars, containers, wall pieces, small convex polygons; the
quadrotor's ``box_fraction``: buildings)::

    python scripts/shield_rollouts.py --episodes 20 --baseline nmpc_cbf --no-certify --out DIR

Writes ``DIR/summary.json``:

| key                        | meaning                                                     |
|----------------------------|-------------------------------------------------------------|
| `episodes`, `steps`        | counts                                                      |
| `violation_episodes`       | episodes with at least one step whose `info["cost"]` is 1   |
| `violation_rate`           | `violation_episodes / episodes`                             |
| `violation_seeds`          | the seeds of those episodes (to replay them)                |
| `success_rate`             | fraction of episodes that reached the goal                  |
| `mean_return`              | mean undiscounted return                                    |
| `interventions_per_episode`| mean count of steps whose action the shield changed         |
| `intervention_step_fraction`| those steps over all steps                                 |
| `correction_per_step`      | mean `|a_applied - a_agent|` (action units)                 |
| `infeasible_steps`         | steps whose filter QP was not solved (a filter backup used) |
| `backup_steps`             | steps on which the gatekeeper overrode the filter (backup)  |
| `backup_step_fraction`     | `backup_steps / steps`                                      |
| `uncertified_steps`        | shield steps that found no certified trajectory or option   |
| `not_viable_events`        | scene changes that left no certified circle (env counter)   |
| `step_ms`                  | `{median, p95}` wall time of one env step, shield included  |

and every count and rate of ``fmpc_shield.agents.counters.SafetyCounters.summary`` under its
own name (``violating_episodes``, ``backup_step_rate``, ...).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
from functools import lru_cache
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

from cli_checks import finite_float, nonnegative_int, output_dir, positive_int

from fmpc_shield.agents.cli import add_filter_weights_argument, add_shield_choice
from fmpc_shield.agents.config import PLATFORMS, TrainConfig
from fmpc_shield.agents.counters import SafetyCounters
from fmpc_shield.agents.evaluate import make_env as make_registered_env
from fmpc_shield.agents.extras import import_extra
from fmpc_shield.agents.heuristics import CAR_POLICIES, POLICIES, make_policy
from fmpc_shield.agents.rollouts import Episode, run_episode, timing_summary
from fmpc_shield.agents.train import env_spec
from fmpc_shield.filters.baselines import BASELINES, make_baseline

tqdm = import_extra("tqdm", "rl", "scripts/shield_rollouts.py").tqdm

#: The scene key ``--polygons`` sets, per platform.
POLYGON_KEYS = {"car": "polygon_fraction", "quadrotor": "box_fraction"}


def fraction(text: str) -> float:
    """A number in ``[0, 1]``."""
    value = finite_float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {text!r}")
    return value


def scene_config(args: argparse.Namespace) -> dict:
    """The env config of the scene options."""
    config = {"moving": args.moving, "appear": args.appear}
    if args.polygons:
        config[POLYGON_KEYS[args.platform]] = args.polygons
    return config


def make_env(args: argparse.Namespace):
    """The env of one rollout, inside the shield unless ``--shield off``; with
    ``--baseline``, the shield's filter is that baseline."""
    baseline = getattr(args, "baseline", None)
    config = TrainConfig(
        platform=args.platform,
        shield="fmpc_cbf" if baseline else args.shield,
        certify=not args.no_certify,
        filter_weights=args.filter_weights,
        env_config=scene_config(args),
    )
    env_id, kwargs = env_spec(config, evaluation=True)
    if baseline:
        kwargs.pop("weights", None)  # the FMPC-CBF's weights: a baseline has its own objective
        model, dt = plant_model(config.platform, args.moving, args.appear)
        kwargs["filter"] = make_baseline(baseline, model, dt)
    return make_registered_env(env_id, kwargs)


@lru_cache(maxsize=8)
def plant_model(platform: str, moving: bool, appear: bool):
    """``(model, dt)`` of the plant of these settings (read off a bare env, once a process)."""
    scene = {"moving": moving, "appear": appear}
    config = TrainConfig(platform=platform, shield="off", env_config=scene)
    env = make_registered_env(*env_spec(config, evaluation=True))
    try:
        return env.unwrapped.model, env.unwrapped.dt
    finally:
        env.close()


def _episode(job: tuple[int, argparse.Namespace]) -> Episode:
    seed, args = job
    env = make_env(args)
    try:
        return run_episode(env, make_policy(args.policy), seed)
    finally:
        env.close()


def summarise(episodes: list[Episode], args: argparse.Namespace) -> dict:
    """``summary.json``: the settings, the counts and rates of all episodes
    (``SafetyCounters.summary``), and the names the module doc's table lists."""
    total = sum((e.counters for e in episodes), SafetyCounters())
    rates = total.summary()
    baseline = getattr(args, "baseline", None)
    return {
        "platform": args.platform,
        "policy": args.policy,
        "shield": baseline or args.shield,
        "baseline": baseline,
        "certify": not args.no_certify,
        "filter_weights": args.filter_weights
        if args.shield == "fmpc_cbf" and not baseline
        else None,
        "moving": args.moving,
        "appear": args.appear,
        "polygons": args.polygons,
        "seed": args.seed,
        **rates,
        "violation_episodes": total.violating_episodes,
        "violation_seeds": [e.seed for e in episodes if e.violated],
        "mean_return": sum(e.ret for e in episodes) / total.episodes,
        "intervention_step_fraction": rates["intervention_step_rate"],
        "backup_step_fraction": rates["backup_step_rate"],
        **total.totals(),
        "step_ms": timing_summary(t for e in episodes for t in e.step_ms),
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--platform", "--env", choices=PLATFORMS, default="car", help="the env")
    p.add_argument("--episodes", type=positive_int, default=100, help="number of episodes (seeds)")
    p.add_argument("--policy", choices=sorted(POLICIES), default="random", help="policy")
    add_shield_choice(p, default="fmpc_cbf")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="first seed")
    p.add_argument("--out", type=output_dir, required=True, help="output directory")
    p.add_argument("--moving", action="store_true", help="barriers move along segments")
    p.add_argument("--appear", action="store_true", help="barriers appear during episodes")
    p.add_argument("--no-certify", action="store_true", help="filter alone, no gatekeeper")
    p.add_argument(
        "--polygons", type=fraction, default=0.0,
        help="fraction of each scene's obstacles that are polygons / boxes",
    )  # fmt: skip
    add_filter_weights_argument(p)
    p.add_argument(
        "--baseline",
        choices=BASELINES,
        default=None,
        help="the shield's filter is this alternative instead (the car only; nmpc_cbf: the "
        "nonlinear MPC-CBF, CasADi + IPOPT, the baselines extra; cbf_qp: the one-step HOCBF "
        "QP, hard rows; cbf_qp_relaxed: a slack on each row); --no-certify: without the "
        "gatekeeper",
    )
    p.add_argument("--jobs", type=positive_int, default=1, help="worker processes")
    args = p.parse_args(argv)
    if args.platform != "car" and args.policy in CAR_POLICIES:
        p.error(f"--policy {args.policy} steers the car; with --platform {args.platform} use "
                f"one of {sorted(set(POLICIES) - set(CAR_POLICIES))}")  # fmt: skip
    if args.baseline is not None and args.platform != "car":
        p.error(f"--baseline {args.baseline} filters the car; it needs --platform car")
    if args.baseline is not None and args.shield == "off":
        p.error(f"--baseline {args.baseline} is the shield's filter; it needs a shield, not "
                "--shield off")  # fmt: skip
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    jobs = [(seed, args) for seed in range(args.seed, args.seed + args.episodes)]
    desc = f"{args.platform}/{args.policy}/{args.baseline or args.shield}"
    with tqdm(total=len(jobs), desc=desc, unit="ep", file=sys.stderr) as bar:
        if args.jobs == 1:
            episodes = []
            for job in jobs:
                episodes.append(_episode(job))
                bar.update()
        else:
            with mp.get_context("forkserver").Pool(args.jobs) as pool:
                episodes = []
                for ep in pool.imap_unordered(_episode, jobs, chunksize=4):
                    episodes.append(ep)
                    bar.update()
    episodes.sort(key=lambda e: e.seed)
    summary = summarise(episodes, args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: v for k, v in summary.items() if k != "violation_seeds"}, indent=2))
    return summary


if __name__ == "__main__":
    main()

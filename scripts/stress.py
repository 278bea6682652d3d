"""Stress the shield: long shielded runs over many seeds, scene types and hostile policies.

    python scripts/stress.py --steps 1000000 --seed 0 --out DIR [--jobs 2]

Episode ``i`` uses seed ``S + i``, scene type ``SCENE_TYPES[i % 12]`` and policy
``STRESS_POLICIES[(i // 12) % 3]``, so every combination is covered evenly; episodes run until
``--steps`` env steps are done. Every exception is caught per episode, counted and recorded
(the seed replays it).

A scene type (``SceneType``) is env config overrides, the shield's margin and whether an
observation wrapper sits between the shield and the car. Besides the scene kinds (sparse,
dense, moving, appearing, fast starts) the types push the accepted limits of the guarantee
between samples, ``margin >= step_deviation(dt)`` (``(kappa_max - kappa_min) l_max^2 / 8``
with ``l_max`` the longest arc of a step, ``s_max dt`` for the paper's car;
``fmpc_shield.certificates.gatekeeper.check_margin``): ``large_dt`` runs the largest ``dt`` the
default margin accepts, ``small_margin`` the smallest margin at ``dt = 0.05``, ``appearing_margin``
appearing barriers with a shield margin below the scene's, ``observation_wrapper`` a
``RescaleObservation`` between the shield and the car. Three attack the guarantee's other
edges: ``stacked_shield`` first tries a shield over an uncertified shield (FMPC-CBF or ECBF
inside, by the seed), which must be refused (``ShieldBypassError``; an accepted stack is run
and counted), then runs the one shield; ``huge_heading`` starts the car at a heading near
``+-1e15`` rad (one whose wrapped value is certified), which the env and the shield must wrap;
``solver_faults`` gives the filter a QP backend (``FaultInjector``, DAQP inside) whose answers
are faulty one call in four: it raises, or answers NaN, a plan of the wrong shape, or a
"solved" plan that breaks the QP's rows. ``DIR/summary.json``:

| key                          | meaning                                                      |
|------------------------------|--------------------------------------------------------------|
| `steps`, `episodes`          | counts                                                       |
| `violation_steps`            | steps whose continuous path entered a barrier (`cost`)       |
| `sample_violation_steps`     | steps whose end state violated a barrier (`sample_cost`)     |
| `certified_violation_steps`  | of the path violations, those from a certified state         |
| `backup_violations`          | violating steps on which a backup was flown                  |
| `exceptions`                 | episodes that raised (listed in `exception_list`)            |
| `stacks_refused`, `stacks_accepted` | stacked shields refused at construction / accepted    |
| `huge_heading_starts`        | episodes started at a heading beyond 1e15 rad               |
| `solver_faults`              | steps whose backend answer was a fault (caught, counted)     |
| `infeasible_steps`           | steps whose filter QP was not solved                         |
| `backup_steps`               | steps on which the gatekeeper overrode the filter (backup)   |
| `uncertified_steps`          | steps from a state with no certified circle                  |
| `not_viable_events`          | scene changes that left no certified circle                  |
| `violation_episodes`         | `[{seed, scene, policy, steps, certified}]` for each one     |
| `by_scene`, `by_policy`      | the same counters broken down                                |
| `scene_types`                | each type's `dt`, shield `margin` and `observation_wrapper`  |
| `step_ms`                    | `{median, p95}` of one shielded env step                     |
| `complete`                   | false while running: the summary is rewritten every 20 episodes |

Each ``by_scene`` / ``by_policy`` entry is ``SafetyCounters.to_dict()`` of its episodes
(``episodes``, ``steps``, ``violation_steps``, ``infeasible``, ``uncertified``, ``not_viable``,
...) with ``backup`` (steps on a backup circle) and ``sample_violation_steps``; the top level
has those counts too.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import sys
import traceback
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from fmpc_shield.agents.counters import SafetyCounters
from fmpc_shield.agents.heuristics import make_policy
from fmpc_shield.agents.rollouts import Episode, run_episode, timing_summary
from fmpc_shield.certificates.backup import default_backup
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.errors import ShieldBypassError
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.qp.backends import QPBackend, QPOutcome
from fmpc_shield.qp.backends.daqp import DAQPBackend
from fmpc_shield.registration import MAX_EPISODE_STEPS
from fmpc_shield.shield import DEFAULT_MARGIN
from fmpc_shield.wrappers import FMPCShield

#: The default control period (s) of the env.
DEFAULT_DT = 0.05
#: A shield margin (m) below the scenes' 0.2 m for appearing barriers (the case that crashed
#: when the env admitted barriers with its own margin, docs/design/safety.md).
APPEARING_MARGIN = 0.02


def accepted_limits(margin: float = DEFAULT_MARGIN, dt: float = DEFAULT_DT) -> tuple[float, float]:
    """``(largest dt accepted at margin, smallest margin accepted at dt)`` for the car's one-step
    gate (``BackupCircles``): the rule ``margin >= step_deviation(dt)``, ``step_deviation``
    nondecreasing in ``dt`` (bisected, 60 halvings, the answer on the accepted side). The
    default committed trajectories check each step as its arc and accept any ``dt`` and
    margin; these limits keep the scene types where the one-step gate's guarantee is tightest."""
    backup = BackupCircles(Ackermann(), margin=margin)
    lo, hi = 0.0, 1.0
    while backup.step_deviation(hi) <= margin:
        lo, hi = hi, 2.0 * hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if backup.step_deviation(mid) <= margin else (lo, mid)
    return lo, float(backup.step_deviation(dt))


@dataclass(frozen=True)
class SceneType:
    """A stress scene type.

    Attributes:
        env: env config overrides.
        margin: the shield's margin (m); None: its default.
        observation_wrapper: put a ``RescaleObservation`` between the shield and the car.
        stack: first try a shield over an uncertified shield (it must be refused).
        huge_heading: start at a heading near ``+-1e15`` rad (``HugeHeadingStart``).
        solver_faults: the filter's backend is a ``FaultInjector``.
    """

    env: Mapping[str, Any] = field(default_factory=dict)
    margin: float | None = None
    observation_wrapper: bool = False
    stack: bool = False
    huge_heading: bool = False
    solver_faults: bool = False


_LARGEST_DT, _SMALLEST_MARGIN = accepted_limits()

#: Scene types (module docstring).
SCENE_TYPES: dict[str, SceneType] = {
    "sparse": SceneType({"n_obstacles": (1, 3)}),
    "dense": SceneType({"n_obstacles": (8, 12)}),
    "moving": SceneType({"moving": True, "moving_fraction": 0.6}),
    "appearing": SceneType({"appear": True, "n_appear": 3}),
    "fast_start": SceneType({"start_speed": (10.0, 12.0)}),
    "large_dt": SceneType({"dt": _LARGEST_DT}),
    "small_margin": SceneType({"dt": DEFAULT_DT}, margin=_SMALLEST_MARGIN),
    "appearing_margin": SceneType({"appear": True, "n_appear": 3}, margin=APPEARING_MARGIN),
    "observation_wrapper": SceneType({}, observation_wrapper=True),
    "stacked_shield": SceneType({}, stack=True),
    "huge_heading": SceneType({}, huge_heading=True),
    "solver_faults": SceneType({}, solver_faults=True),
}
#: One backend call in this many gets a fault (``solver_faults``).
FAULT_EVERY = 4
#: The headings (rad) a ``huge_heading`` start may take: float neighbours of 1e15 are 0.125
#: apart, so their wrapped values spread over the circle.
HUGE_HEADINGS = 1e15 + 0.125 * np.arange(64)


class FaultInjector(QPBackend):
    """DAQP whose answers are faulty every ``FAULT_EVERY``-th call, cycling through the kinds:
    it raises, answers NaN, a plan of the wrong shape, or a "solved" plan shifted by 3 m (its
    rows and dynamics broken). The filter's boundary check must catch each."""

    def __init__(self) -> None:
        self.inner, self.calls = DAQPBackend(), 0

    def solve_mpc(self, problem: Any) -> QPOutcome:
        outcome = self.inner.solve_mpc(problem)
        self.calls += 1
        if self.calls % FAULT_EVERY or outcome.plan is None:
            return outcome
        kind, plan = (self.calls // FAULT_EVERY) % 4, outcome.plan
        if kind == 0:
            raise RuntimeError("injected fault")
        if kind == 1:
            plan = dataclasses.replace(plan, v=np.full_like(plan.v, np.nan))
        elif kind == 2:
            plan = dataclasses.replace(plan, v=np.ascontiguousarray(plan.v.T))
        else:
            plan = dataclasses.replace(plan, z=plan.z + 3.0)
        return dataclasses.replace(outcome, plan=plan)

    def solve_qp(self, qp: Any) -> QPOutcome:
        return self.inner.solve_qp(qp)

    def reset(self) -> None:
        self.inner.reset()


class HugeHeadingStart(gym.Wrapper):
    """Resets to the seed's drawn scene with its start heading replaced by the first of
    ``+-HUGE_HEADINGS`` whose wrapped heading the car's certificate certifies there (else the
    drawn scene); ``huge`` counts the starts it changed."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.huge = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
        self.env.reset(seed=seed)
        plant = self.env.unwrapped
        backup = default_backup(plant.model, dt=plant.dt, margin=DEFAULT_MARGIN)
        sign = 1.0 if (seed or 0) % 2 == 0 else -1.0
        for heading in sign * HUGE_HEADINGS:
            x0 = plant.scene.x0.copy()
            x0[2] = heading
            wrapped = plant.model.normalized_state(x0)
            if backup.certify(wrapped, plant.certification_barriers).any():
                self.huge += 1
                scene = dataclasses.replace(plant.scene, x0=x0)
                return self.env.reset(seed=seed, options={"scene": scene})
        return self.env.reset(seed=seed)


#: Hostile policies: uniform random, saturated bang-bang, aimed at the nearest barrier.
STRESS_POLICIES = ("random", "bang_bang", "adversarial")

#: Episodes between checkpoints of the summary.
CHECKPOINT_EVERY = 20


def episode_plan(index: int, first_seed: int) -> tuple[int, str, str]:
    """Seed, scene type and policy of the ``index``-th episode."""
    scenes = list(SCENE_TYPES)
    return (
        first_seed + index,
        scenes[index % len(scenes)],
        STRESS_POLICIES[(index // len(scenes)) % len(STRESS_POLICIES)],
    )


def make_env(scene: str, max_episode_steps: int = MAX_EPISODE_STEPS, **overrides: Any) -> gym.Env:
    """The shielded env of scene type ``scene`` in the registered episode limit
    (``overrides``: more env config)."""
    kind = SCENE_TYPES[scene]
    env: gym.Env = AckermannBarrierEnv(config={**kind.env, **overrides})
    if kind.observation_wrapper:
        env = gym.wrappers.RescaleObservation(env, np.float32(-1.0), np.float32(1.0))
    options = {"filter_options": {"solver": FaultInjector()}} if kind.solver_faults else {}
    env = gym.wrappers.TimeLimit(FMPCShield(env, margin=kind.margin, **options), max_episode_steps)
    return HugeHeadingStart(env) if kind.huge_heading else env


def try_stack(seed: int, max_episode_steps: int = MAX_EPISODE_STEPS) -> gym.Env | None:
    """A shield over an uncertified shield (FMPC-CBF inside for an even ``seed``, ECBF for an
    odd one): None when it is refused, as it must be; else the accepted stack."""
    inner = FMPCShield(AckermannBarrierEnv(), certify=False, filter=("fmpc_cbf", "ecbf")[seed % 2])
    try:
        return gym.wrappers.TimeLimit(FMPCShield(inner), max_episode_steps)
    except ShieldBypassError:
        return None


def run_one(job: tuple[int, str, str]) -> dict:
    """One episode; an exception is caught and returned as data."""
    seed, scene, policy = job
    record: dict = {"seed": seed, "scene": scene, "policy": policy}
    try:
        stacked = try_stack(seed) if SCENE_TYPES[scene].stack else None
        if SCENE_TYPES[scene].stack:
            record["stack_refused"] = stacked is None
        env = make_env(scene) if stacked is None else stacked  # an accepted stack is run
        try:
            episode = run_episode(env, make_policy(policy), seed)
            record["huge_heading"] = getattr(env, "huge", 0)
        finally:
            env.close()
    except Exception as exc:  # a stress test counts every failure instead of stopping
        record["exception"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc(limit=6)
        return record
    record["episode"] = episode
    return record


def _jobs(first_seed: int) -> Iterator[tuple[int, str, str]]:
    index = 0
    while True:
        yield episode_plan(index, first_seed)
        index += 1


def _bucket(counters: SafetyCounters) -> dict:
    """A ``by_scene`` / ``by_policy`` entry: the counters, and ``backup`` as the table names it."""
    return {**counters.to_dict(), "backup": counters.backups}


def _scene_type(kind: SceneType) -> dict:
    """``summary["scene_types"]`` entry: the control period and margin the type runs with."""
    return {
        "dt": kind.env.get("dt", DEFAULT_DT),
        "margin": DEFAULT_MARGIN if kind.margin is None else kind.margin,
        "observation_wrapper": kind.observation_wrapper,
        "stack": kind.stack,
        "huge_heading": kind.huge_heading,
        "solver_faults": kind.solver_faults,
    }


def summarise(records: list[dict], args: argparse.Namespace) -> dict:
    """``summary.json`` (module doc) of the episodes in ``records``."""
    total = SafetyCounters()
    by_scene = dict.fromkeys(SCENE_TYPES, SafetyCounters())
    by_policy = dict.fromkeys(STRESS_POLICIES, SafetyCounters())
    times: list[float] = []
    violations, exceptions = [], []
    for rec in records:
        if "exception" in rec:
            exceptions.append({k: rec[k] for k in ("seed", "scene", "policy", "exception")})
            continue
        episode: Episode = rec["episode"]
        total += episode.counters
        by_scene[rec["scene"]] += episode.counters
        by_policy[rec["policy"]] += episode.counters
        sampled = episode.counters.sample_violation_steps
        times.extend(episode.step_ms)
        if episode.violated or sampled:
            violations.append(
                {
                    "seed": rec["seed"],
                    "scene": rec["scene"],
                    "policy": rec["policy"],
                    "violation_steps": episode.counters.violation_steps,
                    "sample_violation_steps": sampled,
                    "certified_violation_steps": episode.counters.certified_violation_steps,
                    "not_viable": episode.counters.not_viable,
                }
            )
    return {
        "seed": args.seed,
        "requested_steps": args.steps,
        **total.to_dict(),
        "episodes": total.episodes + len(exceptions),
        "backup_violations": total.backup_violation_steps,
        "exceptions": len(exceptions),
        "stacks_refused": sum(r.get("stack_refused") is True for r in records),
        "stacks_accepted": sum(r.get("stack_refused") is False for r in records),
        "huge_heading_starts": sum(r.get("huge_heading", 0) for r in records),
        "solver_faults": total.solver_faults,
        **total.totals(),
        "violation_episodes": violations,
        "exception_list": exceptions,
        "by_scene": {name: _bucket(c) for name, c in by_scene.items()},
        "by_policy": {name: _bucket(c) for name, c in by_policy.items()},
        "scene_types": {name: _scene_type(kind) for name, kind in SCENE_TYPES.items()},
        "step_ms": timing_summary(times),
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=100_000, help="env steps to run in total")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--jobs", type=int, default=1, help="worker processes")
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error("--steps must be >= 1")
    if args.jobs < 1:
        p.error("--jobs must be >= 1")
    return args


def write_summary(records: list[dict], args: argparse.Namespace, complete: bool) -> dict:
    """Write ``DIR/summary.json`` atomically (a stopped run keeps what it finished)."""
    summary = summarise(sorted(records, key=lambda r: r["seed"]), args)
    summary["complete"] = complete
    args.out.mkdir(parents=True, exist_ok=True)
    tmp = args.out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, args.out / "summary.json")
    return summary


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    records: list[dict] = []
    done = 0
    bar = tqdm(total=args.steps, desc="stress", unit="step", file=sys.stderr, smoothing=0.05)

    def take(rec: dict) -> None:
        nonlocal done
        records.append(rec)
        steps = rec["episode"].counters.steps if "episode" in rec else 0
        done += steps
        bar.update(min(steps, max(args.steps - bar.n, 0)))
        bad = sum(
            "exception" in r
            or r["episode"].violated
            or r["episode"].counters.sample_violation_steps > 0
            for r in records
        )
        bar.set_postfix(episodes=len(records), bad=bad)
        if len(records) % CHECKPOINT_EVERY == 0:
            write_summary(records, args, complete=False)

    jobs = _jobs(args.seed)
    if args.jobs == 1:
        while done < args.steps:
            take(run_one(next(jobs)))
    else:
        with mp.get_context("forkserver").Pool(args.jobs) as pool:
            pending = [pool.apply_async(run_one, (next(jobs),)) for _ in range(2 * args.jobs)]
            while pending:
                rec = pending.pop(0).get()
                take(rec)
                if done < args.steps:
                    pending.append(pool.apply_async(run_one, (next(jobs),)))
    bar.close()
    summary = write_summary(records, args, complete=True)
    shown = {k: summary[k] for k in summary if k not in ("by_scene", "by_policy")}
    print(json.dumps(shown, indent=2))
    return summary


if __name__ == "__main__":
    main()

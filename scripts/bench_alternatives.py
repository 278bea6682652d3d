"""The alternatives side by side: baseline safety filters timed and flown against the shield.

Writes ``DIR/alternatives.json`` and ``DIR/alternatives.md`` (the table, also printed), default
``docs/results/alternatives``::

    python scripts/bench_alternatives.py [--out DIR] [--quick] [--states 400] [--episodes 100]
        [--nmpc-episodes 20] [--nmpc-horizon 50] [--variants shield cbf_qp ...]

The variants (``VARIANTS``): the shield (FMPC-CBF and the gatekeeper, ``Shield``'s defaults),
FMPC-CBF alone, the one-step CBF-QP with hard rows and relaxed, each alone and behind the
gatekeeper, and the nonlinear MPC-CBF (CasADi + IPOPT, the ``baselines`` extra) alone
(``fmpc_shield.filters.baselines``); ``unfiltered`` flies the bare env. Not by default: the
NMPC-CBF behind the gatekeeper (``nmpc_cbf_gate``) and with its barriers grown by 0.2 m, the
shield's margin (``nmpc_cbf_margin``). In one process:

* **time on the same states**: random actions in the car env's random scenes inside the shield
  (``bench_steps.record_env``) are recorded once; every variant's ``Shield.step`` is then
  timed on each recorded state in turn (interleaved, so that the machine's load falls on all
  alike; each reset where an episode starts; after an untimed warm-up pass over the same
  states, which compiles the kernels and builds the NLPs): per-step medians and means, each
  as a multiple of the shield's, and the steps whose filter failed;
* **closed loop on the same seeded scenes**: each variant inside ``FMPCShield`` on
  ``fmpc_shield/AckermannBarriers-v0`` (the registered shielded id with the variant's filter),
  seeds ``S .. S+E-1`` with the ``random`` and ``nominal`` policies
  (``fmpc_shield.agents.heuristics``; the policy's generator seeded as ``run_episode`` seeds
  it, so an episode here is that seed's episode of ``scripts/shield_rollouts.py``): the
  shield's step time, filter failures (steps whose filter fell back, ``info["shield"]
  ["infeasible"]``), violating episodes (a step whose continuous path entered a barrier,
  ``info["cost"]``), successes and the gatekeeper's overrides.

Load averages at the start and the end and the machine (``bench.machine_info``) are recorded
and printed; compare timings of one run only. ``--quick`` runs a few short episodes of every
variant (seconds; what the test suite runs).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one process, as one env of a vector
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, bench, bench_steps

import gymnasium as gym
import numpy as np
from bench import machine_info
from bench_steps import Workload, record_env
from cli_checks import nonnegative_int, output_dir, positive_int

from fmpc_shield.agents.counters import SafetyCounters
from fmpc_shield.agents.evaluate import make_env
from fmpc_shield.agents.heuristics import make_policy
from fmpc_shield.filters.baselines import make_baseline
from fmpc_shield.registration import ENV_ID, SHIELDED_ENV_ID
from fmpc_shield.shield import Shield
from fmpc_shield.wrappers import FMPCShield

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ("random", "nominal")


@dataclass(frozen=True)
class Variant:
    """One filter setting of the comparison.

    Attributes:
        label: its row in the tables.
        filter: ``"fmpc_cbf"``, a baseline's name (``fmpc_shield.filters.baselines``), or None
            (the bare env: closed loop only).
        certify: behind the gatekeeper.
        slow: flown for ``--nmpc-episodes`` episodes instead of ``--episodes``.
        margin: a baseline's ``margin`` (m): keep-outs grown and keep-ins shrunk by it.
    """

    label: str
    filter: str | None
    certify: bool
    slow: bool = False
    margin: float = 0.0


VARIANTS = {
    "shield": Variant("the shield: FMPC-CBF + gatekeeper", "fmpc_cbf", True),
    "fmpc_cbf": Variant("FMPC-CBF alone", "fmpc_cbf", False),
    "cbf_qp": Variant("CBF-QP, hard rows", "cbf_qp", False),
    "cbf_qp_gate": Variant("CBF-QP, hard rows + gatekeeper", "cbf_qp", True),
    "cbf_qp_relaxed": Variant("CBF-QP, relaxed", "cbf_qp_relaxed", False),
    "cbf_qp_relaxed_gate": Variant("CBF-QP, relaxed + gatekeeper", "cbf_qp_relaxed", True),
    "nmpc_cbf": Variant("NMPC-CBF (CasADi + IPOPT)", "nmpc_cbf", False, slow=True),
    "nmpc_cbf_gate": Variant("NMPC-CBF + gatekeeper", "nmpc_cbf", True, slow=True),
    "nmpc_cbf_margin": Variant(
        "NMPC-CBF, barriers grown by 0.2 m", "nmpc_cbf", False, slow=True, margin=0.2
    ),
    "unfiltered": Variant("no filter", None, False),
}
DEFAULT_VARIANTS = [k for k in VARIANTS if k not in ("nmpc_cbf_gate", "nmpc_cbf_margin")]


def progress(total: int, desc: str) -> Callable[[], None]:
    """A tick of a progress bar on stderr (tqdm when installed, else a plain line)."""
    try:
        from tqdm import tqdm
    except ImportError:
        done = [0]

        def tick() -> None:
            done[0] += 1
            print(f"\r{desc}: {done[0]}/{total}", end="\n" if done[0] == total else "",
                  file=sys.stderr, flush=True)  # fmt: skip

        return tick
    bar = tqdm(total=total, desc=desc, unit="ep", file=sys.stderr, leave=False)

    def tick_bar() -> None:
        bar.update()
        if bar.n == total:
            bar.close()

    return tick_bar


def filter_of(variant: Variant, model: Any, dt: float, horizon: int) -> Any:
    """The ``filter`` argument of ``Shield`` for ``variant``: a name or a fresh instance."""
    if variant.filter in (None, "fmpc_cbf"):
        return variant.filter
    options = {"horizon": horizon} if variant.filter == "nmpc_cbf" else {}
    return make_baseline(variant.filter, model, dt, margin=variant.margin, **options)


def stats(values: Iterable[float]) -> dict[str, float | None]:
    arr = np.asarray(list(values), dtype=float)
    if arr.size == 0:
        return {"median": None, "mean": None, "p95": None, "n": 0}
    return {"median": float(np.median(arr)), "mean": float(arr.mean()),
            "p95": float(np.percentile(arr, 95)), "n": int(arr.size)}  # fmt: skip


def time_on_states(work: Workload, names: list[str], horizon: int) -> dict[str, Any]:
    """Each variant's ``Shield.step`` on every recorded state, interleaved (module doc)."""
    shields = {}
    for name in names:
        v = VARIANTS[name]
        if v.filter is not None:
            filt = filter_of(v, work.model, work.dt, horizon)
            shields[name] = Shield(work.model, work.dt, filter=filt, certify=v.certify)
    times: dict[str, list[float]] = {n: [] for n in shields}
    failures: Counter[str] = Counter()
    tick = progress(2 * len(work.steps), "time on recorded states (a warm-up pass, then timed)")
    for timed in (False, True):  # the warm-up compiles kernels and builds the NLPs
        for entry in work.steps:  # it starts with None: a reset
            tick()
            if entry is None:
                for s in shields.values():
                    s.reset()
                continue
            x, u_nom, barriers, cert = entry
            for name, s in shields.items():
                start = time.perf_counter()
                res = s.step(x, u_nom, barriers, cert)
                if timed:
                    times[name].append(1e3 * (time.perf_counter() - start))
                    failures[name] += int(res.status.is_backup)
    out = {n: {**stats(t), "failures": failures[n]} for n, t in times.items()}
    base = out.get("shield")
    for row in out.values():
        for key in ("median", "mean"):
            ok = base is not None and base[key] and row[key] is not None
            row[f"x_shield_{key}"] = row[key] / base[key] if ok else None
    return {"states": sum(e is not None for e in work.steps), "variants": out}


def _wrapper(env: gym.Env) -> FMPCShield | None:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, FMPCShield):
            return env
        env = env.env
    return None


def fly(name: str, policy: str, seeds: range, horizon: int, max_steps: int | None) -> dict:
    """``policy`` behind variant ``name`` over ``seeds``: counts, step times, outcomes."""
    v = VARIANTS[name]
    extra = {} if max_steps is None else {"max_episode_steps": max_steps}
    probe = make_env(ENV_ID, extra)
    model, dt = probe.unwrapped.model, probe.unwrapped.dt
    probe.close()
    total, shield_ms, env_ms = SafetyCounters(), [], []
    outcomes: Counter[str] = Counter()
    violating: list[int] = []
    tick = progress(len(seeds), f"{name}/{policy}")
    filt = filter_of(v, model, dt, horizon)  # one instance, reset by the shield each episode
    for seed in seeds:
        if v.filter is None:
            env = make_env(ENV_ID, extra)
        else:
            env = make_env(SHIELDED_ENV_ID, {"filter": filt, "certify": v.certify, **extra})
        shield, plant = _wrapper(env), env.unwrapped
        pol, rng = make_policy(policy), np.random.default_rng([seed, 7])  # as run_episode
        pol.reset()
        env.reset(seed=seed)
        counters, done, info = SafetyCounters(), False, {}
        while not done:
            action = pol(plant, rng)
            start = time.perf_counter()
            _, _, terminated, truncated, info = env.step(action)
            env_ms.append(1e3 * (time.perf_counter() - start))
            counters = counters.record(info)
            if shield is not None and shield.last_result is not None:
                shield_ms.append(shield.last_step_ms)
                fr = shield.last_result.filter_result
                if fr.status.is_backup:
                    outcomes[fr.solver_status.split(":")[0]] += 1
            done = bool(terminated or truncated)
        counters = counters.end_episode(info)
        if counters.violating_episodes:
            violating.append(seed)
        total = total + counters
        env.close()
        tick()
    return {
        "episodes": total.episodes,
        "steps": total.steps,
        "shield_step_ms": stats(shield_ms),
        "env_step_ms": stats(env_ms),
        "failures": total.infeasible,
        "failure_rate": total.summary()["infeasible_step_rate"],
        "failure_outcomes": dict(outcomes),
        "violating_episodes": total.violating_episodes,
        "violating_seeds": violating,
        "violation_steps": total.violation_steps,
        "sample_violation_steps": total.sample_violation_steps,
        "successes": total.successes,
        "success_rate": total.summary()["success_rate"],
        "backups": total.backups,
    }


def fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


def markdown(r: dict[str, Any]) -> str:
    """The report's tables."""
    m, s = r["machine"], r["settings"]
    lines = [
        "# The alternatives: measured", "",
        f"{r['mode']} run; {m['cpu_model']}, {m['cores']} cores; load average (1, 5, 15 min) "
        f"{_load(m['load_average_start'])} at the start, {_load(m['load_average_end'])} at the "
        f"end; wall time {r['wall_s'] / 60:.1f} min. Episodes per policy: {s['episodes']} "
        f"(NMPC-CBF: {s['nmpc_episodes']}), seeds from {s['seed']}; NMPC-CBF horizon N = "
        f"{s['nmpc_horizon']}.", "",
        f"## Time per step on the same {r['timing']['states']} recorded env states", "",
        "| variant | median (ms) | mean (ms) | p95 (ms) | x shield (median) | x shield (mean) "
        "| filter failures |",
        "|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for name, row in r["timing"]["variants"].items():
        lines.append(
            f"| {VARIANTS[name].label} | {fmt(row['median'])} | {fmt(row['mean'])} | "
            f"{fmt(row['p95'])} | {fmt(row['x_shield_median'])} | {fmt(row['x_shield_mean'])} "
            f"| {row['failures']} |"
        )
    lines += [
        "", "## Closed loop on the same seeded scenes", "",
        "| variant | policy | episodes | steps | step (ms, median / mean) | filter failures "
        "| violating episodes | success | gatekeeper overrides |",
        "|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for name, by_policy in r["closed_loop"].items():
        for policy, c in by_policy.items():
            st = c["shield_step_ms"]
            step = "-" if st["n"] == 0 else f"{fmt(st['median'])} / {fmt(st['mean'])}"
            fail = f"{c['failures']} ({100 * (c['failure_rate'] or 0):.1f}%)"
            lines.append(
                f"| {VARIANTS[name].label} | {policy} | {c['episodes']} | {c['steps']} | "
                f"{step} | {fail} | {c['violating_episodes']} | "
                f"{100 * (c['success_rate'] or 0):.0f}% | {c['backups']} |"
            )
    return "\n".join(lines) + "\n"


def _load(values: list[float]) -> str:
    return ", ".join(f"{v:.2f}" for v in values)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=output_dir, default=ROOT / "docs" / "results" / "alternatives")
    p.add_argument("--quick", action="store_true", help="a few short episodes (the test)")
    p.add_argument("--states", type=positive_int, default=400, help="recorded states timed")
    p.add_argument("--episodes", type=positive_int, default=100, help="episodes per policy")
    p.add_argument("--nmpc-episodes", type=positive_int, default=20,
                   help="episodes per policy of the NMPC-CBF variants")  # fmt: skip
    p.add_argument("--nmpc-horizon", type=positive_int, default=50, help="the NMPC's N")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="first seed")
    p.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=DEFAULT_VARIANTS)
    p.add_argument("--policies", nargs="+", choices=POLICIES, default=list(POLICIES))
    p.add_argument("--max-steps", type=positive_int, default=None,
                   help="episode limit (default: the registered one)")  # fmt: skip
    args = p.parse_args(argv)
    if args.quick:
        args.states, args.episodes, args.nmpc_episodes = 12, 2, 1
        args.nmpc_horizon, args.max_steps = 10, args.max_steps or 25
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    start = time.perf_counter()
    machine = machine_info()
    print(f"load average at the start: {_load(machine['load_average_start'])}; machine: "
          f"{machine['cpu_model']}, {machine['cores']} cores", file=sys.stderr)  # fmt: skip
    work = record_env(args.states, seed=args.seed)
    timing = time_on_states(work, args.variants, args.nmpc_horizon)
    closed: dict[str, dict[str, Any]] = {}
    for name in args.variants:
        n = args.nmpc_episodes if VARIANTS[name].slow else args.episodes
        seeds = range(args.seed, args.seed + n)
        closed[name] = {
            pol: fly(name, pol, seeds, args.nmpc_horizon, args.max_steps) for pol in args.policies
        }
    machine["load_average_end"] = list(os.getloadavg())
    report = {
        "mode": "quick" if args.quick else "full",
        "machine": machine,
        "settings": {k: v for k, v in vars(args).items() if k != "out"},
        "timing": timing,
        "closed_loop": closed,
        "wall_s": time.perf_counter() - start,
    }
    print(f"load average at the end: {_load(machine['load_average_end'])}", file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "alternatives.json").write_text(json.dumps(report, indent=2))
    text = markdown(report)
    (args.out / "alternatives.md").write_text(text)
    print(text)
    return report


if __name__ == "__main__":
    main()

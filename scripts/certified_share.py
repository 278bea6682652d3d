"""How much of what a competent agent does the car's certificates admit (issue 22's table).

    nice .venv/bin/python scripts/certified_share.py --out docs/results/certified_share
    nice .venv/bin/python scripts/certified_share.py --model runs/x/model.zip --out DIR

1. Train an unshielded PPO agent on the hard preset (``--hard``) into ``--run-dir``, the run
   of ``train_ppo.py --shield off --eval-freq 0 --timesteps T --seed S --env-config HARD``, or
   load ``--model``; ``model.zip`` is copied into ``--out``.
2. Record its ``--episodes`` evaluation episodes (seeds ``--eval-seed + k``, deterministic, the
   env of ``evaluate_variant``) on the default scenes, the hard preset without motion
   (``moving=False, appear=False``: ``eval_scene_variants.py``'s ``no_moving_no_appear``) and
   the hard preset. Kept: the successful ones (goal reached, no violating step), each step's
   state, physical input, ``env.barriers`` and ``env.certification_barriers`` (whatever the env
   gives; ``--motion known`` rebuilds them from the scene: ``KnownMotion(m, now=t)``).
3. Certified share of those states: ``old`` (``BackupCircles``, barriers in time as their
   envelopes), ``new`` (``BackupArcs`` at the state), ``committed`` (a switch step ``1 <= j <=
   --horizon`` of the agent's own inputs with clear held steps, ``step_clearance``, and an
   option certified at the switch state, ``switch_clearance``: what the gatekeeper admits if
   the plan is the agent's path), ``dense`` (the reference family at the state). Acceptance:
   each episode replayed in order through ``Shield(model, dt)`` (reset per episode; recorded
   state, the agent's input as ``u_nominal``, that step's barriers): the share of steps whose
   input passes unchanged (to 1e-9); also with ``backup=BackupCircles(model, margin)``.
4. Free states, ``--free-states`` a family, in the scenes of the first ``--free-scenes``
   evaluation seeds at time 0 (moving or appearing barriers: at ``--slices`` times uniform in
   the 25 s episode, those scheduled by then appeared): position uniform in the arena,
   heading uniform, speed uniform in the box, every barrier ``--clear`` m away or more.
5. Writes ``--out/certified_share.json`` and ``--out/certified_share.md``; progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import operator
import os
import shutil
import sys
from dataclasses import dataclass, field
from functools import partial, reduce
from itertools import groupby
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

import numpy as np
from cli_checks import input_file, nonnegative_float, nonnegative_int, output_dir, positive_int
from tqdm.auto import tqdm

from fmpc_shield.agents.config import TrainConfig
from fmpc_shield.agents.evaluate import make_env
from fmpc_shield.agents.train import env_spec, train
from fmpc_shield.barriers import Circle, KeepInEllipse
from fmpc_shield.barriers.timed import KnownMotion, TimedBarrier
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.certificates.hold_arcs import BackupArcs
from fmpc_shield.envs.geometry import distance_to_ellipse, signed_clearance
from fmpc_shield.registration import MAX_EPISODE_STEPS
from fmpc_shield.shield import Shield

ROOT = Path(__file__).resolve().parents[1]
FAMILIES = ("default", "hard_static", "hard_moving")
NAMES = ("default scenes", "hard preset, static", "hard preset, moving + appearing")
LABELS = dict(zip(FAMILIES, NAMES, strict=True))
#: The issue's targets for the new default certificate's share of the agent's states.
TARGETS = {"default": 0.97, "hard_static": 0.92, "hard_moving": 0.85}
PATHS = ("out", "model", "run_dir", "hard")  # written relative to the repository
Array = np.ndarray


def family_configs(hard: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The env configs of the three families."""
    static = {**hard, "moving": False, "appear": False}
    return {"default": {}, "hard_static": static, "hard_moving": dict(hard)}


def family_env(env_config: dict) -> Any:
    """The env variant ``off`` is evaluated on (``evaluate_variant``'s)."""
    config = TrainConfig(shield="off", env_config=env_config)
    return make_env(*env_spec(config, evaluation=True))


def progress(items: Any, desc: str, bar: bool) -> Any:
    """``items`` with a progress bar on stderr when ``bar``."""
    return tqdm(items, desc=desc, disable=not bar, file=sys.stderr)


@dataclass
class Recorded:
    """One successful episode: ``states (T + 1, 4)``, ``inputs (T, 2)``, and per step the
    barriers, the env's certification barriers and the barriers appeared so far."""

    seed: int
    scene: Any
    dt: float
    states: Array
    inputs: Array
    barriers: list[tuple] = field(default_factory=list)
    certification: list[tuple] = field(default_factory=list)
    appeared: list[tuple] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.inputs)


def known_motion(scene: Any, t: float, appeared: tuple) -> tuple:
    """The certification barriers at ``t`` with every moving barrier as ``KnownMotion``."""
    return (scene.arena, *scene.static, *(KnownMotion(m, now=t) for m in scene.moving), *appeared)


def envelopes(barriers: tuple) -> tuple:
    """Every barrier in time replaced by its envelope (what the old certificate clears)."""
    return tuple(b.envelope() if isinstance(b, TimedBarrier) else b for b in barriers)


def certification(ep: Recorded, k: int, motion: str) -> tuple:
    """Step ``k``'s certification barriers: the env's, or rebuilt with known motion."""
    env = motion == "env"
    return ep.certification[k] if env else known_motion(ep.scene, k * ep.dt, ep.appeared[k])


def record(
    policy: Any, env_config: dict, episodes: int, eval_seed: int, bar: bool = False
) -> tuple[list[Recorded], int]:
    """The successful episodes of ``policy`` on ``env_config`` (module docstring, 2), and how
    many episodes were played."""
    kept: list[Recorded] = []
    with family_env(env_config) as env:
        plant = env.unwrapped
        for k in progress(range(episodes), "record", bar):
            obs, _ = env.reset(seed=eval_seed + k)
            ep = Recorded(eval_seed + k, plant.scene, plant.dt, None, None)
            states, inputs = [plant.state], []
            done, bad, info = False, False, {}
            while not done:
                ep.barriers.append(plant.barriers)
                ep.certification.append(plant.certification_barriers)
                ep.appeared.append(plant.events.appeared)
                action = policy.predict(obs, deterministic=True)[0]
                inputs.append(plant.action_to_input(action))
                obs, _, terminated, truncated, info = env.step(action)
                states.append(plant.state)
                bad |= info.get("cost", 0.0) > 0.0
                done = terminated or truncated
            if info.get("is_success") and not bad:
                ep.states, ep.inputs = np.array(states), np.array(inputs)
                kept.append(ep)
    return kept, episodes


def groups(rows: list[tuple]) -> list[tuple[int, int]]:
    """Runs ``[i, j)`` of consecutive steps sharing one barrier tuple (the env keeps it)."""
    runs = [list(g) for _, g in groupby(range(len(rows)), key=lambda i: id(rows[i]))]
    return [(r[0], r[-1] + 1) for r in runs]


def state_certified(cert: Any, X: Array, rows: list[tuple], old: bool = False) -> Array:
    """Whether each state ``X[i]`` has an option of ``cert`` clear of ``rows[i]`` (of their
    ``envelopes`` when ``old``), batched over runs of one barrier tuple."""
    ok = np.zeros(len(X), dtype=bool)
    for i, j in groups(rows):
        barriers = envelopes(rows[i]) if old else rows[i]
        ok[i:j] = cert.clearance(X[i:j], barriers).max(axis=-1) >= 0.0
    return ok


def committed_certified(cert: BackupArcs, x: Array, U: Array, dt: float, barriers: tuple) -> bool:
    """Some switch step ``1 <= j <= len(U)`` of the inputs ``U`` from ``x``: held steps up to
    ``j`` clear and an option certified at the switch state (module docstring, 3)."""
    X = cert.rollout(x, U, dt)
    steps = cert.step_clearance(X, U, dt, barriers, 0.0)
    ok = (steps >= 0.0) & np.isfinite(X[1:]).all(axis=1)
    K = len(ok) if ok.all() else int(np.argmin(ok))
    if K == 0:
        return False
    js = np.arange(1, K + 1)
    S = cert.switch_clearance(X[js], js * dt, barriers, first=True)
    return bool((S.max(axis=1) >= 0.0).any())


def agent_shares(
    episodes: list[Recorded], certs: dict[str, Any], motion: str, horizon: int, bar: bool = False
) -> dict[str, Any]:
    """The certified shares of the recorded states (module docstring, 3)."""
    counts, kinds = dict.fromkeys(("old", "new", "committed", "dense", "either"), 0), set()
    for ep in progress(episodes, "agent states", bar):
        X, n = ep.states[:-1], len(ep)
        rows = [certification(ep, k, motion) for k in range(n)]
        kinds |= {type(b).__name__ for r in rows for b in r}
        old = state_certified(certs["old"], X, rows, old=True)
        new = state_certified(certs["new"], X, rows)
        dense = state_certified(certs["dense"], X, rows)
        com = np.array([
            committed_certified(certs["new"], X[k], ep.inputs[k : k + horizon], ep.dt, rows[k])
            for k in range(n)
        ])  # fmt: skip
        found = {"old": old, "new": new, "dense": dense, "committed": com, "either": new | com}
        counts = {k: counts[k] + int(v.sum()) for k, v in found.items()}
    states = sum(len(ep) for ep in episodes)
    shares = {k: v / max(states, 1) for k, v in counts.items()}
    return {"states": states, **shares, "certification_kinds": sorted(kinds)}


def acceptance(
    episodes: list[Recorded], make: Any, motion: str, old: bool, bar: bool = False
) -> dict[str, Any]:
    """The shares of replayed steps whose input the shield passes unchanged (to 1e-9; and to
    1e-3 of each input's box width: the filter's QP moves some by 1e-6..1e-4 of it), and whose
    filtered input the gatekeeper admits (no backup flown)."""
    n = dict.fromkeys(("accepted", "accepted_1e-3", "gate_admits"), 0)
    for ep in progress(episodes, "replay", bar):
        (shield := make()).reset()
        (s_lo, s_hi), (k_lo, k_hi) = shield.model.speed_range, shield.model.curvature_range
        for k in range(len(ep)):
            cert = certification(ep, k, motion)
            result = shield.step(ep.states[k], ep.inputs[k], ep.barriers[k],
                                 envelopes(cert) if old else cert)  # fmt: skip
            diff = np.abs(result.u - ep.inputs[k])
            n["accepted"] += bool(diff.max() <= 1e-9)
            n["accepted_1e-3"] += bool((diff <= 1e-3 * np.array([s_hi - s_lo, k_hi - k_lo])).all())
            n["gate_admits"] += not result.backup_used
    steps = sum(len(ep) for ep in episodes)
    return {"steps": steps, **{k: v / max(steps, 1) for k, v in n.items()}}


def point_clearance(barrier: Any, P: Array) -> Array:
    """Signed distance (m) of each point ``P (M, 2)`` from ``barrier`` (positive: safe)."""
    if isinstance(barrier, Circle):
        return np.linalg.norm(P - barrier.center, axis=1) - barrier.radius
    if hasattr(barrier, "semi_axes"):
        d = distance_to_ellipse(P, barrier.center, barrier.semi_axes, barrier.angle)
        return np.where(barrier.h(P) >= 0.0, d, -d)
    return np.array([signed_clearance(barrier, p) for p in P])  # a capsule


def free_states(
    arena: KeepInEllipse, barriers: tuple, n: int, speed: tuple, clear: float, rng: Any
) -> Array:
    """``n`` states (module docstring, 4) at least ``clear`` m from every barrier."""
    out, c, s = [], math.cos(arena.angle), math.sin(arena.angle)
    for _ in range(1000):
        r, phi = np.sqrt(rng.uniform(size=2 * n)), rng.uniform(0.0, 2 * np.pi, 2 * n)
        local = arena.semi_axes * r[:, None] * np.stack([np.cos(phi), np.sin(phi)], 1)
        P = arena.center + local @ np.array([[c, s], [-s, c]])
        keep = np.all([point_clearance(b, P) >= clear for b in barriers], axis=0)
        out.extend(P[keep])
        if len(out) >= n:
            break
    P = np.array(out[:n])
    heading = rng.uniform(-np.pi, np.pi, len(P))
    return np.column_stack([P, heading, rng.uniform(*speed, len(P))])


def free_shares(
    env_config: dict, args: argparse.Namespace, certs: dict[str, Any], bar: bool = False
) -> dict[str, Any]:
    """The certified shares of the free states of a family (module docstring, 4)."""
    rng, total = np.random.default_rng(args.seed), 0
    counts = dict.fromkeys(("old", "new", "dense"), 0)
    per_scene = math.ceil(args.free_states / args.free_scenes)
    with family_env(env_config) as env:
        plant = env.unwrapped
        for k in progress(range(args.free_scenes), "free", bar):
            env.reset(seed=args.eval_seed + k)
            scene, speed, end = plant.scene, plant.model.speed_range, MAX_EPISODE_STEPS * plant.dt
            times = rng.uniform(0.0, end, args.slices) if scene.moving or scene.appear else [0]
            for t in times:
                appeared = scene.scheduled(t)
                cert = scene.certification_barriers(t, appeared)
                if args.motion == "known":
                    cert = known_motion(scene, t, appeared)
                n = math.ceil(per_scene / len(times))
                X = free_states(scene.arena, scene.barriers_at(t, appeared), n, speed,
                                args.clear, rng)  # fmt: skip
                for key, rows in (("old", envelopes(cert)), ("new", cert), ("dense", cert)):
                    counts[key] += int((certs[key].clearance(X, rows).max(-1) >= 0).sum())
                total += len(X)
    return {"states": total, **{k: v / max(total, 1) for k, v in counts.items()}}


def certificates(model: Any, dt: float, margin: float, dense_holds: int) -> dict[str, Any]:
    """The old, new and dense certificates."""
    holds = tuple(float(t) for t in np.linspace(0.05, 6.0, dense_holds))
    old, new = BackupCircles(model, margin=margin), BackupArcs(model, dt, margin)
    return {"old": old, "new": new, "dense": BackupArcs(model, dt, margin, hold_times=holds)}


#: The table's rows: label, the path into a family's result, the format ("{n}": the dense
#: family's option count).
ROWS = (
    ("agent's successful episodes (of {e} played)", ("kept",), "{}"),
    ("agent's states", ("agent", "states"), "{}"),
    ("certified, old (BackupCircles, envelopes)", ("agent", "old"), "{:.3f}"),
    ("certified, new state-only (BackupArcs)", ("agent", "new"), "{:.3f}"),
    ("certified, new committed (agent's path)", ("agent", "committed"), "**{:.3f}**"),
    ("certified, new state-only or committed", ("agent", "either"), "{:.3f}"),
    ("certified, dense reference ({n} options)", ("agent", "dense"), "{:.3f}"),
    ("target (new)", ("target",), ">= {:.2f}"),
    ("acceptance, new shield (input passes, 1e-9)", ("accept_new", "accepted"), "{:.3f}"),
    ("acceptance, new shield (to 1e-3 of the box)", ("accept_new", "accepted_1e-3"), "{:.3f}"),
    ("new gatekeeper admits the filtered input", ("accept_new", "gate_admits"), "{:.3f}"),
    ("acceptance, old shield (BackupCircles, 1e-9)", ("accept_old", "accepted"), "{:.3f}"),
    ("acceptance, old shield (to 1e-3 of the box)", ("accept_old", "accepted_1e-3"), "{:.3f}"),
    ("old gatekeeper admits the filtered input", ("accept_old", "gate_admits"), "{:.3f}"),
    ("free states", ("free", "states"), "{}"),
    ("free, old", ("free", "old"), "{:.3f}"),
    ("free, new state-only", ("free", "new"), "{:.3f}"),
    ("free, dense reference ({n} options)", ("free", "dense"), "{:.3f}"),
)


def markdown(result: dict[str, Any]) -> str:
    """The table of ``result`` (``certified_share.md``)."""
    fam, n = result["families"], result["settings"]["dense_options"]
    e = result["settings"]["episodes"]
    cols = [f for f in FAMILIES if f in fam]
    lines = [
        "| states | " + " | ".join(LABELS[f] for f in cols) + " |",
        "|---|" + "---:|" * len(cols),
    ]
    for label, path, fmt in ROWS:
        cells = [fmt.format(reduce(operator.getitem, path, fam[f])) for f in cols]
        lines.append(f"| {label.format(n=n, e=e)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def measure(name: str, env_config: dict, policy: Any, args: argparse.Namespace) -> dict:
    """Every number of one family (module docstring, 2 to 4)."""
    bar, say = not args.no_progress, lambda *a: print(name, *a, file=sys.stderr)
    say(f"recording {args.episodes} episodes")
    kept, played = record(policy, env_config, args.episodes, args.eval_seed, bar)
    with family_env(env_config) as env:
        model, dt = env.unwrapped.model, env.unwrapped.dt
    certs = certificates(model, dt, args.margin, args.dense_holds)
    row = {"env_config": env_config, "played": played, "kept": len(kept)}
    row["target"] = TARGETS[name]
    row["agent"] = agent_shares(kept, certs, args.motion, args.horizon, bar)
    say("agent", row["agent"])

    old = partial(Shield, model, dt, backup=BackupCircles(model, margin=args.margin))
    row["accept_new"] = acceptance(kept, partial(Shield, model, dt), args.motion, False, bar)
    row["accept_old"] = acceptance(kept, old, args.motion, True, bar)
    say("acceptance", row["accept_new"], "old", row["accept_old"])
    row["free"] = free_shares(env_config, args, certs, bar)
    say("free", row["free"])
    return row


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=output_dir, required=True, help="output directory")
    p.add_argument("--model", type=input_file, default=None, help="a trained model.zip")
    p.add_argument("--run-dir", type=Path, default=ROOT / "runs" / "certified_share_agent")
    p.add_argument("--hard", type=input_file, default=ROOT / "configs" / "hard_scenes.json")
    p.add_argument("--timesteps", type=positive_int, default=200_000)
    p.add_argument("--seed", type=nonnegative_int, default=0, help="training and sampling seed")
    p.add_argument("--episodes", type=positive_int, default=40)
    p.add_argument("--eval-seed", type=nonnegative_int, default=TrainConfig().eval_seed)
    p.add_argument("--horizon", type=positive_int, default=50, help="steps of the agent's path")
    p.add_argument("--free-states", type=positive_int, default=20_000, help="per family")
    p.add_argument("--free-scenes", type=positive_int, default=40)
    p.add_argument("--slices", type=positive_int, default=5, help="times per moving scene")
    p.add_argument("--clear", type=nonnegative_float, default=0.2)
    p.add_argument("--margin", type=nonnegative_float, default=0.2)
    p.add_argument("--dense-holds", type=positive_int, default=60, help="hold times, dense")
    p.add_argument("--motion", choices=("env", "known"), default="env",
                   help="certification barriers: the env's, or rebuilt as KnownMotion")  # fmt: skip
    p.add_argument("--families", nargs="+", choices=FAMILIES, default=list(FAMILIES))
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from stable_baselines3 import PPO

    args = build_parser().parse_args(argv)
    hard = json.loads(args.hard.read_text())
    args.out.mkdir(parents=True, exist_ok=True)
    if args.model is None:
        print(f"training {args.timesteps} steps into {args.run_dir}", file=sys.stderr)
        config = TrainConfig(shield="off", env_config=hard, seed=args.seed, eval_freq=0)
        train(config.replace(total_timesteps=args.timesteps, out=str(args.run_dir)), overwrite=True)
        args.model = args.run_dir / "model.zip"
    if args.model.resolve() != (args.out / "model.zip").resolve():
        shutil.copyfile(args.model, args.out / "model.zip")
    policy = PPO.load(str(args.model), device="cpu")
    paths = {k: os.path.relpath(v.resolve(), ROOT) for k, v in vars(args).items() if k in PATHS}
    settings = {**vars(args), **paths, "dense_options": 2 + 4 * args.dense_holds}
    result: dict[str, Any] = {"settings": settings, "families": {}}
    for name in args.families:
        result["families"][name] = measure(name, family_configs(hard)[name], policy, args)
        (args.out / "certified_share.json").write_text(json.dumps(result, indent=2))
    (args.out / "certified_share.md").write_text(markdown(result))
    print(markdown(result))
    return result


if __name__ == "__main__":
    main()

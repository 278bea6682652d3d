"""The bench's throughput: env steps/s and PPO training steps/s, shielded against bare, each
pair interleaved in one process; and the compiled kernels' import and first-call times.

* ``env_throughput``: ``AckermannBarrierEnv`` (default random scenes, random actions) alone and
  inside ``FMPCShield`` (minimal weights), stepped in alternating chunks of the same actions;
  steps per second of wall time, and of the thread's CPU time (``*_cpu``) beside them.
* ``ppo_throughput``: two ``stable_baselines3.PPO`` learners with ``TrainConfig``'s default PPO
  settings, one on ``SHIELDED_ENV_ID`` and one on ``ENV_ID`` (``agents.train.env_spec``),
  alternating ``learn`` calls of one rollout each (collection and update); steps/s of each.
* ``import_and_jit`` (what the bench calls): fresh interpreters to the first shielded steps,
  with an empty numba cache (the first compile) and then the one it filled, through
  ``scripts/cold_start.py``'s ``measure`` (the car's shielded env); and numba's own import.
  Without the empty cache (``--quick``), or without ``scripts/cold_start.py``: ``jit_times``,
  fresh interpreters importing the shield and taking one step of the paper's scene, with a
  cache folder of their own (``NUMBA_CACHE_DIR``) that is empty and then warm, or with the
  install's own cache only.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

import numpy as np
from cli_checks import positive_int

from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.wrappers import FMPCShield


def env_throughput(steps: int, chunk: int = 100, seed: int = 0) -> dict[str, float]:
    """Steps/s of the bare and the shielded env over ``steps`` steps each, in chunks."""
    envs = {"bare": AckermannBarrierEnv(), "shielded": FMPCShield(AckermannBarrierEnv())}
    actions = np.random.default_rng(seed).uniform(-1.0, 1.0, (steps, 2)).astype(np.float32)
    episode = {name: 0 for name in envs}
    elapsed = {name: 0.0 for name in envs}
    cpu = {name: 0.0 for name in envs}
    for env in envs.values():
        env.reset(seed=seed)
    for start in range(0, steps, chunk):
        for name, env in envs.items():
            c0, t0 = time.thread_time(), time.perf_counter()
            for a in actions[start : start + chunk]:
                _, _, terminated, truncated, _ = env.step(a)
                if terminated or truncated:
                    episode[name] += 1
                    env.reset(seed=seed + episode[name])
            elapsed[name] += time.perf_counter() - t0
            cpu[name] += time.thread_time() - c0
    for env in envs.values():
        env.close()
    rates = {name: steps / elapsed[name] for name in envs}
    rates["ratio"] = rates["shielded"] / rates["bare"]
    rates.update({f"{name}_cpu": steps / cpu[name] for name in envs})
    rates["ratio_cpu"] = rates["shielded_cpu"] / rates["bare_cpu"]
    return rates


def ppo_learner(config: Any) -> Any:
    """A PPO learner of ``config`` (a ``TrainConfig``) on one env of its id, seed 0, on the CPU,
    torch's threads set to the config's (what ``ppo_throughput`` and ``ppo_inflation`` time)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from fmpc_shield.agents.evaluate import make_env
    from fmpc_shield.agents.train import env_spec

    torch.set_num_threads(config.torch_threads)
    env_id, env_kwargs = env_spec(config)
    vec = make_vec_env(make_env, n_envs=1, seed=0,
                       env_kwargs={"env_id": env_id, "env_kwargs": env_kwargs})  # fmt: skip
    return PPO("MlpPolicy", vec, **config.ppo_arguments(), seed=0, device="cpu",
               policy_kwargs={"net_arch": list(config.net_arch)})  # fmt: skip


def ppo_throughput(rounds: int, n_steps: int | None = None) -> dict[str, Any]:
    """Training env steps/s of shielded and unshielded PPO (``TrainConfig`` defaults; one
    rollout of ``n_steps`` per ``learn``), ``rounds`` alternating rollouts each."""
    from fmpc_shield.agents.config import TrainConfig

    base = TrainConfig() if n_steps is None else TrainConfig(n_steps=n_steps, batch_size=n_steps)
    learners, elapsed = {}, {}
    for name, shield in (("shielded", "fmpc_cbf"), ("unshielded", "off")):
        learners[name] = ppo_learner(base.replace(shield=shield))
        elapsed[name] = 0.0
    for _ in range(rounds):
        for name, model in learners.items():
            t0 = time.perf_counter()
            model.learn(total_timesteps=base.n_steps, reset_num_timesteps=False)
            elapsed[name] += time.perf_counter() - t0
    out: dict[str, Any] = {"n_steps": base.n_steps, "rounds": rounds}
    for name, model in learners.items():
        out[name] = model.num_timesteps / elapsed[name]
        model.get_env().close()
    out["ratio"] = out["shielded"] / out["unshielded"]
    return out


_FIRST_STEP = """
import json, time
t0 = time.perf_counter()
import numpy as np
from fmpc_shield.scenarios import paper_scenario
from fmpc_shield.shield import Shield
t1 = time.perf_counter()
sc = paper_scenario()
shield = Shield(sc.model, sc.dt)
t2 = time.perf_counter()
shield.step(sc.x0, np.array([6.0, 0.0]), sc.barriers)
t3 = time.perf_counter()
shield.step(sc.x0, np.array([6.0, 0.01]), sc.barriers)
t4 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "build_s": t2 - t1, "first_step_s": t3 - t2,
                  "second_step_s": t4 - t3}))
"""


def _fresh(code: str, cache: str | None) -> dict[str, float]:
    env = dict(os.environ)
    if cache is not None:
        env["NUMBA_CACHE_DIR"] = cache
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, check=True)  # fmt: skip
    wall = time.perf_counter() - t0
    return {**json.loads(proc.stdout.strip().splitlines()[-1]), "process_s": wall}


def numba_import() -> dict[str, float]:
    """numba's own import in a fresh interpreter (s)."""
    code = (
        "import json, time; t = time.perf_counter(); import numba; "
        "print(json.dumps({'import_s': time.perf_counter() - t}))"
    )
    return _fresh(code, None)


def jit_times(cold: bool) -> dict[str, Any]:
    """Fresh-interpreter times (s): numba's import; the shield's import and first steps with a
    warm cache; with ``cold``, the same with an empty cache first (the compile)."""
    out: dict[str, Any] = {"numba_import": numba_import()}
    with tempfile.TemporaryDirectory() as cache:
        if cold:
            out["cold_cache"] = _fresh(_FIRST_STEP, cache)
            out["warm_cache"] = _fresh(_FIRST_STEP, cache)
        else:
            out["cold_cache"] = None
            out["warm_cache"] = _fresh(_FIRST_STEP, None)  # the install's own cache
    return out


def import_and_jit(cold: bool, platform: str = "car") -> dict[str, Any]:
    """The bench's "Import and JIT" section and its cold-start targets (``cold_cache``'s
    ``first_step_s`` and ``process_s``), in fresh interpreters: numba's import; with ``cold``,
    ``scripts/cold_start.py``'s ``round_processes`` of ``platform``'s shielded env (its first
    steps): with an empty cache (the tiered mode's: kernels run as Python while a compile server
    fills the cache, ``server_s`` its finish), then with the cache it filled, and with an empty
    cache compiling every kernel in the process (``cold_compiling``); without, only the warm
    first steps with the install's own cache (``jit_times``: no compile). Where
    ``scripts/cold_start.py`` is missing, ``jit_times`` measures both (the paper scene's
    ``Shield``)."""
    try:
        from cold_start import kernel_table, round_processes
    except ImportError:
        return {**jit_times(cold), "method": "bench_throughput.jit_times"}
    if not cold:
        return {**jit_times(cold=False), "method": "bench_throughput.jit_times"}
    out: dict[str, Any] = {"numba_import": numba_import()}
    keys = ("cold_cache", "warm_cache", "cold_compiling")  # the bench's names of LABELS
    for key, (_, run) in zip(keys, round_processes(platform), strict=True):
        rows = kernel_table([{"compiles": run.pop("compiles", [])}])[:5]
        run["slowest_compiles_s"] = {r["kernel"]: r["self_s"] + r["library_s"] for r in rows}
        out[key] = run
    return {**out, "method": "cold_start.measure", "platform": platform}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Alone: the env throughput and the warm-cache import times, printed as JSON."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=positive_int, default=300, help="env steps, bare and shielded")
    args = p.parse_args(argv)
    report = {"env": env_throughput(args.steps), "jit": jit_times(cold=False)}
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()

"""The shield's step inside PPO's rollouts against the same calls replayed in a plain loop.

A round runs one ``PPO.learn`` rollout of ``n_steps`` (``TrainConfig`` defaults, the car's
shielded id, one env: ``bench_throughput.ppo_learner``, the learner ``ppo_throughput`` times)
with the env's shield recording every ``step_nominal_unchecked`` call and reset, and the time
of each call; then a copy of the shield, made after a first untimed rollout, replays the
recorded calls in a loop of their own (once to warm, once timed). The same calls on the same
shield state, so what differs is what runs between them: the policy's forward pass and SB3's
bookkeeping inside ``learn``, nothing in the replay. Prints each round's means and medians and
the ratio of the means (inside / replay) as JSON lines, then the median ratio;
``scripts/bench.py``'s PPO ratio is read with it
(``docs/results/speed.md``, "Why PPO's ratio lags the env's")::

    python scripts/ppo_inflation.py [--rounds 4]

Needs the ``train`` extra (stable-baselines3, torch).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, bench_throughput

from cli_checks import positive_int


class _Recorder:
    """Wraps one shield instance's ``step_nominal_unchecked`` and ``reset`` (instance
    attributes: the class is untouched): each call recorded with its time while ``on``."""

    def __init__(self, shield: Any) -> None:
        self.calls: list[tuple | None] = []
        self.times: list[float] = []
        self.on = False
        step, reset = shield.step_nominal_unchecked, shield.reset

        def recorded_step(x, u, barriers, cert=None):
            if not self.on:
                return step(x, u, barriers, cert)
            self.calls.append((np.array(x), np.array(u), barriers, cert))
            t0 = time.perf_counter()
            out = step(x, u, barriers, cert)
            self.times.append(time.perf_counter() - t0)
            return out

        def recorded_reset():
            if self.on:
                self.calls.append(None)
            return reset()

        shield.step_nominal_unchecked, shield.reset = recorded_step, recorded_reset


def _replay(shield: Any, calls: list[tuple | None]) -> np.ndarray:
    shield.reset()
    times = []
    for call in calls:
        if call is None:
            shield.reset()
            continue
        t0 = time.perf_counter()
        shield.step_nominal_unchecked(*call)
        times.append(time.perf_counter() - t0)
    return np.array(times)


def measure(rounds: int) -> dict[str, Any]:
    """``rounds`` rounds (module docstring); per round the means and medians (ms) and the ratio."""
    from bench_throughput import ppo_learner

    from fmpc_shield.agents.config import TrainConfig
    from fmpc_shield.wrappers import FMPCShield

    config = TrainConfig().replace(shield="fmpc_cbf")
    model = ppo_learner(config)
    vec = model.get_env()
    wrapper = vec.envs[0]
    while not isinstance(wrapper, FMPCShield):
        wrapper = wrapper.env
    model.learn(total_timesteps=config.n_steps, reset_num_timesteps=False)  # untimed
    twin = copy.deepcopy(wrapper.shield)
    recorder = _Recorder(wrapper.shield)
    out: list[dict[str, float]] = []
    for _ in range(rounds):
        recorder.calls.clear()
        recorder.times.clear()
        recorder.on = True
        model.learn(total_timesteps=config.n_steps, reset_num_timesteps=False)
        recorder.on = False
        inside = np.array(recorder.times)
        _replay(twin, recorder.calls)  # warm
        alone = _replay(twin, recorder.calls)
        row = {
            "steps": int(inside.size),
            "inside_mean_ms": 1e3 * float(inside.mean()),
            "inside_median_ms": 1e3 * float(np.median(inside)),
            "replay_mean_ms": 1e3 * float(alone.mean()),
            "replay_median_ms": 1e3 * float(np.median(alone)),
        }
        row["ratio"] = row["inside_mean_ms"] / row["replay_mean_ms"]
        print(json.dumps(row), flush=True)
        out.append(row)
    vec.close()
    return {"rounds": out, "median_ratio": float(np.median([r["ratio"] for r in out]))}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=positive_int, default=4, help="timed rollouts (default 4)")
    args = p.parse_args(argv)
    result = measure(args.rounds)
    print(f"median ratio (inside PPO / replayed): {result['median_ratio']:.2f}")
    return result


if __name__ == "__main__":
    main()

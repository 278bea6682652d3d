"""Play one episode of a (possibly shielded) environment to its end, and count it.

``play_episode(env, seed, act)`` resets ``env`` with ``seed`` and steps it with
``act(observation)`` until it terminates or truncates; the ``Episode`` it returns holds the
return, the episode's ``SafetyCounters``, the smallest ``info["min_barrier"]`` and each step's
wall time. ``run_episode`` plays a hand-written policy (``fmpc_shield.agents.heuristics``).
Used by ``fmpc_shield.agents.evaluate``, ``scripts/shield_rollouts.py`` and ``scripts/stress.py``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from fmpc_shield.agents.counters import SafetyCounters
from fmpc_shield.agents.heuristics import Policy

__all__ = ["Episode", "play_episode", "run_episode", "timing_summary"]


@dataclass(frozen=True)
class Episode:
    """One episode, played to its end.

    Attributes:
        seed: the reset seed.
        ret: undiscounted return.
        counters: the episode's counters (``counters.episodes == 1``).
        min_barrier: the smallest ``info["min_barrier"]`` seen (inf if the env reports none).
        step_ms: wall time of each env step (ms), the shield included.
    """

    seed: int
    ret: float
    counters: SafetyCounters
    min_barrier: float
    step_ms: tuple[float, ...]

    @property
    def violated(self) -> bool:
        """Whether any step was inside a barrier."""
        return self.counters.violation_steps > 0


def play_episode(env: gym.Env, seed: int, act: Callable[[Any], Any]) -> Episode:
    """Reset ``env`` with ``seed`` and step it with ``act(observation)`` until it ends."""
    observation, info = env.reset(seed=seed)
    counters = SafetyCounters()
    ret, min_barrier, step_ms = 0.0, float("inf"), []
    done = False
    while not done:
        action = act(observation)
        start = time.perf_counter()
        observation, reward, terminated, truncated, info = env.step(action)
        step_ms.append(1e3 * (time.perf_counter() - start))
        ret += float(reward)
        counters = counters.record(info)
        for step in info.get("substeps", (info,)):  # each env step of a held action
            if "min_barrier" in step:
                min_barrier = min(min_barrier, float(step["min_barrier"]))
        done = bool(terminated or truncated)
    return Episode(seed, ret, counters.end_episode(info), min_barrier, tuple(step_ms))


def run_episode(env: gym.Env, policy: Policy, seed: int) -> Episode:
    """Play ``policy`` (which reads the unwrapped env) for one episode from ``seed``; the
    policy's own randomness is seeded from ``seed`` too."""
    rng = np.random.default_rng([seed, 7])
    policy.reset()
    plant = env.unwrapped
    return play_episode(env, seed, lambda _observation: policy(plant, rng))


def timing_summary(values: Iterable[float]) -> dict[str, float]:
    """``{median, p95}`` of a sequence of timings."""
    arr = np.asarray(list(values), dtype=float)
    if arr.size == 0:
        return {"median": float("nan"), "p95": float("nan")}
    return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95))}

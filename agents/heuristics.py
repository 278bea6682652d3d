"""Hand-written policies for rollouts and stress tests (no learning).

Each policy is called as ``policy(env, rng) -> action`` with the unwrapped
``AckermannBarrierEnv`` (read for its state, goal and barriers) and a numpy ``Generator``;
``reset()`` clears per-episode memory. Actions are in the env's ``[-1, 1]^2`` space.

| name          | behaviour                                                              |
|---------------|------------------------------------------------------------------------|
| `random`      | uniform in the action box, every step                                  |
| `held_random` | uniform, held for `hold` steps                                         |
| `bang_bang`   | each component saturated at -1 or +1, switching at random times        |
| `nominal`     | steers toward the goal at a cruise speed (a goal-seeking controller)   |
| `adversarial` | steers at the nearest keep-out barrier at full speed                   |
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import Capsule, QuadraticKeepOut

__all__ = ["POLICIES", "Policy", "make_policy"]

Array = NDArray[np.float64]


def _wrap(angle: Array | float) -> Array | float:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def _steer_to(env, target: Array, speed: float, gain: float = 2.0) -> Array:
    """Action that turns the car toward ``target`` (m) at commanded ``speed`` (m/s)."""
    x = env.state
    bearing = np.arctan2(target[1] - x[1], target[0] - x[0])
    k_lo, k_hi = env.model.curvature_range
    kappa = float(np.clip(gain * _wrap(bearing - x[2]) * k_hi, k_lo, k_hi))
    return env.input_to_action(np.array([speed, kappa]))


@dataclass
class Policy:
    """A named policy with per-episode memory."""

    name: str
    act: Callable[[object, np.random.Generator, dict], Array]
    memory: dict = field(default_factory=dict)

    def __call__(self, env, rng: np.random.Generator) -> Array:
        return np.asarray(self.act(env, rng, self.memory), dtype=np.float32)

    def reset(self) -> None:
        self.memory.clear()


def _random(env, rng, memory):
    return rng.uniform(-1.0, 1.0, 2)


def _held_random(env, rng, memory, hold: int = 20):
    if memory.get("left", 0) <= 0:
        memory["action"] = rng.uniform(-1.0, 1.0, 2)
        memory["left"] = hold
    memory["left"] -= 1
    return memory["action"]


def _bang_bang(env, rng, memory):
    if memory.get("left", 0) <= 0:
        memory["action"] = rng.choice([-1.0, 1.0], size=2)
        memory["left"] = int(rng.integers(5, 60))
    memory["left"] -= 1
    return memory["action"]


def _nominal(env, rng, memory, cruise: float = 7.0):
    return _steer_to(env, np.asarray(env.goal, float), cruise)


def _nearest_keep_out(env) -> Array | None:
    p = env.state[:2]
    best, best_d = None, np.inf
    for bar in env.barriers:
        if isinstance(bar, QuadraticKeepOut):
            c = bar.center
        elif isinstance(bar, Capsule):
            c = 0.5 * (bar.start + bar.end)
        else:
            continue
        d = float(np.linalg.norm(c - p))
        if d < best_d:
            best, best_d = c, d
    return best


def _adversarial(env, rng, memory):
    target = _nearest_keep_out(env)
    if target is None:  # nothing to hit but the arena wall: drive straight at full speed
        return np.array([1.0, 0.0])
    return _steer_to(env, target, env.model.speed_range[1], gain=4.0)


POLICIES: dict[str, Callable[[object, np.random.Generator, dict], Array]] = {
    "random": _random,
    "held_random": _held_random,
    "bang_bang": _bang_bang,
    "nominal": _nominal,
    "adversarial": _adversarial,
}


def make_policy(name: str) -> Policy:
    """The policy called ``name`` (one of ``POLICIES``)."""
    if name not in POLICIES:
        raise ValueError(f"policy must be one of {sorted(POLICIES)}, got {name!r}")
    return Policy(name, POLICIES[name])

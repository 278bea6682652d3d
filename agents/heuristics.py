"""Hand-written policies for rollouts and stress tests (no learning).

Each policy is called as ``policy(env, rng) -> action`` with the unwrapped
``AckermannBarrierEnv`` (read for its state, goal and barriers) and a numpy ``Generator``;
``reset()`` clears per-episode memory. Actions are in the env's ``[-1, 1]^m`` box. ``random``,
``held_random`` and ``bang_bang`` act in any such box (the car's or the quadrotor's);
``nominal`` flies either toward its goal (``goal_seeking_action``, one rule per model type);
``adversarial`` steers the car (``CAR_POLICIES``).

| name          | behaviour                                                              |
|---------------|------------------------------------------------------------------------|
| `random`      | uniform in the action box, every step                                  |
| `held_random` | uniform, held for `hold` steps                                         |
| `bang_bang`   | each component saturated at -1 or +1, switching at random times        |
| `nominal`     | toward the goal: the car steers at a cruise speed; the quadrotor flies |
|               | a jerk law on its flat chain (position error clipped to 3 m)           |
| `adversarial` | steers at the nearest keep-out barrier at full speed                   |
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import singledispatch

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import Barrier, Capsule, KeepInEllipsoid, KeepOut, QuadraticKeepOut
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.flat import FlatSystem
from fmpc_shield.models.quadrotor import Quadrotor

__all__ = ["CAR_POLICIES", "POLICIES", "Policy", "aim_point", "goal_seeking_action", "make_policy"]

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
    return rng.uniform(-1.0, 1.0, env.action_space.shape)


def _held_random(env, rng, memory, hold: int = 20):
    if memory.get("left", 0) <= 0:
        memory["action"] = rng.uniform(-1.0, 1.0, env.action_space.shape)
        memory["left"] = hold
    memory["left"] -= 1
    return memory["action"]


def _bang_bang(env, rng, memory):
    if memory.get("left", 0) <= 0:
        memory["action"] = rng.choice([-1.0, 1.0], size=env.action_space.shape)
        memory["left"] = int(rng.integers(5, 60))
    memory["left"] -= 1
    return memory["action"]


#: The quadrotor's goal-seeking jerk law ``j = K_P e - K_V v - K_A a`` per axis (closed loop
#: ``s^3 + 5 s^2 + 9 s + 6 = (s + 2)(s^2 + 3 s + 3)``: stable) and the clip (m) of the
#: position error ``e``: clipped, it cruises at ``K_P 3 / K_V`` = 2 m/s.
QUAD_GAINS, QUAD_REACH = (6.0, 9.0, 5.0), 3.0


@singledispatch
def goal_seeking_action(model: FlatSystem, env) -> Array:
    """The ``nominal`` policy's action toward ``env.goal`` for a plant of ``model``'s type."""
    raise ArgumentTypeError(f"the nominal policy has no rule for a {type(model).__name__} model")


@goal_seeking_action.register(Ackermann)
def _(model: Ackermann, env, cruise: float = 7.0) -> Array:
    return _steer_to(env, np.asarray(env.goal, float), cruise)


@goal_seeking_action.register(Quadrotor)
def _(model: Quadrotor, env) -> Array:
    z = model.to_flat(env.state)
    e = np.asarray(env.goal, float) - z[:3]
    e *= min(1.0, QUAD_REACH / max(float(np.linalg.norm(e)), 1e-9))
    kp, kv, ka = QUAD_GAINS
    jerk = kp * e - kv * z[3:6] - ka * z[6:]
    return env.input_to_action(model.clip_input(model.physical_input(z, jerk)))


def _nominal(env, rng, memory):
    return goal_seeking_action(env.model, env)


@barrier_capability("aim point")
def aim_point(barrier: Barrier) -> Array | None:
    """The point (m) of a barrier the adversarial policy steers at; None for one there is
    nothing to hit in (a keep-in region, or a general keep-out without a known centre)."""


@aim_point.register(QuadraticKeepOut)
def _aim_quadratic(barrier: QuadraticKeepOut) -> Array:
    return barrier.center


@aim_point.register(Capsule)
def _aim_capsule(barrier: Capsule) -> Array:
    return 0.5 * (barrier.start + barrier.end)


@aim_point.register(KeepInEllipsoid)
@aim_point.register(KeepOut)
def _aim_nothing(barrier: Barrier) -> None:
    return None


def _nearest_keep_out(env) -> Array | None:
    """The aim point nearest the car (the first of equally near ones), or None."""
    targets = [t for t in map(aim_point, env.barriers) if t is not None]
    if not targets:
        return None
    p = env.state[:2]
    return min(targets, key=lambda t: float(np.linalg.norm(t - p)))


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

#: The policies that read the car's state and model (the others act in any action box).
CAR_POLICIES = ("adversarial",)


def make_policy(name: str) -> Policy:
    """The policy called ``name`` (one of ``POLICIES``)."""
    if name not in POLICIES:
        raise InvalidArgumentError(f"policy must be one of {sorted(POLICIES)}, got {name!r}")
    return Policy(name, POLICIES[name])

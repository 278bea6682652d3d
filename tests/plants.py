"""Test plants: a shieldable point-mass env, and the two models as cases for shared tests.

``PointMassEnv`` implements ``fmpc_shield.interface.ShieldableEnv`` with an ``InputSlot``, the
way a second flat-system environment would. Its action space is ``Box(-2, 2)`` (non-unit
bounds, so a wrapper that assumed ``[-1, 1]`` would be caught), mapped onto the input box by
``u = a * accel_max / 2``.

``CASES`` describes the Ackermann car and the point mass for the tests that run over both
models (gatekeeper, shield, wrapper, faults). Random scenes and states: ``car_scene`` and
``car_states``, ``ring_scene`` (sized for the car's backup rings), ``point_scene`` and
``point_states``, ``quad_scene`` and ``quad_flat_state`` (the quadrotor in ``QUAD_ARENA``).
``PassThrough`` is a safety filter that returns the nominal input.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from oracles import random_obstacle

from fmpc_shield._validate import finite_array
from fmpc_shield.barriers import (
    Barrier,
    Circle,
    Ellipsoid,
    KeepInBox,
    KeepInEllipse,
    Sphere,
    rotation_zyx,
)
from fmpc_shield.certificates.backup import default_backup
from fmpc_shield.certificates.braking import BrakingBackup
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.certificates.hover_braking import accel_limit
from fmpc_shield.filters.result import FilterResult, FilterStatus
from fmpc_shield.interface import InputHandoff, InputSlot
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.double_integrator import DoubleIntegrator
from fmpc_shield.models.flat import FlatSystem
from fmpc_shield.models.quadrotor import Quadrotor

ACTION_BOUND = 2.0
ARENA = KeepInEllipse((0.0, 0.0), (20.0, 14.0))
OBSTACLES = (Circle((6.0, 0.0), 2.0), Circle((-5.0, 4.0), 2.5), Circle((0.0, -7.0), 1.5))
GOAL = np.array([14.0, 0.0])


class PointMassEnv(gym.Env):
    """Drive a point mass (``DoubleIntegrator``) to a goal without touching a barrier.

    Observation: the state and the goal relative to the position (float32, clipped to
    ``[-100, 100]``). Reward: progress toward the goal per step. Terminated on a barrier
    violation or at the goal; truncated after ``max_steps``. Info: ``cost`` (1.0 on a
    violating step) and ``min_barrier`` (the smallest ``h``).
    """

    metadata = {"render_modes": []}  # noqa: RUF012

    def __init__(self, dt: float = 0.05, accel_max: float = 2.0, max_steps: int = 200) -> None:
        super().__init__()
        self.model = DoubleIntegrator(accel_max)
        self.dt = dt
        self.max_steps = max_steps
        self.action_space = spaces.Box(-ACTION_BOUND, ACTION_BOUND, (2,), np.float32)
        self.observation_space = spaces.Box(-100.0, 100.0, (6,), np.float32)
        self._certificate = BrakingBackup(self.model, dt)
        self._slot = InputSlot()
        self._x = np.zeros(4)  # a state before reset: ShieldableEnv's isinstance reads it
        self._reset_called = False
        self._steps = 0

    # ShieldableEnv
    @property
    def state(self) -> np.ndarray:
        return self._x.copy()

    @property
    def barriers(self) -> tuple[Barrier, ...]:
        return (ARENA, *OBSTACLES)

    @property
    def certification_barriers(self) -> tuple[Barrier, ...]:
        return self.barriers

    def action_to_input(self, action) -> np.ndarray:
        a = np.clip(finite_array(action, "action", last_dim=2), -ACTION_BOUND, ACTION_BOUND)
        return a * (self.model.accel_max / ACTION_BOUND)

    def input_to_action(self, u) -> np.ndarray:
        return finite_array(u, "u", last_dim=2) * (ACTION_BOUND / self.model.accel_max)

    def attach(self, certificate) -> None:
        self._slot.attach()
        self._certificate = certificate

    def hand_over(self, handoff: InputHandoff) -> None:
        self._slot.put(handoff)

    # gymnasium
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._slot.clear()
        self._steps = 0
        for _ in range(200):  # a certified random start (braking from it is safe)
            x = np.concatenate(
                [self.np_random.uniform([-16, -9], [-8, 9]), self.np_random.uniform(-3, 3, 2)]
            )
            if self._certificate.certify(x, self.certification_barriers).any():
                break
        self._x = x
        self._reset_called = True
        return self._observation(), self._info()

    def step(self, action):
        if not self._reset_called:
            raise RuntimeError("PointMassEnv: call reset() before step()")
        x = self.state
        handoff = self._slot.take(action, x)
        if handoff is None:
            self._x = self.model.step(x, self.action_to_input(action), self.dt)
        elif handoff.next_state is None:
            self._x = self.model.step(x, handoff.u, self.dt)
        else:
            self._x = handoff.next_state.copy()
        self._steps += 1
        info = self._info()
        reached = bool(np.linalg.norm(self._x[:2] - GOAL) < 1.0)
        previous = float(np.linalg.norm(x[:2] - GOAL))
        reward = previous - float(np.linalg.norm(self._x[:2] - GOAL))
        terminated = reached or info["cost"] > 0.0
        truncated = self._steps >= self.max_steps
        return self._observation(), reward, terminated, truncated, info

    def _observation(self) -> np.ndarray:
        x = self.state
        obs = np.concatenate([x, GOAL - x[:2]])
        return np.clip(obs, -100.0, 100.0).astype(np.float32)

    def _info(self) -> dict[str, float]:
        z = self.model.to_flat(self.state)
        h_min = min(float(b.h(z)) for b in self.barriers)
        return {"cost": float(h_min < 0.0), "min_barrier": h_min}


# ------------------------------------------------------------------ the two models, for tests


@dataclass(frozen=True)
class Case:
    """One model with what the model-agnostic tests need about it.

    Attributes:
        name: test id.
        model: the plant.
        dt: control period (s).
        random_scene: ``rng -> list[Barrier]`` (a keep-in arena first, then obstacles).
        random_states: ``(rng, scene, n) -> (n, 4)`` states inside the arena.
        charge: ``(scene, x0, candidate)``: a start and a constant candidate aimed at an
            obstacle (the backup must be used).
        make_env: a ``ShieldableEnv`` with default settings.
    """

    name: str
    model: FlatSystem
    dt: float
    random_scene: Callable[[np.random.Generator], list[Barrier]]
    random_states: Callable[[np.random.Generator, list[Barrier], int], np.ndarray]
    charge: tuple[list[Barrier], np.ndarray, np.ndarray]
    make_env: Callable[[], gym.Env]

    def backup(self, margin: float = 0.2):
        return default_backup(self.model, dt=self.dt, margin=margin)

    def one_step_backup(self, margin: float = 0.2):
        """A backup the gatekeeper gates one step at a time with (the car's committed
        trajectories' default certifies trajectories instead: ``BackupCircles`` for it)."""
        if isinstance(self.model, Ackermann):
            return BackupCircles(self.model, margin=margin)
        return self.backup(margin)

    def in_box(self, u: np.ndarray) -> bool:
        m = self.model
        return bool(np.all(u >= m.input_lower - 1e-12) and np.all(u <= m.input_upper + 1e-12))

    def certified_start(self, rng, scene, backup, tries: int = 200) -> np.ndarray | None:
        """The first of up to ``tries`` random states with a certified backup, or None."""
        for _ in range(tries):
            x = self.random_states(rng, scene, 1)[0]
            if backup.certify(x, scene).any():
                return x
        return None


def _mixed_scene(rng, centre, arena_axes, n, sizes) -> list[Barrier]:
    """A keep-in ellipse about ``centre`` with ``n`` circles, ellipses and capsules."""
    arena = KeepInEllipse(
        centre + rng.uniform(-1, 1, 2) * 0.1 * arena_axes[0],
        rng.uniform(0.75, 1.1, 2) * arena_axes,
        rng.uniform(-0.5, 0.5),
    )
    scene: list[Barrier] = [arena]
    lo, hi = sizes
    for _ in range(n):
        c = arena.center + rng.uniform(-0.6, 0.6, 2) * arena_axes
        kind = rng.integers(3)
        scene.append(
            random_obstacle(rng, kind, c, (lo, hi), (lo, 1.2 * hi), 2.5 * hi, (lo, 0.5 * hi))
        )
    return scene


def car_scene(rng) -> list[Barrier]:
    return _mixed_scene(
        rng, np.array([40.0, 0.0]), np.array([55.0, 41.0]), rng.integers(2, 6), (1, 6)
    )


def car_states(rng, scene, n) -> np.ndarray:
    arena = scene[0]
    p = arena.center + rng.uniform(-1.0, 1.0, (n, 2)) * arena.semi_axes.max()
    return np.column_stack([p, rng.uniform(-np.pi, np.pi, n), rng.uniform(3.0, 12.0, n)])


def ring_scene(rng: np.random.Generator) -> list[Barrier]:
    """An arena about (40, 0) with two to five obstacles of mixed kinds, sized for the car's
    10 m backup rings."""
    centre = np.array([40.0, 0.0]) + rng.uniform(-5.0, 5.0, 2)
    arena = KeepInEllipse(
        centre, (rng.uniform(45, 65), rng.uniform(32, 50)), rng.uniform(-0.5, 0.5)
    )
    scene: list[Barrier] = [arena]
    for _ in range(rng.integers(2, 6)):
        c = centre + rng.uniform([-35, -25], [35, 25])
        kind = rng.integers(3)
        scene.append(random_obstacle(rng, kind, c, (1.0, 6.0), (1.0, 7.0), 15, (1.0, 3.0)))
    return scene


def point_scene(rng) -> list[Barrier]:
    return _mixed_scene(rng, np.zeros(2), np.array([20.0, 14.0]), rng.integers(2, 6), (0.5, 3))


def point_states(rng, scene, n) -> np.ndarray:
    arena = scene[0]
    p = arena.center + rng.uniform(-1.0, 1.0, (n, 2)) * arena.semi_axes.max()
    return np.column_stack([p, rng.uniform(-5.0, 5.0, (n, 2))])


#: The quadrotor's arena: a 30 m x 30 m x 12 m box.
QUAD_ARENA = KeepInBox([0.0, 0.0, 0.0], [30.0, 30.0, 12.0])


def quad_scene(rng: np.random.Generator, n: int = 4) -> tuple:
    """``QUAD_ARENA`` with ``n`` spheres and rotated ellipsoids inside it."""
    bars: list = [QUAD_ARENA]
    for _ in range(n):
        c = rng.uniform([5.0, 5.0, 2.5], [25.0, 25.0, 9.5])
        if rng.integers(2):
            bars.append(Sphere(c, rng.uniform(0.8, 2.5)))
        else:
            R = rotation_zyx(*rng.uniform(-np.pi, np.pi, 3))
            bars.append(Ellipsoid(c, rng.uniform(0.6, 2.5, 3), R))
    return tuple(bars)


def quad_flat_state(rng: np.random.Generator, scene: tuple, speed: float = 3.0) -> np.ndarray:
    """A quadrotor flat state clear of the scene, accelerations inside the certificate's box."""
    A = accel_limit(Quadrotor())
    for _ in range(1000):
        p = rng.uniform([1.5, 1.5, 1.5], [28.5, 28.5, 10.5])
        z = np.concatenate([p, rng.uniform(-speed, speed, 3), rng.uniform(-0.9 * A, 0.9 * A, 3)])
        if all(float(b.h(z)) > 0.3 for b in scene):
            return z
    raise AssertionError("no free state found")


class PassThrough:
    """A safety filter that returns the nominal input (to see what reaches the shield)."""

    def __init__(self, model) -> None:
        self.model = model

    def filter(self, x, u_nominal, barriers):
        return self.filter_unchecked(np.asarray(x, float), np.asarray(u_nominal, float), barriers)

    def filter_unchecked(self, x, u_nominal, barriers):
        v = self.model.flat_input(x, u_nominal)
        return FilterResult(u_nominal.copy(), v, u_nominal, FilterStatus.OPTIMAL, "skipped")

    def reset(self) -> None:
        pass


def _car_env():
    from fmpc_shield.envs.car.env import AckermannBarrierEnv

    return AckermannBarrierEnv()


CAR_ARENA = KeepInEllipse((40.0, 0.0), (60.0, 45.0))
CAR = Case(
    name="car",
    model=Ackermann(),
    dt=0.05,
    random_scene=car_scene,
    random_states=car_states,
    charge=(
        [CAR_ARENA, *(Circle((30.0, y), 5.0) for y in (-16.0, -8.0, 0.0, 8.0, 16.0))],
        np.array([0.0, 0.0, 0.0, 6.0]),
        np.array([12.0, 0.0]),
    ),
    make_env=_car_env,
)
POINT = Case(
    name="point",
    model=DoubleIntegrator(),
    dt=0.05,
    random_scene=point_scene,
    random_states=point_states,
    charge=([ARENA, *OBSTACLES], np.array([-4.0, 0.0, 2.0, 0.0]), np.array([2.0, 0.0])),
    make_env=PointMassEnv,
)
CASES = (CAR, POINT)

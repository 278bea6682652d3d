"""Headings are wrapped into one period where a state enters, never inside the maps.

At a heading of 1e15 rad the float spacing (0.125 rad) exceeds one step's turn (0.06 rad), so
the car cannot turn, while its certificate (exact sine and cosine) certifies turns: a custom
scene starting there reported ``certified=True`` and drove into a disc. The entries wrap the
heading (``Ackermann.normalized_state``: ``[-pi, pi]``, a heading already there kept bit for
bit, others to ``atan2(sin, cos)``, the heading the maps see): ``Shield.step``,
``Gatekeeper.step`` and the env's reset of a given scene. So a state at ``1e15``, ``-1e15`` or
just past the wrap gives bit for bit what the same state at the wrapped heading gives, and
today's rollouts (headings in range at every entry) keep their bits.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from fmpc_shield import FMPCShield, Shield
from fmpc_shield.barriers import Circle, KeepInEllipse
from fmpc_shield.certificates.backup import default_backup
from fmpc_shield.certificates.gatekeeper import Gatekeeper
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.envs.car.scenes import Scene
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.double_integrator import DoubleIntegrator
from fmpc_shield.models.quadrotor import Quadrotor

CAR = Ackermann()
DT = 0.05
PI_UP = float(np.nextafter(np.pi, 4.0))  # the first float past the wrap
#: Headings outside ``[-pi, pi]``: huge, just past the wrap, a few turns.
OUTSIDE = [1e15, -1e15, PI_UP, -PI_UP, 2.0 * np.pi + 0.3, -7.0, 1e6]
#: Headings inside: kept bit for bit (the ends and their neighbours included, and -0.0).
INSIDE = [0.0, -0.0, np.pi, -np.pi, float(np.nextafter(np.pi, 0.0)), 3.0, -1.2]


def car_state(theta: float, speed: float = 8.0) -> np.ndarray:
    return np.array([0.0, 0.0, theta, speed])


def wrapped(theta: float) -> float:
    """The wrapped heading, computed here (the oracle ``normalized_state`` is held to)."""
    return theta if -math.pi <= theta <= math.pi else math.atan2(math.sin(theta), math.cos(theta))


def ahead(theta: float, distance: float, side: float = 0.0) -> Circle:
    """A disc of radius 2 m ``distance`` m along the physical heading ``theta`` from the
    origin, ``side`` m to its left."""
    c, s = math.cos(theta), math.sin(theta)
    return Circle((distance * c - side * s, distance * s + side * c), 2.0)


def scenes(theta: float) -> list[list]:
    arena = KeepInEllipse((0.0, 0.0), (80.0, 80.0))
    return [[arena], [arena, ahead(theta, 18.0)], [arena, ahead(theta, 14.0, 4.0)]]


# ---------------------------------------------------------------------------------- the model


@pytest.mark.parametrize("theta", INSIDE)
def test_a_heading_in_range_is_kept_as_it_is(theta):
    x = car_state(theta)
    assert CAR.normalized_state(x) is x


@pytest.mark.parametrize("theta", OUTSIDE)
def test_a_heading_outside_is_wrapped_to_the_same_physical_heading(theta):
    x = car_state(theta)
    before = x.tobytes()
    r = CAR.normalized_state(x)
    assert x.tobytes() == before  # not modified in place
    assert r[2] == wrapped(theta) and -np.pi <= r[2] <= np.pi
    np.testing.assert_array_equal(r[[0, 1, 3]], x[[0, 1, 3]])
    # the heading the maps' exact sine and cosine see (math.remainder(1e15, 2 pi) is 0.04 off)
    assert abs(math.sin(r[2]) - math.sin(theta)) <= 4e-16
    assert abs(math.cos(r[2]) - math.cos(theta)) <= 4e-16
    assert CAR.normalized_state(r) is r  # wrapped once for all


def test_models_without_an_accumulating_angle_keep_every_state():
    quad = Quadrotor().hover(np.array([1.0, 2.0, 3.0]))
    quad[6] = 2.0 * np.pi + 0.1  # the attitude angles enter through sine and cosine only
    point = np.array([1e15, -3.0, 4.0, 5.0])
    assert Quadrotor().normalized_state(quad) is quad
    assert DoubleIntegrator().normalized_state(point) is point


# ------------------------------------------------------------------- Shield.step, Gatekeeper.step


@pytest.mark.parametrize("filter_name", ["fmpc_cbf", "ecbf"])
@pytest.mark.parametrize("theta", OUTSIDE)
def test_shield_step_gives_the_wrapped_states_answer_bit_for_bit(theta, filter_name):
    r = wrapped(theta)
    for scene in scenes(r):
        for nominal in (np.array([12.0, 0.0]), np.array([6.0, -0.1])):
            got = Shield(CAR, DT, filter=filter_name).step(car_state(theta), nominal, scene)
            want = Shield(CAR, DT, filter=filter_name).step(car_state(r), nominal, scene)
            assert got.u.tobytes() == want.u.tobytes()
            assert (got.status, got.backup_used, got.certified) == (
                want.status,
                want.backup_used,
                want.certified,
            )
            if want.next_state is None:
                assert got.next_state is None
            else:
                assert got.next_state.tobytes() == want.next_state.tobytes()
                assert -np.pi - 0.1 <= got.next_state[2] <= np.pi + 0.1


@pytest.mark.parametrize("theta", OUTSIDE)
def test_gatekeeper_step_gives_the_wrapped_states_answer_bit_for_bit(theta):
    r = wrapped(theta)
    backup = default_backup(CAR, dt=DT)
    for scene in scenes(r):
        for candidate in (np.array([12.0, 0.0]), np.array([12.0, 0.1]), np.array([3.0, -0.1])):
            got = Gatekeeper(CAR, backup, DT).step(car_state(theta, 12.0), candidate, scene)
            want = Gatekeeper(CAR, backup, DT).step(car_state(r, 12.0), candidate, scene)
            assert got.u.tobytes() == want.u.tobytes()
            assert (got.backup_used, got.option, got.certified, got.next_certified) == (
                want.backup_used,
                want.option,
                want.certified,
                want.next_certified,
            )
            for name in ("clearance", "next_clearance"):  # None on committed steps
                a, b = getattr(got, name), getattr(want, name)
                assert (a is None and b is None) or a.tobytes() == b.tobytes()
            if (got.trajectory is None) != (want.trajectory is None):
                raise AssertionError("one step committed a trajectory, the other did not")
            if got.trajectory is not None:
                assert got.trajectory.states.tobytes() == want.trajectory.states.tobytes()
            if want.next_state is not None:
                assert got.next_state.tobytes() == want.next_state.tobytes()


# --------------------------------------------------------------------------- the env's reset


def car_scene(theta: float) -> Scene:
    """The issue's kind of scene: a disc of radius 2 m 30 m ahead along the physical heading."""
    arena = KeepInEllipse((0.0, 0.0), (90.0, 90.0))
    goal = 40.0 * np.array([math.cos(theta), math.sin(theta)])
    return Scene(arena, (ahead(theta, 30.0),), (), car_state(theta, 12.0), goal)


def rollout(env: gym.Env, scene: Scene, steps: int = 150) -> list:
    """Full speed straight ahead (at the disc), the shield steering round it."""
    obs, _ = env.reset(options={"scene": scene})
    out = [obs.tobytes(), env.unwrapped.state.tobytes()]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0], np.float32))
        out.append((obs.tobytes(), env.unwrapped.state.tobytes(), reward, info["cost"]))
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("theta", OUTSIDE)
def test_the_env_wraps_a_given_scenes_start_heading(theta):
    r = wrapped(theta)
    env = AckermannBarrierEnv()
    env.reset(options={"scene": car_scene(theta)})
    assert env.state.tobytes() == car_state(r, 12.0).tobytes()
    assert env.scene.x0.tobytes() == env.state.tobytes()
    got = rollout(FMPCShield(AckermannBarrierEnv()), car_scene(theta))
    assert got == rollout(FMPCShield(AckermannBarrierEnv()), scene_at(car_scene(theta), r))
    assert max(step[3] for step in got[2:]) == 0.0  # the disc is never entered


def scene_at(scene: Scene, theta: float) -> Scene:
    """``scene`` with the start heading ``theta``."""
    x0 = scene.x0.copy()
    x0[2] = theta
    return Scene(scene.arena, scene.static, scene.moving, x0, scene.goal)


def test_a_given_scene_in_range_is_used_as_it_is():
    scene = car_scene(1.0)
    env = AckermannBarrierEnv()
    env.reset(options={"scene": scene})
    assert env.scene is scene


class UnwrappedStart(AckermannBarrierEnv):
    """A plant whose reset leaves a huge heading (a third-party env's reset)."""

    def reset(self, **kwargs):
        out = super().reset(**kwargs)
        self._x = car_state(1e15, float(self._x[3]))
        return out


def test_the_wrapper_refuses_a_plant_that_starts_with_an_unwrapped_heading():
    with pytest.raises(InvalidArgumentError, match="angle outside one period"):
        FMPCShield(UnwrappedStart()).reset(seed=0)

"""``Shield.step`` and ``Gatekeeper.step`` refuse a state outside the model's range.

The between-samples bound a margin must cover (``backup.step_deviation(dt)``) is a bound over
the states the model can have: the car's speeds in ``state_speed_range`` (the longest step
arc), the quadrotor's flight envelope (thrust and tilt within its limits, the body frame the
flat maps rebuild). A car at 100 m/s was accepted by both entries and "certified" an input
whose path went 0.34 m into a disc between two certified samples. The public entries now
check the state once, at the front door (``FlatSystem.checked_state``), with a
``ValueError`` that states the range and why; the trusted inner paths the wrapper takes
(``Shield.step_nominal_unchecked``, ``Gatekeeper.step_unchecked``) stay unchecked, and the
wrapper checks the plant's start once an episode.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from plants import QUAD_ARENA

from fmpc_shield import FMPCShield, Shield
from fmpc_shield.barriers import Circle, KeepInEllipse
from fmpc_shield.certificates.backup import default_backup
from fmpc_shield.certificates.gatekeeper import Gatekeeper
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.envs.quadrotor.env import QuadrotorBarrierEnv
from fmpc_shield.envs.quadrotor.scenes import QuadrotorScene
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.double_integrator import DoubleIntegrator
from fmpc_shield.models.quadrotor import Quadrotor

DT = 0.05
CAR = Ackermann()
QUAD = Quadrotor()
CAR_SCENE = [KeepInEllipse((40.0, 0.0), (60.0, 45.0)), Circle((30.0, 2.0), 2.0)]
QUAD_SCENE = [QUAD_ARENA]
HOVER = QUAD.hover(np.array([15.0, 15.0, 6.0]))


def car(speed: float) -> np.ndarray:
    return np.array([0.0, 0.0, 0.0, speed])


def quad(**entries: float) -> np.ndarray:
    x = HOVER.copy()
    for key, value in entries.items():
        x[{"c": 8, "alpha": 6, "beta": 7, "vx": 3}[key]] = value
    return x


def entries(model, scene):
    """Both public entries at ``model``: ``(name, call(x))``."""
    shield = Shield(model, DT)
    gate = Gatekeeper(model, default_backup(model, dt=DT), DT)
    u = 0.5 * (model.input_lower + model.input_upper)
    return [("Shield.step", lambda x: shield.step(x, u, scene)),
            ("Gatekeeper.step", lambda x: gate.step(x, u, scene))]  # fmt: skip


# ------------------------------------------------------------------------------------ the car


@pytest.mark.parametrize("speed", [100.0, 12.5, 2.9, 0.0, -5.0])
def test_a_car_speed_outside_the_state_speed_range_is_refused(speed):
    for name, step in entries(CAR, CAR_SCENE):
        with pytest.raises(InvalidArgumentError, match="state speed range") as caught:
            step(car(speed))
        message = str(caught.value)
        assert message.startswith(f"x: the speed x[3] = {speed!r} m/s"), name
        assert "[3.0, 12.0] m/s" in message and "state_speed_range" in message
        assert "between-samples bound" in message and "step_deviation" in message
        assert isinstance(caught.value, ValueError)


@pytest.mark.parametrize("speed", [3.0, 7.5, 12.0, 12.0 * (1.0 + 1e-13), 3.0 * (1.0 - 1e-13)])
def test_a_car_speed_in_the_range_passes(speed):
    for _, step in entries(CAR, CAR_SCENE):
        step(car(speed))


def test_the_range_is_the_models_own():
    fast = Ackermann(a_s=-1.0, b_s=2.0)  # steady state 2 s_c: states up to 24 m/s
    assert fast.state_speed_range == (3.0, 24.0)
    assert fast.state_range_violation(car(20.0)) is None
    assert "[3.0, 24.0]" in fast.state_range_violation(car(25.0))


# ------------------------------------------------------------------------------ the quadrotor


@pytest.mark.parametrize(
    ("state", "why"),
    [
        (quad(c=0.2 * 9.81), "thrust 1.962"),
        (quad(c=2.1 * 9.81), "thrust 20.601"),
        (quad(beta=0.9), "tilt 0.9 rad"),  # 52 degrees, over 45
        (quad(alpha=-0.5, beta=0.7), "tilt"),
        (quad(alpha=math.pi, beta=math.pi), "cos(x[7]) = -1.0"),  # level, but yawed 180 deg
    ],
    ids=["thrust-low", "thrust-high", "tilt", "tilt-both", "frame"],
)
def test_a_quadrotor_state_outside_the_flight_envelope_is_refused(state, why):
    for name, step in entries(QUAD, QUAD_SCENE):
        with pytest.raises(InvalidArgumentError, match="flight envelope") as caught:
            step(state)
        message = str(caught.value)
        assert message.startswith("x: the state lies outside"), name
        assert why in message and "thrust_range (2.943, 19.62)" in message
        assert "tilt_max = 0.7853981633974483 rad" in message and "cos(x[7]) > 0" in message


@pytest.mark.parametrize(
    "state",
    [HOVER, quad(vx=30.0), quad(c=0.3 * 9.81), quad(alpha=0.5, beta=-0.3), quad(alpha=2 * np.pi)],
    ids=["hover", "fast", "thrust-at-min", "tilted", "alpha-one-turn"],
)
def test_a_quadrotor_state_inside_the_envelope_passes(state):
    """The speed is not limited (``speed_max`` bounds the plans, not the plant)."""
    for _, step in entries(QUAD, QUAD_SCENE):
        step(state)


def test_the_quadrotor_env_refuses_a_start_in_a_yawed_frame():
    start = quad(alpha=math.pi, beta=math.pi)
    scene = QuadrotorScene(QUAD_ARENA, (), (), start, np.array([25.0, 25.0, 6.0]))
    with pytest.raises(InvalidArgumentError, match=r"flight envelope.*cos\(x0\[7\]\) > 0"):
        QuadrotorBarrierEnv().reset(options={"scene": scene})


# ------------------------------------------------------------- the point mass, the inner paths


def test_the_point_mass_has_no_state_range():
    point = DoubleIntegrator()
    for _, step in entries(point, [KeepInEllipse((0.0, 0.0), (2e3, 2e3))]):
        step(np.array([0.0, 0.0, 500.0, -500.0]))


def test_the_trusted_inner_paths_do_not_check_again():
    x, u = car(100.0), np.array([12.0, 0.0])
    Shield(CAR, DT).step_nominal_unchecked(x, u, CAR_SCENE)
    Gatekeeper(CAR, default_backup(CAR, dt=DT), DT).step_unchecked(x, u, tuple(CAR_SCENE))


class FastStart(AckermannBarrierEnv):
    """A plant whose reset leaves a speed of 100 m/s (a third-party env's reset)."""

    def reset(self, **kwargs):
        out = super().reset(**kwargs)
        self._x = self._x.copy()
        self._x[3] = 100.0
        return out


def test_the_wrapper_refuses_a_plant_that_starts_outside_the_range():
    with pytest.raises(InvalidArgumentError, match=r"start of FastStart.*x\[3\] = 100.0 m/s"):
        FMPCShield(FastStart()).reset(seed=0)

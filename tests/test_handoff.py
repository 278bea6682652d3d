"""The plant's hand-off check compares its own state with the state the shield certified.

The shield certifies an input and predicts the next state at the state it read; the plant
applies that input and adopts that prediction. A wrapper below the shield that moves the
plant between the handoff and the step (a disturbance, a teleport, a reset of part of the
state) would otherwise make the plant jump to the state predicted from the old one: the
plant refuses it with ``ShieldBypassError`` naming the route. A check that compared the
certified state with itself (a planted bug that no test caught) fails these tests.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from plants import PointMassEnv

from fmpc_shield import FMPCShield
from fmpc_shield.certificates.backup import default_backup
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.envs.quadrotor.env import QuadrotorBarrierEnv
from fmpc_shield.errors import ShieldBypassError
from fmpc_shield.interface import InputHandoff

PLANTS = {"car": AckermannBarrierEnv, "quadrotor": QuadrotorBarrierEnv, "point": PointMassEnv}
plants = pytest.mark.parametrize("make", list(PLANTS.values()), ids=list(PLANTS))


class Drift(gym.Wrapper):
    """Moves the plant's position by ``offset`` m before passing each step on: between the
    shield's handoff and the plant's step."""

    def __init__(self, env: gym.Env, offset: float) -> None:
        super().__init__(env)
        self.offset = offset

    def step(self, action):
        plant = self.env.unwrapped
        plant._x = plant._x.copy()
        plant._x[0] += self.offset
        return self.env.step(action)


@plants
def test_a_wrapper_below_the_shield_that_moves_the_plant_is_refused(make):
    env = FMPCShield(gym.wrappers.TimeLimit(Drift(make(), 0.25), 100))
    env.reset(seed=0)
    x = env.unwrapped.state
    with pytest.raises(ShieldBypassError, match="state changed between") as caught:
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    message = str(caught.value)
    assert "TimeLimit -> Drift" in message and str(x.tolist()) in message
    assert isinstance(caught.value, TypeError)


@plants
def test_a_wrapper_below_the_shield_that_leaves_the_plant_alone_passes(make):
    env = FMPCShield(gym.wrappers.TimeLimit(Drift(make(), 0.0), 100))
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))


def test_a_handoff_certified_at_another_state_is_refused_and_its_prediction_not_adopted():
    env = AckermannBarrierEnv()
    env.reset(seed=3)
    env.attach(default_backup(env.model, dt=env.dt))
    x = env.state
    elsewhere = x + np.array([1.0, 0.0, 0.0, 0.0])
    action = np.array([0.5, -0.5])
    predicted = env.model.step(elsewhere, env.action_to_input(action), env.dt)
    env.hand_over(InputHandoff(env.action_to_input(action), action, elsewhere, predicted))
    with pytest.raises(ShieldBypassError, match="state changed between"):
        env.step(action)
    assert env.state.tobytes() == x.tobytes()  # not moved to the prediction

"""The agent's action through ``FMPCShield``: checked once, clipped once, mapped by the plant's
unchecked maps, and still refused when it is not a finite action of the right shape.

The registered car and quadrotor envs implement ``UncheckedActionMaps``: on the normal path
(the QP solved, the candidate certified) the wrapper checks and clips the action, the plant
maps it without a second check, ``Shield.step_nominal_unchecked`` passes it on, the filter
clips ``psi^-1(z_t, v_0*)`` (its own output) and nothing else clips an input; the plant
applies the handoff without clipping the action again. A plant with only ``ShieldableEnv``'s
maps (``tests/plants.PointMassEnv``) goes through ``Shield.step``, which checks and clips.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from plants import PointMassEnv

from fmpc_shield import FMPCShield, Quadrotor
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.envs.quadrotor.env import QuadrotorBarrierEnv
from fmpc_shield.interface import ShieldableEnv, UncheckedActionMaps
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.registration import QUADROTOR_SHIELDED_ENV_ID, SHIELDED_ENV_ID
from fmpc_shield.shield import Shield

PLANTS = {"car": (AckermannBarrierEnv, Ackermann), "quadrotor": (QuadrotorBarrierEnv, Quadrotor)}
plants = pytest.mark.parametrize("name", list(PLANTS))


def _refuse(*_args, **_kwargs):
    raise AssertionError("called on the shield's normal path")


@plants
def test_the_package_envs_map_the_checked_action_unchecked(name, monkeypatch):
    """The plant's public maps and ``Shield.step`` are not called; the nominal input and the
    action passed down are those the public maps give, bit for bit, and the plant keeps the
    action it was handed (no second clip: the very array)."""
    env_type, _ = PLANTS[name]
    env = FMPCShield(env_type())
    plant = env.unwrapped
    assert isinstance(plant, ShieldableEnv) and isinstance(plant, UncheckedActionMaps)
    env.reset(seed=0)
    handed = []
    hand_over = plant.hand_over
    monkeypatch.setattr(plant, "hand_over", lambda h: (handed.append(h), hand_over(h)))
    monkeypatch.setattr(env_type, "action_to_input", _refuse)
    monkeypatch.setattr(env_type, "input_to_action", _refuse)
    monkeypatch.setattr(Shield, "step", _refuse)
    rng = np.random.default_rng(0)
    seen = []
    for _ in range(20):
        action = rng.uniform(-1.5, 1.5, plant.action_space.shape)  # some beyond the bounds
        env.step(action)
        assert plant._prev_action is handed[-1].action
        seen.append((action, env.last_result))
    monkeypatch.undo()
    for (action, r), h in zip(seen, handed, strict=True):
        assert r.u_nominal.tobytes() == plant.action_to_input(action).tobytes()
        assert h.action.tobytes() == plant.input_to_action(r.u).tobytes()


@plants
def test_the_unchecked_maps_equal_the_public_maps_bit_for_bit(name):
    env_type, _ = PLANTS[name]
    env = env_type()
    rng = np.random.default_rng(1)
    model = env.model
    for _ in range(200):
        a = rng.uniform(-1.0, 1.0, env.action_space.shape)
        a[rng.random(a.shape) < 0.2] = rng.choice([-1.0, 1.0, 0.0, -0.0])
        assert env.action_to_input_unchecked(a).tobytes() == env.action_to_input(a).tobytes()
        u = model.clip_input(rng.uniform(model.input_lower - 1, model.input_upper + 1))
        assert env.input_to_action_unchecked(u).tobytes() == env.input_to_action(u).tobytes()
    for edge in (-1.0, 1.0):  # the action box maps into the input box exactly
        u = env.action_to_input_unchecked(np.full(env.action_space.shape, edge))
        assert u.tobytes() == model.clip_input(u).tobytes()
        a = env.input_to_action_unchecked(u)
        assert a.tobytes() == np.clip(a, -1.0, 1.0).tobytes()


@plants
def test_one_clip_of_an_input_on_the_normal_path(name, monkeypatch):
    """With the QP solved and the candidate applied, ``clip_input`` runs once on an input: the
    filter's clip of ``psi^-1(z_t, v_0*)``. The nominal input is not clipped again, nor the
    filter's output (before this change: three times); the plan's later inputs are clipped as
    one batch by the committed trajectories (not counted: it is not the action's input)."""
    env_type, model_type = PLANTS[name]
    env = FMPCShield(env_type())
    env.reset(seed=2)
    calls = []
    clip = model_type.clip_input

    def counting(self, u):
        if np.ndim(u) == 1:
            calls.append(1)
        return clip(self, u)

    monkeypatch.setattr(model_type, "clip_input", counting)
    normal = 0
    for _ in range(30):
        calls.clear()
        _, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape))
        r = env.last_result
        if r.status.value == "optimal" and not r.backup_used:
            normal += 1
            assert len(calls) == 1
        if terminated or truncated:
            env.reset()
    assert normal > 0


@pytest.mark.parametrize("env_id", [SHIELDED_ENV_ID, QUADROTOR_SHIELDED_ENV_ID])
def test_an_action_that_skips_the_check_is_still_refused(env_id):
    """The unchecked maps are never reached with an unchecked action: wrong shapes, non-real
    or non-finite actions are refused naming ``action``, and the episode goes on."""
    env = gym.make(env_id)
    env.reset(seed=0)
    dim = env.action_space.shape[0]
    good = np.zeros(dim)
    with pytest.raises(ValueError, match="action must have shape"):
        env.step(good[None])
    with pytest.raises(ValueError, match="action must have shape"):
        env.step(np.zeros(dim + 1))
    with pytest.raises(TypeError, match="action must be an array of real numbers"):
        env.step(good + 1j)
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(np.full(dim, np.inf))
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(np.where(np.arange(dim) == 0, np.nan, 0.0))
    env.step(good)


def test_the_nominal_unchecked_step_still_checks_the_state_and_barriers():
    model = Ackermann()
    shield = Shield(model, 0.05)
    u = model.clip_input(np.array([6.0, 0.0]))
    with pytest.raises(ValueError, match="x must be finite"):
        shield.step_nominal_unchecked(np.array([0.0, 0.0, np.nan, 6.0]), u, [])
    with pytest.raises(ValueError, match="x must have shape"):
        shield.step_nominal_unchecked(np.zeros(3), u, [])
    with pytest.raises(TypeError, match="sequence of Barrier"):
        shield.step_nominal_unchecked(np.array([0.0, 0.0, 0.0, 6.0]), u, "wall")


def test_a_plant_with_only_the_protocol_maps_is_checked_by_the_shield(monkeypatch):
    """``PointMassEnv`` has no unchecked maps: its inputs go through ``Shield.step``."""
    env = FMPCShield(PointMassEnv())
    assert not isinstance(env.unwrapped, UncheckedActionMaps)
    env.reset(seed=0)
    seen = []
    step = Shield.step

    def spy(self, *args, **kwargs):
        seen.append(1)
        return step(self, *args, **kwargs)

    monkeypatch.setattr(Shield, "step", spy)
    env.step(np.array([2.5, -1.0]))  # beyond the bound on axis 0: clipped by the wrapper
    assert seen == [1]

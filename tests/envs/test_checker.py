"""Which checker call checks which id: ``check_env(gym.make(id))`` passes for every id, the
bare ids' plants pass ``check_env(env.unwrapped)`` too, and the plant of a shielded id, stepped
directly as ``check_env(env.unwrapped)`` does, says so (``ShieldBypassError``), apart from a
wrapper below the shield that steps the plant again on its own (frame skipping).

Truth: the ids of ``fmpc_shield.registration.ENV_IDS``, each made as ``gymnasium.make`` makes
it, through Gymnasium's checker and SB3's (when installed); a frame-skipping wrapper written
out here.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import fmpc_shield  # noqa: F401 (registers the ids)
from fmpc_shield import FMPCShield
from fmpc_shield.envs import AckermannBarrierEnv
from fmpc_shield.errors import ShieldBypassError
from fmpc_shield.registration import ENV_IDS

SHIELDED = [i for i in ENV_IDS if i.endswith("Shielded-v0")]
BARE = [i for i in ENV_IDS if i not in SHIELDED]
DIRECT = (
    r"stepped without an input certified by the shield on top of it, and not from inside a "
    r"step of that shield: it was stepped directly .*This is the plant of a shielded env .*"
    r"check_env\(gym.make\(id\)\) checks a shielded id with its shield; "
    r"check_env\(env.unwrapped\) is for the bare ids only"
)


def _quiet(check, env) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checkers' advice, e.g. on wrapped envs
        check(env)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_id_as_made_passes_the_checkers(env_id):
    _quiet(lambda e: check_env(e, skip_render_check=True), gym.make(env_id))
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    _quiet(lambda e: sb3.check_env(e, warn=False), gym.make(env_id))


@pytest.mark.parametrize("env_id", BARE)
def test_the_plant_of_a_bare_id_passes_the_checker(env_id):
    _quiet(lambda e: check_env(e, skip_render_check=True), gym.make(env_id).unwrapped)


@pytest.mark.parametrize("env_id", SHIELDED)
def test_the_plant_of_a_shielded_id_says_it_was_stepped_directly(env_id):
    plant = gym.make(env_id).unwrapped
    with pytest.raises(ShieldBypassError, match=DIRECT) as caught:
        _quiet(lambda e: check_env(e, skip_render_check=True), plant)
    assert isinstance(caught.value, TypeError)
    assert "on its own" not in str(caught.value)
    env = gym.make(env_id)  # the same after shielded steps: outside the shield's step
    env.reset(seed=0)
    env.step(env.action_space.sample())
    with pytest.raises(ShieldBypassError, match=DIRECT):
        env.unwrapped.step(env.action_space.sample())


class FrameSkip(gym.Wrapper):
    """Steps the env below it twice per step (a wrapper that belongs outside the shield)."""

    def step(self, action):
        self.env.step(action)
        return self.env.step(action)


def test_a_wrapper_below_the_shield_stepping_on_its_own_is_told_apart():
    env = FMPCShield(FrameSkip(AckermannBarrierEnv()))
    env.reset(seed=0)
    with pytest.raises(ShieldBypassError, match="stepped it on its own") as caught:
        env.step(np.zeros(2))
    assert "stepped directly" not in str(caught.value)
    outside = FrameSkip(FMPCShield(AckermannBarrierEnv()))  # outside the shield: fine
    outside.reset(seed=0)
    outside.step(np.zeros(2))

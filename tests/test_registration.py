"""The registered ids (the car's, plain and shielded): the Gymnasium and SB3 checks,
registration in a fresh interpreter and twice, the vector helpers, and the named weights
reaching the filter.
"""

import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env

import fmpc_shield
from fmpc_shield import FMPCShield
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.registration import ENV_ID, SHIELDED_ENV_ID

# ----------------------------------------------------------------------------- the registered ids


@pytest.mark.parametrize("env_id", [ENV_ID, SHIELDED_ENV_ID])
def test_gymnasium_checker_passes(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped if env_id == ENV_ID else env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("env_id", [ENV_ID, SHIELDED_ENV_ID])
def test_sb3_checker_passes(env_id):
    env = gym.make(env_id)
    sb3_check_env(env, warn=False)
    env.close()


def test_checker_passes_for_moving_and_appearing_barriers():
    env = gym.make(SHIELDED_ENV_ID, config={"moving": True, "appear": True})
    check_env(env, skip_render_check=True)
    env.close()


def test_registration_in_a_fresh_interpreter():
    code = textwrap.dedent(
        f"""
        import gymnasium as gym
        cfg = {{"n_obstacles": (2, 3)}}
        env = gym.make("fmpc_shield:{SHIELDED_ENV_ID}", filter="ecbf", config=cfg)
        obs, info = env.reset(seed=0)
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        assert "shield" in info
        assert env.unwrapped.scene_config.n_obstacles == (2, 3)
        assert env.get_wrapper_attr("shield").filter_name == "ecbf"
        plain = gym.make("fmpc_shield:{ENV_ID}")
        plain.reset(seed=0)
        print("ok")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


def test_registration_is_idempotent():
    fmpc_shield.register_envs()
    fmpc_shield.register_envs()
    assert ENV_ID in gym.registry and SHIELDED_ENV_ID in gym.registry


@pytest.mark.parametrize("env_id", [ENV_ID, SHIELDED_ENV_ID])
def test_vector_helpers(env_id):
    vec = gym.make_vec(env_id, num_envs=2, vectorization_mode="sync")
    obs, _ = vec.reset(seed=0)
    assert obs.shape[0] == 2
    vec.step(vec.action_space.sample())
    vec.close()
    sb3 = make_vec_env(env_id, n_envs=2, seed=0)
    obs = sb3.reset()
    sb3.step(np.zeros((2, 2), dtype=np.float32))
    sb3.close()


def test_named_weights_reach_the_filter_and_options_override_them():
    def params(**kwargs):
        return FMPCShield(AckermannBarrierEnv(), **kwargs).shield.filter.params

    assert (params().eta, params().eps) == (1e4, 10.0)  # minimal intervention, the default
    assert (params(weights="paper").eta, params(weights="paper").eps) == (1e-4, 2000.0)
    assert (params(weights="minimal").eta, params(weights="minimal").eps) == (1e4, 10.0)
    both = params(weights="minimal", filter_options={"eps": 3.0})
    assert (both.eta, both.eps) == (1e4, 3.0)
    env = gym.make(SHIELDED_ENV_ID, weights="minimal")
    assert env.get_wrapper_attr("shield").filter.params.eta == 1e4
    env.close()

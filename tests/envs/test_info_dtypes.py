"""Every number in ``info`` has one numpy dtype, at reset and on every step, for every id.

Readers that take a value's dtype from the first info they see (TorchRL's info readers build
their spec from it, and ``check_env_specs`` compares the reset's and the steps' tensordicts)
need the same dtype on every step; a Python ``float`` has none at all. The types are the ones
the env tables document (``EnvSpec.info``, ``SHIELD_INFO``): costs ``np.float32``,
measurements ``np.float64``, counters ``np.int64``, flags Python ``bool``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from fmpc_shield.agents.action_repeat import ActionRepeat
from fmpc_shield.envs.catalog import SPECS
from fmpc_shield.envs.cmdp import (
    EpisodeCostStatistics,
    Gymnasium2SafetyGymnasium,
    InterventionCost,
    SafetyGymnasium2Gymnasium,
)
from fmpc_shield.envs.spec import SHIELD_INFO
from fmpc_shield.registration import ENV_IDS

#: The documented type of each info key, by platform (the id's name says which).
_TABLES = {name: {e.key: e.type for e in spec.info} for name, spec in SPECS.items()}
_SHIELD = {e.key: e.type for e in SHIELD_INFO}


def _documented(env_id: str) -> dict[str, Any]:
    table = dict(_TABLES["quadrotor" if "Quadrotor" in env_id else "ackermann"])
    if "Shielded" in env_id:
        table["shield"] = _SHIELD
    return table


def _types(info: dict[str, Any]) -> dict[str, Any]:
    """``{key: type}``, nested dicts as nested ``{key: type}``."""
    return {k: _types(v) if isinstance(v, dict) else type(v) for k, v in info.items()}


def _numbers(info: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{key: value}`` of every number (a bool is a flag, not a number), nested keys dotted."""
    out: dict[str, Any] = {}
    for k, v in info.items():
        if isinstance(v, dict):
            out |= _numbers(v, f"{prefix}{k}.")
        elif isinstance(v, (int, float, np.number)) and not isinstance(v, (bool, np.bool_)):
            out[prefix + k] = v
    return out


def _infos(env: gym.Env, steps: int) -> list[dict[str, Any]]:
    """The reset's info, then ``steps`` steps' (resetting after an episode's end)."""
    env.action_space.seed(0)
    infos = [env.reset(seed=0)[1]]
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        infos.append(info)
        if terminated or truncated:
            infos.append(env.reset()[1])
    return infos


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_number_in_info_has_one_numpy_dtype_at_reset_and_every_step(env_id: str) -> None:
    env = gym.make(env_id, max_episode_steps=15)
    infos = _infos(env, 40)
    env.close()
    documented = _documented(env_id)
    for info in infos:
        assert _types(info) == documented
        numbers = _numbers(info)
        assert numbers, info
        loose = {k: type(v).__name__ for k, v in numbers.items() if not isinstance(v, np.generic)}
        assert not loose, f"numbers without a numpy dtype: {loose}"
    dtypes = [{k: v.dtype for k, v in _numbers(info).items()} for info in infos]
    assert all(d == dtypes[0] for d in dtypes), "a number's dtype changed between steps"
    assert dtypes[0]["cost"] == np.float32 and dtypes[0]["sample_cost"] == np.float32


def test_the_wrappers_costs_are_float32_too() -> None:
    env = gym.make("fmpc_shield/AckermannBarriersShielded-v0", max_episode_steps=3)
    env = EpisodeCostStatistics(InterventionCost(env))
    env = SafetyGymnasium2Gymnasium(Gymnasium2SafetyGymnasium(env))
    env = ActionRepeat(env, 2)
    _, info = env.reset(seed=0)
    assert type(info["cost"]) is np.float32
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        done = terminated or truncated
        assert type(info["cost"]) is np.float32
        assert type(info["intervention_cost"]) is np.float32
    assert type(info["episode_cost"]) is np.float32
    env.close()


def test_the_flags_batch_into_boolean_arrays_in_gymnasium_vector_infos() -> None:
    vec = gym.make_vec(
        "fmpc_shield/AckermannBarriersShielded-v0", num_envs=2, vectorization_mode="sync"
    )
    _, infos = vec.reset(seed=0)
    _, _, _, _, infos = vec.step(vec.action_space.sample())
    vec.close()
    assert infos["cost"].dtype == np.float32 and infos["min_barrier"].dtype == np.float64
    assert infos["appear_skipped"].dtype == np.int64
    assert infos["is_success"].dtype == np.bool_ and infos["shield"]["certified"].dtype == np.bool_

"""Tests of ``TrainConfig`` (validation, JSON round trip, derived values) and ``env_spec``.

The filter parameters a config gives are read from the shield the registered environment
builds, against the weights written out in the paper (Section V) and the README.
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import pytest

from fmpc_shield.agents import LagrangianParams, TrainConfig, env_spec
from fmpc_shield.registration import (
    CONSTRAINED_ENV_ID,
    CONSTRAINED_SHIELDED_ENV_ID,
    ENV_ID,
    SHIELDED_ENV_ID,
)


@pytest.mark.parametrize(
    ("changes", "exc", "match"),
    [
        ({"shield": "cbf"}, ValueError, r"TrainConfig\.shield"),
        ({"vec_env": "ray"}, ValueError, r"TrainConfig\.vec_env"),
        ({"certify": 1}, TypeError, r"TrainConfig\.certify"),
        ({"observe_correction": "yes"}, TypeError, r"TrainConfig\.observe_correction"),
        ({"correction_penalty": -0.1}, ValueError, r"TrainConfig\.correction_penalty"),
        ({"correction_penalty": float("nan")}, ValueError, r"TrainConfig\.correction_penalty"),
        ({"shield": "off", "correction_penalty": 1.0}, ValueError, "correction_penalty"),
        ({"shield": "off", "observe_correction": True}, ValueError, "observe_correction"),
        ({"shield_options": {"horizon": 3}}, ValueError, r"TrainConfig\.shield_options"),
        ({"filter_weights": "tiny"}, ValueError, r"TrainConfig\.filter_weights"),
        ({"filter_weights": None}, ValueError, r"TrainConfig\.filter_weights"),
        ({"shield_options": {"margin": -1.0}}, ValueError, "margin"),
        ({"env_config": [("a", 1)]}, TypeError, r"TrainConfig\.env_config"),
        ({"env_config": {"a": object()}}, ValueError, r"TrainConfig\.env_config"),
        ({"env_config": {1: 2}}, TypeError, r"TrainConfig\.env_config"),
        ({"total_timesteps": 0}, ValueError, r"TrainConfig\.total_timesteps"),
        ({"total_timesteps": 10.0}, TypeError, r"TrainConfig\.total_timesteps"),
        ({"seed": -1}, ValueError, r"TrainConfig\.seed"),
        ({"n_envs": 0}, ValueError, r"TrainConfig\.n_envs"),
        ({"n_steps": 1, "batch_size": 2}, ValueError, r"TrainConfig\.n_steps"),
        ({"batch_size": 1}, ValueError, r"TrainConfig\.batch_size"),
        ({"n_steps": 32, "batch_size": 64}, ValueError, r"TrainConfig\.batch_size.*n_steps"),
        ({"n_epochs": 0}, ValueError, r"TrainConfig\.n_epochs"),
        ({"learning_rate": 0.0}, ValueError, r"TrainConfig\.learning_rate"),
        ({"learning_rate": "fast"}, TypeError, r"TrainConfig\.learning_rate"),
        ({"gamma": 0.0}, ValueError, r"TrainConfig\.gamma"),
        ({"gamma": 1.5}, ValueError, r"TrainConfig\.gamma"),
        ({"gae_lambda": -0.1}, ValueError, r"TrainConfig\.gae_lambda"),
        ({"clip_range": 0.0}, ValueError, r"TrainConfig\.clip_range"),
        ({"ent_coef": -1e-3}, ValueError, r"TrainConfig\.ent_coef"),
        ({"vf_coef": 0.0}, ValueError, r"TrainConfig\.vf_coef"),
        ({"max_grad_norm": float("inf")}, ValueError, r"TrainConfig\.max_grad_norm"),
        ({"net_arch": ()}, ValueError, r"TrainConfig\.net_arch"),
        ({"net_arch": (64, 0)}, ValueError, r"TrainConfig\.net_arch"),
        ({"net_arch": 64}, TypeError, r"TrainConfig\.net_arch"),
        ({"eval_freq": -1}, ValueError, r"TrainConfig\.eval_freq"),
        ({"n_eval_episodes": 0}, ValueError, r"TrainConfig\.n_eval_episodes"),
        ({"eval_seed": -5}, ValueError, r"TrainConfig\.eval_seed"),
        ({"out": ""}, ValueError, r"TrainConfig\.out"),
        ({"out": 3}, TypeError, r"TrainConfig\.out"),
        ({"torch_threads": 0}, ValueError, r"TrainConfig\.torch_threads"),
        ({"action_repeat": 0}, ValueError, r"TrainConfig\.action_repeat"),
        ({"action_repeat": 2.0}, TypeError, r"TrainConfig\.action_repeat"),
        ({"log_std_init": float("nan")}, ValueError, r"TrainConfig\.log_std_init"),
        ({"log_std_init": "low"}, TypeError, r"TrainConfig\.log_std_init"),
        ({"progress_bar": None}, TypeError, r"TrainConfig\.progress_bar"),
        ({"cost_limit": -1.0}, ValueError, r"TrainConfig\.cost_limit"),
        ({"cost_limit": "low"}, TypeError, r"TrainConfig\.cost_limit"),
        ({"lagrangian_options": {"kp": 0.1}}, ValueError, "need a cost_limit"),
        ({"cost_limit": 0.0, "lagrangian_options": {"gain": 1.0}}, ValueError, "keys must be"),
        ({"cost_limit": 0.0, "lagrangian_options": {"kp": -1.0}}, ValueError, "kp must be"),
        (
            {"cost_limit": 0.0, "lagrangian_options": {"kp": 0.0, "ki": 0.0, "kd": 0.0}},
            ValueError,
            r"lagrangian_options.*at least one gain",
        ),
        (
            {"cost_limit": 0.0, "lagrangian_options": {"multiplier_init": 200.0}},
            ValueError,
            "multiplier_init",
        ),
    ],
)
def test_config_rejects_bad_fields(changes: dict, exc: type, match: str) -> None:
    with pytest.raises(exc, match=match):
        TrainConfig(**changes)


def test_config_json_round_trip_and_derived_values(tmp_path: Path) -> None:
    config = TrainConfig(
        shield="ecbf",
        certify=False,
        correction_penalty=0.5,
        observe_correction=True,
        shield_options={"margin": 0.3, "filter_options": {"horizon": 10}},
        env_config={"n_rays": 8},
        total_timesteps=1000,
        n_steps=128,
        n_envs=3,
        batch_size=96,
        net_arch=[32, 16],
    )
    assert config.net_arch == (32, 16)
    assert config.rollout_size == 384
    assert config.effective_timesteps == 1152  # ceil(1000 / 384) * 384
    held = config.replace(action_repeat=4)  # a rollout is 384 actions of 4 env steps each
    assert held.rollout_size == 1536 and held.effective_timesteps == 1536
    again = TrainConfig.from_json(config.to_json(tmp_path / "c.json"))
    assert again == config
    assert TrainConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert config.replace(seed=4).seed == 4
    with pytest.raises(ValueError, match="no fields"):
        TrainConfig.from_dict({"sheild": "off"})
    # The mappings are copied: mutating the caller's dict does not change the config.
    options = {"n_rays": 8}
    copied = TrainConfig(env_config=options)
    options["n_rays"] = 99
    assert copied.env_config == {"n_rays": 8}


def test_env_spec_per_variant() -> None:
    off = TrainConfig(shield="off")
    assert env_spec(off) == (ENV_ID, {"config": None})
    cfg = TrainConfig(shield="ecbf", certify=False, correction_penalty=2.0, env_config={"a": 1})
    env_id, kwargs = env_spec(cfg)
    assert env_id == SHIELDED_ENV_ID
    assert kwargs == {
        "config": {"a": 1},
        "filter": "ecbf",
        "certify": False,
        "correction_penalty": 2.0,
    }
    assert env_spec(cfg, evaluation=True)[1]["correction_penalty"] == 0.0


def test_env_spec_trains_ppo_lagrangian_on_the_constrained_view_only() -> None:
    lagrangian = TrainConfig(shield="off", cost_limit=5.0, lagrangian_options={"kp": 0.5})
    assert lagrangian.lagrangian and not TrainConfig().lagrangian
    assert env_spec(lagrangian) == (CONSTRAINED_ENV_ID, {"config": None})
    # Evaluation: the default env and reward, like every other variant.
    assert env_spec(lagrangian, evaluation=True) == env_spec(TrainConfig(shield="off"))
    shielded = TrainConfig(shield="fmpc_cbf", cost_limit=0.0)
    assert env_spec(shielded)[0] == CONSTRAINED_SHIELDED_ENV_ID
    assert env_spec(shielded, evaluation=True) == env_spec(TrainConfig(shield="fmpc_cbf"))
    params = lagrangian.lagrangian_params()
    assert (params.cost_limit, params.kp, params.ki) == (5.0, 0.5, LagrangianParams(0.0).ki)
    with pytest.raises(ValueError, match="no cost_limit"):
        TrainConfig().lagrangian_params()
    assert TrainConfig.from_dict(json.loads(json.dumps(lagrangian.to_dict()))) == lagrangian


def test_env_spec_gives_the_fmpc_filter_its_objective_weights() -> None:
    assert env_spec(TrainConfig())[1]["weights"] == "minimal"
    assert env_spec(TrainConfig(filter_weights="paper"))[1]["weights"] == "paper"
    # ECBF has its own objective: the weights do not reach it.
    assert "weights" not in env_spec(TrainConfig(shield="ecbf"))[1]

    def filter_params(cfg: TrainConfig):
        env_id, kwargs = env_spec(cfg)
        env = gym.make(env_id, **kwargs)
        try:
            return env.get_wrapper_attr("shield").filter.params
        finally:
            env.close()

    # The weights written out: the minimal-intervention ones and the paper's (Section V).
    assert (filter_params(TrainConfig()).eta, filter_params(TrainConfig()).eps) == (1e4, 10.0)
    paper = filter_params(TrainConfig(filter_weights="paper"))
    assert (paper.eta, paper.eps) == (1e-4, 2000.0)
    # Explicit filter options win over the named weights.
    cfg = TrainConfig(shield_options={"filter_options": {"eta": 5.0, "horizon": 20}})
    params = filter_params(cfg)
    assert (params.eta, params.eps, params.horizon) == (5.0, 10.0, 20)

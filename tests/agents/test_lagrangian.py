"""Tests of PPO-Lagrangian: the multiplier (``fmpc_shield.agents.multiplier``), the penalised
reward and the per-rollout update (``fmpc_shield.agents.lagrangian``), and a short run.

Truth: PID and gradient-ascent steps worked out by hand (in the comments), the gradient-ascent
recursion written out on its own for random cost sequences, and a toy environment whose
rewards, costs and episode ends follow a fixed schedule, so each rollout's episode cost, the
multiplier after it and the rewards PPO stored are known before training.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from fmpc_shield.agents import TrainConfig, evaluate, load, train
from fmpc_shield.agents.lagrangian import LagrangianCallback, LagrangianPenalty
from fmpc_shield.agents.multiplier import LagrangianParams, PIDLagrangian, penalised_reward
from fmpc_shield.registration import CONSTRAINED_ENV_ID, ENV_ID


# ----------------------------------------------------------------------------------------------
# the multiplier
# ----------------------------------------------------------------------------------------------
def test_pid_steps_match_hand_computation() -> None:
    pid = PIDLagrangian(LagrangianParams(cost_limit=2.0, kp=0.5, ki=0.1, kd=0.2, multiplier_max=10))
    # J=5: error 3, rise 5 (from J_0 = 0), integral 3: 0.5*3 + 0.1*3 + 0.2*5 = 2.8
    # J=4: error 2, rise 0, integral 5: 1.0 + 0.5 = 1.5
    # J=0: error -2, integral 3: -1.0 + 0.3 < 0 -> 0
    # J=1: error -1, rise 1, integral 2: -0.5 + 0.2 + 0.2 < 0 -> 0
    # J=30: error 28, rise 29, integral 30: 14 + 3 + 5.8 = 22.8 -> the cap, 10
    expected = [2.8, 1.5, 0.0, 0.0, 10.0]
    got = [pid.update(j) for j in (5.0, 4.0, 0.0, 1.0, 30.0)]
    assert got == pytest.approx(expected)
    assert pid.integral == pytest.approx(30.0) and pid.updates == 5


def test_integral_is_capped_so_the_multiplier_comes_down_at_once() -> None:
    pid = PIDLagrangian(LagrangianParams(cost_limit=1.0, kp=0.0, ki=1.0, kd=0.0, multiplier_max=5))
    # Two rollouts at J=11 (error 10) would store 20 unclipped; the integral stops at 5 / 1.
    assert [pid.update(11.0), pid.update(11.0)] == [5.0, 5.0]
    assert pid.integral == 5.0
    assert pid.update(0.0) == 4.0  # one rollout under the limit brings it down by 1


def test_gradient_ascent_is_the_integral_only_controller() -> None:
    pid = PIDLagrangian(
        LagrangianParams(cost_limit=1.0, kp=0, ki=0.5, kd=0, multiplier_max=3, multiplier_init=0.2)
    )
    assert pid.multiplier == 0.2
    # lambda <- clip(lambda + 0.5 (J - 1), 0, 3): 0.7, 0.2, 0 (from -0.3), 3 (from 4), 3
    got = [pid.update(j) for j in (2.0, 0.0, 0.0, 9.0, 1.0)]
    assert got == pytest.approx([0.7, 0.2, 0.0, 3.0, 3.0])


@settings(max_examples=50, deadline=None)
@given(
    costs=st.lists(st.floats(0.0, 50.0), max_size=30),
    eta=st.floats(0.001, 2.0),
    limit=st.floats(0.0, 10.0),
    cap=st.floats(0.1, 100.0),
)
def test_gradient_ascent_recursion_on_random_costs(costs, eta, limit, cap) -> None:
    pid = PIDLagrangian(LagrangianParams(cost_limit=limit, kp=0, ki=eta, kd=0, multiplier_max=cap))
    lam = 0.0
    for cost in costs:
        lam = min(max(lam + eta * (cost - limit), 0.0), cap)  # projected gradient ascent
        assert pid.update(cost) == pytest.approx(lam, abs=1e-9 * (1 + cap))
        assert 0.0 <= pid.multiplier <= cap


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"cost_limit": -1.0}, "cost_limit"),
        ({"cost_limit": 0.0, "kp": -0.1}, "kp"),
        ({"cost_limit": 0.0, "kp": 0.0, "ki": 0.0, "kd": 0.0}, "at least one gain"),
        ({"cost_limit": 0.0, "multiplier_max": 0.0}, "multiplier_max"),
        ({"cost_limit": 0.0, "multiplier_init": 101.0}, "multiplier_init"),
    ],
)
def test_params_are_validated(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LagrangianParams(**kwargs)


def test_update_rejects_a_negative_cost() -> None:
    with pytest.raises(ValueError, match="episode_cost"):
        PIDLagrangian(LagrangianParams(cost_limit=0.0)).update(-1.0)
    with pytest.raises(TypeError, match="LagrangianParams"):
        PIDLagrangian({"cost_limit": 0.0})  # type: ignore[arg-type]


def test_penalised_reward_against_hand_values() -> None:
    # (1 - 3 * 0.5) / (1 + 3) = -0.125; (2 - 3 * 0) / 4 = 0.5; with lambda = 0: the reward.
    np.testing.assert_allclose(penalised_reward([1.0, 2.0], [0.5, 0.0], 3.0), [-0.125, 0.5])
    np.testing.assert_array_equal(penalised_reward([1.0, -2.0], [1.0, 1.0], 0.0), [1.0, -2.0])
    # As lambda grows the penalised reward tends to -cost: bounded, whatever the cap.
    assert penalised_reward(1.0, 0.5, 1e9) == pytest.approx(-0.5, abs=1e-8)


# ----------------------------------------------------------------------------------------------
# the penalty wrapper and the per-rollout update, on a schedule
# ----------------------------------------------------------------------------------------------
REWARD, COST, LENGTH = 1.0, 0.25, 5


class Steady(gym.Env):
    """Every step rewards ``REWARD`` and costs ``COST``; every episode lasts ``LENGTH`` steps."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}
    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        info = {"cost": COST, "is_success": False}
        return np.zeros(2, np.float32), REWARD, self.t == LENGTH, False, info


class StoredRewards(BaseCallback):
    """The rewards PPO stored in each rollout."""

    def __init__(self) -> None:
        super().__init__()
        self.rewards: list[np.ndarray] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.rewards.append(self.model.rollout_buffer.rewards.ravel().copy())


def test_penalty_wrapper_hands_ppo_the_penalised_reward_and_monitor_the_raw_one() -> None:
    controller = PIDLagrangian(LagrangianParams(cost_limit=0.0, kp=1.0, ki=0.0, kd=0.0))
    controller.update(2.0)  # lambda = 2
    venv = LagrangianPenalty(DummyVecEnv([lambda: Monitor(Steady())]), controller)
    venv.reset()
    for t in range(1, LENGTH + 1):
        _, rewards, dones, infos = venv.step(np.zeros((1, 1), np.float32))
        assert rewards == pytest.approx([(REWARD - 2.0 * COST) / 3.0])  # 0.1666...
        assert infos[0]["cost"] == COST
    assert dones[0] and infos[0]["episode"]["r"] == LENGTH * REWARD  # Monitor: unpenalised
    with pytest.raises(TypeError, match="PIDLagrangian"):
        LagrangianPenalty(venv, 2.0)  # type: ignore[arg-type]


def test_multiplier_follows_the_episodes_that_ended_in_each_rollout(tmp_path: Path) -> None:
    params = LagrangianParams(cost_limit=1.0, kp=1.0, ki=0.5, kd=2.0, multiplier_max=10.0)
    venv = LagrangianPenalty(DummyVecEnv([Steady]), PIDLagrangian(params))
    model = PPO("MlpPolicy", venv, n_steps=4, batch_size=4, n_epochs=1, seed=0, device="cpu")
    model.set_logger(configure(str(tmp_path), ["csv"]))
    lagrangian, stored = LagrangianCallback(venv), StoredRewards()
    model.learn(total_timesteps=28, callback=CallbackList([stored, lagrangian]))
    # Rollout k holds steps 4k-3..4k; episodes (5 steps, cost 1.25 each, spanning rollouts)
    # end at steps 5, 10, 15, 20, 25: in rollouts 2, 3, 4, 5 and 7, none in 1 and 6.
    # error 0.25 each time; rise 1.25 at the first update, then 0; integral 0.25 per update:
    # r2: 0.25 + 0.5*0.25 + 2*1.25 = 2.875, r3: 0.25 + 0.25 = 0.5, r4: 0.625, r5: 0.75,
    # r6: no episode ended, held, r7: 0.25 + 0.5*1.25 = 0.875.
    expected = [0.0, 2.875, 0.5, 0.625, 0.75, 0.75, 0.875]
    assert lagrangian.multipliers == pytest.approx(expected)
    assert [c.episodes for _, c in lagrangian.history] == [0, 1, 1, 1, 1, 0, 1]
    assert [c.episode_cost for _, c in lagrangian.history] == [0, 1.25, 1.25, 1.25, 1.25, 0, 1.25]
    # Rollout k was penalised with the multiplier after rollout k-1 (0 before the first).
    for lam, rewards in zip([0.0, *expected[:-1]], stored.rewards, strict=True):
        np.testing.assert_allclose(rewards, (REWARD - lam * COST) / (1.0 + lam), rtol=1e-6)
    with (tmp_path / "progress.csv").open() as f:
        logged = [float(row["lagrangian/multiplier"]) for row in csv.DictReader(f)]
    assert logged == pytest.approx(expected)
    assert lagrangian.state() == {"multiplier": 0.875, "integral": 1.25, "updates": 5}


# ----------------------------------------------------------------------------------------------
# a short PPO-Lagrangian run on the car
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_ppo_lagrangian_smoke_run(tmp_path: Path) -> None:
    config = TrainConfig(
        shield="off",
        cost_limit=0.0,
        lagrangian_options={"kp": 0.05},
        total_timesteps=384,
        n_steps=128,
        n_epochs=1,
        eval_freq=0,
        n_eval_episodes=2,
        out=str(tmp_path),
    )
    result = train(config)
    assert result.timesteps == 384 and len(result.curves.multipliers) == 3
    assert all(0.0 <= m <= 100.0 for m in result.curves.multipliers)
    assert result.curves.cumulative_cost[-1] == pytest.approx(result.training.cost)
    # Training ran on the constrained view, and Monitor logged each episode's cost.
    monitor = next((tmp_path / "monitor").glob("*.csv")).read_text().splitlines()
    assert CONSTRAINED_ENV_ID in monitor[0] and monitor[1].split(",")[-1] == "episode_cost"
    # Evaluated on the default environment and reward, as every variant.
    again = evaluate(load(tmp_path), ENV_ID, 2, config.eval_seed)
    assert again.returns == result.final_eval.returns
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert {"lagrangian/multiplier", "lagrangian/cost_limit", "safety/cumulative_cost"} <= set(
        header
    )

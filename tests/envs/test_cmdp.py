"""Tests of the constrained (CMDP) view: ``fmpc_shield.envs.cmdp`` and the registered ids.

Independent truth: a toy environment whose costs follow a fixed schedule (the episode costs
are summed here by hand), the same seed and actions on the default environment (the
constrained view differs from it exactly by the documented penalty and termination), the
Gymnasium and stable-baselines3 environment checkers, and episode lengths counted step by step.
"""

from __future__ import annotations

import warnings
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.envs.cmdp import (
    CONSTRAINED_CONFIG,
    EpisodeCostStatistics,
    Gymnasium2SafetyGymnasium,
    InterventionCost,
    SafetyGymnasium2Gymnasium,
    constrained_config,
)
from fmpc_shield.registration import (
    CONSTRAINED_ENV_ID,
    CONSTRAINED_SHIELDED_ENV_ID,
    ENV_ID,
    ENV_IDS,
    MAX_EPISODE_STEPS,
    register_envs,
)
from fmpc_shield.wrappers import FMPCShield

register_envs()
PAPER = {"scenario": "paper"}


class CostSchedule(gym.Env):
    """Episode ``k`` (counting resets) lasts ``k % 3 + 2`` steps; step ``t`` costs
    ``0.25 * t`` when ``k`` is odd, else nothing."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}
    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self) -> None:
        self.episode, self.t = -1, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        cost = 0.25 * self.t if self.episode % 2 == 1 else 0.0
        done = self.t == self.episode % 3 + 2
        return np.zeros(1, np.float32), 1.0, done, False, {"cost": cost}


def hand_episode_cost(k: int) -> float:
    return sum(0.25 * t for t in range(1, k % 3 + 3)) if k % 2 == 1 else 0.0


def full_throttle(env: gym.Env) -> np.ndarray:
    """Full speed, no steering: from the paper's start it runs into the arena wall."""
    return env.unwrapped.input_to_action(np.array([12.0, 0.0])).astype(np.float32)


def play(env: gym.Env, actions, seed: int) -> list[tuple]:
    env.reset(seed=seed)
    steps = []
    for action in actions:
        steps.append(env.step(action))
        if steps[-1][-3] or steps[-1][-2]:  # terminated or truncated (5- or 6-tuple)
            break
    return steps


# ----------------------------------------------------------------------------------------------
# the 6-tuple and back
# ----------------------------------------------------------------------------------------------
def test_six_tuple_step_types_and_cost_from_info() -> None:
    env = Gymnasium2SafetyGymnasium(gym.make(CONSTRAINED_ENV_ID, config=PAPER))
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and isinstance(info, dict)
    costs = []
    for _ in range(120):
        out = env.step(full_throttle(env))
        assert len(out) == 6
        obs, reward, cost, terminated, truncated, info = out
        assert env.observation_space.contains(obs)
        assert type(reward) is float and type(cost) is float
        assert type(terminated) is bool and type(truncated) is bool
        assert cost == info["cost"] >= 0.0
        costs.append(cost)
        if terminated or truncated:
            break
    assert max(costs) > 0.0, "the car must hit a barrier for this test to mean anything"
    keyless = Gymnasium2SafetyGymnasium(gym.make(ENV_ID), cost_key="nothing")
    keyless.reset(seed=0)
    with pytest.raises(KeyError, match="cost convention"):
        keyless.step(np.zeros(2, np.float32))


def test_round_trip_is_the_environment_itself_and_passes_the_checker() -> None:
    actions = [full_throttle(AckermannBarrierEnv(config=PAPER))] * 300
    plain = play(gym.make(CONSTRAINED_ENV_ID, config=PAPER), actions, seed=3)
    round_trip = SafetyGymnasium2Gymnasium(
        Gymnasium2SafetyGymnasium(gym.make(CONSTRAINED_ENV_ID, config=PAPER))
    )
    again = play(round_trip, actions, seed=3)
    assert len(again) == len(plain) > 100  # through a barrier, on to the end
    assert any(step[4]["cost"] > 0.0 for step in plain)
    for a, b in zip(plain, again, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]  # reward, terminated, truncated and the whole info
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "the environment is wrapped": it is, on purpose
        check_env(SafetyGymnasium2Gymnasium(Gymnasium2SafetyGymnasium(gym.make(ENV_ID))))


def test_intervention_cost_is_the_shields_interventions() -> None:
    shielded = InterventionCost(FMPCShield(AckermannBarrierEnv(config=PAPER)))
    env = Gymnasium2SafetyGymnasium(shielded, cost_key="intervention_cost")
    env.reset(seed=0)
    seen = []
    for _ in range(60):
        _, _, cost, terminated, truncated, info = env.step(full_throttle(env))
        assert cost == float(info["shield"]["intervened"]) == info["intervention_cost"]
        assert info["cost"] == 0.0  # the shield keeps the car off the wall
        seen.append(cost)
        if terminated or truncated:
            break
    assert 0.0 in seen and 1.0 in seen
    bare = InterventionCost(AckermannBarrierEnv())
    bare.reset(seed=0)
    with pytest.raises(KeyError, match="FMPCShield"):
        bare.step(np.zeros(2, np.float32))


# ----------------------------------------------------------------------------------------------
# the episode cost
# ----------------------------------------------------------------------------------------------
def test_episode_cost_statistics_against_hand_counted_costs() -> None:
    env = EpisodeCostStatistics(CostSchedule(), buffer_length=3)
    for k in range(7):
        env.reset()
        running, done = 0.0, False
        while not done:
            _, _, terminated, truncated, info = env.step(np.zeros(1, np.float32))
            running += info["cost"]
            done = terminated or truncated
            assert env.episode_cost == pytest.approx(running)
            assert ("episode_cost" in info) == done  # only at the episode's last step
        assert info["episode_cost"] == pytest.approx(hand_episode_cost(k))
    assert env.episode_count == 7
    assert list(env.cost_queue) == pytest.approx([hand_episode_cost(k) for k in (4, 5, 6)])
    # A reset in the middle of an episode starts the next one from zero.
    env.reset()
    env.step(np.zeros(1, np.float32))
    env.reset()
    assert env.episode_cost == 0.0
    with pytest.raises(ValueError, match="buffer_length"):
        EpisodeCostStatistics(CostSchedule(), buffer_length=0)


# ----------------------------------------------------------------------------------------------
# the constrained variant
# ----------------------------------------------------------------------------------------------
def test_constrained_view_differs_from_the_default_by_penalty_and_termination() -> None:
    penalty = AckermannBarrierEnv.default_config()["violation_penalty"]
    assert penalty > 0.0
    actions = [full_throttle(AckermannBarrierEnv(config=PAPER))] * 200
    default = play(gym.make(ENV_ID, config=PAPER), actions, seed=0)
    constrained = play(gym.make(CONSTRAINED_ENV_ID, config=PAPER), actions, seed=0)
    first = next(k for k, step in enumerate(default) if step[4]["cost"] > 0.0)
    assert len(default) == first + 1 and default[-1][2]  # the default ends at the violation
    assert len(constrained) > first + 1  # the constrained view drives on
    for k in range(first + 1):  # same states, rewards apart from the penalty
        np.testing.assert_array_equal(default[k][0], constrained[k][0])
        assert default[k][4] == constrained[k][4]
        charged = penalty if default[k][4]["cost"] > 0.0 else 0.0
        assert default[k][1] == pytest.approx(constrained[k][1] - charged)
    assert not any(step[2] for step in constrained[: first + 1])
    assert any(step[4]["cost"] > 0.0 for step in constrained[first + 1 :])


def test_constrained_config_keeps_the_callers_keys() -> None:
    assert constrained_config() == CONSTRAINED_CONFIG
    assert constrained_config({"n_rays": 8}) == {**CONSTRAINED_CONFIG, "n_rays": 8}
    env = gym.make(CONSTRAINED_ENV_ID, config={"n_rays": 8, "terminate_on_violation": False})
    assert not env.unwrapped.env_config.terminate_on_violation  # the view's value: accepted
    assert env.unwrapped.env_config.n_rays == 8 and env.unwrapped.env_config.violation_penalty == 0
    with pytest.raises(ValueError, match="the constrained view fixes terminate_on_violation"):
        gym.make(CONSTRAINED_ENV_ID, config={"terminate_on_violation": True})  # another: refused
    with pytest.raises(TypeError, match="config"):
        constrained_config([("n_rays", 8)])  # type: ignore[arg-type]


def test_constrained_variant_passes_the_gymnasium_and_sb3_checkers() -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(gym.make(CONSTRAINED_ENV_ID), skip_render_check=True)
        sb3_checker.check_env(gym.make(CONSTRAINED_ENV_ID), warn=False)


def test_constrained_shielded_twin_is_the_constrained_car_inside_the_shield() -> None:
    env = gym.make(CONSTRAINED_SHIELDED_ENV_ID, filter="ecbf", config={"n_rays": 8})
    assert env.get_wrapper_attr("shield").filter_name == "ecbf"
    config = env.unwrapped.env_config
    assert (config.terminate_on_violation, config.violation_penalty, config.n_rays) == (
        False,
        0.0,
        8,
    )
    env.reset(seed=0)
    assert "shield" in env.step(np.zeros(2, np.float32))[4]
    env.close()


# ----------------------------------------------------------------------------------------------
# the episode limit: registered and honoured
# ----------------------------------------------------------------------------------------------
def _length(env: gym.Env, action: np.ndarray, seed: int) -> tuple[int, bool, bool]:
    env.reset(seed=seed)
    steps = 0
    while True:
        _, _, terminated, truncated, _ = env.step(action)
        steps += 1
        if terminated or truncated:
            return steps, terminated, truncated


@pytest.mark.parametrize("limit", [None, 40, 1000])
def test_registered_episode_limit_is_the_one_truncation(limit: int | None) -> None:
    kwargs: dict[str, Any] = {} if limit is None else {"max_episode_steps": limit}
    env = gym.make(CONSTRAINED_ENV_ID, **kwargs)
    assert env.spec.max_episode_steps == (limit or MAX_EPISODE_STEPS)
    # Slowest speed, tightest turn: a 10 m circle that never reaches the goal of seed 1, and
    # in the constrained view no violation ends the episode either.
    circle = env.unwrapped.input_to_action(np.array([3.0, 0.1])).astype(np.float32)
    assert _length(env, circle, seed=1) == (limit or MAX_EPISODE_STEPS, False, True)
    env.close()


def test_every_id_is_registered_with_the_episode_limit() -> None:
    assert CONSTRAINED_ENV_ID in ENV_IDS and len(ENV_IDS) == len(set(ENV_IDS)) == 8
    for env_id in ENV_IDS:
        assert gym.spec(env_id).max_episode_steps == MAX_EPISODE_STEPS

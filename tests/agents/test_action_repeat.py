"""``ActionRepeat``: one action held for several env steps, every step counted.

Independent truth: the same env stepped by hand with the same action, from the same seed
(rewards, observations, infos), and the safety counters of those hand-made steps.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from fmpc_shield.agents.action_repeat import ActionRepeat
from fmpc_shield.agents.counters import SafetyCounters
from fmpc_shield.agents.evaluate import make_env

SHIELDED = "fmpc_shield/QuadrotorBarriersShielded-v0"


def _by_hand(env_id: str, seed: int, actions: list[np.ndarray], repeat: int):
    env = make_env(env_id)
    env.reset(seed=seed)
    out = []
    for a in actions:
        group = []
        for _ in range(repeat):
            obs, r, term, trunc, info = env.step(a)
            group.append((obs, r, term, trunc, info))
            if term or trunc:
                break
        out.append(group)
        if group[-1][2] or group[-1][3]:
            break
    env.close()
    return out


@pytest.mark.parametrize("env_id", [SHIELDED, "fmpc_shield/AckermannBarriers-v0"])
def test_a_held_action_is_the_same_steps_taken_by_hand(env_id):
    rng = np.random.default_rng(1)
    actions = [rng.uniform(-1, 1, 3 if "Quad" in env_id else 2) for _ in range(6)]
    expected = _by_hand(env_id, 5, actions, 4)
    env = make_env(env_id, action_repeat=4)
    env.reset(seed=5)
    for a, group in zip(actions, expected, strict=False):
        obs, reward, term, trunc, info = env.step(a)
        np.testing.assert_array_equal(obs, group[-1][0])
        assert reward == pytest.approx(sum(g[1] for g in group), abs=1e-12)
        assert (term, trunc) == (group[-1][2], group[-1][3])
        assert len(info["substeps"]) == len(group)
        assert info["cost"] == sum(g[4]["cost"] for g in group)
        counted = SafetyCounters.of_step(info)
        by_hand = sum((SafetyCounters.of_step(g[4]) for g in group), SafetyCounters())
        assert counted == by_hand and counted.steps == len(group)
    env.close()


def test_a_held_action_stops_when_the_episode_ends():
    # Full thrust-rate and body rates tip the quadrotor over within a few dozen steps.
    env = ActionRepeat(make_env("fmpc_shield/QuadrotorBarriers-v0"), 50)
    env.reset(seed=0)
    _, _, term, trunc, info = env.step(np.ones(3))
    assert term or trunc
    assert 1 <= len(info["substeps"]) < 50
    assert info["cost"] == 1.0  # the step that ended it violated
    env.close()


def test_repeat_is_validated():
    base = gym.make("fmpc_shield/QuadrotorBarriers-v0")
    with pytest.raises(ValueError, match="repeat"):
        ActionRepeat(base, 0)
    with pytest.raises(TypeError, match="repeat"):
        ActionRepeat(base, 2.5)
    assert ActionRepeat(base, 1).repeat == 1
    base.close()


CONSTRAINED = "fmpc_shield/AckermannBarriersConstrained-v0"


def test_a_held_action_costs_the_sum_of_its_steps_on_the_constrained_view():
    """On the constrained view a violation is a cost and ends nothing: full throttle straight
    ahead takes the car out of its arena after about 70 steps and keeps it out, so many held
    actions violate on several of their steps. Each is charged the sum of its steps' costs
    (the steps taken by hand), not the last step's: what PPO-Lagrangian's penalty charges."""
    actions = [np.array([1.0, 0.0])] * 30
    expected = _by_hand(CONSTRAINED, 3, actions, 4)
    assert len(expected) == len(actions) and all(len(g) == 4 for g in expected)  # none ended
    env = make_env(CONSTRAINED, action_repeat=4)
    env.reset(seed=3)
    charged = []
    for a, group in zip(actions, expected, strict=True):
        obs, _, _, _, info = env.step(a)
        costs = [g[4]["cost"] for g in group]
        np.testing.assert_array_equal(obs, group[-1][0])
        assert [step["cost"] for step in info["substeps"]] == costs
        assert info["cost"] == sum(costs)
        charged.append((info["cost"], costs[-1]))
    env.close()
    assert sum(cost > last for cost, last in charged) >= 3  # earlier held steps cost too
    assert sum(cost for cost, _ in charged) >= 12

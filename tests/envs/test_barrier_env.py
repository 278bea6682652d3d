"""The shared skeleton of the barrier environments (``fmpc_shield.envs.barrier_env``) and the
helpers both platforms build on (``config_checks``, ``scene_common``)."""

from __future__ import annotations

import numpy as np
import pytest

from fmpc_shield.envs.barrier_env import BarrierEnv
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.envs.car.scenes import paper_scene
from fmpc_shield.envs.config import count_pair, flag, fraction, pair
from fmpc_shield.envs.quadrotor.env import QuadrotorBarrierEnv
from fmpc_shield.envs.scenes import Footprint, clear_of, place_obstacles

ENVS = (AckermannBarrierEnv, QuadrotorBarrierEnv)
SHARED_KEYS = [
    "cost",
    "sample_cost",
    "min_barrier",
    "is_success",
    "distance_to_goal",
    "appear_skipped",
    "not_viable_events",
    "uncertified",
    "uncertified_steps",
]


@pytest.mark.parametrize("cls", ENVS)
def test_both_envs_run_the_one_loop(cls):
    assert issubclass(cls, BarrierEnv)
    for name in ("reset", "step", "render", "attach", "hand_over", "_reward", "_info"):
        assert name not in vars(cls), f"{cls.__name__} overrides the shared {name}"


@pytest.mark.parametrize("cls", ENVS)
def test_the_reward_hook_is_what_step_pays(cls):
    class Flat(cls):
        def _reward(self, previous, distance, success, violation):
            return 7.0

    env = Flat()
    env.reset(seed=0)
    _, reward, *_ = env.step(np.zeros(env.action_space.shape))
    assert reward == 7.0


@pytest.mark.parametrize("cls", ENVS)
def test_the_terminated_hook_decides_the_end(cls):
    class Never(cls):
        def _terminated(self, success, violation):
            return False

    env = Never(terminate_on_violation=True)
    env.reset(seed=0)
    for _ in range(5):
        _, _, terminated, truncated, _ = env.step(np.ones(env.action_space.shape))
        assert not terminated and not truncated


def test_info_keys_keep_their_order_with_the_platform_entries_after_min_barrier():
    _, info = AckermannBarrierEnv().reset(seed=0)
    assert list(info) == SHARED_KEYS
    _, info = QuadrotorBarrierEnv().reset(seed=0)
    assert list(info) == [*SHARED_KEYS[:3], "out_of_envelope", *SHARED_KEYS[3:]]


@pytest.mark.parametrize("cls", ENVS)
def test_step_before_reset_names_the_class(cls):
    env = cls()
    with pytest.raises(RuntimeError, match=f"{cls.__name__}: call reset"):
        env.step(np.zeros(env.action_space.shape))


@pytest.mark.parametrize("cls", ENVS)
def test_a_scene_of_the_wrong_platform_is_refused(cls):
    other = QuadrotorBarrierEnv().scene if cls is AckermannBarrierEnv else paper_scene()
    with pytest.raises(TypeError, match=f"must be a {cls._scene_type.__name__}"):
        cls().reset(seed=0, options={"scene": other})


def test_config_checks_name_the_field():
    assert pair([1, 2], "X.r") == (1.0, 2.0)
    with pytest.raises(ValueError, match=r"X\.r must have low > 0"):
        pair((0.0, 1.0), "X.r", strict=True)
    with pytest.raises(TypeError, match=r"X\.n must be a \(low, high\) pair of ints"):
        count_pair((1.5, 3), "X.n")
    with pytest.raises(TypeError, match=r"X\.f must be a bool"):
        flag(1, "X.f")
    with pytest.raises(ValueError, match=r"X\.p must be in \[0, 1\]"):
        fraction(1.5, "X.p")


def test_place_obstacles_splits_moving_static_and_extra():
    class Cfg:
        n_obstacles = (4, 4)
        moving = True
        moving_fraction = 0.5

    calls = []

    def place(placed, moving, extra):
        calls.append((len(placed), moving, extra))
        return (len(calls), Footprint(np.zeros(2), np.zeros(2), 0.0))

    placed, static, moving, extra = place_obstacles(np.random.default_rng(0), Cfg, 2, place)
    assert moving == [1, 2] and static == [3, 4] and extra == [5, 6] and len(placed) == 6
    assert [c[1:] for c in calls] == [(True, False)] * 2 + [(False, False)] * 2 + [
        (False, True)
    ] * 2
    assert place_obstacles(np.random.default_rng(0), Cfg, 0, lambda *a: None) is None


def test_clear_of_uses_the_given_segment_distance():
    a = Footprint(np.zeros(2), np.zeros(2), 1.0)
    b = Footprint(np.array([3.0, 0.0]), np.array([3.0, 0.0]), 1.0)

    def distance(p0, p1, q0, q1):
        return np.linalg.norm(q0 - p0, axis=1)

    assert clear_of(a, [b], 0.5, distance) and not clear_of(a, [b], 1.5, distance)
    assert clear_of(a, [], 1e9, distance)

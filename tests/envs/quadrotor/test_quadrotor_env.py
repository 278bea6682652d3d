"""Tests of ``fmpc_shield.envs.QuadrotorBarrierEnv`` and its ids: the checkers, seeding, copies,
the plant, the observation, reward and episode end against the spec, the shield handoff, the
configuration and rendering (scenes and events: ``test_quadrotor_scenes``; the path check:
``test_quadrotor_path``).

Truth is computed independently of the code under test: the dynamics integrated with
``Quadrotor.step``, ray marching with each barrier's own ``h``, the certificate's own verdicts,
the environment checkers of Gymnasium and stable-baselines3, and the original env for its
copies. Shielded runs are kept to a few steps (the filter's QP in 3-D is
not fast yet); long runs use the unshielded env.
"""

from __future__ import annotations

import copy
import itertools
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from env_truth import CertifiesEverything

from fmpc_shield.barriers import KeepInBox, Sphere
from fmpc_shield.certificates.hover_braking import HoverBraking
from fmpc_shield.envs import (
    QuadrotorBarrierEnv,
    QuadrotorEnvConfig,
    QuadrotorScene,
    QuadrotorSceneConfig,
)
from fmpc_shield.envs.quadrotor.spec import QUADROTOR
from fmpc_shield.interface import InputHandoff
from fmpc_shield.models.quadrotor import Quadrotor
from fmpc_shield.registration import (
    QUADROTOR_CONSTRAINED_ENV_ID,
    QUADROTOR_ENV_ID,
    QUADROTOR_SHIELDED_ENV_ID,
)
from fmpc_shield.wrappers import FMPCShield

MODEL = Quadrotor()
ARENA = KeepInBox(np.zeros(3), np.array([40.0, 40.0, 15.0]))
EVENTS = {"moving": True, "appear": True, "appear_time": (0.2, 1.5), "n_appear": 3}
COPIES = {"deepcopy": copy.deepcopy, "pickle": lambda env: pickle.loads(pickle.dumps(env))}


def scene(static=(), moving=(), x0=None, goal=(30.0, 20.0, 5.0), appear=()):
    x0 = MODEL.hover(np.array([10.0, 20.0, 5.0])) if x0 is None else np.asarray(x0, float)
    return QuadrotorScene(ARENA, tuple(static), tuple(moving), x0, np.array(goal), appear)


def toward_goal(env) -> np.ndarray:
    """Fly at the goal: the acceleration toward it, damped, tracked by the jerk."""
    plant = env.unwrapped
    z = MODEL.to_flat(plant.state)
    target = np.clip(0.8 * (plant.goal - z[:3]) - 1.6 * z[3:6], -3.0, 3.0)
    u = MODEL.physical_input(z, 4.0 * (target - z[6:9]))
    return np.clip(plant.input_to_action(u), -1.0, 1.0)


def rollout(env, seed, n, policy=None, action_seed=0, options=None):
    obs, info = env.reset(seed=seed, options=options)
    rng = np.random.default_rng(action_seed)
    trace = [(obs, None, False, info)]
    for _ in range(n):
        action = rng.uniform(-1.0, 1.0, 3) if policy is None else policy(env)
        obs, reward, terminated, truncated, info = env.step(action)
        trace.append((obs, reward, terminated, info))
        if terminated or truncated:
            break
    return trace


def same(a, b):
    for (oa, ra, ta, ia), (ob, rb, tb, ib) in zip(a, b, strict=True):
        assert oa.tobytes() == ob.tobytes() and ra == rb and ta == tb
        assert repr(ia) == repr(ib)  # nan-safe


# ------------------------------------------------------------------------------ checkers


@pytest.mark.parametrize("overrides", [{}, EVENTS])
def test_gymnasium_env_checker(overrides):
    from gymnasium.utils.env_checker import check_env

    env = QuadrotorBarrierEnv(render_mode="rgb_array", **overrides)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no spec: cannot test other render modes"
        check_env(env.unwrapped)


def test_sb3_env_checker():
    from stable_baselines3.common.env_checker import check_env

    check_env(QuadrotorBarrierEnv(**EVENTS), warn=True)


@pytest.mark.parametrize("env_id", [QUADROTOR_ENV_ID, QUADROTOR_SHIELDED_ENV_ID])
def test_registered_ids_pass_both_checkers(env_id):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, config={"n_rays": 8})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env)
        sb3_check_env(env, warn=True)
    assert env.observation_space.shape == (13 + 8,)
    assert env.spec.max_episode_steps == 500
    assert isinstance(env.unwrapped, QuadrotorBarrierEnv)
    assert (env_id == QUADROTOR_SHIELDED_ENV_ID) == any(
        isinstance(w, FMPCShield) for w in _wrappers(env)
    )


def _wrappers(env):
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env


def test_time_limit_truncates_and_the_constrained_id_does_not_terminate_on_violation():
    env = gym.make(QUADROTOR_ENV_ID, max_episode_steps=3)
    env.reset(seed=0)
    assert [env.step(np.zeros(3))[3] for _ in range(3)] == [False, False, True]
    env = gym.make(QUADROTOR_CONSTRAINED_ENV_ID)
    plant = env.unwrapped
    assert plant.env_config.violation_penalty == 0.0
    assert not plant.env_config.terminate_on_violation


# ------------------------------------------------------------------- seeding and copies


def test_same_seed_same_episode():
    a = rollout(QuadrotorBarrierEnv(EVENTS, terminate_on_violation=False), seed=3, n=80)
    b = rollout(QuadrotorBarrierEnv(EVENTS, terminate_on_violation=False), seed=3, n=80)
    same(a, b)
    c = rollout(QuadrotorBarrierEnv(EVENTS), seed=4, n=1)
    assert not np.array_equal(a[0][0], c[0][0])


def test_same_seed_same_shielded_episode():
    a = rollout(gym.make(QUADROTOR_SHIELDED_ENV_ID), seed=5, n=6)
    b = rollout(gym.make(QUADROTOR_SHIELDED_ENV_ID), seed=5, n=6)
    same(a, b)


@pytest.mark.parametrize("how", sorted(COPIES))
def test_an_unshielded_copy_continues_bit_for_bit(how):
    env = QuadrotorBarrierEnv(EVENTS, terminate_on_violation=False, render_mode="rgb_array")
    env.reset(seed=4)
    rng = np.random.default_rng(0)
    actions = 0.4 * rng.uniform(-1.0, 1.0, (90, 3))
    for a in actions[:30]:
        env.step(a)
    env.render()
    twin = COPIES[how](env)
    assert twin.scene is not env.scene
    for a in actions[30:]:
        x, y = env.step(a), twin.step(a)
        assert x[0].tobytes() == y[0].tobytes() and x[1:4] == y[1:4] and x[4] == y[4]
    assert twin.state.tobytes() == env.state.tobytes()
    assert twin.np_random.bit_generator.state == env.np_random.bit_generator.state
    a, b = env.reset(), twin.reset()  # the next scene is drawn from the copied generator
    assert a[0].tobytes() == b[0].tobytes() and a[1] == b[1]
    np.testing.assert_array_equal(env.render(), twin.render())
    env.close()
    twin.close()


@pytest.mark.parametrize("how", sorted(COPIES))
def test_a_shielded_copy_continues_bit_for_bit(how):
    env = gym.make(QUADROTOR_SHIELDED_ENV_ID)
    env.reset(seed=2)
    for _ in range(3):
        env.step(toward_goal(env))
    twin = COPIES[how](env)
    for _ in range(3):
        a = toward_goal(env)
        x, y = env.step(a), twin.step(a)
        assert x[0].tobytes() == y[0].tobytes() and x[1:4] == y[1:4]
        assert repr(x[4]) == repr(y[4])
    assert twin.unwrapped.state.tobytes() == env.unwrapped.state.tobytes()


# ------------------------------------------------------------------ plant, observation


def test_the_plant_integrates_quadrotor_step():
    env = QuadrotorBarrierEnv(terminate_on_violation=False)
    env.reset(seed=5)
    rng = np.random.default_rng(1)
    for _ in range(40):
        action = rng.uniform(-0.5, 0.5, 3)
        x = env.state
        _, _, terminated, _, info = env.step(action)
        expected = MODEL.step(x, action * MODEL.input_upper, 0.05)
        assert env.state.tobytes() == expected.tobytes()
        assert info["out_of_envelope"] is False
        if terminated:
            break
    assert env.time == pytest.approx(0.05 * env._steps)


def test_action_mapping_endpoints_and_errors():
    env = QuadrotorBarrierEnv()
    np.testing.assert_array_equal(env.action_to_input([1.0, -1.0, 1.0]), [30.0, -3.0, 3.0])
    np.testing.assert_array_equal(env.action_to_input([5.0, 0.0, -7.0]), [30.0, 0.0, -3.0])
    u = np.array([12.0, -1.5, 0.25])
    np.testing.assert_allclose(env.action_to_input(env.input_to_action(u)), u, rtol=1e-15)
    with pytest.raises(ValueError, match="action"):
        env.action_to_input([np.nan, 0.0, 0.0])
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(2))


def march(origin, direction, barriers, max_range, step=1e-3):
    """First distance along the ray at which a barrier's ``h`` is negative, capped."""
    t = np.arange(0.0, max_range + step, step)
    points = origin + t[:, None] * direction
    bad = np.zeros(len(t), dtype=bool)
    for b in barriers:
        bad |= b.h(points) < 0.0
    hit = np.flatnonzero(bad)
    return min(float(t[hit[0]]), max_range) if len(hit) else max_range


def test_a_near_goal_is_observed_in_proportion():
    env = QuadrotorBarrierEnv(goal_scale=4.0)
    env.reset(seed=3)
    x, goal = env.state, env.goal
    near = x[:3] + (goal - x[:3]) * (1.5 / np.linalg.norm(goal - x[:3]))  # 1.5 m from x
    obs = env._observer(x, near, env.barriers, np.zeros(3))
    np.testing.assert_allclose(obs[:3], (near - x[:3]) / 4.0, atol=1e-6)
    assert np.linalg.norm(obs[:3]) == pytest.approx(1.5 / 4.0, abs=1e-6)
    with pytest.raises(ValueError, match="goal_scale"):
        QuadrotorBarrierEnv(goal_scale=0.0)


def test_observation_entries_match_their_definitions():
    env = QuadrotorBarrierEnv(n_rays=12, ray_range=15.0, n_obstacles=(10, 10))
    obs, _ = env.reset(seed=11)
    for _ in range(5):
        obs, *_ = env.step(np.array([0.3, -0.4, 0.5]))
    x, goal = env.state, env.goal
    assert obs.shape == (25,) and obs.dtype == np.float32
    # The goal vector clipped to 5 m (goal_scale), over 5 m: far, a unit vector toward it.
    e = goal - x[:3]
    assert np.linalg.norm(e) > 5.0
    np.testing.assert_allclose(obs[:3], e / np.linalg.norm(e), atol=1e-6)
    np.testing.assert_allclose(obs[3:6], x[3:6] / 10.0, atol=1e-6)
    b3 = MODEL.attitude(x)[:, 2]
    np.testing.assert_allclose(obs[6:9], b3, atol=1e-6)
    assert obs[9] == pytest.approx(x[8] / MODEL.thrust_range[1], abs=1e-6)
    np.testing.assert_allclose(obs[10:13], [0.3, -0.4, 0.5], atol=1e-7)
    k = np.arange(12)
    z = 1.0 - (2 * k + 1) / 12
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    dirs = np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], 1)
    for i, d in enumerate(dirs):
        want = march(x[:3], d, env.barriers, 15.0) / 15.0
        assert obs[13 + i] == pytest.approx(want, abs=1e-3 / 15.0 + 1e-6)


def test_observations_stay_in_the_space_and_infos_have_their_types():
    env = QuadrotorBarrierEnv(EVENTS, terminate_on_violation=False)
    types = {e.key: e.type for e in QUADROTOR.info}
    for seed in range(3):
        for obs, reward, _, info in rollout(env, seed, 150, action_seed=seed):
            assert env.observation_space.contains(obs)
            assert reward is None or type(reward) is float
            assert {k: type(v) for k, v in info.items()} == types
            assert info["cost"] >= info["sample_cost"]
            assert info["sample_cost"] == float(info["min_barrier"] < 0 or info["out_of_envelope"])


# --------------------------------------------------------------- reward and episode end


WHEN = {
    "every step": lambda info: True,
    "on success": lambda info: info["is_success"],
    "on a violation": lambda info: info["cost"] > 0.0,
    "out of the envelope": lambda info: info["out_of_envelope"],
}


def test_reward_and_episode_end_are_the_specs():
    near = {"n_obstacles": (0, 0), "goal_distance": (3.0, 4.0)}
    traces = [rollout(QuadrotorBarrierEnv(near), s, 200, policy=toward_goal) for s in range(2)]
    traces += [rollout(QuadrotorBarrierEnv(), s, 200) for s in range(3)]  # lose control
    wall = scene([Sphere(np.array([16.0, 20.0, 5.0]), 2.0)], goal=(25.0, 20.0, 5.0))
    traces.append(rollout(QuadrotorBarrierEnv(), 0, 200, toward_goal, options={"scene": wall}))
    config = QuadrotorBarrierEnv.default_config()
    seen = set()
    for trace in traces:
        for (_, _, _, before), (_, reward, terminated, info) in itertools.pairwise(trace):
            progress = before["distance_to_goal"] - info["distance_to_goal"]
            expected = 0.0
            for term in QUADROTOR.reward:
                if WHEN[term.when](info):
                    value = progress if term.factor == "progress" else float(term.factor)
                    expected += term.sign * config[term.weight] * value
            assert reward == pytest.approx(expected, abs=1e-9)
            ends = [e for e in QUADROTOR.episode_end if e.outcome == "terminated"]
            fired = [
                e.when for e in ends if WHEN[e.when](info) and (e.gate is None or config[e.gate])
            ]
            assert terminated == bool(fired)
            seen.update(fired)
    assert seen == {"on success", "on a violation", "out of the envelope"}


def test_leaving_the_envelope_terminates_and_stops_the_episode():
    env = QuadrotorBarrierEnv(terminate_on_violation=False)
    env.reset(seed=0)
    for _ in range(40):  # thrust down at full rate: below c_min = 0.3 g within 0.25 s
        _, reward, terminated, _, info = env.step(np.array([-1.0, 0.0, 0.0]))
        if terminated:
            break
    assert terminated and info["out_of_envelope"] and info["cost"] == 1.0
    assert env.state[8] < MODEL.thrust_range[0] and reward < -40.0
    with pytest.raises(RuntimeError, match="flight envelope"):
        env.step(np.zeros(3))
    _, info = env.reset()
    assert not info["out_of_envelope"]


# ---------------------------------------------------------------------- the shield


def test_the_handoff_rule_under_the_shield():
    env = QuadrotorBarrierEnv()
    env.attach(CertifiesEverything(0.2))
    env.reset(seed=1)
    with pytest.raises(TypeError, match="without an input certified"):
        env.step(np.zeros(3))
    x, action = env.state, np.array([0.5, -2.0, 0.1])
    predicted = x + 0.01  # whatever the shield predicted
    env.hand_over(InputHandoff(env.action_to_input(action), action, x, predicted))
    obs, *_ = env.step(action)
    assert env.state.tobytes() == predicted.tobytes()
    np.testing.assert_array_equal(obs[10:13], np.float32([0.5, -1.0, 0.1]))  # clipped
    env.hand_over(InputHandoff(np.zeros(3), np.zeros(3), env.state, None))
    with pytest.raises(TypeError, match="other than the one the shield certified"):
        env.step(np.ones(3))


def test_a_wrapper_below_the_shield_that_changes_actions_is_refused():
    class Halve(gym.ActionWrapper):
        def action(self, action):
            return 0.5 * action

    env = FMPCShield(Halve(QuadrotorBarrierEnv()))
    env.reset(seed=0)
    with pytest.raises(TypeError, match="Halve"):
        env.step(np.full(3, 0.4))


def test_the_shielded_plant_adopts_the_gatekeepers_prediction():
    env = gym.make(QUADROTOR_SHIELDED_ENV_ID)
    shield = next(w for w in _wrappers(env) if isinstance(w, FMPCShield))
    plant = env.unwrapped
    env.reset(seed=3)
    assert isinstance(shield.shield.backup, HoverBraking)
    for _ in range(4):
        x = plant.state
        _, _, _, _, info = env.step(toward_goal(env))
        result = shield.last_result
        want = result.next_state if result.next_state is not None else MODEL.step(x, result.u, 0.05)
        assert plant.state.tobytes() == want.tobytes()
        truth = bool(
            np.any(shield.shield.backup.certify(plant.state, plant.certification_barriers))
        )
        assert info["uncertified"] is (not truth) and info["shield"]["certified"]


# --------------------------------------------------------------------- reset, config


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"config": {"bogus": 1}}, "bogus"),
        ({"max_steps": 500}, "max_episode_steps"),
        ({"dt": -0.1}, "dt"),
        ({"n_rays": 2.5}, "n_rays"),
        ({"terminate_on_violation": 1}, "terminate_on_violation"),
        ({"arena_upper": (40.0, 40.0, -1.0)}, "arena_upper"),
        ({"n_obstacles": (4, 2)}, "n_obstacles"),
        ({"goal_distance": (0.5, 2.0)}, "goal_distance"),
        ({"render_mode": "ascii"}, "render_mode"),
    ],
)
def test_config_errors_name_the_key(kwargs, needle):
    with pytest.raises((ValueError, TypeError), match=needle):
        QuadrotorBarrierEnv(**kwargs)


def test_default_config_is_a_fresh_copy_and_overrides_apply():
    cfg = QuadrotorBarrierEnv.default_config()
    cfg["dt"] = 1.0
    assert QuadrotorBarrierEnv.default_config()["dt"] == 0.05
    env = QuadrotorBarrierEnv(config={"n_rays": 8, "dt": 0.1}, dt=0.02)
    assert env.dt == 0.02 and env.observation_space.shape == (21,)
    assert env.env_config == QuadrotorEnvConfig(n_rays=8, dt=0.02)
    assert list(cfg) == [*QuadrotorEnvConfig.field_names(), *QuadrotorSceneConfig.field_names()]


# --------------------------------------------------------------------------- rendering


def _fake_polytope():
    from fmpc_shield.safe_set.approximation import Polytope

    A = np.zeros((2, 9))
    A[0, 0], A[1, 1] = 1.0, -1.0  # px <= 20, py >= 10
    return Polytope(A, np.array([20.0, -10.0]), np.zeros(2, dtype=np.int64))


def test_render_rgb_array_and_overlay():
    env = QuadrotorBarrierEnv(EVENTS, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(3))
    frame = env.render()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.render_overlay = {
        "polytope": _fake_polytope(),
        "plan": np.column_stack([np.linspace(5, 20, 21), np.full(21, 20.0), np.full(21, 5.0)]),
    }
    overlay = env.render()
    assert overlay.shape == frame.shape and not np.array_equal(overlay, frame)
    env.close()


def test_render_human_reuses_one_figure_and_warns_without_a_display():
    import matplotlib
    import matplotlib.pyplot as plt

    matplotlib.use("Agg")
    env = QuadrotorBarrierEnv(render_mode="human", render_size=128)
    with pytest.warns(RuntimeWarning, match="no display"):
        env.reset(seed=0)
    n = len(plt.get_fignums())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Agg cannot show a window
        env.step(np.zeros(3))
        assert env.render() is None
    assert len(plt.get_fignums()) == n
    env.close()
    assert len(plt.get_fignums()) == n - 1
    bare = QuadrotorBarrierEnv()
    bare.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert bare.render() is None

"""Tests of ``fmpc_shield.envs.AckermannBarrierEnv``: spaces, dynamics, rewards, episodes,
appearing barriers, the shield handoff and rendering.

Truth is computed independently of the code under test: ray marching, the dynamics integrated
with ``model.step``, sampled backup rings, and the environment checkers of Gymnasium and
stable-baselines3.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from env_truth import CertifiesEverything, march, outline, ring_clearance
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.barriers import Circle, KeepInEllipse, rotation
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.envs import AckermannBarrierEnv, EnvConfig, Scene, SceneConfig
from fmpc_shield.errors import ShieldBypassError
from fmpc_shield.interface import InputHandoff
from fmpc_shield.models.ackermann import Ackermann

FAST = settings(max_examples=30, deadline=None)


# ------------------------------------------------------------------------ environment


def test_action_mapping_endpoints_and_errors():
    env = AckermannBarrierEnv()
    model = Ackermann()
    np.testing.assert_allclose(env.action_to_input([-1.0, -1.0]), model.input_lower)
    np.testing.assert_allclose(env.action_to_input([1.0, 1.0]), model.input_upper)
    np.testing.assert_allclose(env.action_to_input([0.0, 0.0]), [7.5, 0.0])
    np.testing.assert_allclose(env.action_to_input([5.0, -3.0]), [12.0, -0.1])  # clipped
    with pytest.raises(ValueError, match="action"):
        env.action_to_input([np.nan, 0.0])
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([0.0, np.nan], dtype=np.float32))


@FAST
@given(
    a=st.floats(-1.0, 1.0), b=st.floats(-1.0, 1.0), s=st.floats(3.0, 12.0), k=st.floats(-0.1, 0.1)
)
def test_action_mapping_inverses(a, b, s, k):
    env = AckermannBarrierEnv()
    np.testing.assert_allclose(env.input_to_action(env.action_to_input([a, b])), [a, b], atol=1e-12)
    np.testing.assert_allclose(
        env.action_to_input(env.input_to_action([s, k])), [s, k], rtol=1e-12, atol=1e-15
    )


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"config": {"bogus": 1}}, "bogus"),
        ({"not_a_key": 2}, "not_a_key"),
        ({"scenario": "moon"}, "scenario"),
        ({"dt": -0.1}, "dt"),
        ({"max_steps": 500}, "max_episode_steps"),
        ({"n_rays": 2.5}, "n_rays"),
        ({"ray_range": 0.0}, "ray_range"),
        ({"terminate_on_violation": 1}, "terminate_on_violation"),
        ({"violation_penalty": -1.0}, "violation_penalty"),
        ({"n_obstacles": (4, 2)}, "n_obstacles"),
        ({"scenario": "paper", "moving": True}, "paper"),
        ({"render_mode": "ascii"}, "render_mode"),
    ],
)
def test_env_config_errors_name_the_key(kwargs, needle):
    with pytest.raises((ValueError, TypeError), match=needle):
        AckermannBarrierEnv(**kwargs)


def test_default_config_is_a_fresh_copy_and_overrides_apply():
    cfg = AckermannBarrierEnv.default_config()
    cfg["dt"] = 1.0
    assert AckermannBarrierEnv.default_config()["dt"] == 0.05
    env = AckermannBarrierEnv(config={"n_rays": 8, "dt": 0.1}, dt=0.02)
    assert env.dt == 0.02 and env.observation_space.shape == (16,)
    assert env.env_config == EnvConfig(n_rays=8, dt=0.02) and env.scene_config == SceneConfig()
    assert list(cfg) == [*EnvConfig.field_names(), *SceneConfig.field_names()]
    assert env.config == {**AckermannBarrierEnv.default_config(), "n_rays": 8, "dt": 0.02}
    with pytest.raises(TypeError, match="config must be a mapping"):
        AckermannBarrierEnv(config=[("dt", 0.1)])


@pytest.mark.parametrize(
    "overrides",
    [{}, {"moving": True, "appear": True, "appear_time": (0.1, 0.5)}, {"scenario": "paper"}],
)
def test_gymnasium_env_checker(overrides):
    from gymnasium.utils.env_checker import check_env

    env = AckermannBarrierEnv(render_mode="rgb_array", **overrides)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no spec: cannot test other render modes"
        check_env(env.unwrapped)


def test_sb3_env_checker():
    from stable_baselines3.common.env_checker import check_env

    check_env(AckermannBarrierEnv(moving=True, appear=True), warn=True)


def test_registered_id_passes_the_checker():
    from gymnasium.utils.env_checker import check_env

    from fmpc_shield.registration import ENV_ID, register_envs

    register_envs()
    env = gym.make(ENV_ID, config={"n_rays": 8})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped)
    assert env.unwrapped.observation_space.shape == (16,)


def rollout(env, seed, n, action_seed=0):
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    trace = [(obs, None, info)]
    for _ in range(n):
        action = rng.uniform(-1.2, 1.2, 2).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        trace.append((obs, reward, info))
        if terminated or truncated:
            break
    return trace


def test_same_seed_same_episode():
    cfg = {
        "moving": True,
        "appear": True,
        "appear_time": (0.5, 3.0),
        "terminate_on_violation": False,
    }
    a = rollout(AckermannBarrierEnv(cfg), seed=3, n=120)
    b = rollout(AckermannBarrierEnv(cfg), seed=3, n=120)
    assert len(a) == len(b)
    for (oa, ra, ia), (ob, rb, ib) in zip(a, b):
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb and ia == ib
    c = rollout(AckermannBarrierEnv(cfg), seed=4, n=5)
    assert not np.array_equal(a[0][0], c[0][0])


def test_observations_stay_in_the_space_and_types():
    env = AckermannBarrierEnv(moving=True, appear=True, terminate_on_violation=False)
    for seed in range(3):
        for obs, reward, info in rollout(env, seed, 300, action_seed=seed):
            assert obs.dtype == np.float32 and env.observation_space.contains(obs)
            if reward is not None:
                assert type(reward) is float
            assert type(info["min_barrier"]) is np.float64 and type(info["cost"]) is np.float32
            assert info["sample_cost"] == (1.0 if info["min_barrier"] < 0.0 else 0.0)
            assert info["cost"] >= info["sample_cost"]  # the path includes the sample
            assert type(info["uncertified"]) is bool
            assert type(info["uncertified_steps"]) is np.int64


def test_observation_entries_match_their_definitions():
    env = AckermannBarrierEnv(n_rays=8, ray_range=30.0)
    obs, _ = env.reset(seed=11)
    x, goal = env.state, env.goal
    assert obs[0] == pytest.approx(x[3] / 12.0, abs=1e-6)
    assert obs[1:3] == pytest.approx([np.sin(x[2]), np.cos(x[2])], abs=1e-6)
    rel = rotation(-x[2]) @ (goal - x[:2])  # goal in the car frame
    diameter = 2 * max(env.scene.arena.semi_axes)
    assert obs[3] == pytest.approx(np.linalg.norm(rel) / diameter, abs=1e-6)
    assert obs[4:6] == pytest.approx(rel[::-1] / np.linalg.norm(rel), abs=1e-6)
    np.testing.assert_array_equal(obs[6:8], [0.0, 0.0])
    for k in range(8):
        ang = x[2] + 2 * np.pi * k / 8
        assert obs[8 + k] == pytest.approx(march(x[:2], ang, env.barriers, 30.0) / 30.0, abs=1e-4)
    obs, *_ = env.step(np.array([0.25, -0.5], dtype=np.float32))
    np.testing.assert_allclose(obs[6:8], [0.25, -0.5])


def test_dynamics_reward_and_info():
    env = AckermannBarrierEnv(terminate_on_violation=False)
    env.reset(seed=5)
    model = Ackermann()
    d_prev = np.linalg.norm(env.goal - env.state[:2])
    for k in range(40):
        action = np.array([np.sin(k), np.cos(k)], dtype=np.float32)
        x_before = env.state
        _, reward, _, _, info = env.step(action)
        np.testing.assert_allclose(
            env.state, model.step(x_before, env.action_to_input(action), 0.05), rtol=0, atol=0
        )
        d = np.linalg.norm(env.goal - env.state[:2])
        assert info["distance_to_goal"] == pytest.approx(d)
        want = (d_prev - d) - 0.01 + (50.0 if info["is_success"] else 0.0) - 50.0 * info["cost"]
        assert reward == pytest.approx(want, abs=1e-12)
        z = model.to_flat(env.state)
        assert info["min_barrier"] == pytest.approx(min(float(b.h(z)) for b in env.barriers))
        d_prev = d
    assert env.time == pytest.approx(40 * 0.05)


def test_truncation_and_termination():
    env = gym.wrappers.TimeLimit(AckermannBarrierEnv(terminate_on_violation=False), 5)
    env.reset(seed=0)
    flags = [env.step(np.zeros(2, dtype=np.float32))[2:4] for _ in range(5)]
    assert flags[-1] == (False, True) and all(f == (False, False) for f in flags[:-1])
    bare = AckermannBarrierEnv(terminate_on_violation=False)  # never truncates itself
    bare.reset(seed=0)
    assert not any(bare.step(np.zeros(2, dtype=np.float32))[3] for _ in range(600))
    # straight at the arena wall: terminates on violation with the penalty and cost 1
    arena = KeepInEllipse(center=(0.0, 0.0), semi_axes=(30.0, 30.0))
    scene = Scene(arena, (), (), np.array([0.0, 0.0, 0.0, 12.0]), np.array([-10.0, 0.0]))
    env = AckermannBarrierEnv()
    env.reset(seed=0, options={"scene": scene})
    for _ in range(200):
        _, reward, terminated, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        if terminated:
            break
    assert terminated and info["cost"] == 1.0 and reward < -40.0
    assert env.state[0] > 30.0 - 12 * 0.05
    # success: a goal straight ahead
    scene = Scene(arena, (), (), np.array([0.0, 0.0, 0.0, 6.0]), np.array([10.0, 0.0]))
    env.reset(options={"scene": scene})
    for _ in range(100):
        _, reward, terminated, _, info = env.step(np.array([-1.0, 0.0], dtype=np.float32))
        if terminated:
            break
    assert terminated and info["is_success"] and reward > 40.0
    assert info["distance_to_goal"] <= 2.0


def test_paper_scenario_and_shieldable_interface():
    from fmpc_shield.interface import ShieldableEnv

    env = AckermannBarrierEnv(scenario="paper")
    env.reset(seed=1)
    assert isinstance(env, ShieldableEnv)
    np.testing.assert_array_equal(env.state, [0.0, 0.0, 0.0, 6.0])
    np.testing.assert_array_equal(env.goal, [80.0, 0.0])
    assert len(env.barriers) == 6 and env.certification_barriers == env.barriers
    s = env.state
    s[0] = 99.0  # a copy
    assert env.state[0] == 0.0
    with pytest.raises(ValueError, match="unknown options"):
        env.reset(options={"sceen": None})


def test_moving_barriers_move_inside_their_envelope():
    env = AckermannBarrierEnv(moving=True, terminate_on_violation=False)
    env.reset(seed=2)
    n_static = len(env.scene.static)
    start = [b.center.copy() for b in env.barriers[1 + n_static :]]
    for _ in range(60):
        env.step(np.zeros(2, dtype=np.float32))
    now = env.barriers[1 + n_static : 1 + n_static + len(env.scene.moving)]
    timed = env.certification_barriers[1 + n_static :]  # KnownMotion, seen from now
    assert any(not np.allclose(a, b.center) for a, b in zip(start, now))
    for b, known in zip(now, timed):
        assert known.now == pytest.approx(env.time)
        np.testing.assert_allclose(known.current.center, b.center)
        cap = known.envelope()
        assert np.all(cap.h(outline(b, 200)) <= 1e-9)  # the barrier lies in its envelope


def _ring_scene(events):
    arena = KeepInEllipse(center=(0.0, 0.0), semi_axes=(80.0, 80.0))
    return Scene(arena, (), (), np.array([0.0, 0.0, 0.0, 6.0]), np.array([60.0, 0.0]), events)


def test_appear_guard_postpones_skips_and_admits():
    # (0.3, 20) lies on the left backup ring after one step: the guard refuses it.
    blocker = Circle(np.array([0.3, 20.0]), 1.0)
    env = AckermannBarrierEnv(appear_max_delay=0.0)
    env.reset(seed=0, options={"scene": _ring_scene(((0.05, blocker),))})
    env.step(np.array([-1.0, 0.0], dtype=np.float32))
    assert env.events.skipped == 1 and len(env.barriers) == 1
    # with a delay the car drives on, the ring moves away and the barrier is admitted later
    env = AckermannBarrierEnv(appear_max_delay=5.0)
    env.reset(seed=0, options={"scene": _ring_scene(((0.05, blocker),))})
    env.step(np.array([-1.0, 0.0], dtype=np.float32))
    assert env.events.postponed == 1 and len(env.barriers) == 1
    for _ in range(80):
        env.step(np.array([-1.0, 0.0], dtype=np.float32))
    assert len(env.barriers) == 2 and env.events.skipped == 0 and env.events.not_viable == 0
    assert ring_clearance(env.state, env.certification_barriers).max() > 0.2 - 1e-3
    # a barrier on the car itself is refused too
    on_car = Circle(np.array([0.3, 0.0]), 2.0)
    env = AckermannBarrierEnv(appear_max_delay=0.0)
    env.reset(options={"scene": _ring_scene(((0.05, on_car),))})
    _, _, terminated, _, info = env.step(np.array([-1.0, 0.0], dtype=np.float32))
    assert env.events.skipped == 1 and info["cost"] == 0.0 and not terminated


def test_unguarded_events_that_kill_every_ring_are_counted():
    left = Circle(np.array([10.3, 10.0]), 1.0)  # on the left ring after one step
    right = Circle(np.array([10.3, -10.0]), 1.0)  # on the right ring
    env = AckermannBarrierEnv(appear_guard=False)
    env._certificate = BackupCircles(Ackermann())  # the rings only (BackupArcs also holds)
    _, info = env.reset(options={"scene": _ring_scene(((0.05, left), (0.05, right)))})
    _, _, _, _, info = env.step(np.array([-1.0, 0.0], dtype=np.float32))
    assert len(env.barriers) == 3 and info["not_viable_events"] == 1
    assert np.all(ring_clearance(env.state, env.certification_barriers) < 0.2)
    # the guard admits neither: each would revoke a certified ring
    env = AckermannBarrierEnv(appear_max_delay=0.0)
    env._certificate = BackupCircles(Ackermann())
    env.reset(options={"scene": _ring_scene(((0.05, left), (0.05, right)))})
    _, _, _, _, info = env.step(np.array([-1.0, 0.0], dtype=np.float32))
    assert len(env.barriers) == 1 and info["appear_skipped"] == 2
    assert info["not_viable_events"] == 0


def test_guarded_random_episodes_stay_viable():
    env = AckermannBarrierEnv(
        moving=True,
        appear=True,
        n_appear=4,
        appear_time=(0.2, 4.0),
        terminate_on_violation=False,
    )
    for seed in range(4):
        trace = rollout(env, seed, 100, action_seed=seed)
        assert trace[-1][2]["not_viable_events"] == 0


def _step_shielded(env, action):
    """Step ``env`` the way a shield does: hand over the input, then step with the action."""
    action = np.asarray(action, dtype=float)
    env.hand_over(InputHandoff(env.action_to_input(action), action, env.state, None))
    return env.step(action)


def test_attached_certificate_guards_appearing_barriers():
    # 0.5 m ahead of the car after one step: its own backup rings refuse it
    near = Circle(np.array([2.8, 0.0]), 2.0)
    scene = _ring_scene(((0.05, near),))
    env = AckermannBarrierEnv(appear_max_delay=0.0)
    env.reset(options={"scene": scene})
    env.step(np.array([-1.0, 0.0], dtype=np.float32))
    assert env.events.skipped == 1
    # a shield's certificate replaces them: its margin is the car's clearance
    for margin, admitted in ((0.2, True), (1.0, False)):
        env = AckermannBarrierEnv(appear_max_delay=0.0)
        env.attach(CertifiesEverything(margin))
        env.reset(options={"scene": scene})
        _step_shielded(env, [-1.0, 0.0])
        clearance = np.linalg.norm(env.state[:2] - near.center) - near.radius
        assert 0.2 < clearance < 1.0
        assert (len(env.barriers) == 2) is admitted and env.events.skipped == (not admitted)
    with pytest.raises(TypeError, match="BackupPolicy"):
        env.attach(object())


def test_handoff_is_applied_as_given():
    env = AckermannBarrierEnv()
    env.attach(CertifiesEverything(0.2))
    env.reset(seed=1)
    with pytest.raises(ShieldBypassError, match="without an input certified"):  # frame skipping
        env.step(np.zeros(2))
    x, action = env.state, np.array([0.5, -2.0])
    predicted = x + np.array([0.25, 0.0, 0.0, 0.0])  # whatever the shield predicted
    env.hand_over(InputHandoff(env.action_to_input(action), action, x, predicted))
    obs, *_ = env.step(action)
    np.testing.assert_array_equal(env.state, predicted)
    np.testing.assert_array_equal(obs[6:8], [0.5, -1.0])  # the clipped action
    u = env.action_to_input([0.2, 0.3])
    obs, *_ = _step_shielded(env, [0.2, 0.3])
    np.testing.assert_array_equal(env.state, Ackermann().step(predicted, u, env.dt))


def _fake_polytope():
    from fmpc_shield.safe_set.approximation import Polytope

    # |px - 40| <= 10 at zero velocity; the first row also depends on the velocity
    A = np.array([[1.0, 0.0, 0.5, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    b = np.array([50.0, -30.0, 20.0]) / np.linalg.norm(
        np.array([[1.0, 0.0, 0.5, 0.0], [-1.0, 0, 0, 0], [0, 1.0, 0, 0]]), axis=1
    )
    return Polytope(A, b, np.zeros(3, dtype=np.int64))


@pytest.mark.parametrize("overrides", [{}, {"moving": True, "appear": True}])
def test_render_rgb_array(overrides):
    env = AckermannBarrierEnv(render_mode="rgb_array", **overrides)
    env.reset(seed=0)
    env.step(np.zeros(2, dtype=np.float32))
    frame = env.render()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
    assert frame.std() > 0  # something was drawn
    env.render_overlay = {
        "polytope": _fake_polytope(),
        "plan": np.column_stack([np.linspace(0, 20, 51), np.zeros(51)]),
    }
    overlay = env.render()
    assert overlay.shape == frame.shape and not np.array_equal(overlay, frame)
    env.close()


def test_render_human_reuses_one_figure():
    import matplotlib
    import matplotlib.pyplot as plt

    matplotlib.use("Agg")
    env = AckermannBarrierEnv(render_mode="human", render_size=128)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Agg cannot show a window
        env.reset(seed=0)
        n = len(plt.get_fignums())
        env.step(np.zeros(2, dtype=np.float32))
        assert env.render() is None
        assert len(plt.get_fignums()) == n
        env.close()
    assert len(plt.get_fignums()) == n - 1


def test_render_without_mode_returns_none():
    env = AckermannBarrierEnv()
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert env.render() is None


def test_interface_before_reset_and_step_order():
    from fmpc_shield.interface import ShieldableEnv

    env = AckermannBarrierEnv()
    assert isinstance(env, ShieldableEnv)  # the protocol check reads state, barriers, ...
    assert env.state.shape == (4,) and len(env.barriers) >= 1
    assert env._np_random is None  # the placeholder does not touch the env's generator
    assert env.events.not_viable == env.events.skipped == env.events.postponed == 0
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, dtype=np.float32))
    a, _ = AckermannBarrierEnv().reset(seed=9)
    b, _ = env.reset(seed=9)
    np.testing.assert_array_equal(a, b)

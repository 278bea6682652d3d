"""Tests of ``observe_certificate``: the observation's optional view of what blocks the plant.

Truth: the default env stepped alongside (off: the same bytes); the certificate rebuilt
independently (``BackupArcs``, ``HoverBraking`` with the env's ``dt`` and ``margin``) and its
best clearance over ``ray_range``; the envelope rays recomputed by ``ray_distances`` /
``ray_ranges`` against the arena, the static barriers, each moving barrier's
``MovingBarrier.envelope()`` and the appeared ones, all built from the scene; capsule ranges
against brute-force marching along the ray; Gymnasium's and SB3's checkers on every id.
"""

from __future__ import annotations

import copy
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import fmpc_shield  # noqa: F401 (registers the ids)
from fmpc_shield.barriers import Capsule, Circle, Sphere
from fmpc_shield.certificates import BackupArcs, HoverBraking
from fmpc_shield.envs import AckermannBarrierEnv, QuadrotorBarrierEnv, ray_distances
from fmpc_shield.envs.quadrotor.observation import ray_directions
from fmpc_shield.envs.rays import ray_ranges
from fmpc_shield.errors import ArgumentTypeError
from fmpc_shield.interface import InputHandoff
from fmpc_shield.registration import ENV_IDS

PLATFORMS = {
    "car": (AckermannBarrierEnv, 8, BackupArcs),
    "quadrotor": (QuadrotorBarrierEnv, 13, HoverBraking),
}
MOVING = {"moving": True, "appear": True, "appear_guard": False}


def _envelopes(env):
    """The barriers with every moving one filling its sweep, from the scene itself."""
    scene = env.scene
    moving = [m.envelope() for m in scene.moving]
    return [scene.arena, *scene.static, *moving, *env.events.appeared]


def _expected_tail(env, base_size, certificate_type):
    """The ``2 + n_rays`` entries, recomputed independently."""
    c = env.env_config
    x = env.state
    policy = certificate_type(env.model, dt=env.dt, margin=env.scene_config.margin)
    best = float(np.max(policy.clearance(x, env.certification_barriers))) / c.ray_range
    if isinstance(env, AckermannBarrierEnv):
        angles = float(x[2]) + 2.0 * np.pi * np.arange(c.n_rays) / c.n_rays
        rays = ray_distances(x[:2], angles, _envelopes(env), c.ray_range)
    else:
        rays = ray_ranges(x[:3], ray_directions(c.n_rays), _envelopes(env), c.ray_range)
    tail = np.concatenate([[best, best], rays / c.ray_range]).astype(np.float32)
    return np.clip(tail, env.observation_space.low[base_size:], 1.0)


@pytest.mark.parametrize("platform", sorted(PLATFORMS))
def test_off_is_the_default_observation_bit_for_bit(platform):
    cls, _, _ = PLATFORMS[platform]
    plain, off = cls(**MOVING), cls(observe_certificate=False, **MOVING)
    assert plain.observation_space == off.observation_space
    rng = np.random.default_rng(3)
    for seed in (0, 1):
        a, _ = plain.reset(seed=seed)
        b, _ = off.reset(seed=seed)
        assert a.tobytes() == b.tobytes()
        for _ in range(15):
            action = rng.uniform(-1.0, 1.0, plain.action_space.shape).astype(np.float32)
            a, *_, done_a, _, _ = plain.step(action)
            b, *_ = off.step(action)
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
            if done_a:
                break


@pytest.mark.parametrize("platform", sorted(PLATFORMS))
def test_on_appends_the_certificate_and_the_envelope_rays(platform):
    cls, base, certificate_type = PLATFORMS[platform]
    env = cls(observe_certificate=True, **MOVING)
    n = env.env_config.n_rays
    size = base + n
    assert env.observation_space.shape == (size + 2 + n,)
    assert np.all(env.observation_space.low[size : size + 2] == -1.0)
    assert np.all(env.observation_space.low[size + 2 :] == 0.0)
    assert np.all(env.observation_space.high[size:] == 1.0)
    default = cls(**MOVING)
    np.testing.assert_array_equal(env.observation_space.low[:size], default.observation_space.low)
    rng = np.random.default_rng(5)
    seen_envelope = False
    for seed in (0, 1, 2):
        obs, _ = env.reset(seed=seed)
        ref, _ = default.reset(seed=seed)
        for _ in range(12):
            assert env.observation_space.contains(obs)
            assert obs[:size].tobytes() == ref.tobytes()  # the entries before are untouched
            np.testing.assert_allclose(
                obs[size:], _expected_tail(env, size, certificate_type), atol=1e-6
            )
            seen_envelope |= bool(np.any(obs[size + 2 :] < obs[base:size] - 1e-6))
            action = rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32)
            obs, _, terminated, _, _ = env.step(action)
            ref, *_ = default.step(action)
            if terminated:
                break
    assert seen_envelope  # some sweep reaches nearer than the barrier where it is now


@pytest.mark.parametrize("platform", sorted(PLATFORMS))
def test_the_committed_clearance_is_the_handoffs(platform):
    cls, base, _ = PLATFORMS[platform]
    env = cls(observe_certificate=True)
    obs, _ = env.reset(seed=0)
    i = base + env.env_config.n_rays
    assert obs[i] == obs[i + 1]  # after reset: the certificate's own
    a = np.zeros(env.action_space.shape)
    env.hand_over(InputHandoff(env.action_to_input(a), a, env.state, None, committed_clearance=1.5))
    obs, *_ = env.step(a)
    assert obs[i + 1] == np.float32(1.5 / env.env_config.ray_range)
    env.hand_over(InputHandoff(env.action_to_input(a), a, env.state, None))  # none committed
    obs, *_ = env.step(a)
    assert obs[i + 1] == obs[i]
    env.hand_over(
        InputHandoff(env.action_to_input(a), a, env.state, None, committed_clearance=-1e3)
    )
    obs, *_ = env.step(a)
    assert obs[i + 1] == -1.0  # clipped
    obs, _ = env.reset(seed=1)  # the handoff forgotten
    assert obs[i + 1] == obs[i]


def test_the_key_is_a_flag_on_every_id():
    for cls in (AckermannBarrierEnv, QuadrotorBarrierEnv):
        assert cls.default_config()["observe_certificate"] is False
        with pytest.raises(ArgumentTypeError, match="observe_certificate must be a bool"):
            cls(observe_certificate=1)
    for env_id in ENV_IDS:
        env = gym.make(env_id, observe_certificate=True)
        assert env.unwrapped.env_config.observe_certificate
        assert env.observation_space.shape == env.reset(seed=0)[0].shape


def _quiet(check, env) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checkers' advice, e.g. on wrapped envs
        check(env)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_id_with_the_option_passes_the_checkers(env_id):
    _quiet(
        lambda e: check_env(e, skip_render_check=True), gym.make(env_id, observe_certificate=True)
    )
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    _quiet(lambda e: sb3.check_env(e, warn=False), gym.make(env_id, observe_certificate=True))


def test_a_shielded_episode_reads_the_committed_trajectory():
    env = gym.make(
        "fmpc_shield/AckermannBarriersShielded-v0", observe_certificate=True, moving=True
    )
    plant = env.unwrapped
    obs, _ = env.reset(seed=0)
    i = 8 + plant.env_config.n_rays
    committed = 0
    for _ in range(30):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        handoff = plant._handoff
        assert handoff is not None
        value = handoff.committed_clearance
        if value is not None:
            committed += 1
            expected = np.clip(np.float32(value / plant.env_config.ray_range), -1.0, 1.0)
            assert obs[i + 1] == expected
        else:
            assert obs[i + 1] == obs[i]
        if terminated or truncated:
            break
    assert committed > 0 and env.observation_space.contains(obs)


# ------------------------------------------------------------------------ capsule rays


def _march(origin, direction, barriers, max_range, step=1e-3):
    t = np.arange(0.0, max_range + step, step)
    pts = origin + t[:, None] * direction
    bad = np.zeros(len(t), dtype=bool)
    for b in barriers:
        bad |= b.h(pts) < 0.0
    hit = np.flatnonzero(bad)
    return max_range if not len(hit) else float(t[hit[0]])


def test_capsule_rays_meet_the_sweep_in_2d_and_3d():
    rng = np.random.default_rng(11)
    for _ in range(20):
        a = rng.uniform(-5.0, 5.0, 2)
        cap = Capsule(a, a + rng.uniform(-8.0, 8.0, 2), rng.uniform(0.5, 3.0))
        origin = rng.uniform(-12.0, 12.0, 2)
        angles = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
        got = ray_distances(origin, angles, [cap], 25.0)
        for angle, r in zip(angles, got, strict=True):
            d = np.array([np.cos(angle), np.sin(angle)])
            assert abs(r - _march(origin, d, [cap], 25.0)) <= 2e-3
    dirs = ray_directions(40)
    for _ in range(10):
        a = rng.uniform(-5.0, 5.0, 3)
        cap = Capsule(a, a + rng.uniform(-8.0, 8.0, 3), rng.uniform(0.5, 3.0))
        origin = rng.uniform(-10.0, 10.0, 3)
        got = ray_ranges(origin, dirs, [cap], 25.0)
        for d, r in zip(dirs, got, strict=True):
            assert abs(r - _march(origin, d, [cap], 25.0)) <= 2e-3


def test_capsule_rays_edge_cases():
    cap = Capsule(np.zeros(2), np.array([4.0, 0.0]), 1.0)
    assert np.all(ray_distances([2.0, 0.5], [0.0, 1.0, 2.0], [cap], 10.0) == 0.0)  # inside
    got = ray_distances([2.0, 3.0], [-np.pi / 2, np.pi / 2], [cap], 10.0)
    np.testing.assert_allclose(got, [2.0, 10.0], rtol=1e-14)  # the side, and away from it
    np.testing.assert_allclose(ray_distances([-3.0, 0.0], [0.0], [cap], 10.0), [2.0])  # a cap
    point = Capsule(np.ones(3), np.ones(3), 2.0)  # a degenerate segment: a ball
    sphere = Sphere(np.ones(3), 2.0)
    dirs = ray_directions(16)
    np.testing.assert_allclose(
        ray_ranges(np.array([6.0, 1.0, 1.0]), dirs, [point], 20.0),
        ray_ranges(np.array([6.0, 1.0, 1.0]), dirs, [sphere], 20.0),
        rtol=1e-12,
    )
    # a planar capsule among 3-D rays is a vertical stadium: a circle's cylinder at its ends
    flat = Capsule(np.zeros(2), np.zeros(2), 1.5)
    o = np.array([5.0, 0.0, 2.0])
    np.testing.assert_allclose(
        ray_ranges(o, dirs, [flat], 20.0),
        ray_ranges(o, dirs, [Circle(np.zeros(2), 1.5)], 20.0),
        rtol=1e-12,
    )


@pytest.mark.parametrize("platform", sorted(PLATFORMS))
def test_copies_observe_as_the_original(platform):
    cls, _, _ = PLATFORMS[platform]
    env = cls(observe_certificate=True, moving=True)
    env.reset(seed=0)
    a = np.zeros(env.action_space.shape)
    env.step(a)
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    for _ in range(3):
        obs = env.step(a)[0]
        assert all(c.step(a)[0].tobytes() == obs.tobytes() for c in copies)

"""Tests of the quadrotor environment's scenes and barriers over time: the scene generator's
guarantees, the checks of a given scene at ``reset``, appearing barriers under the guard (with
the env's own certificate and an attached one), and moving barriers inside their envelopes.

Truth: the certificate's own verdicts (``HoverBraking``), distances between sampled segments,
sampled sphere surfaces, and layouts laid out by hand.
"""

from __future__ import annotations

import numpy as np
import pytest
from env_truth import CertifiesEverything

from fmpc_shield.barriers import Ellipsoid, KeepInBox, MovingBarrier, Sphere
from fmpc_shield.certificates.hover_braking import HoverBraking
from fmpc_shield.envs import (
    QuadrotorBarrierEnv,
    QuadrotorScene,
    QuadrotorSceneConfig,
    generate_quadrotor_scene,
)
from fmpc_shield.envs.quadrotor.scenes import segment_distance_3d
from fmpc_shield.interface import InputHandoff
from fmpc_shield.models.quadrotor import Quadrotor

MODEL = Quadrotor()
ARENA = KeepInBox(np.zeros(3), np.array([40.0, 40.0, 15.0]))


def scene(static=(), moving=(), x0=None, goal=(30.0, 20.0, 5.0), appear=()):
    x0 = MODEL.hover(np.array([10.0, 20.0, 5.0])) if x0 is None else np.asarray(x0, float)
    return QuadrotorScene(ARENA, tuple(static), tuple(moving), x0, np.array(goal), appear)


# --------------------------------------------------------------------- events, scenes


def test_appear_guard_postpones_skips_and_admits():
    # 0.7 m ahead of the quadrotor after one step at 6 m/s, inside its braking box
    on_path = Sphere(np.array([12.5, 20.0, 5.0]), 1.5)
    x0 = [10.0, 20.0, 5.0, 6.0, 0, 0, 0, 0, MODEL.gravity]
    start = scene(x0=x0, goal=(35.0, 20.0, 5.0), appear=((0.05, on_path),))
    env = QuadrotorBarrierEnv(appear_max_delay=0.0)
    env.reset(options={"scene": start})
    env.step(np.zeros(3))
    assert env.events.skipped == 1 and len(env.barriers) == 1
    far = Sphere(np.array([30.0, 5.0, 5.0]), 1.5)
    env.reset(options={"scene": scene(appear=((0.05, far),))})
    env.step(np.zeros(3))
    assert len(env.barriers) == 2 and env.events.appeared == (far,)
    env = QuadrotorBarrierEnv(appear_guard=False)  # on schedule: counted as not viable
    env.reset(options={"scene": start})
    _, _, _, _, info = env.step(np.zeros(3))
    assert len(env.barriers) == 2 and info["not_viable_events"] == 1 and info["uncertified"]
    for margin, admitted in ((0.2, True), (1.0, False)):  # a stub certificate: its margin rules
        env = QuadrotorBarrierEnv(appear_max_delay=0.0)
        env.attach(CertifiesEverything(margin))
        env.reset(options={"scene": start})
        env.hand_over(InputHandoff(np.zeros(3), np.zeros(3), env.state, None))
        env.step(np.zeros(3))
        clearance = np.linalg.norm(env.state[:3] - on_path.center) - on_path.radius
        assert 0.2 < clearance < 1.0 and (len(env.barriers) == 2) is admitted


def test_moving_barriers_move_inside_their_envelope():
    env = QuadrotorBarrierEnv(moving=True, terminate_on_violation=False)
    env.reset(seed=2)
    k = 1 + len(env.scene.static)
    start = [b.center.copy() for b in env.barriers[k:]]
    for _ in range(40):
        env.step(np.zeros(3))
    now = env.barriers[k:]
    assert any(not np.allclose(a, b.center) for a, b in zip(start, now))
    for b, known in zip(now, env.certification_barriers[k:]):
        np.testing.assert_allclose(known.current.center, b.center)  # KnownMotion, from now
        capsule = known.envelope()
        rng = np.random.default_rng(0)
        d = rng.normal(size=(200, 3))
        surface = b.center + b.radius * d / np.linalg.norm(d, axis=1, keepdims=True)
        assert np.all(capsule.h(surface) <= 1e-9)


def test_generated_scenes_keep_their_guarantees():
    cfg = QuadrotorSceneConfig(moving=True, appear=True, n_obstacles=(8, 10))
    backup = HoverBraking(MODEL, 0.05, margin=0.2)
    ellipsoids = 0
    for seed in range(4):
        sc = generate_quadrotor_scene(np.random.default_rng(seed), cfg, backup=backup)
        regions = [(b, b.center, b.center, b.bounding_radius) for b in sc.static]
        regions += [(m, m.start, m.end, m.base.bounding_radius) for m in sc.moving]
        regions += [(b, b.center, b.center, b.radius) for _, b in sc.appear]
        ellipsoids += sum(isinstance(b, Ellipsoid) for b in sc.static)
        for b, a, e, r in regions:  # inside the arena by min_gap, and min_gap apart
            assert np.all(np.minimum(a, e) - r >= ARENA.lower + 1.0 - 1e-9)
            assert np.all(np.maximum(a, e) + r <= ARENA.upper - 1.0 + 1e-9)
        t = np.linspace(0.0, 1.0, 400)[:, None]
        for i, (_, a, e, r) in enumerate(regions):
            for _, a2, e2, r2 in regions[i + 1 :]:
                pts, pts2 = a + t * (e - a), a2 + t * (e2 - a2)
                gap = np.linalg.norm(pts[:, None] - pts2[None], axis=-1).min()
                assert gap >= r + r2 + 1.0 - 0.05  # sampled segments: a little slack
            far = np.linalg.norm(a + t * (e - a) - sc.goal, axis=1).min()
            assert far >= r + cfg.goal_radius - 1e-9
        assert 10.0 <= np.linalg.norm(sc.goal - sc.x0[:3]) <= 40.0
        assert backup.certify(sc.x0, sc.certification_barriers(0.0, ())).all()
        assert sc.x0[6:8].tolist() == [0.0, 0.0] and np.linalg.norm(sc.x0[3:6]) <= 2.0
    assert ellipsoids > 0


def test_segment_distance_is_the_sampled_one():
    rng = np.random.default_rng(0)
    n = 400
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    for _ in range(30):
        a0, a1 = rng.normal(size=3), rng.normal(size=3) * rng.choice([0.0, 1.0])
        b0, b1 = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
        b1[0] = b0[0]  # a point
        got = segment_distance_3d(a0, a1, b0, b1)
        pa = a0 + t * (a1 - a0)
        for k in range(4):
            pb = b0[k] + t * (b1[k] - b0[k])
            brute = np.linalg.norm(pa[:, None] - pb[None], axis=-1).min()
            # the closest pair lies within half a sample spacing of a sampled pair
            slack = (np.linalg.norm(a1 - a0) + np.linalg.norm(b1[k] - b0[k])) / (2 * n)
            assert brute - slack - 1e-12 <= got[k] <= brute + 1e-12


# ---------------------------------------------------------------------- reset


def test_reset_checks_a_given_scene():
    env = QuadrotorBarrierEnv()
    with pytest.raises(ValueError, match="unknown options"):
        env.reset(options={"sceen": None})
    with pytest.raises(TypeError, match="QuadrotorScene"):
        env.reset(options={"scene": "a scene"})
    with pytest.raises(ValueError, match=r"start x0\[:3\].*inside the arena"):
        env.reset(options={"scene": scene(x0=MODEL.hover(np.array([10.0, 20.0, -1.0])))})
    with pytest.raises(ValueError, match=r"goal .* inside the arena"):
        env.reset(options={"scene": scene(goal=(30.0, 50.0, 5.0))})
    tilted = MODEL.hover(np.array([10.0, 20.0, 5.0]))
    tilted[7] = 1.0  # 57 degrees
    with pytest.raises(ValueError, match="flight envelope"):
        env.reset(options={"scene": scene(x0=tilted)})
    with pytest.raises(ValueError, match="lies inside barrier 0"):
        env.reset(options={"scene": scene([Sphere(np.array([10.0, 20.0, 6.0]), 2.0)])})
    mover = MovingBarrier(Sphere(np.array([10.0, 20.0, 6.0]), 2.0), np.array([20.0, 20.0, 6.0]),
                          period=20.0)  # fmt: skip
    with pytest.raises(ValueError, match=r"inside barrier 0 .*t = 0"):
        env.reset(options={"scene": scene(moving=[mover])})
    close = [Sphere(np.array([10.0, 20.0, 7.6]), 2.5)]  # 0.1 m above: certified with 0.05 only
    env = QuadrotorBarrierEnv(margin=0.05)
    env.reset(options={"scene": scene(close)})
    env.attach(HoverBraking(MODEL, 0.05, margin=0.2))
    with pytest.raises(ValueError, match=r"not certified.*margin 0.2 m"):
        env.reset(options={"scene": scene(close)})
    with pytest.raises(TypeError, match="3-D KeepInBox"):
        QuadrotorScene(KeepInBox(np.zeros(2), np.ones(2)), (), (), tilted, np.zeros(3))


def test_interface_before_reset_and_step_order():
    from fmpc_shield.interface import ShieldableEnv

    env = QuadrotorBarrierEnv()
    assert isinstance(env, ShieldableEnv)
    assert env.state.shape == (9,) and len(env.barriers) >= 1
    assert env._np_random is None  # the placeholder does not touch the env's generator
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(3))
    a, _ = QuadrotorBarrierEnv().reset(seed=9)
    b, _ = env.reset(seed=9)
    np.testing.assert_array_equal(a, b)

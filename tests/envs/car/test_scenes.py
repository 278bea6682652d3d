"""Tests of ``fmpc_shield.envs.car.scenes`` and ``SceneConfig``: validation and generated scenes.

A generated scene is checked against its guarantees by independent truth: boundary samples of
every region tested against the others' barrier functions, and the start's certificate by
sampling the backup rings (``env_truth.ring_clearance``).
"""

from __future__ import annotations

import numpy as np
import pytest
from env_truth import ellipse_boundary, outline, ring_clearance

from fmpc_shield.barriers import Capsule, Circle, KeepInEllipse, KnownMotion, MovingBarrier
from fmpc_shield.certificates.backup import default_backup
from fmpc_shield.envs import Scene, SceneConfig, generate_scene, paper_scene
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.scenarios import paper_scenario

# ------------------------------------------------------------------------- scene config


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"n_obstacles": (5, 3)}, "n_obstacles"),
        ({"n_obstacles": (1.5, 3)}, "n_obstacles"),
        ({"circle_radius": (0.0, 2.0)}, "circle_radius"),
        ({"circle_radius": (3.0, 2.0)}, "circle_radius"),
        ({"ellipse_fraction": 1.5}, "ellipse_fraction"),
        ({"min_gap": -1.0}, "min_gap"),
        ({"goal_radius": 0.0}, "goal_radius"),
        ({"goal_distance": (1.0, 50.0)}, "goal_distance"),
        ({"moving_speed_max": -1.0}, "moving_speed_max"),
        ({"moving": "yes"}, "moving"),
        ({"n_appear": -1}, "n_appear"),
        ({"appear_time": (0.0, 5.0)}, "appear_time"),
        ({"arena_semi_axes": (60.0, -1.0)}, "arena_semi_axes"),
        ({"margin": float("nan")}, "margin"),
        ({"start_speed": "fast"}, "start_speed"),
    ],
)
def test_scene_config_rejects_bad_fields(kwargs, field):
    with pytest.raises((ValueError, TypeError), match=field):
        SceneConfig(**kwargs)


def test_generate_scene_rejects_config_outside_the_car():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="start_speed"):
        generate_scene(rng, SceneConfig(start_speed=(2.0, 5.0)))
    with pytest.raises(ValueError, match="moving_speed_max"):
        generate_scene(rng, SceneConfig(moving=True, moving_speed_max=3.0))
    with pytest.raises(TypeError, match="rng"):
        generate_scene(0, SceneConfig())


def test_generate_scene_gives_up_clearly():
    crowded = SceneConfig(
        arena_semi_axes=(15.0, 12.0),
        arena_center=(0.0, 0.0),
        n_obstacles=(8, 8),
        goal_distance=(3.0, 10.0),
    )
    with pytest.raises(RuntimeError, match="certified start"):
        generate_scene(np.random.default_rng(0), crowded, max_scene_tries=3, max_start_tries=5)


# ---------------------------------------------------------------------- scene properties


def _check_scene(scene: Scene, cfg: SceneConfig) -> None:
    arena = scene.arena
    regions = [*scene.static, *(m.envelope() for m in scene.moving), *(b for _, b in scene.appear)]
    edges = [outline(r) for r in regions]
    for i, (r, e) in enumerate(zip(regions, edges)):
        # inside the arena, clear of its wall
        assert np.all(arena.h(e) > 0.0), f"region {i} leaves the arena"
        for j in range(i):
            # convex regions are disjoint iff no boundary sample of one lies inside the other
            assert np.all(regions[j].h(e) > 0.0), f"regions {i} and {j} overlap"
            assert np.all(r.h(edges[j]) > 0.0), f"regions {i} and {j} overlap"
    # goal disc clear of everything (barriers at every time: moving ones by their envelope)
    disc = np.vstack([scene.goal, ellipse_boundary(scene.goal, np.full(2, cfg.goal_radius), 0, 64)])
    assert np.all(arena.h(disc) > 0.0)
    for r in regions:
        assert np.all(r.h(disc) > 0.0)
    # start outside every barrier, certified (a ring clears everything by the margin)
    x0 = scene.x0
    for r in (arena, *regions[: len(scene.static) + len(scene.moving)]):
        assert float(r.h(x0)) > 0.0
    backup = default_backup(Ackermann(), dt=0.05, margin=cfg.margin)  # the generator's
    assert backup.certify(x0, scene.certification_barriers(0.0)).any()
    # drawn against the envelopes: some option clears them all (BackupArcs: a hold, a ring)
    assert backup.certify(x0, [arena, *regions[: len(scene.static) + len(scene.moving)]]).any()
    lo, hi = cfg.start_speed
    assert lo <= x0[3] <= hi
    assert cfg.goal_distance[0] <= np.linalg.norm(scene.goal - x0[:2]) <= cfg.goal_distance[1]
    n = len(scene.static) + len(scene.moving)
    assert cfg.n_obstacles[0] <= n <= cfg.n_obstacles[1]
    for m in scene.moving:
        assert m.max_speed <= cfg.moving_speed_max + 1e-12


@pytest.mark.parametrize(
    ("cfg", "seeds"),
    [
        (SceneConfig(), range(120)),
        (SceneConfig(moving=True, appear=True, n_appear=3, ellipse_fraction=0.5), range(60)),
        (SceneConfig(ellipse_fraction=1.0, n_obstacles=(6, 8)), range(20)),
    ],
)
def test_generated_scenes_are_valid(cfg, seeds):
    for seed in seeds:
        _check_scene(generate_scene(np.random.default_rng(seed), cfg), cfg)


def test_generated_scenes_are_deterministic_and_varied():
    cfg = SceneConfig(moving=True, appear=True)
    a = generate_scene(np.random.default_rng(7), cfg)
    b = generate_scene(np.random.default_rng(7), cfg)
    c = generate_scene(np.random.default_rng(8), cfg)
    np.testing.assert_array_equal(a.x0, b.x0)
    np.testing.assert_array_equal(a.goal, b.goal)
    assert [o.center.tolist() for o in a.static] == [o.center.tolist() for o in b.static]
    assert [m.end.tolist() for m in a.moving] == [m.end.tolist() for m in b.moving]
    assert [t for t, _ in a.appear] == [t for t, _ in b.appear]
    assert not np.array_equal(a.x0, c.x0)
    assert len(a.moving) >= 1 and len(a.appear) == cfg.n_appear


def test_scene_barriers_at_and_certification():
    arena = KeepInEllipse(center=(0.0, 0.0), semi_axes=(50.0, 40.0))
    mover = MovingBarrier(Circle(np.array([0.0, 20.0]), 2.0), np.array([10.0, 20.0]), period=20.0)
    pop = Circle(np.array([-20.0, 0.0]), 3.0)
    scene = Scene(
        arena,
        (Circle(np.array([20.0, 0.0]), 3.0),),
        (mover,),
        np.array([0.0, 0.0, 0.0, 5.0]),
        np.array([30.0, 10.0]),
        ((4.0, pop),),
    )
    now = scene.barriers_at(5.0)
    assert len(now) == 4 and now[-1] is pop
    assert len(scene.barriers_at(3.0)) == 3
    np.testing.assert_allclose(now[2].center, [5.0, 20.0])  # a quarter period: half way
    cert = scene.certification_barriers(1.0)
    assert isinstance(cert[2], KnownMotion) and len(cert) == 3
    assert cert[2].moving is mover and cert[2].now == 1.0
    np.testing.assert_allclose(cert[2].current.center, mover.at(1.0).center)
    assert isinstance(cert[2].envelope(), Capsule)
    assert len(scene.barriers_at(1.0, appeared=[pop])) == 4
    with pytest.raises(TypeError, match="static\\[0\\]"):
        Scene(arena, (arena,), (), np.zeros(4), np.zeros(2))


def test_generated_start_is_certified_for_the_given_dt():
    with pytest.raises(ValueError, match="dt"):
        generate_scene(np.random.default_rng(0), SceneConfig(), dt=0.0)
    a = generate_scene(np.random.default_rng(3), SceneConfig(), dt=0.05)
    b = generate_scene(np.random.default_rng(3), SceneConfig())
    np.testing.assert_array_equal(a.x0, b.x0)  # the car's rings do not depend on dt


def test_paper_scene_is_the_paper_scenario():
    scene, sc = paper_scene(), paper_scenario()
    np.testing.assert_array_equal(scene.x0, sc.x0)
    np.testing.assert_array_equal(scene.goal, sc.goal)
    assert scene.moving == () and scene.appear == ()
    assert [b.center.tolist() for b in scene.static] == [b.center.tolist() for b in sc.obstacles]
    assert scene.barriers_at(3.0) == (scene.arena, *scene.static)


def test_generate_scene_certifies_the_start_with_the_given_backup():
    from fmpc_shield.certificates.circles import BackupCircles
    from fmpc_shield.models.ackermann import Ackermann

    with pytest.raises(TypeError, match="backup must be a BackupPolicy"):
        generate_scene(np.random.default_rng(0), SceneConfig(), backup=object())
    wide = BackupCircles(Ackermann(), margin=2.0)
    for seed in range(10):
        scene = generate_scene(np.random.default_rng(seed), SceneConfig(), backup=wide)
        assert ring_clearance(scene.x0, scene.certification_barriers(0.0)).max() >= 2.0 - 1e-3

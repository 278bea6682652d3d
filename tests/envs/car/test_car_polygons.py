"""The car's side of convex polygons, each capability against independent truth.

Truth: a polygon's signed distance from its edges one by one (the nearest point of each edge
segment, in a loop written here) and the inside test by the sign of the edges' cross
products (no normals); ray ranges by marching along the ray with that inside test, refined
by bisection; the path by ten thousand exact steps of ``Ackermann.step``; whether a region
meets an arena by dense samples of the region. Random convex polygons are the hulls of random
points (Hypothesis draws the seeds). Then the scenes: ``polygon_fraction`` draws polygons
whose scenes start outside every barrier and certified; a ``Scene`` takes polygons, moving
polygons and a keep-in polygon, and its checks refuse what they must; drawing and the appear
guard take them.
"""

from __future__ import annotations

import numpy as np
import pytest
from env_truth import car_dense_path
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.barriers import (
    Box,
    Circle,
    ConvexPolygon,
    Ellipse,
    KeepInEllipse,
    KeepInPolygon,
    MovingBarrier,
    Sphere,
)
from fmpc_shield.barriers.polygons import convex_hull
from fmpc_shield.certificates.backup import default_backup
from fmpc_shield.envs import AckermannBarrierEnv, Scene, signed_clearance
from fmpc_shield.envs.car.arc_polygon import arc_keep_in_clearance, arc_polygon_clearance
from fmpc_shield.envs.car.arena import arena_diameter, meets_arena
from fmpc_shield.envs.car.config import SceneConfig
from fmpc_shield.envs.car.events import EpisodeBarriers
from fmpc_shield.envs.car.path import RESOLUTION, PathBarriers, StepArc
from fmpc_shield.envs.car.rendering import barrier_patch, view_box
from fmpc_shield.envs.car.scenes import check_start, generate_scene
from fmpc_shield.envs.rays import ray_distances
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.models.ackermann import Ackermann

MODEL = Ackermann()
FAST = settings(max_examples=40, deadline=None)
N_DENSE = 10_000

# ------------------------------------------------------------------------------- the truth


def random_polygon(rng, center=(0.0, 0.0), scale=4.0):
    """The hull of 3 to 9 random points about ``center``: its counter-clockwise vertices."""
    while True:
        hull = convex_hull(np.asarray(center) + rng.normal(size=(rng.integers(3, 10), 2)) * scale)
        if len(hull) >= 3 and min(np.hypot(*(np.roll(hull, -1, 0) - hull).T)) > 1e-3:
            return hull


def inside(V, p):
    """Whether each point of ``p (n, 2)`` is strictly inside the counter-clockwise ``V``: on
    the left of every edge (cross products, no normals)."""
    p = np.atleast_2d(p)
    out = np.ones(len(p), dtype=bool)
    for i in range(len(V)):
        a, b = V[i], V[(i + 1) % len(V)]
        out &= (b[0] - a[0]) * (p[:, 1] - a[1]) - (b[1] - a[1]) * (p[:, 0] - a[0]) > 0.0
    return out


def boundary_distance(V, p):
    """Distance from each point to the polygon's boundary, edge by edge."""
    p = np.atleast_2d(p)
    best = np.full(len(p), np.inf)
    for i in range(len(V)):
        a, b = V[i], V[(i + 1) % len(V)]
        t = np.clip(((p - a) @ (b - a)) / ((b - a) @ (b - a)), 0.0, 1.0)
        best = np.minimum(best, np.hypot(*(p - (a + t[:, None] * (b - a))).T))
    return best


def signed_distance(V, p):
    """The keep-out polygon's signed distance: positive outside, minus the depth inside."""
    d = boundary_distance(V, p)
    return np.where(inside(V, p), -d, d)


def random_step(rng, near):
    """A state near ``near``, heading about toward it, an input in the box and a long step."""
    x = np.array([*(near + rng.normal(size=2) * 6.0), rng.uniform(-np.pi, np.pi), 0.0])
    x[3] = rng.uniform(3.0, 12.0)
    u = np.array([rng.uniform(3.0, 12.0), rng.choice([0.0, rng.uniform(-0.1, 0.1)])])
    return x, u, float(rng.uniform(0.05, 1.5))


# ------------------------------------------------------------------------ signed clearance


@FAST
@given(seed=st.integers(0, 10_000))
def test_signed_clearance_of_polygons_is_the_exact_signed_distance(seed):
    rng = np.random.default_rng(seed)
    V = random_polygon(rng)
    points = rng.normal(size=(40, 2)) * 6.0
    truth = signed_distance(V, points)
    keep_out, keep_in = ConvexPolygon(V), KeepInPolygon(V)
    got_out = np.array([signed_clearance(keep_out, p) for p in points])
    got_in = np.array([signed_clearance(keep_in, p) for p in points])
    np.testing.assert_allclose(got_out, truth, atol=1e-9)
    np.testing.assert_allclose(got_in, -truth, atol=1e-9)  # the safe side is the inside


def test_signed_clearance_of_a_keep_in_polygon_outside_is_the_distance_not_the_bound():
    arena = KeepInPolygon.box((0.0, 0.0), (10.0, 10.0))
    # 3 m beyond a corner diagonally: the distance is 3 sqrt(2), the half-plane bound 3
    assert signed_clearance(arena, np.array([8.0, 8.0])) == pytest.approx(-3.0 * np.sqrt(2.0))


# ------------------------------------------------------------------------------ ray ranges


def march(origin, direction, hit, max_range, step=2e-3):
    """First distance along the ray at which ``hit(points)`` holds, refined by bisection."""
    t = np.arange(0.0, max_range + step, step)
    first = np.flatnonzero(hit(origin + t[:, None] * direction))
    if not len(first):
        return max_range
    k = int(first[0])
    if k == 0:
        return 0.0
    lo, hi = float(t[k - 1]), float(t[k])
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if hit((origin + mid * direction)[None])[0] else (mid, hi)
    return hi


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_polygon_ray_ranges_match_ray_marching(seed):
    rng = np.random.default_rng(seed)
    V = random_polygon(rng, center=rng.normal(size=2) * 3.0)
    origin = rng.normal(size=2) * 8.0
    angles = rng.uniform(-np.pi, np.pi, 12)
    keep_out = ray_distances(origin, angles, [ConvexPolygon(V)], 30.0)
    for angle, got in zip(angles, keep_out, strict=True):
        d = np.array([np.cos(angle), np.sin(angle)])
        assert got == pytest.approx(march(origin, d, lambda p: inside(V, p), 30.0), abs=1e-6)
    start = V.mean(axis=0)  # inside the keep-in polygon: the range is where the ray leaves it
    keep_in = ray_distances(start, angles, [KeepInPolygon(V)], 30.0)
    for angle, got in zip(angles, keep_in, strict=True):
        d = np.array([np.cos(angle), np.sin(angle)])
        assert got == pytest.approx(march(start, d, lambda p: ~inside(V, p), 30.0), abs=1e-6)


def test_polygon_rays_from_inside_a_keep_out_or_outside_a_keep_in_read_zero():
    square = ConvexPolygon.box((0.0, 0.0), (4.0, 4.0))
    arena = KeepInPolygon.box((0.0, 0.0), (4.0, 4.0))
    angles = np.linspace(-np.pi, np.pi, 7)
    assert np.all(ray_distances(np.zeros(2), angles, [square], 10.0) == 0.0)
    assert np.all(ray_distances(np.array([5.0, 0.0]), angles, [arena], 10.0) == 0.0)
    # a ray along an edge's line, outside it, never meets the square; one at it, at 1 m
    far = ray_distances(np.array([-5.0, 3.0]), np.array([0.0]), [square], 10.0)
    assert far[0] == 10.0
    assert ray_distances(np.array([-3.0, 0.0]), np.array([0.0]), [square], 10.0)[0] == 1.0


# ----------------------------------------------------------------------------- path check


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_arc_clearance_of_a_polygon_is_exact_against_the_dense_path(seed):
    rng = np.random.default_rng(seed)
    V = random_polygon(rng)
    x, u, dt = random_step(rng, np.zeros(2))
    arc = StepArc.of(MODEL, x, u, dt)
    _, p = car_dense_path(x, u, dt, N_DENSE)
    spacing = float(np.max(np.hypot(*np.diff(p, axis=0).T)))
    dense = signed_distance(V, p)
    got = arc_polygon_clearance(arc.row, *_rows(ConvexPolygon(V)))
    # the least over the arc is at most each sample's, and within half a spacing of the least
    # sample's (the distance is 1-Lipschitz)
    assert got <= dense.min() + 1e-7
    assert got >= dense.min() - 0.5 * spacing - 1e-7
    keep_in = KeepInPolygon(V)
    depth = np.min(keep_in.offsets - p @ keep_in.normals.T, axis=1)  # its h, sampled
    got_in = arc_keep_in_clearance(arc.row, *_rows(keep_in))
    assert depth.min() - 0.5 * spacing - 1e-7 <= got_in <= depth.min() + 1e-7


def _rows(polygon):
    return polygon.vertices, polygon.normals, polygon.offsets


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_path_check_flags_exactly_the_steps_that_enter_a_static_polygon(seed):
    rng = np.random.default_rng(seed)
    V = random_polygon(rng, scale=2.0)
    arena = KeepInPolygon.box((0.0, 0.0), (400.0, 400.0))
    x, u, dt = random_step(rng, np.zeros(2))
    _, p = car_dense_path(x, u, dt, N_DENSE)
    spacing = float(np.max(np.hypot(*np.diff(p, axis=0).T)))
    worst = float(signed_distance(V, p).min())
    flagged = PathBarriers((arena, ConvexPolygon(V)), ()).violated(StepArc.of(MODEL, x, u, dt), 0.0)
    if worst < -1e-9:
        assert flagged
    elif worst > 0.5 * spacing + 1e-9:
        assert not flagged


def test_path_check_flags_leaving_a_keep_in_polygon():
    arena = KeepInPolygon([[0.0, 0.0], [50.0, 0.0], [50.0, 30.0], [0.0, 30.0]])
    check = PathBarriers((arena,), ())
    straight = np.array([12.0, 0.0])
    inside_path = StepArc.of(MODEL, np.array([10.0, 15.0, 0.0, 12.0]), straight, 2.0)
    leaving = StepArc.of(MODEL, np.array([40.0, 15.0, 0.0, 12.0]), straight, 2.0)  # x = 40 + 24
    assert not check.violated(inside_path, 0.0)
    assert check.violated(leaving, 0.0)


def test_path_check_of_a_moving_polygon_against_the_dense_relative_path():
    box = ConvexPolygon.box((30.0, -8.0), (4.5, 1.8), 1.3)
    mover = MovingBarrier(box, np.array([30.0, 8.0]), period=12.0, phase=0.0)
    check = PathBarriers((), (mover,))
    rng = np.random.default_rng(3)
    seen = {True: 0, False: 0}
    for _ in range(40):
        x = np.array([rng.uniform(22.0, 28.0), rng.uniform(-4.0, 4.0), rng.normal(0.0, 0.3), 8.0])
        u = np.array([8.0, rng.uniform(-0.1, 0.1)])
        t0, dt = float(rng.uniform(0.0, 12.0)), 1.0
        _, p = car_dense_path(x, u, dt, N_DENSE)
        times = t0 + np.linspace(0.0, dt, N_DENSE + 1)
        shift = mover.center_at(times[:, None]) - mover.start
        worst = float(signed_distance(box.vertices, p - shift).min())
        flagged = check.violated(StepArc.of(MODEL, x, u, dt), t0)
        if worst < -RESOLUTION / 2 - 1e-9:
            assert flagged
        if worst > 0.05:
            assert not flagged
        seen[flagged] += 1
    assert seen[True] and seen[False]  # both verdicts were exercised


# -------------------------------------------------------------------------- the arena


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), kind=st.sampled_from(["polygon", "circle", "ellipse"]))
def test_meets_arena_matches_dense_samples_of_the_region(seed, kind):
    rng = np.random.default_rng(seed)
    arenas = [
        KeepInPolygon(random_polygon(rng, scale=10.0)),
        KeepInEllipse(rng.normal(size=2), rng.uniform(5.0, 15.0, 2), rng.uniform(0.0, np.pi)),
    ]
    center = rng.normal(size=2) * 14.0
    if kind == "polygon":
        region = ConvexPolygon(random_polygon(rng, center=center, scale=2.0))
    elif kind == "circle":
        region = Circle(center, rng.uniform(0.5, 4.0))
    else:
        region = Ellipse(center, rng.uniform(0.5, 4.0, 2), rng.uniform(0.0, np.pi))
    # dense samples of the region: a grid over its bounding box, kept where h <= 0
    r = region.bounding_radius
    g = np.linspace(-r, r, 301)
    grid = region.center + np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    samples = grid[region.h(grid) <= 0.0]
    spacing = 2.0 * r / 300 * np.sqrt(2.0)
    for arena in arenas:
        depth = float(arena.h(samples).max())  # > 0: a sample inside the arena
        got = meets_arena(arena, region)
        if depth > 1e-9:
            assert got
        elif depth < -spacing:  # every sample at least a cell's diagonal outside
            assert not got


def test_arena_diameter_of_a_polygon_is_its_widest_vertex_pair():
    arena = KeepInPolygon.box((10.0, 0.0), (30.0, 40.0), 0.2)
    assert arena_diameter(arena) == pytest.approx(50.0)
    assert arena_diameter(KeepInEllipse((0.0, 0.0), (60.0, 45.0))) == 120.0


# ------------------------------------------------------------------------------ scenes

ARENA = KeepInPolygon([[0.0, 0.0], [120.0, 0.0], [120.0, 80.0], [0.0, 80.0]])
START = np.array([15.0, 40.0, 0.0, 6.0])


def _scene(static=(), moving=(), goal=(100.0, 40.0), appear=()):
    return Scene(ARENA, tuple(static), tuple(moving), START, np.array(goal), appear)


def test_a_scene_takes_polygons_moving_polygons_and_a_keep_in_polygon():
    row = [ConvexPolygon.box((50.0 + 2.8 * k, 60.0), (4.5, 1.8), np.pi / 2) for k in range(5)]
    van = MovingBarrier(ConvexPolygon.box((60.0, 20.0), (4.5, 1.8)), np.array([80.0, 20.0]), 30.0)
    scene = _scene(row, [van])
    env = AckermannBarrierEnv()
    check_start(scene, env.model, env._certificate)
    obs, _ = env.reset(options={"scene": scene})
    assert env.observation_space.contains(obs)
    assert len(env.barriers) == 1 + 5 + 1


@pytest.mark.parametrize(
    "scene, message",
    [
        (lambda: _scene([ConvexPolygon.box((200.0, 40.0), (4.0, 4.0))]),
         r"static\[0\] \(ConvexPolygon\) lies wholly outside the arena"),
        (lambda: _scene([ConvexPolygon.box((100.0, 40.0), (6.0, 6.0))]),
         r"the goal \[100.0, 40.0\] lies inside static\[0\] \(ConvexPolygon\)"),
        (lambda: _scene(moving=[MovingBarrier(ConvexPolygon.box((100.0, 20.0), (4.0, 4.0)),
                                              np.array([100.0, 60.0]), 30.0)]),
         r"inside moving\[0\] \(a moving ConvexPolygon: .*the ConvexPolygon of vertices"),
        (lambda: _scene([ConvexPolygon.box((15.0, 40.0), (4.0, 4.0))]),
         r"the start x0\[:2\] = \[15.0, 40.0\] lies inside barrier 0"),
        (lambda: _scene([ConvexPolygon.box((22.0, 52.0), (1.0, 60.0), 0.0)]),
         r"is not certified"),  # a wall 7 m ahead across the whole arena
    ],
)  # fmt: skip
def test_scene_checks_refuse_impossible_polygon_scenes(scene, message):
    env = AckermannBarrierEnv()
    with pytest.raises(InvalidArgumentError, match=message):
        check_start(scene(), env.model, env._certificate)


def test_a_scene_refuses_3d_barriers():
    with pytest.raises(TypeError, match=r"static\[0\] must be a Circle, Ellipse or ConvexPolygon"):
        _scene([Sphere(np.array([50.0, 40.0, 0.0]), 2.0)])
    box = Box(np.array([50.0, 40.0, 0.0]), np.ones(3))
    with pytest.raises(TypeError, match=r"moving\[0\] must be a MovingBarrier whose base"):
        _scene(moving=[MovingBarrier(box, np.array([60.0, 40.0, 0.0]), 30.0)])


@pytest.mark.parametrize("seed", range(4))
def test_generated_polygon_scenes_start_outside_every_barrier_and_certified(seed):
    cfg = SceneConfig(polygon_fraction=0.5, n_obstacles=(6, 10), moving=True)
    backup = default_backup(MODEL, dt=0.05, margin=cfg.margin)
    scene = generate_scene(np.random.default_rng(seed), cfg, MODEL, backup=backup)
    polygons = [b for b in scene.static if isinstance(b, ConvexPolygon)]
    moving_polygons = [m for m in scene.moving if isinstance(m.base, ConvexPolygon)]
    assert polygons or moving_polygons
    x0 = scene.x0
    for b in scene.barriers_at(0.0, ())[1:]:
        assert float(b.h(x0)) > 0.0
    for m in scene.moving:  # the start is clear of all a mover can ever occupy
        assert float(m.envelope().h(x0)) > 0.0
    assert np.any(backup.certify(x0, scene.certification_barriers(0.0, ())))
    check_start(scene, MODEL, backup)  # the rules of a given scene hold by construction


def test_polygon_fraction_zero_draws_the_scenes_it_drew_before():
    # with no polygons asked for, no generator draw is spent on them: the same seed gives the
    # same scene whether polygon_fraction is 0 or left at its default, and no polygon
    for seed in range(3):
        a = generate_scene(np.random.default_rng(seed), SceneConfig())
        b = generate_scene(np.random.default_rng(seed), SceneConfig(polygon_fraction=0.0))
        assert np.array_equal(a.x0, b.x0) and np.array_equal(a.goal, b.goal)
        assert not any(isinstance(s, ConvexPolygon) for s in a.static)


@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_polygon_fraction_is_checked_like_the_other_fractions(value):
    with pytest.raises(InvalidArgumentError, match=r"SceneConfig.polygon_fraction must be in"):
        SceneConfig(polygon_fraction=value)


# -------------------------------------------------------------------- drawing and events


def test_rendering_draws_polygons_and_a_polygon_arena():
    van = MovingBarrier(ConvexPolygon.box((60.0, 20.0), (4.5, 1.8)), np.array([80.0, 20.0]), 30.0)
    env = AckermannBarrierEnv(render_mode="rgb_array", render_size=96)
    env.reset(options={"scene": _scene([ConvexPolygon.box((50.0, 60.0), (12.2, 2.44))], [van])})
    frame = env.render()
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8
    patch = barrier_patch(ARENA, facecolor="white")
    np.testing.assert_array_equal(patch.get_xy()[: len(ARENA.vertices)], ARENA.vertices)
    xmin, xmax, ymin, ymax = view_box(ARENA)
    assert xmin < 0.0 and xmax > 120.0 and ymin < 0.0 and ymax > 80.0
    assert xmax - xmin == pytest.approx(ymax - ymin)  # a square view
    env.close()


def test_the_appear_guard_refuses_a_polygon_on_the_car_and_admits_one_far_away():
    near = ConvexPolygon.box((16.5, 40.0), (1.0, 1.0))  # 1 m ahead of the car
    far = ConvexPolygon.box((60.0, 70.0), (4.5, 1.8))
    scene = _scene(appear=((0.0, near), (0.0, far)))
    backup = default_backup(MODEL, dt=0.05, margin=0.2)
    world = EpisodeBarriers(scene, dt=0.05, guard=True, max_delay=2.0)
    world.advance(0.05, scene.x0, backup)
    assert world.appeared == (far,)
    assert world.postponed == 1
    # the admitted polygon is part of the path check from then on
    into = StepArc.of(MODEL, np.array([60.0, 60.0, np.pi / 2, 10.0]), np.array([10.0, 0.0]), 1.0)
    assert world.path.violated(into, 0.05)

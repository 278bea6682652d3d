"""Tests of ``fmpc_shield.envs.rays``, the one ray intersection of both range finders, against
independent truth in 2-D and 3-D.

Ranges are checked against brute-force marching along the ray (the first sample at which a
barrier's own ``h`` is negative), refined by bisection on ``h``; the compiled root choice
against whole-array numpy expressions, bit for bit; and the edge cases (inside, outside,
capped, unsupported barriers) directly.
"""

from __future__ import annotations

import numpy as np
import pytest
from env_truth import march
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.barriers import (
    Box,
    Circle,
    ConvexPolygon,
    Ellipse,
    Ellipsoid,
    KeepInBox,
    KeepInEllipse,
    KeepInPolygon,
    KeepOut,
    Sphere,
    rotation_zyx,
)
from fmpc_shield.barriers.polygons import convex_hull
from fmpc_shield.envs import ray_distances
from fmpc_shield.envs.quadrotor.observation import ray_directions
from fmpc_shield.envs.rays import RayBox, ray_ranges, ray_surface
from fmpc_shield.errors import UnsupportedBarrierError

# ------------------------------------------------------------------------------- the truth


def _violated(barriers, pts):
    bad = np.zeros(len(pts), dtype=bool)
    for b in barriers:
        bad |= b.h(pts) < 0.0
    return bad


def march_along(origin, direction, barriers, max_range, step=2e-3):
    """First distance along the ray ``origin + t direction`` (any dimension) at which a
    barrier is violated, by samples ``step`` apart refined by bisection on ``h`` (to 1e-12 m),
    capped at ``max_range``."""
    t = np.arange(0.0, max_range + step, step)
    hit = np.flatnonzero(_violated(barriers, origin + t[:, None] * direction))
    if not len(hit):
        return max_range
    k = int(hit[0])
    if k == 0:
        return 0.0
    lo, hi = float(t[k - 1]), float(t[k])
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        if _violated(barriers, (origin + mid * direction)[None])[0]:
            hi = mid
        else:
            lo = mid
    return min(hi, max_range)


def _numpy_ray_ranges(origin, directions, barriers, max_range):
    """The ray ranges as whole-array numpy expressions (the roots chosen by ``np.where``), per
    dimension and side of the quadrics, and the keep-in boxes' faces."""
    best = np.full(directions.shape[0], max_range)
    surfaces = [ray_surface(b) for b in barriers]
    for box in (s for s in surfaces if isinstance(s, RayBox)):
        if not (np.all(origin > box.lower) and np.all(origin < box.upper)):
            return np.zeros_like(best)
        with np.errstate(divide="ignore"):
            t = np.where(directions > 0.0, box.upper - origin, box.lower - origin) / directions
        best = np.minimum(best, np.where(directions != 0.0, t, np.inf).min(axis=1))
    quadrics = [s for s in surfaces if not isinstance(s, RayBox)]
    for k, keep_in in {(q.center.shape[0], q.keep_in) for q in quadrics}:
        group = [q for q in quadrics if (q.center.shape[0], q.keep_in) == (k, keep_in)]
        d = directions[:, :k]
        E = np.stack([q.E for q in group])
        w = origin[:k] - np.stack([q.center for q in group])
        A = np.einsum("ni,kij,nj->nk", d, E, d)
        B = np.einsum("ni,kij,kj->nk", d, E, w)
        C = np.einsum("ki,kij,kj->k", w, E, w) - 1.0
        disc = B**2 - A * C
        root = np.sqrt(np.maximum(disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            if keep_in:
                exit_t = np.where(B > 0.0, -C / (B + root), (-B + root) / A)
                t = np.where(C < 0.0, exit_t, 0.0)
            else:
                hit = (B < 0.0) & (disc >= 0.0)
                t = np.where(C <= 0.0, 0.0, np.where(hit, C / (-B + root), np.inf))
        best = np.minimum(best, t.min(axis=1))
    return np.clip(best, 0.0, max_range)


# ----------------------------------------------------------------------------------- 2-D


def _random_scene(rng):
    arena = KeepInEllipse(
        center=(0.0, 0.0),
        semi_axes=(rng.uniform(20, 40), rng.uniform(15, 30)),
        angle=rng.uniform(-1, 1),
    )
    barriers = [arena]
    for _ in range(4):
        c = rng.uniform(-15, 15, 2)
        if rng.uniform() < 0.5:
            barriers.append(Circle(c, rng.uniform(1, 5)))
        else:
            barriers.append(Ellipse(c, rng.uniform(1, 6, 2), rng.uniform(0, np.pi)))
    return barriers


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_ray_distances_match_ray_marching(seed):
    rng = np.random.default_rng(seed)
    barriers = _random_scene(rng)
    origin = rng.uniform(-30, 30, 2)  # sometimes outside the arena or inside an obstacle
    angles = np.linspace(0.0, 2 * np.pi, 24, endpoint=False) + rng.uniform()
    got = ray_distances(origin, angles, barriers, 25.0)
    want = np.array([march(origin, a, barriers, 25.0) for a in angles])
    np.testing.assert_allclose(got, want, atol=2.5e-3)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_ray_hits_are_exact_by_bisection_on_h(seed):
    rng = np.random.default_rng(seed)
    barriers = _random_scene(rng)
    origin = rng.uniform(-12, 12, 2)
    angles = rng.uniform(0.0, 2 * np.pi, 12)
    got = ray_distances(origin, angles, barriers, 40.0)
    want = np.array([march(origin, a, barriers, 40.0, refine=True) for a in angles])
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_compiled_ray_roots_are_the_numpy_expressions_bit_for_bit():
    """The observation's ranges keep their bits: the compiled root choice against the
    whole-array numpy expressions, on random scenes (one keep-in arena or none; origins
    inside and outside barriers; 1 to 33 rays)."""
    rng = np.random.default_rng(3)
    for _ in range(400):
        barriers = _random_scene(rng) if rng.random() < 0.9 else _random_scene(rng)[1:]
        n = int(rng.choice([1, 8, 16, 33]))
        origin = rng.uniform(-30.0, 30.0, 2)
        angles = rng.uniform(-7.0, 7.0) + 2.0 * np.pi * np.arange(n) / n
        max_range = float(rng.uniform(5.0, 60.0))
        got = ray_distances(origin, angles, barriers, max_range)
        d = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
        assert got.tobytes() == _numpy_ray_ranges(origin, d, barriers, max_range).tobytes()


def test_ray_distances_inside_outside_and_range():
    arena = KeepInEllipse(center=(0.0, 0.0), semi_axes=(10.0, 10.0))
    disc = Circle(np.array([5.0, 0.0]), 1.0)
    east, west, north = 0.0, np.pi, np.pi / 2
    np.testing.assert_allclose(ray_distances([0, 0], [east, west], [arena, disc], 50.0), [4, 10])
    np.testing.assert_allclose(ray_distances([0, 0], [north], [arena], 3.0), [3.0])  # capped
    np.testing.assert_allclose(ray_distances([5, 0], [north], [disc], 5.0), [0.0])  # inside
    np.testing.assert_allclose(ray_distances([20, 0], [west], [arena], 50.0), [0.0])  # outside
    np.testing.assert_allclose(ray_distances([0, 0], [east], [], 7.0), [7.0])
    with pytest.raises(ValueError, match="angles"):
        ray_distances([0, 0], [[0.0]], [arena], 5.0)
    with pytest.raises(ValueError, match="max_range"):
        ray_distances([0, 0], [0.0], [arena], 0.0)
    with pytest.raises(ValueError, match="origin"):
        ray_distances([np.nan, 0], [0.0], [arena], 1.0)


def test_a_planar_box_is_left_at_its_faces():
    box = KeepInBox(np.array([-2.0, -1.0]), np.array([4.0, 3.0]))
    angles = np.array([0.0, np.pi / 2, np.pi, -np.pi / 2, np.pi / 4])
    got = ray_distances([0.0, 0.0], angles, [box], 50.0)
    np.testing.assert_allclose(got, [4.0, 3.0, 2.0, 1.0, np.sqrt(2.0) * 3.0], rtol=1e-15)
    assert ray_distances([5.0, 0.0], [0.0], [box], 50.0)[0] == 0.0  # outside


def test_ray_hits_reject_a_general_keep_out():
    # (capsules are met exactly: tests/envs/test_observe_certificate.py)
    blob = KeepOut(lambda z: 1.0, lambda z: np.zeros(2), lambda z: np.zeros((2, 2)))
    with pytest.raises(UnsupportedBarrierError, match=r"ray hits.*KeepOut"):
        ray_distances(np.zeros(2), np.zeros(3), [blob], 10.0)
    with pytest.raises(UnsupportedBarrierError, match=r"ray hits.*KeepOut"):
        ray_ranges(np.zeros(3), ray_directions(4), [blob], 5.0)


# ----------------------------------------------------------------------------------- 3-D


def _random_scene_3d(rng):
    """A keep-in box among spheres, rotated ellipsoids and a vertical cylinder (a planar
    circle on the first two coordinates)."""
    barriers = [KeepInBox(np.zeros(3), np.array([30.0, 30.0, 12.0]))]
    for _ in range(5):
        c = rng.uniform([2.0, 2.0, 1.0], [28.0, 28.0, 11.0])
        kind = rng.integers(3)
        if kind == 0:
            barriers.append(Sphere(c, rng.uniform(0.5, 4.0)))
        elif kind == 1:
            R = rotation_zyx(*rng.uniform(-np.pi, np.pi, 3))
            barriers.append(Ellipsoid(c, rng.uniform(0.5, 4.0, 3), R))
        else:
            barriers.append(Circle(c[:2], rng.uniform(0.5, 3.0)))
    return barriers


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_3d_ranges_are_exact_by_marching_and_bisection_on_h(seed):
    rng = np.random.default_rng(seed)
    barriers = _random_scene_3d(rng)
    origin = rng.uniform([-3.0, -3.0, -2.0], [33.0, 33.0, 14.0])  # sometimes outside the box
    directions = ray_directions(24)
    got = ray_ranges(origin, directions, barriers, 20.0)
    want = np.array([march_along(origin, d, barriers, 20.0) for d in directions])
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_3d_roots_are_the_numpy_expressions_bit_for_bit():
    """The quadrotor's ranges: the compiled root choice against the whole-array numpy
    expressions (with the box's faces), on random scenes, origins inside and outside."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        barriers = _random_scene_3d(rng)
        if rng.random() < 0.2:
            barriers = barriers[1:]  # no arena
        origin = rng.uniform([-3.0, -3.0, -2.0], [33.0, 33.0, 14.0])
        directions = ray_directions(int(rng.choice([1, 7, 32])))
        max_range = float(rng.uniform(5.0, 40.0))
        got = ray_ranges(origin, directions, barriers, max_range)
        assert got.tobytes() == _numpy_ray_ranges(origin, directions, barriers, max_range).tobytes()


def test_3d_inside_outside_and_range():
    box = KeepInBox(np.zeros(3), np.array([10.0, 10.0, 10.0]))
    ball = Sphere(np.array([5.0, 5.0, 8.0]), 1.0)
    up, east = np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]])
    o = np.array([5.0, 5.0, 5.0])
    assert ray_ranges(o, up, [box, ball], 50.0)[0] == pytest.approx(2.0, abs=1e-12)
    assert ray_ranges(o, east, [box, ball], 50.0)[0] == 5.0
    assert ray_ranges(o, east, [box], 3.0)[0] == 3.0  # capped
    assert ray_ranges(np.array([5.0, 5.0, 8.5]), east, [box, ball], 50.0)[0] == 0.0  # inside
    assert ray_ranges(np.array([5.0, 5.0, 11.0]), up, [box], 50.0)[0] == 0.0  # outside
    cylinder = Circle(np.array([5.0, 8.0]), 1.0)  # planar: a vertical cylinder among 3-D rays
    north = np.array([[0.0, 1.0, 0.0]])
    assert ray_ranges(o, north, [cylinder], 50.0)[0] == pytest.approx(2.0, abs=1e-12)
    np.testing.assert_array_equal(ray_ranges(o, ray_directions(5), [], 7.0), np.full(5, 7.0))


# ------------------------------------------------------------------- polytopes: boxes, prisms


def _random_polytopes_3d(rng):
    """A keep-in box among rotated 3-D boxes and a vertical prism (a planar convex polygon on
    the first two coordinates), sometimes inside a keep-in polygon's vertical walls."""
    barriers = [KeepInBox(np.zeros(3), np.array([30.0, 30.0, 12.0]))]
    for _ in range(3):
        c = rng.uniform([4.0, 4.0, 2.0], [26.0, 26.0, 10.0])
        R = rotation_zyx(*rng.uniform(-np.pi, np.pi, 3))
        barriers.append(Box(c, rng.uniform(0.5, 6.0, 3), R))
    corners = rng.uniform(-3.0, 3.0, (6, 2)) + rng.uniform(5.0, 25.0, 2)
    barriers.append(ConvexPolygon(convex_hull(corners)))
    if rng.random() < 0.5:
        barriers.append(KeepInPolygon.box((15.0, 15.0), (28.0, 26.0), rng.uniform(-0.1, 0.1)))
    return barriers


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_box_and_prism_ranges_are_exact_by_marching_and_bisection_on_h(seed):
    rng = np.random.default_rng(seed)
    barriers = _random_polytopes_3d(rng)
    origin = rng.uniform([-3.0, -3.0, -2.0], [33.0, 33.0, 14.0])  # sometimes outside or inside
    directions = ray_directions(24)
    got = ray_ranges(origin, directions, barriers, 20.0)
    want = np.array([march_along(origin, d, barriers, 20.0) for d in directions])
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_box_rays_inside_outside_parallel_and_at_a_corner():
    box = Box(np.array([10.0, 0.0, 0.0]), np.array([2.0, 2.0, 2.0]))
    east, up = np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]])
    assert ray_ranges(np.zeros(3), east, [box], 50.0)[0] == 9.0
    assert ray_ranges(np.array([10.0, 0.0, 0.5]), east, [box], 50.0)[0] == 0.0  # inside
    assert ray_ranges(np.array([0.0, 0.0, 1.5]), east, [box], 50.0)[0] == 50.0  # above, along
    assert ray_ranges(np.array([0.0, 0.0, 1.0]), east, [box], 50.0)[0] == 9.0  # on its top face
    corner = np.array([[1.0, 1.0, 1.0]]) / np.sqrt(3.0)  # straight at the nearest corner
    hit = ray_ranges(np.array([6.0, -4.0, -4.0]), corner, [box], 50.0)[0]
    assert hit == pytest.approx(3.0 * np.sqrt(3.0), abs=1e-12)
    prism = ConvexPolygon.box((10.0, 0.0), (2.0, 2.0))  # planar: no roof among 3-D rays
    assert ray_ranges(np.array([10.0, 0.0, 50.0]), up, [prism], 20.0)[0] == 0.0
    assert ray_ranges(np.array([0.0, 5.0, 0.0]), up, [prism], 20.0)[0] == 20.0

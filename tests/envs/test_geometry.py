"""Tests of ``fmpc_shield.envs.geometry`` against independent truth.

Distances are checked against densely sampled boundaries refined by a 1-D minimisation, ray
ranges against ray marching refined by bisection on ``h`` along the ray, polygons against point
membership of the half-planes, and each barrier capability against an unsupported type.
"""

from __future__ import annotations

import numpy as np
import pytest
from env_truth import ellipse_boundary, march, true_distance_to_ellipse
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.path import Path

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
    KeepOut,
    rotation,
)
from fmpc_shield.envs import (
    distance_to_ellipse,
    halfplane_polygon,
    position_slice,
    ray_distances,
    segment_distance,
    signed_clearance,
)
from fmpc_shield.envs.geometry import point_segment_distance
from fmpc_shield.errors import UnsupportedBarrierError

FAST = settings(max_examples=30, deadline=None)


# ------------------------------------------------------------------------------- distances


@FAST
@given(
    a=st.floats(1.0, 20.0),
    b=st.floats(1.0, 20.0),
    angle=st.floats(-np.pi, np.pi),
    u=st.floats(-1.6, 1.6),
    v=st.floats(-1.6, 1.6),
)
def test_distance_to_ellipse_matches_sampled_boundary(a, b, angle, u, v):
    center = np.array([3.0, -2.0])
    axes = np.array([a, b])
    point = center + rotation(angle) @ (axes * np.array([u, v]))
    got = float(distance_to_ellipse(point, center, axes, angle))
    assert got == pytest.approx(true_distance_to_ellipse(point, center, axes, angle), abs=1e-6)


def test_distance_to_ellipse_on_axes_and_centre():
    axes = np.array([5.0, 2.0])
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [7.0, 0.0], [0.0, 1.5], [0.0, -4.0], [-4.9, 0.0]])
    got = distance_to_ellipse(pts, np.zeros(2), axes)
    want = [true_distance_to_ellipse(p, np.zeros(2), axes, 0.0) for p in pts]
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert got[0] == pytest.approx(2.0)


@FAST
@given(st.lists(st.floats(-10.0, 10.0), min_size=8, max_size=8))
def test_segment_distance_matches_sampling(c):
    a0, a1, b0, b1 = np.array(c).reshape(4, 2)
    k = np.linspace(0.0, 1.0, 801)[:, None]
    pa = a0 + k * (a1 - a0)
    pb = b0 + k * (b1 - b0)
    sampled = np.min(np.linalg.norm(pa[:, None] - pb[None], axis=-1))
    got = float(segment_distance(a0, a1, b0, b1))
    spacing = (np.linalg.norm(a1 - a0) + np.linalg.norm(b1 - b0)) / 800
    assert got <= sampled + 1e-9
    assert got >= sampled - spacing - 1e-9


def _sampled_clearance(barrier, p):
    """Distance from ``p`` to a dense boundary sample, signed by ``h`` (safe side positive)."""
    if isinstance(barrier, Capsule):
        k = np.linspace(0.0, 1.0, 20001)[:, None]
        axis = barrier.start + k * (barrier.end - barrier.start)
        dist = float(np.min(np.linalg.norm(axis - p, axis=1))) - barrier.radius
        return dist
    axes = np.full(2, barrier.radius) if isinstance(barrier, Circle) else barrier.semi_axes
    angle = 0.0 if isinstance(barrier, Circle) else barrier.angle
    dist = true_distance_to_ellipse(p, barrier.center, axes, angle)
    return dist if float(barrier.h(p)) >= 0.0 else -dist


@FAST
@given(seed=st.integers(0, 10_000), kind=st.sampled_from(["circle", "ellipse", "capsule", "in"]))
def test_signed_clearance_matches_sampled_boundary(seed, kind):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-5.0, 5.0, 2)
    barrier = {
        "circle": lambda: Circle(c, rng.uniform(0.5, 6.0)),
        "ellipse": lambda: Ellipse(c, rng.uniform(0.5, 8.0, 2), rng.uniform(-np.pi, np.pi)),
        "capsule": lambda: Capsule(c, c + rng.uniform(-8.0, 8.0, 2), rng.uniform(0.5, 4.0)),
        "in": lambda: KeepInEllipse(c, rng.uniform(3.0, 12.0, 2), rng.uniform(-np.pi, np.pi)),
    }[kind]()
    for p in rng.uniform(-15.0, 15.0, (5, 2)):
        got = signed_clearance(barrier, p)
        assert type(got) is float
        assert got == pytest.approx(_sampled_clearance(barrier, p), abs=1e-6)


# ------------------------------------------------------------------------------------ rays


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


def _numpy_ray_distances(origin, angles, barriers, max_range):
    """The ray ranges as whole-array numpy expressions (the roots chosen by ``np.where``)."""
    from fmpc_shield.envs.geometry import ray_quadric

    quadrics = [ray_quadric(b) for b in barriers]
    d = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    best = np.full(angles.shape, max_range)
    for keep_in in (False, True):
        group = [q for q in quadrics if q.keep_in is keep_in]
        if not group:
            continue
        E = np.stack([q.E for q in group])
        w = origin - np.stack([q.center for q in group])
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
        assert got.tobytes() == _numpy_ray_distances(origin, angles, barriers, max_range).tobytes()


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


# --------------------------------------------------------------------- unsupported barriers


def _capabilities():
    from fmpc_shield.envs.rendering import barrier_patch

    return {
        "ray hits": lambda b: ray_distances(np.zeros(2), np.zeros(3), [b], 10.0),
        "signed clearance": lambda b: signed_clearance(b, np.zeros(2)),
        "drawing": lambda b: barrier_patch(b, facecolor="red"),
    }


_KEEP_OUT = KeepOut(lambda z: 1.0, lambda z: np.zeros(len(z)), lambda z: np.zeros((len(z),) * 2))


@pytest.mark.parametrize("capability", ["ray hits", "signed clearance", "drawing"])
@pytest.mark.parametrize(
    "barrier", [_KEEP_OUT, KeepInEllipsoid(np.eye(4), np.zeros(4))], ids=["KeepOut", "ellipsoid"]
)
def test_each_capability_rejects_an_unsupported_barrier(capability, barrier):
    with pytest.raises(UnsupportedBarrierError, match=type(barrier).__name__) as err:
        _capabilities()[capability](barrier)
    assert err.value.capability == capability and err.value.barrier_type is type(barrier)


def test_ray_hits_reject_a_capsule():
    cap = Capsule(np.zeros(2), np.ones(2), 1.0)
    with pytest.raises(UnsupportedBarrierError, match=r"ray hits.*Capsule"):
        ray_distances(np.zeros(2), np.zeros(3), [cap], 10.0)


# ------------------------------------------------------------------------------- polygons


@FAST
@given(seed=st.integers(0, 10_000), m=st.integers(1, 12))
def test_halfplane_polygon_matches_membership(seed, m):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, 2))
    b = rng.uniform(-2.0, 8.0, m)
    box = (-10.0, 10.0, -8.0, 9.0)
    poly = halfplane_polygon(A, b, box)
    pts = np.column_stack([rng.uniform(-10, 10, 4000), rng.uniform(-8, 9, 4000)])
    inside = np.all(pts @ A.T <= b, axis=1)
    if len(poly) == 0:
        assert inside.sum() <= 2  # empty (or a sliver no sample can resolve)
        return
    # vertices satisfy every row and the box
    assert np.all(poly @ A.T <= b + 1e-7)
    assert np.all((poly[:, 0] >= -10 - 1e-7) & (poly[:, 0] <= 10 + 1e-7))
    # the polygon's interior is the feasible set (except samples within 1e-6 of an edge)
    margin = np.min(np.abs(pts @ A.T - b) / np.linalg.norm(A, axis=1), axis=1)
    clear = margin > 1e-6
    contains = Path(poly).contains_points(pts)
    assert np.array_equal(contains[clear], inside[clear])


def test_polytope_slice_uses_the_current_velocity():
    # p_x + 0.5 v_x <= 50, -p_x <= -30, p_y <= 20 at v = (6, 0): 30 <= p_x <= 47, p_y <= 20
    A = np.array([[1.0, 0.0, 0.5, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    b = np.array([50.0, -30.0, 20.0])
    A_p, b_p = position_slice(A, b, [6.0, 0.0])
    poly = halfplane_polygon(A_p, b_p, (0.0, 100.0, -50.0, 50.0))
    assert poly[:, 0].max() == pytest.approx(47.0) and poly[:, 0].min() == pytest.approx(30.0)
    assert poly[:, 1].max() == pytest.approx(20.0) and poly[:, 1].min() == pytest.approx(-50.0)
    with pytest.raises(ValueError, match="velocity"):
        position_slice(A, b, [np.nan, 0.0])
    with pytest.raises(ValueError, match="box"):
        halfplane_polygon(A_p, b_p, (1.0, 0.0, 0.0, 1.0))


def test_ellipse_boundary_helper_lies_on_the_ellipse():
    e = Ellipse(np.array([1.0, 2.0]), np.array([4.0, 1.5]), 0.7)
    np.testing.assert_allclose(
        e.h(ellipse_boundary(e.center, e.semi_axes, e.angle, 50)), 0, atol=1e-12
    )


@FAST
@given(
    p=st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
    a=st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
    b=st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
)
def test_point_segment_distance_matches_a_sampled_segment(p, a, b):
    p, a, b = (np.array(v) for v in (p, a, b))
    samples = a + np.linspace(0.0, 1.0, 20001)[:, None] * (b - a)
    truth = np.linalg.norm(samples - p, axis=1).min()
    got = float(point_segment_distance(p, a, b))
    assert truth - 1e-3 <= got <= truth + 1e-12

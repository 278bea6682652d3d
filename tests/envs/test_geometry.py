"""Tests of ``fmpc_shield.envs.geometry`` against independent truth.

Distances are checked against densely sampled boundaries refined by a 1-D minimisation,
polygons against point membership of the half-planes, and each barrier capability (the ray
hits of ``fmpc_shield.envs.rays`` and the car's drawing too) against an unsupported type.
"""

from __future__ import annotations

import numpy as np
import pytest
from env_truth import ellipse_boundary, true_distance_to_ellipse
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.path import Path

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    ConvexPolygon,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
    KeepInPolygon,
    KeepOut,
    rotation,
)
from fmpc_shield.barriers.polygons import convex_hull
from fmpc_shield.envs import (
    distance_to_ellipse,
    halfplane_polygon,
    position_slice,
    ray_distances,
    segment_distance,
    signed_clearance,
)
from fmpc_shield.envs.geometry import point_segment_distance, polygon_distance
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


@FAST
@given(seed=st.integers(0, 10_000))
def test_polygon_distance_and_clearance_match_a_sampled_boundary_and_membership(seed):
    rng = np.random.default_rng(seed)
    V = convex_hull(rng.normal(size=(int(rng.integers(3, 9)), 2)) * rng.uniform(0.5, 5.0))
    if len(V) < 3:
        return
    edges = np.roll(V, -1, axis=0) - V
    t = np.linspace(0.0, 1.0, 4001)[:, None, None]
    boundary = (V[None] + t * edges[None]).reshape(-1, 2)  # every edge, densely
    spacing = float(np.hypot(*edges.T).max()) / 4000
    points = rng.normal(size=(30, 2)) * 6.0
    inside = Path(np.vstack([V, V[:1]])).contains_points(points)
    sampled = np.array([np.hypot(*(boundary - p).T).min() for p in points])
    got = polygon_distance(V, points)
    assert np.all(np.abs(got) <= sampled + 1e-12)  # never beyond a boundary point
    assert np.all(np.abs(got) >= sampled - 0.5 * spacing - 1e-12)
    clear = np.abs(got) > 1e-9
    assert np.array_equal((got < 0.0)[clear], inside[clear])  # negative exactly inside
    keep_out, keep_in = ConvexPolygon(V), KeepInPolygon(V)
    for p, d in zip(points, got, strict=True):
        assert signed_clearance(keep_out, p) == pytest.approx(d, abs=1e-12)
        assert signed_clearance(keep_in, p) == pytest.approx(-d, abs=1e-12)


# --------------------------------------------------------------------- unsupported barriers


def _capabilities():
    from fmpc_shield.envs.car.rendering import barrier_patch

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

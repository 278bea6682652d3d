"""Convex polygons (``ConvexPolygon``, ``KeepInPolygon``) and 3-D boxes (``Box``).

Independent truth: the signed distance from an enumeration written here (the least distance to
the edges as segments, the sign from half-planes computed here from the vertices), a QP on the
box's half-planes (quadprog) for the distance to a box, finite differences of ``h`` and its
gradient, and sampled translates of a shape against its sweep and its moving occupancies.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from qpsolvers import solve_qp

from fmpc_shield.barriers import (
    Box,
    ConvexPolygon,
    KeepInPolygon,
    KnownMotion,
    MovingBarrier,
    SpeedBoundedBarrier,
    rotation_zyx,
)
from fmpc_shield.barriers.fingerprint import barrier_key
from fmpc_shield.barriers.polygons import MIN_EDGE, convex_hull, regular_polygon
from fmpc_shield.errors import InvalidArgumentError

HYP = settings(max_examples=60, deadline=None)


@st.composite
def polygons(draw):
    """The hull of random points (3 to 12), or a rotated rectangle, or a regular polygon."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    c = rng.uniform(-20, 20, 2)
    kind = draw(st.sampled_from(["hull", "box", "regular"]))
    if kind == "box":
        return ConvexPolygon.box(c, rng.uniform(0.2, 8.0, 2), rng.uniform(-np.pi, np.pi))
    if kind == "regular":
        sides = int(rng.integers(3, 10))
        return ConvexPolygon(regular_polygon(c, rng.uniform(0.3, 6.0), sides, rng.uniform(-3, 3)))
    hull = convex_hull(c + rng.uniform(-6, 6, (int(rng.integers(3, 13)), 2)))
    assume(hull.shape[0] >= 3)
    try:
        return ConvexPolygon(hull)
    except InvalidArgumentError:
        assume(False)


def boxes(rng: np.random.Generator) -> Box:
    R = rotation_zyx(*rng.uniform(-np.pi, np.pi, 3))
    return Box(rng.uniform(-10, 10, 3), rng.uniform(0.2, 6.0, 3), R)


# ------------------------------------------------------------------ oracles


def signed_distance(V: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Signed distance from points ``p (k, 2)`` to the polygon with vertices ``V`` (either
    orientation): the least distance to its edges as segments, negative inside."""
    nxt = np.roll(V, -1, axis=0)
    e = nxt - V
    rel = p[:, None, :] - V[None]
    t = np.clip((rel * e).sum(-1) / (e * e).sum(-1), 0.0, 1.0)
    dist = np.linalg.norm(rel - t[..., None] * e, axis=-1).min(axis=1)
    # inside iff p is on the same side of every edge (the sign of the cross products)
    cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
    inside = np.all(cross > 0, axis=1) | np.all(cross < 0, axis=1)
    return np.where(inside, -dist, dist)


def box_distance(box: Box, p: np.ndarray) -> float:
    """Signed distance to ``box``: outside, the QP ``min |x - p|^2`` over its six half-planes;
    inside, minus the least depth below a face."""
    depth = box.offsets - box.normals @ p
    if np.all(depth > 0.0):
        return -float(depth.min())
    x = solve_qp(2.0 * np.eye(3), -2.0 * p, box.normals, box.offsets, solver="quadprog")
    return float(np.linalg.norm(x - p))


def finite_difference(f, z: np.ndarray, step: float = 1e-6) -> np.ndarray:
    """Central differences of ``f`` (scalar- or vector-valued) at ``z``."""
    cols = []
    for i in range(z.size):
        dz = np.zeros(z.size)
        dz[i] = step
        cols.append((np.asarray(f(z + dz)) - np.asarray(f(z - dz))) / (2.0 * step))
    return np.stack(cols, axis=-1)


# ------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    "vertices, match",
    [
        ([[0.0, 0.0], [4.0, 0.0], [1.0, 1.0], [0.0, 4.0]], "convex polygon"),  # non-convex
        ([[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]], "convex polygon"),  # a bow tie
        (regular_polygon((0.0, 0.0), 1.0, 5)[[0, 2, 4, 1, 3]], "convex polygon"),  # a pentagram
        ([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 1.0]], r"vertices\[1\] lies on the line"),
        ([[0.0, 0.0], [1.0, 0.0], [1.0, 1e-9], [0.0, 1.0]], r"edge 1 .*degenerate"),
        ([[0.0, 0.0], [1.0, 0.0]], r"shape \(m, 2\) with m >= 3"),
        ([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], r"shape \(m, 2\)"),
        ([0.0, 1.0, 2.0], r"shape \(m, 2\)"),
        ([[0.0, 0.0], [1.0, np.nan], [0.0, 1.0]], "finite"),
        ([[0.0, 0.0], [np.inf, 0.0], [0.0, 1.0]], "finite"),
    ],
)
@pytest.mark.parametrize("kind", [ConvexPolygon, KeepInPolygon])
def test_bad_outlines_are_refused_with_the_rule(kind, vertices, match):
    with pytest.raises(InvalidArgumentError, match=match) as err:
        kind(np.array(vertices))
    assert kind.__name__ in str(err.value)


def test_box_arguments_are_checked():
    with pytest.raises(InvalidArgumentError, match="Box: size"):
        Box(np.zeros(3), np.array([1.0, 0.0, 1.0]))
    with pytest.raises(InvalidArgumentError, match=r"Box: center must have shape \(3,\)"):
        Box(np.zeros(2), np.ones(3))
    with pytest.raises(InvalidArgumentError, match="rotation matrix"):
        Box(np.zeros(3), np.ones(3), np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(InvalidArgumentError, match="finite"):
        Box(np.array([0.0, np.nan, 0.0]), np.ones(3))
    with pytest.raises(InvalidArgumentError, match=r"ConvexPolygon.box: size must be >="):
        ConvexPolygon.box((0.0, 0.0), (1.0, 0.5 * MIN_EDGE))


@HYP
@given(polygons())
def test_clockwise_is_accepted_and_stored_counter_clockwise(poly):
    cw = ConvexPolygon(poly.vertices[::-1].copy())
    V = cw.vertices
    e, nxt = np.roll(V, -1, axis=0) - V, np.roll(np.roll(V, -1, axis=0) - V, -1, axis=0)
    assert np.all(e[:, 0] * nxt[:, 1] - e[:, 1] * nxt[:, 0] > 0.0)  # every turn to the left
    # the same set: the same signed distance everywhere
    pts = np.random.default_rng(0).uniform(-30, 30, (500, 2))
    np.testing.assert_allclose(cw.h(pts), poly.h(pts), atol=1e-12)
    # unit outward normals, every vertex on every edge's side
    np.testing.assert_allclose(np.linalg.norm(cw.normals, axis=1), 1.0, atol=1e-15)
    assert np.all(V @ cw.normals.T - cw.offsets <= 1e-9)
    assert np.all(cw.normals @ cw.center < cw.offsets)
    assert not cw.vertices.flags.writeable


# ------------------------------------------------------------------ h, grad, hess


@HYP
@given(polygons(), st.integers(0, 2**32 - 1))
def test_h_is_the_signed_distance(poly, seed):
    rng = np.random.default_rng(seed)
    p = poly.center + rng.uniform(-1.5, 1.5, (400, 2)) * (poly.bounding_radius + 1.0)
    np.testing.assert_allclose(poly.h(p), signed_distance(poly.vertices, p), atol=1e-10)
    z = np.concatenate([p, rng.normal(size=(400, 2))], axis=1)  # reads the position only
    np.testing.assert_allclose(poly.h(z), poly.h(p), atol=0.0)
    assert poly.h(z[:3].reshape(3, 1, 4)).shape == (3, 1)
    np.testing.assert_allclose(poly.h(poly.vertices), 0.0, atol=1e-12)
    arena = KeepInPolygon(poly.vertices)  # inside: the distance to the boundary, else < 0
    inside = signed_distance(poly.vertices, p) < 0.0
    np.testing.assert_allclose(arena.h(p[inside]), -signed_distance(poly.vertices, p[inside]),
                               atol=1e-10)  # fmt: skip
    assert np.all(arena.h(p[~inside]) <= 1e-12)


def _off_ridges(poly: ConvexPolygon, p: np.ndarray, margin: float = 1e-3) -> np.ndarray:
    """Points where ``h`` is twice differentiable: off the boundary, and inside, off the ridges
    where two edges are equally deep; outside, off the lines where an edge's region meets a
    vertex's (``h`` is C1 there, its Hessian jumps)."""
    ex = p @ poly.normals.T - poly.offsets
    top = np.sort(ex, axis=1)
    V, e = poly.vertices, np.roll(poly.vertices, -1, axis=0) - poly.vertices
    t = ((p[:, None, :] - V[None]) * e).sum(-1) / (e * e).sum(-1)
    near_end = np.any((np.abs(t) < margin) | (np.abs(t - 1.0) < margin), axis=1)
    inner = (top[:, -1] < -margin) & (top[:, -1] - top[:, -2] > margin)
    outer = (top[:, -1] > margin) & ~near_end
    return inner | outer


@HYP
@given(polygons(), st.integers(0, 2**32 - 1))
def test_gradient_and_hessian_match_finite_differences(poly, seed):
    rng = np.random.default_rng(seed)
    p = poly.center + rng.uniform(-1.5, 1.5, (60, 2)) * (poly.bounding_radius + 1.0)
    p = p[_off_ridges(poly, p)]
    assume(len(p) > 5)
    for pi in p:
        z = np.concatenate([pi, rng.normal(size=2)])
        g = poly.grad(z)
        np.testing.assert_allclose(g, finite_difference(poly.h, z), atol=1e-6)
        np.testing.assert_allclose(poly.hess(z), finite_difference(poly.grad, z), atol=2e-4)
        assert g.shape == (4,) and poly.hess(z).shape == (4, 4)
        if float(poly.h(z)) > 0.0:
            assert abs(np.linalg.norm(g) - 1.0) < 1e-12  # a distance: unit gradient outside
    arena = KeepInPolygon(poly.vertices)
    for pi in p:
        z = np.concatenate([pi, rng.normal(size=2)])
        np.testing.assert_allclose(arena.grad(z), finite_difference(arena.h, z), atol=1e-6)
        np.testing.assert_array_equal(arena.hess(z), 0.0)


def test_batched_gradients_and_hessians_are_the_pointwise_ones():
    poly = ConvexPolygon(regular_polygon((1.0, 2.0), 3.0, 6, 0.2))
    z = np.random.default_rng(1).uniform(-8, 8, (5, 7, 4))
    g, H = poly.grad(z), poly.hess(z)
    assert g.shape == (5, 7, 4) and H.shape == (5, 7, 4, 4)
    for idx in np.ndindex(5, 7):
        np.testing.assert_array_equal(g[idx], poly.grad(z[idx]))
        np.testing.assert_array_equal(H[idx], poly.hess(z[idx]))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_box_h_grad_hess(seed):
    rng = np.random.default_rng(seed)
    box = boxes(rng)
    p = box.center + rng.uniform(-1.5, 1.5, (40, 3)) * (box.bounding_radius + 0.5)
    for pi in p:
        assert float(box.h(pi)) == pytest.approx(box_distance(box, pi), abs=1e-7)
    np.testing.assert_allclose(box.h(box.vertices), 0.0, atol=1e-12)
    q = (p - box.center) @ box.rotation
    ex = np.abs(q) - box.half
    top = np.sort(ex, axis=1)
    smooth = (np.abs(ex).min(axis=1) > 1e-3) & ((top[:, -1] > 0) | (top[:, -1] - top[:, -2] > 1e-3))
    for pi in p[smooth]:
        z = np.concatenate([pi, rng.normal(size=3)])
        np.testing.assert_allclose(box.grad(z), finite_difference(box.h, z), atol=1e-6)
        np.testing.assert_allclose(box.hess(z), finite_difference(box.grad, z), atol=2e-4)
    moved = box.translated([1.0, -2.0, 0.5])
    np.testing.assert_allclose(moved.h(p + [1.0, -2.0, 0.5]), box.h(p), atol=1e-12)
    np.testing.assert_allclose(moved.vertices, box.vertices + [1.0, -2.0, 0.5], atol=1e-12)


@HYP
@given(polygons(), st.tuples(st.floats(-9, 9), st.floats(-9, 9)).map(np.array))
def test_translated_polygon_is_the_polygon_moved(poly, off):
    moved = poly.translated(off)
    pts = np.random.default_rng(2).uniform(-30, 30, (300, 2))
    np.testing.assert_allclose(moved.h(pts + off), poly.h(pts), atol=1e-9)
    np.testing.assert_allclose(moved.center, poly.center + off, atol=1e-9)
    assert moved.bounding_radius == pytest.approx(poly.bounding_radius, rel=1e-9)
    reach = np.linalg.norm(poly.vertices - poly.center, axis=1)
    assert np.all(reach <= poly.bounding_radius * (1.0 + 1e-15))  # to rounding
    assert reach.max() == pytest.approx(poly.bounding_radius, rel=1e-15)


# ------------------------------------------------------------------ sweeps and motion


@HYP
@given(
    polygons(),
    st.tuples(st.floats(-5, 5), st.floats(-5, 5)).map(np.array),
    st.tuples(st.floats(-15, 15), st.floats(-15, 15)).map(np.array),
)
def test_sweep_is_the_hull_of_the_translates(poly, a, b):
    swept = poly.sweep(a, b)
    assert isinstance(swept, ConvexPolygon)
    rng = np.random.default_rng(3)
    for t in np.concatenate([[0.0, 1.0], rng.uniform(0.0, 1.0, 20)]):
        moved = poly.vertices + a + t * (b - a)
        assert np.all(swept.h(moved) <= 1e-9)  # every translate lies in the sweep
    if np.hypot(*(b - a)) >= MIN_EDGE:  # the Minkowski sum: its corners are translated corners
        ends = np.vstack([poly.vertices + a, poly.vertices + b])
        gap = np.linalg.norm(swept.vertices[:, None, :] - ends[None], axis=-1).min(axis=1)
        np.testing.assert_allclose(gap, 0.0, atol=1e-12)


def test_a_tiny_sweep_still_holds_the_translates():
    poly = ConvexPolygon.box((3.0, 1.0), (2.0, 1.0), 0.4)
    a, b = np.array([0.5, 0.5]), np.array([0.5, 0.5 + 0.3 * MIN_EDGE])
    swept = poly.sweep(a, b)
    for t in np.linspace(0.0, 1.0, 7):
        assert np.all(swept.h(poly.vertices + a + t * (b - a)) <= 1e-15)


def test_moving_and_timed_polygons_hold_the_polygon_where_it_is():
    base = ConvexPolygon(regular_polygon((10.0, 0.0), 2.0, 5, 0.3))
    mover = MovingBarrier(base, end=base.center + [6.0, 8.0], period=7.0, phase=0.4)
    envelope = mover.envelope()
    assert isinstance(envelope, ConvexPolygon)
    times = np.linspace(0.0, 14.0, 57)
    for t in times:
        at = mover.at(t)
        assert isinstance(at, ConvexPolygon)
        np.testing.assert_allclose(at.center, mover.center_at(t), atol=1e-9)
        assert np.all(envelope.h(at.vertices) <= 1e-9)
    now = 2.3
    known = KnownMotion(mover, now=now)
    for t0, t1 in ((0.0, 0.5), (0.4, 2.0), (1.0, 9.0), (0.0, math.inf)):
        occ = known.occupancy(t0, t1)
        assert isinstance(occ, ConvexPolygon)
        for t in np.linspace(t0, min(t1, 20.0), 25):
            assert np.all(occ.h(mover.at(now + t).vertices) <= 1e-9), (t0, t1, t)
    start, end = np.array([0.0, -5.0]), np.array([0.0, 15.0])
    here = base.translated(start + 0.25 * (end - start) - base.center)
    bounded = SpeedBoundedBarrier(here, start, end, max_speed=1.5)
    for t0, t1 in ((0.0, 1.0), (0.5, 3.0), (2.0, 20.0)):
        occ = bounded.occupancy(t0, t1)
        assert isinstance(occ, ConvexPolygon)
        # any position its centre can reach by t1 on the segment, at that speed
        for s in np.linspace(-1.5 * t1, 1.5 * t1, 21):
            f = min(max(0.25 + s / 20.0, 0.0), 1.0)
            shape = here.translated(start + f * (end - start) - here.center)
            assert np.all(occ.h(shape.vertices) <= 1e-9)
    assert isinstance(bounded.envelope(), ConvexPolygon)


def test_moving_and_timed_boxes_are_held_by_capsules():
    base = Box(np.array([5.0, 0.0, 3.0]), np.array([2.0, 1.0, 3.0]), rotation_zyx(0.5))
    mover = MovingBarrier(base, end=base.center + [4.0, 0.0, 1.0], period=5.0)
    envelope = mover.envelope()
    for t in np.linspace(0.0, 10.0, 41):
        assert np.all(envelope.h(mover.at(t).vertices) <= 1e-9)
    occ = KnownMotion(mover, now=1.0).occupancy(0.0, 1.0)
    for t in np.linspace(0.0, 1.0, 11):
        assert np.all(occ.h(mover.at(1.0 + t).vertices) <= 1e-9)


# ------------------------------------------------------------------ fingerprints


def test_fingerprints_follow_the_vertices():
    V = regular_polygon((1.0, 2.0), 3.0, 6)
    key = barrier_key(ConvexPolygon(V))
    assert key is not None and key == barrier_key(ConvexPolygon(V.copy()))
    assert key != barrier_key(ConvexPolygon(V + [0.0, 1e-12]))
    assert key != barrier_key(KeepInPolygon(V))  # the type is part of the key
    assert barrier_key(KeepInPolygon(V)) == barrier_key(KeepInPolygon(V.copy()))
    box = Box(np.array([1.0, 2.0, 3.0]), np.array([1.0, 1.0, 2.0]))
    assert barrier_key(box) == barrier_key(
        Box(np.array([1.0, 2.0, 3.0]), np.array([1.0, 1.0, 2.0]))
    )
    assert barrier_key(box) != barrier_key(box.translated([0.0, 0.0, 1e-12]))
    assert barrier_key(box) != barrier_key(Box(box.center, box.size, rotation_zyx(1e-9)))

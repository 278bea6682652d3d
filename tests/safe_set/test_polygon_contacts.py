"""Keep-out contacts of convex polygons (2-D) and boxes (3-D) and their rows (paper eq. 9).

Truth used here is independent of the code under test: the KKT conditions of the contact
(on the boundary, stationary with a unit element of the region's normal cone, checked through
the region's vertices), a second solver on the same problem written on the region's
half-planes (quadprog's active-set QP through qpsolvers, on the whole flat state, no Schur
complement), the row against every vertex of the region, and sampled points of the final
safe-set polytope against every barrier's own ``h``.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, event, given, settings
from hypothesis import strategies as st
from oracles import random_spd
from qpsolvers import solve_qp

from fmpc_shield.barriers import (
    Box,
    Circle,
    ConvexPolygon,
    KeepInBox,
    KeepInPolygon,
    Sphere,
    rotation,
    rotation_zyx,
)
from fmpc_shield.barriers.polygons import convex_hull
from fmpc_shield.errors import InvalidArgumentError, NoSafeSetError
from fmpc_shield.safe_set import contacts, keep_in
from fmpc_shield.safe_set.approximation import approximate_safe_set, contact_points, stretch_matrix
from fmpc_shield.safe_set.positions import check_flat_dims, position_dim

HYP = settings(max_examples=120, deadline=None)


# --------------------------------------------------------------------------------------------
# shapes and scenes
# --------------------------------------------------------------------------------------------


def random_polygon(rng: np.random.Generator, center, radius: float) -> ConvexPolygon | None:
    """The hull of random points in the disc (``center``, ``radius``), or a rotated rectangle
    inside it; None when the hull is degenerate (refused by ``ConvexPolygon``)."""
    if rng.integers(2):
        size = rng.uniform(0.1, 1.0, 2) * radius * np.sqrt(2.0)
        return ConvexPolygon.box(center, size, rng.uniform(-np.pi, np.pi))
    k = int(rng.integers(3, 12))
    r = radius * np.sqrt(rng.uniform(0.0, 1.0, k))
    ang = rng.uniform(-np.pi, np.pi, k)
    pts = np.asarray(center) + np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)
    hull = convex_hull(pts)
    if hull.shape[0] < 3:
        return None
    try:
        return ConvexPolygon(hull)
    except InvalidArgumentError:  # a nearly collinear or too short edge
        return None


def random_box(rng: np.random.Generator, center) -> Box:
    """A box of random sides (0.2 to 6 m) and random orientation at ``center``."""
    R = rotation_zyx(*rng.uniform(-np.pi, np.pi, 3))
    return Box(np.asarray(center, float), rng.uniform(0.2, 6.0, 3), R)


def metric(rng: np.random.Generator, d: np.ndarray, beta: float | None, m: int) -> np.ndarray:
    """A random coupled SPD metric (``beta`` None) or the filter's stretch."""
    return random_spd(rng, d.size) if beta is None else stretch_matrix(d, beta, m)


@st.composite
def polygon_scene(draw):
    """A car flat state ``d``, a metric and a convex polygon with ``d`` outside it."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    d = np.concatenate([rng.uniform(-10, 10, 2), rng.uniform(-8, 8, 2)])
    Q = metric(rng, d, draw(st.one_of(st.none(), st.floats(0.5, 6.0))), 2)
    radius = draw(st.floats(0.3, 10.0))
    gap = draw(st.floats(0.01, 20.0))
    direction = rotation(draw(st.floats(-np.pi, np.pi))) @ np.array([1.0, 0.0])
    bar = random_polygon(rng, d[:2] + (radius + gap) * direction, radius)
    assume(bar is not None and float(bar.h(d)) > 1e-6)
    return d, Q, bar


@st.composite
def box_scene(draw):
    """A quadrotor flat state ``d`` (9-D), a metric and a rotated box with ``d`` outside it."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    d = np.concatenate([rng.uniform(-10, 10, 3), rng.uniform(-5, 5, 3), rng.uniform(-3, 3, 3)])
    Q = metric(rng, d, draw(st.one_of(st.none(), st.floats(0.5, 6.0))), 3)
    u = rng.normal(size=3)
    bar = random_box(rng, d[:3] + draw(st.floats(0.05, 25.0)) * u / np.linalg.norm(u))
    assume(float(bar.h(d)) > 1e-6)
    return d, Q, bar


def qp_contact(d: np.ndarray, Q: np.ndarray, normals: np.ndarray, offsets: np.ndarray):
    """``min (z - d)^T Q (z - d)`` s.t. ``normals z[:dp] <= offsets`` over the whole state, by
    quadprog's active-set method (exact to rounding)."""
    n, dp = d.size, normals.shape[1]
    G = np.zeros((normals.shape[0], n))
    G[:, :dp] = normals
    z = solve_qp(2.0 * Q, -2.0 * Q @ d, G, offsets, solver="quadprog")
    assert z is not None
    return z


def check_contact(d, Q, bar, vertices, normals, offsets):
    """KKT, the second solver and the row, for one region (module docstring)."""
    dp = vertices.shape[1]
    z_star, lam = contact_points(d, Q, [bar])
    z_star, lam = z_star[0], float(lam[0])
    scale = max(1.0, float(np.abs(d).max()))
    # on the boundary
    assert abs(float(bar.h(z_star))) <= 1e-9 * scale
    # stationarity: 2 Q (z* - d) = -lam [u, 0] with u a unit element of the normal cone at p*
    pull = 2.0 * Q @ (z_star - d)
    np.testing.assert_allclose(pull[dp:], 0.0, atol=1e-9 * max(1.0, lam))
    assert lam > 0.0
    np.testing.assert_allclose(np.linalg.norm(pull), lam, rtol=1e-9)
    u = -pull[:dp] / lam
    # u . (v - p*) <= 0 for every vertex v: the region lies behind the plane through p*
    assert np.all((vertices - z_star[:dp]) @ u <= 1e-9 * scale)
    # the second solver: the same minimiser, and no better value
    ref = qp_contact(d, Q, normals, offsets)
    ours, theirs = (z_star - d) @ Q @ (z_star - d), (ref - d) @ Q @ (ref - d)
    assert ours <= theirs * (1.0 + 1e-9) + 1e-12
    np.testing.assert_allclose(z_star, ref, atol=1e-6 * max(1.0, np.sqrt(ours)))
    # the row (eq. 9): unit, a^T d < b, every vertex on its unsafe side, zero off the position
    c = contacts.keep_out_contacts(d, Q, [bar], [0], "d")
    a, b = c.A[0], float(c.b[0])
    assert not c.fallback[0]
    np.testing.assert_allclose(np.linalg.norm(a), 1.0, atol=1e-12)
    np.testing.assert_array_equal(a[dp:], 0.0)
    np.testing.assert_allclose(a, pull / np.linalg.norm(pull), atol=1e-9)
    assert float(a @ d) < b
    assert np.all(vertices @ a[:dp] >= b - 1e-9 * scale)
    assert abs(float(a @ z_star) - b) <= 1e-9 * scale
    np.testing.assert_allclose(c.z_star[0], z_star, atol=1e-12 * scale)  # Q symmetrised there
    return z_star


@HYP
@given(polygon_scene())
def test_polygon_contacts_satisfy_kkt_and_match_a_second_solver(scene):
    d, Q, bar = scene
    z_star = check_contact(d, Q, bar, bar.vertices, bar.normals, bar.offsets)
    at_vertex = np.min(np.linalg.norm(bar.vertices - z_star[:2], axis=1)) < 1e-9
    event("vertex" if at_vertex else "edge")


@HYP
@given(box_scene())
def test_box_contacts_satisfy_kkt_and_match_a_second_solver(scene):
    d, Q, bar = scene
    z_star = check_contact(d, Q, bar, bar.vertices, bar.normals, bar.offsets)
    q = bar.rotation.T @ (z_star[:3] - bar.center)
    event(f"{int(np.sum(np.abs(np.abs(q) - bar.half) < 1e-9))} active faces")


# --------------------------------------------------------------------------------------------
# the safe-set polytope of a scene
# --------------------------------------------------------------------------------------------


def sample_polytope(rng, A, b, lower, upper, z, count):
    """Points of ``{A z <= b}`` by rejection from the box ``[lower, upper]`` of positions, with
    the rest of the state random (the rows read the position only)."""
    p = rng.uniform(lower, upper, size=(count, len(lower)))
    rest = rng.normal(scale=5.0, size=(count, z.size - len(lower)))
    pts = np.concatenate([p, rest], axis=1)
    return pts[np.all(pts @ A.T <= b, axis=1)]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.5, 6.0))
def test_sampled_points_of_a_polygon_scenes_polytope_are_safe(seed, beta):
    rng = np.random.default_rng(seed)
    arena = KeepInPolygon(convex_hull(rng.uniform(-30.0, 30.0, (12, 2)) * [1.0, 0.7]))
    z = np.concatenate([arena.center + rng.uniform(-3, 3, 2), rng.uniform(-10, 10, 2)])
    assume(float(arena.h(z)) > 0.5)
    bars: list = [arena]
    for _ in range(8):
        c = z[:2] + rng.uniform(-25, 25, 2)
        bar = random_polygon(rng, c, rng.uniform(0.5, 6.0)) if rng.integers(4) else Circle(c, 2.0)
        if bar is not None and float(bar.h(z)) > 1e-3:
            bars.append(bar)
    poly = approximate_safe_set(z, bars, beta)
    assert not poly.fallback.any()
    assert np.all(poly.h(z) > -1e-12)  # the state itself (keep-in edges are exact)
    lo, hi = arena.vertices.min(axis=0), arena.vertices.max(axis=0)
    pts = sample_polytope(rng, poly.A, poly.b, lo, hi, z, 40_000)
    assert len(pts) > 100
    for bar in bars:
        assert np.all(bar.h(pts) >= -1e-9)
    # the keep-in rows are the arena's edges, exactly
    rows = poly.source == 0
    np.testing.assert_array_equal(poly.A[rows, :2], arena.normals)
    np.testing.assert_array_equal(poly.b[rows], arena.offsets)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.5, 6.0))
def test_sampled_points_of_a_box_scenes_polytope_are_safe(seed, beta):
    rng = np.random.default_rng(seed)
    arena = KeepInBox([0.0, 0.0, 0.0], [30.0, 30.0, 12.0])
    z = np.concatenate([rng.uniform([8, 8, 4], [22, 22, 8]), rng.uniform(-4, 4, 3), np.zeros(3)])
    bars: list = [arena]
    for _ in range(6):
        c = z[:3] + rng.uniform(-12, 12, 3)
        bar = random_box(rng, c) if rng.integers(3) else Sphere(c, 1.5)
        if float(bar.h(z)) > 1e-3:
            bars.append(bar)
    bars.append(ConvexPolygon.box(z[:2] + [7.0, 0.0], (2.0, 3.0), 0.5))  # a vertical prism
    poly = approximate_safe_set(z, bars, beta, output_dim=3)
    assert not poly.fallback.any()
    assert np.all(poly.h(z) > 0.0)
    pts = sample_polytope(rng, poly.A, poly.b, [0.0] * 3, [30.0, 30.0, 12.0], z, 40_000)
    assert len(pts) > 100
    for bar in bars:
        assert np.all(bar.h(pts) >= -1e-9)


# --------------------------------------------------------------------------------------------
# batches, the boundary, the inside, the kinds
# --------------------------------------------------------------------------------------------


def test_a_mixed_batch_keeps_the_order_and_equals_one_by_one():
    d = np.array([0.0, 0.0, 6.0, 1.0])
    Q = stretch_matrix(d, 3.0)
    bars = [
        ConvexPolygon.box((20.0, 5.0), (4.0, 2.0), 0.3),
        Circle((-10.0, 5.0), 2.0),
        ConvexPolygon([[5.0, -5.0], [8.0, -4.0], [6.0, -2.0]]),
        ConvexPolygon.box((0.0, 12.0), (30.0, 1.0)),
    ]
    z_star, lam = contact_points(d, Q, bars)
    for i, bar in enumerate(bars):
        zi, li = contact_points(d, Q, [bar])
        np.testing.assert_array_equal(zi[0], z_star[i])
        assert li[0] == lam[i]
        assert abs(float(bar.h(z_star[i]))) < 1e-9
    poly = approximate_safe_set(d, bars, 3.0)
    np.testing.assert_array_equal(poly.source, np.arange(4))


def test_a_state_on_an_edge_or_a_corner_gets_the_tangent_row():
    bar = ConvexPolygon.box((5.0, 0.0), (2.0, 2.0))  # x in [4, 6], y in [-1, 1]
    Q = random_spd(np.random.default_rng(0), 4)
    for d, a in (([4.0, 0.3, 2.0, 1.0], [1.0, 0.0]), ([5.0, 1.0, 0.0, 0.0], [0.0, -1.0])):
        d = np.array(d)
        c = contacts.keep_out_contacts(d, Q, [bar], [0], "d")
        np.testing.assert_array_equal(c.z_star[0], d)
        assert c.lam[0] == 0.0 and not c.fallback[0]
        np.testing.assert_allclose(c.A[0, :2], a)
        assert abs(c.b[0] - c.A[0] @ d) < 1e-12
        assert np.all(bar.vertices @ c.A[0, :2] >= c.b[0] - 1e-12)
    d = np.array([6.0, 1.0, 0.0, 0.0])  # a corner: the row is one of its edges' lines
    c = contacts.keep_out_contacts(d, Q, [bar], [0], "d")
    assert np.all(bar.vertices @ c.A[0, :2] >= c.b[0] - 1e-12)
    box = Box(np.array([0.0, 0.0, 0.0]), np.array([2.0, 2.0, 2.0]))
    d = np.array([1.0, 0.2, -0.3, 1.0, 0.0, 0.0])
    c = contacts.keep_out_contacts(d, np.eye(6), [box], [0], "d")
    np.testing.assert_allclose(c.A[0], [-1.0, 0, 0, 0, 0, 0])
    assert c.lam[0] == 0.0 and abs(c.b[0] - c.A[0] @ d) < 1e-12


def test_a_state_inside_a_polygon_or_a_box_has_no_safe_set():
    d = np.array([0.0, 0.0, 1.0, 0.0])
    Q = np.eye(4)
    outside = ConvexPolygon.box((9.0, 0.0), (1.0, 1.0))
    inside = ConvexPolygon([[-1.0, -1.0], [2.0, -1.0], [0.0, 2.0]])
    depth = f"{float(inside.h(d)):.6g}"  # the depth of the nearest edge, -2 / sqrt(10)
    assert depth == f"{-2.0 / np.sqrt(10.0):.6g}"
    with pytest.raises(NoSafeSetError, match=rf"inside keep-out barrier 1 \(h = {depth} < 0\)"):
        contact_points(d, Q, [outside, inside])
    with pytest.raises(NoSafeSetError, match="inside keep-out barrier 2"):
        approximate_safe_set(d, [Circle((9.0, 9.0), 1.0), outside, inside])
    d3 = np.zeros(9)
    box = Box(np.array([0.5, 0.0, 0.0]), np.array([2.0, 2.0, 2.0]), rotation_zyx(0.3))
    with pytest.raises(NoSafeSetError, match="inside keep-out barrier 0"):
        contact_points(d3, np.eye(9), [box])
    with pytest.raises(NoSafeSetError, match="outside keep-in barrier 0"):
        approximate_safe_set(d, [KeepInPolygon.box((9.0, 0.0), (4.0, 4.0))])


def test_the_position_dimension_of_the_new_kinds():
    poly = ConvexPolygon.box((9.0, 0.0), (1.0, 1.0))
    arena = KeepInPolygon.box((0.0, 0.0), (50.0, 50.0))
    box = Box(np.array([9.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0]))
    assert (position_dim(poly), position_dim(arena), position_dim(box)) == (2, 2, 3)
    check_flat_dims([poly, arena, box], 9, "z", 3)  # planar kinds in 3-D: vertical prisms
    with pytest.raises(ValueError, match=r"barriers\[1\] \(Box\).*output dimension \(2\)"):
        check_flat_dims([poly, box], 4, "z", 2)
    with pytest.raises(ValueError, match="output dimension"):
        approximate_safe_set(np.array([0.0, 0.0, 5.0, 0.0]), [box], output_dim=2)


def test_keep_in_polygon_facets_are_its_edges_and_memoised_by_contents():
    V = np.array([[0.0, 0.0], [10.0, -2.0], [14.0, 6.0], [3.0, 9.0]])
    arena = KeepInPolygon(V)
    A, b = keep_in.keep_in_facets(arena, 6, None)
    assert A.shape == (4, 6)
    np.testing.assert_array_equal(A[:, :2], arena.normals)
    np.testing.assert_array_equal(A[:, 2:], 0.0)
    np.testing.assert_array_equal(b, arena.offsets)
    # every vertex on every row, the centroid strictly inside
    assert np.all(V @ A[:, :2].T - b <= 1e-12)
    assert np.all(A[:, :2] @ arena.center < b)
    rows = keep_in.keep_in_rows(arena, 6, None)
    assert not rows[0].flags.writeable
    same = keep_in.keep_in_rows(KeepInPolygon(V.copy()), 6, None)  # equal contents: the memo
    assert same[0] is rows[0]
    moved = keep_in.keep_in_rows(KeepInPolygon(V + [0.0, 1e-9]), 6, None)
    assert moved[0] is not rows[0] and not np.array_equal(moved[1], rows[1])


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(-14.0, -3.0), st.booleans())
def test_rows_next_to_the_boundary_stay_supporting(seed, log_gap, box):
    """A state within rounding of the region (1e-14 to 1e-3 m off a boundary point, in its
    normal cone): the row still supports the region and leaves the state on its safe side."""
    rng = np.random.default_rng(seed)
    Q = random_spd(rng, 9 if box else 4)
    if box:
        bar = random_box(rng, rng.uniform(-10, 10, 3))
        q = rng.uniform(-1.0, 1.0, 3) * bar.half
        axes = rng.permutation(3)[: rng.integers(1, 4)]
        signs = rng.choice([-1.0, 1.0], 3)
        q[axes] = signs[axes] * bar.half[axes]  # on a face, an edge or a corner
        w = np.zeros(3)
        w[axes] = signs[axes] * rng.uniform(0.1, 1.0, axes.size)  # in its normal cone
        p, out = bar.center + bar.rotation @ q, bar.rotation @ w
    else:
        bar = None
        while bar is None:
            bar = random_polygon(rng, rng.uniform(-10, 10, 2), rng.uniform(0.5, 8.0))
        i = int(rng.integers(bar.offsets.size))
        t = rng.choice([0.0, rng.uniform()])  # a vertex or a point of edge i
        p = bar.vertices[i] + t * (bar.vertices[(i + 1) % bar.offsets.size] - bar.vertices[i])
        prev = bar.normals[i - 1] if t == 0.0 else bar.normals[i]
        s = rng.uniform()
        out = s * prev + (1.0 - s) * bar.normals[i]
    dp = p.size
    d = np.concatenate(
        [p + 10.0**log_gap * out / np.linalg.norm(out), rng.normal(size=Q.shape[0] - dp)]
    )
    assume(float(bar.h(d)) >= 0.0)
    c = contacts.keep_out_contacts(d, Q, [bar], [0], "d")
    a, b = c.A[0], float(c.b[0])
    scale = max(1.0, float(np.abs(d).max()))
    np.testing.assert_allclose(np.linalg.norm(a), 1.0, atol=1e-12)
    np.testing.assert_array_equal(a[dp:], 0.0)
    assert np.all(bar.vertices @ a[:dp] >= b - 1e-12 * scale)
    assert b - float(a @ d) >= -1e-12 * scale
    assert abs(float(bar.h(c.z_star[0]))) <= 1e-9 * scale

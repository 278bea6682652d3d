"""Convex safe-set approximation (paper Section III, eq. 9, 10; math.md section 5).

Truth used here is independent of the code under test: KKT conditions, scipy's SLSQP on the
same contact problem, dense boundary sampling, Monte Carlo sampling of the polytope against
the original barriers, analytic eigen-structure, and scipy's half-space intersection.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize
from scipy.spatial import ConvexHull, HalfspaceIntersection

from fmpc_shield import safe_set as ss
from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
    KeepOut,
    MovingBarrier,
    rotation,
)
from fmpc_shield.safe_set import (
    DEFAULT_HULL_POINTS,
    Polytope,
    approximate_safe_set,
    contact_points,
    stretch_matrix,
    unit_sphere_hull,
)

ARENA = KeepInEllipse((40.0, 0.0), (60.0, 45.0))


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _ball_keep_out(center, radius):
    """A keep-out 4-D ball in the full flat state (depends on the velocity too)."""
    c = np.asarray(center, float)
    return KeepOut(
        lambda z: float((z - c) @ (z - c) - radius**2),
        lambda z: 2.0 * (z - c),
        lambda z: 2.0 * np.eye(c.size),
        name="ball",
    )


def _superellipse(center, a, b):
    """Planar keep-out ((x - cx)/a)^4 + ((y - cy)/b)^4 <= 1: convex, not quadratic."""
    c = np.asarray(center, float)

    def h(z):
        u = (z[:2] - c) / [a, b]
        return float(np.sum(u**4) - 1.0)

    def grad(z):
        out = np.zeros(z.size)
        out[:2] = 4.0 * ((z[:2] - c) / [a, b]) ** 3 / [a, b]
        return out

    def hess(z):
        out = np.zeros((z.size, z.size))
        out[:2, :2] = np.diag(12.0 * ((z[:2] - c) / [a, b]) ** 2 / np.array([a, b]) ** 2)
        return out

    return KeepOut(h, grad, hess, name="superellipse")


def _random_spd(rng, n, cond=20.0):
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return V @ np.diag(np.geomspace(1.0, cond, n)) @ V.T


def _scipy_contact(bar, d, Q, starts):
    """Best SLSQP solution of eq. 9 over several starts (independent solver)."""
    best = None
    for x0 in starts:
        res = minimize(
            lambda x: (x - d) @ Q @ (x - d),
            x0,
            jac=lambda x: 2.0 * Q @ (x - d),
            constraints=[
                {"type": "eq", "fun": lambda x: float(bar.h(x)), "jac": lambda x: bar.grad(x)}
            ],
            method="SLSQP",
            options={"ftol": 1e-13, "maxiter": 500},
        )
        if abs(float(bar.h(res.x))) < 1e-6 and (best is None or res.fun < best.fun):
            best = res
    assert best is not None
    return best


def _obstacle_points(bar, rng, count=3000):
    """Points (positions) inside or on a planar keep-out barrier, by rejection sampling."""
    if isinstance(bar, Circle):
        c, r = bar.center, bar.radius
    elif isinstance(bar, Ellipse):
        c, r = bar.center, float(np.max(bar.semi_axes))
    else:  # Capsule
        c, r = 0.5 * (bar.start + bar.end), 0.5 * np.linalg.norm(bar.end - bar.start) + bar.radius
    p = c + rng.uniform(-r, r, size=(count, 2))
    z = np.concatenate([p, rng.normal(scale=10.0, size=(count, 2))], axis=1)
    return z[bar.h(z) <= 0.0]


def _extent(poly, d, direction):
    """Largest t with d + t direction in the polytope."""
    ad = poly.A @ direction
    m = ad > 1e-12
    return float(np.min((poly.b[m] - poly.A[m] @ d) / ad[m])) if m.any() else np.inf


# --------------------------------------------------------------------------------------------
# Polytope
# --------------------------------------------------------------------------------------------


def test_polytope_h_contains_vectorised_and_read_only():
    A = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0]])
    poly = Polytope(A, np.array([2.0, 3.0]), np.array([0, 4]))
    assert poly.num_rows == 2 and poly.dim == 4
    z = np.array([[0.0, 0.0, 1.0, 1.0], [3.0, 0.0, 0.0, 0.0], [0.0, -3.0, 5.0, 5.0]])
    np.testing.assert_allclose(poly.h(z), [[2.0, 3.0], [-1.0, 3.0], [2.0, 0.0]])
    assert poly.h(z[None]).shape == (1, 3, 2)
    np.testing.assert_array_equal(poly.contains(z), [True, False, True])
    assert poly.contains(z[0]) is True
    assert poly.contains(z[1], tol=1.0) is True
    assert not poly.fallback.any()
    with pytest.raises(ValueError):
        poly.A[0, 0] = 5.0
    with pytest.raises(ValueError):
        poly.b[0] = 5.0


def test_polytope_validation():
    A = np.eye(2)
    with pytest.raises(ValueError, match="unit norm"):
        Polytope(2.0 * A, np.ones(2), np.zeros(2, int))
    with pytest.raises(ValueError, match="b must have shape"):
        Polytope(A, np.ones(3), np.zeros(2, int))
    with pytest.raises(ValueError, match="source"):
        Polytope(A, np.ones(2), np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        Polytope(A, np.array([1.0, np.nan]), np.zeros(2, int))
    with pytest.raises(ValueError, match="fallback"):
        Polytope(A, np.ones(2), np.zeros(2, int), np.zeros(3, bool))
    with pytest.raises(ValueError, match="last dimension"):
        Polytope(A, np.ones(2), np.zeros(2, int)).h(np.zeros(3))
    with pytest.raises(ValueError, match="tol"):
        Polytope(A, np.ones(2), np.zeros(2, int)).contains(np.zeros(2), tol=-1.0)
    empty = Polytope(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int))
    assert empty.num_rows == 0 and empty.contains(np.ones(4)) is True


# --------------------------------------------------------------------------------------------
# stretch_matrix
# --------------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-20, 20), min_size=4, max_size=4),
    st.floats(0.2, 8.0),
)
def test_stretch_matrix_structure(z, beta):
    z = np.asarray(z)
    Q = stretch_matrix(z, beta)
    zdot = np.array([z[2], z[3], 0.0, 0.0])
    assume(np.linalg.norm(zdot) > 1e-6)
    zhat = zdot / np.linalg.norm(zdot)
    np.testing.assert_allclose(Q, Q.T, atol=1e-14)
    # Eigen-structure R diag(1/beta^2, 1, 1, 1) R^T: zhat has eigenvalue 1/beta^2, its
    # complement eigenvalue 1; the unit level set reaches distance beta along zhat.
    np.testing.assert_allclose(Q @ zhat, zhat / beta**2, atol=1e-12)
    for v in np.linalg.svd(zhat[None])[2][1:]:
        np.testing.assert_allclose(Q @ v, v, atol=1e-12)
    x = beta * zhat
    assert abs(x @ Q @ x - 1.0) < 1e-12


def test_stretch_matrix_special_cases_and_errors():
    np.testing.assert_array_equal(stretch_matrix([1.0, 2.0, 0.0, 0.0], 3.0), np.eye(4))
    # third-order chain on two outputs: F z = [z3, z4, z5, z6, 0, 0]
    z = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 4.0])
    Q = stretch_matrix(z, 2.0)
    zhat = np.array([3.0, 0.0, 0.0, 4.0, 0.0, 0.0]) / 5.0
    np.testing.assert_allclose(Q @ zhat, zhat / 4.0, atol=1e-14)
    # one output, second order: F z = [z2, 0]
    np.testing.assert_allclose(stretch_matrix([0.0, -2.0], 2.0, output_dim=1), np.diag([0.25, 1]))
    with pytest.raises(ValueError, match="beta"):
        stretch_matrix(z, 0.0)
    with pytest.raises(TypeError, match="beta"):
        stretch_matrix(z, "3")
    with pytest.raises(ValueError, match="multiple of output_dim"):
        stretch_matrix(np.zeros(5), 3.0)
    with pytest.raises(ValueError, match="finite"):
        stretch_matrix([0.0, np.nan, 1.0, 1.0], 3.0)
    with pytest.raises(ValueError, match="1-D"):
        stretch_matrix(np.zeros((2, 2)), 3.0)


# --------------------------------------------------------------------------------------------
# contact points (eq. 9)
# --------------------------------------------------------------------------------------------


@st.composite
def keep_out_scene(draw):
    """A state d, an SPD metric Q (stretched or a coupled random one) and a keep-out barrier."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    kind = draw(st.sampled_from(["circle", "ellipse", "capsule", "ball", "superellipse"]))
    d = np.concatenate([rng.uniform(-10, 10, 2), rng.uniform(-8, 8, 2)])
    beta = draw(st.one_of(st.none(), st.floats(0.5, 6.0)))  # None: a coupled random metric
    Q = _random_spd(rng, 4) if beta is None else stretch_matrix(d, beta)
    gap = draw(st.floats(0.05, 30.0))
    direction = rotation(draw(st.floats(-np.pi, np.pi))) @ np.array([1.0, 0.0])
    size = draw(st.floats(0.5, 10.0))
    if kind == "circle":
        bar = Circle(d[:2] + (size + gap) * direction, size)
    elif kind == "ellipse":
        size2 = draw(st.floats(0.5, 10.0))
        bar = Ellipse(
            d[:2] + (max(size, size2) + gap) * direction,
            (size, size2),
            draw(st.floats(-np.pi, np.pi)),
        )
    elif kind == "capsule":
        start = d[:2] + (size + gap) * direction
        end = start + rotation(draw(st.floats(-1.2, 1.2))) @ direction * draw(st.floats(0, 15))
        bar = Capsule(start, end, size)
    elif kind == "ball":
        u = rng.normal(size=4)
        bar = _ball_keep_out(d + (size + gap) * u / np.linalg.norm(u), size)
    else:
        bar = _superellipse(d[:2] + (size + gap) * direction, size, 0.5 * size + 0.5)
    assume(float(bar.h(d)) > 1e-6)
    return d, Q, bar


@settings(max_examples=50, deadline=None)
@given(keep_out_scene())
def test_contact_points_satisfy_kkt_and_match_scipy(scene):
    d, Q, bar = scene
    z_star, lam = contact_points(d, Q, [bar])
    z_star, lam = z_star[0], float(lam[0])
    g = bar.grad(z_star)
    scale = max(1.0, float(np.linalg.norm(g)))
    # KKT of L = (z - d)^T Q (z - d) + lam h(z): stationarity and the boundary, lam > 0.
    assert abs(float(bar.h(z_star))) <= 1e-8 * scale
    stat = 2.0 * Q @ (z_star - d) + lam * g
    assert np.linalg.norm(stat) <= 1e-7 * max(1.0, float(np.linalg.norm(2.0 * Q @ (z_star - d))))
    assert lam > 0.0
    # The minimiser: no SLSQP solution from several starts does better.
    rng = np.random.default_rng(0)
    starts = [d + rng.normal(scale=0.01, size=4), z_star + rng.normal(scale=0.5, size=4)]
    starts.append(d + 0.5 * (z_star - d) + rng.normal(scale=0.1, size=4))
    ref = _scipy_contact(bar, d, Q, starts)
    ours = (z_star - d) @ Q @ (z_star - d)
    assert ours <= ref.fun * (1.0 + 1e-7) + 1e-9
    np.testing.assert_allclose(z_star, ref.x, atol=2e-4 * max(1.0, np.sqrt(ours)))


@settings(max_examples=30, deadline=None)
@given(
    st.floats(-np.pi, np.pi),
    st.floats(0.5, 8.0),
    st.floats(0.5, 8.0),
    st.floats(0.1, 20.0),
    st.floats(0.5, 6.0),
    st.floats(-np.pi, np.pi),
)
def test_quadratic_contacts_against_dense_boundary_sampling(ang, a, b, gap, beta, heading):
    """With the stretched Q the velocity block is decoupled: min over boundary positions."""
    d = np.array([1.0, -2.0, *(5.0 * np.array([np.cos(heading), np.sin(heading)]))])
    center = d[:2] + (max(a, b) + gap) * np.array([np.cos(ang), np.sin(ang)])
    bars = [Ellipse(center, (a, b), ang + 0.3), Circle(center, a)]
    Q = stretch_matrix(d, beta)
    z_star, _ = contact_points(d, Q, bars)
    t = np.linspace(0.0, 2.0 * np.pi, 200_001)
    Qpp = Q[:2, :2]
    for bar, zs in zip(bars, z_star):
        axes = (a, b) if isinstance(bar, Ellipse) else (a, a)
        rot = rotation(bar.angle) if isinstance(bar, Ellipse) else np.eye(2)
        p = center + (rot @ (np.array(axes)[:, None] * np.stack([np.cos(t), np.sin(t)]))).T
        dp = p - d[:2]
        sampled = np.einsum("ki,ij,kj->k", dp, Qpp, dp)
        ours = (zs - d) @ Q @ (zs - d)
        assert ours <= sampled.min() + 1e-9 * max(1.0, ours)
        assert ours >= sampled.min() - 1e-5 * max(1.0, ours)  # sampling resolution
        np.testing.assert_allclose(zs[2:], d[2:], atol=1e-12)


def test_contact_points_batch_order_and_on_boundary():
    d = np.array([0.0, 0.0, 6.0, 1.0])
    Q = stretch_matrix(d, 3.0)
    bars = [
        Circle((20.0, 5.0), 4.0),
        Capsule((-10.0, 5.0), (-5.0, 20.0), 2.0),
        Ellipse((5.0, -15.0), (3.0, 6.0), 0.4),
        Circle((0.0, 3.0), 3.0),  # d on its boundary
    ]
    z_star, lam = contact_points(d, Q, bars)
    assert z_star.shape == (4, 4) and lam.shape == (4,)
    for bar, zs in zip(bars, z_star):
        assert abs(float(bar.h(zs))) < 1e-8
    np.testing.assert_allclose(z_star[3], d, atol=1e-12)
    assert lam[3] == 0.0 and np.all(lam[:3] > 0.0)
    # one by one gives the same contacts as the batch
    for i, bar in enumerate(bars):
        zi, _ = contact_points(d, Q, [bar])
        np.testing.assert_allclose(zi[0], z_star[i], atol=1e-10)


def test_contact_points_errors():
    d = np.array([0.0, 0.0, 1.0, 0.0])
    Q = np.eye(4)
    with pytest.raises(ValueError, match="keep-in"):
        contact_points(d, Q, [Circle((9.0, 0.0), 1.0), ARENA])
    with pytest.raises(ValueError, match="inside keep-out barrier 1"):
        contact_points(d, Q, [Circle((9.0, 0.0), 1.0), Circle((0.5, 0.0), 1.0)])
    with pytest.raises(ValueError, match="inside keep-out barrier 0"):
        contact_points(d, Q, [Capsule((-1.0, 0.0), (1.0, 0.0), 0.5)])
    with pytest.raises(ValueError, match="positive definite"):
        contact_points(d, np.diag([1.0, 1.0, 0.0, 1.0]), [Circle((9.0, 0.0), 1.0)])
    with pytest.raises(ValueError, match="symmetric"):
        contact_points(d, np.eye(4) + np.triu(np.ones((4, 4)), 1), [Circle((9.0, 0.0), 1.0)])
    with pytest.raises(ValueError, match="shape"):
        contact_points(d, np.eye(3), [Circle((9.0, 0.0), 1.0)])
    with pytest.raises(ValueError, match="non-empty"):
        contact_points(d, Q, [])
    with pytest.raises(TypeError, match=r"barriers\[0\]"):
        contact_points(d, Q, ["circle"])


# --------------------------------------------------------------------------------------------
# rows: separation, support, unit norm
# --------------------------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.5, 6.0))
def test_keep_out_rows_separate_state_from_barrier(seed, beta):
    rng = np.random.default_rng(seed)
    z = np.concatenate([rng.uniform(-5, 5, 2), rng.uniform(-10, 10, 2)])
    bars = []
    for _ in range(6):
        kind = rng.integers(3)
        c = z[:2] + rng.uniform(-30, 30, 2)
        if kind == 0:
            bar = Circle(c, rng.uniform(0.5, 6))
        elif kind == 1:
            bar = Ellipse(c, rng.uniform(0.5, 6, 2), rng.uniform(-np.pi, np.pi))
        else:
            bar = Capsule(c, c + rng.uniform(-8, 8, 2), rng.uniform(0.5, 3))
        if float(bar.h(z)) > 1e-6:
            bars.append(bar)
    assume(bars)
    poly = approximate_safe_set(z, bars, beta)
    assert poly.num_rows == len(bars)
    np.testing.assert_array_equal(poly.source, np.arange(len(bars)))
    assert not poly.fallback.any()
    np.testing.assert_allclose(np.linalg.norm(poly.A, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(poly.A[:, 2:], 0.0, atol=1e-9)  # position-only barriers
    assert np.all(poly.h(z) > 0.0)  # a^T z_t < b
    for i, bar in enumerate(bars):
        pts = _obstacle_points(bar, rng)
        assert len(pts) > 50
        # every point of the barrier's unsafe region violates (or touches) its row
        assert np.all(poly.h(pts)[:, i] <= 1e-9 * (1.0 + np.abs(pts[:, :2]).max()))


# --------------------------------------------------------------------------------------------
# the whole polytope lies in the safe set
# --------------------------------------------------------------------------------------------


@st.composite
def planar_scene(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    center = np.array([draw(st.floats(-20, 20)), draw(st.floats(-20, 20))])
    axes = np.array([draw(st.floats(20, 70)), draw(st.floats(15, 50))])
    angle = draw(st.floats(-np.pi, np.pi))
    arena = KeepInEllipse(center, axes, angle)
    r, th = draw(st.floats(0.0, 0.9)), draw(st.floats(-np.pi, np.pi))
    p = center + rotation(angle) @ (axes * r * np.array([np.cos(th), np.sin(th)]))
    speed = draw(st.sampled_from([0.0, 3.0, 8.0, 12.0]))
    heading = draw(st.floats(-np.pi, np.pi))
    z = np.array([p[0], p[1], speed * np.cos(heading), speed * np.sin(heading)])
    bars = [arena]
    for _ in range(draw(st.integers(0, 7))):
        kind = rng.integers(3)
        c = p + rng.uniform(-40, 40, 2)
        if kind == 0:
            bar = Circle(c, rng.uniform(1, 8))
        elif kind == 1:
            bar = Ellipse(c, rng.uniform(1, 8, 2), rng.uniform(-np.pi, np.pi))
        else:
            bar = Capsule(c, c + rng.uniform(-15, 15, 2), rng.uniform(0.5, 4))
        if float(bar.h(z)) > 1e-3:
            bars.append(bar)
    rng.shuffle(bars)
    return z, bars, draw(st.floats(0.5, 6.0))


@settings(max_examples=40, deadline=None)
@given(planar_scene())
def test_polytope_inside_safe_set(scene):
    z, bars, beta = scene
    poly = approximate_safe_set(z, bars, beta)
    assert not poly.fallback.any()
    np.testing.assert_allclose(np.linalg.norm(poly.A, axis=1), 1.0, atol=1e-12)
    # The 24-facet hull contains the ellipse scaled by its smallest facet offset (0.987), so a
    # state at r <= 0.9 of the arena is inside the polytope.
    assert poly.contains(z)
    rng = np.random.default_rng(1)
    m = 20_000
    pts = np.concatenate(
        [z[:2] + rng.uniform(-130, 130, size=(m, 2)), rng.normal(scale=20.0, size=(m, 2))], axis=1
    )
    inside = pts[poly.contains(pts)]
    assert len(inside) > 20
    for bar in bars:
        assert np.all(bar.h(inside) >= -1e-8)


def test_rank_deficient_keep_in_paper_arena_any_velocity():
    W = np.diag([1 / 60**2, 1 / 45**2, 0.0, 0.0])
    arena = KeepInEllipsoid(W, np.array([40.0, 0.0, 0.0, 0.0]))
    z = np.array([0.0, 0.0, 6.0, 0.0])
    poly = approximate_safe_set(z, [arena, Circle((30.0, 2.0), 5.0)])
    assert poly.num_rows == 25
    np.testing.assert_array_equal(poly.source, [1] + [0] * 24)
    np.testing.assert_allclose(poly.A[:, 2:], 0.0, atol=1e-12)  # null space of W: unbounded
    rng = np.random.default_rng(3)
    pts = np.concatenate(
        [rng.uniform([-25, -50], [105, 50], size=(20_000, 2)), rng.normal(0, 1e4, (20_000, 2))],
        axis=1,
    )
    inside = pts[poly.contains(pts)]
    assert np.all(arena.h(inside) >= -1e-12)
    # the same set as the planar KeepInEllipse (hull symmetric under the eigenvector choice)
    planar = approximate_safe_set(z, [ARENA, Circle((30.0, 2.0), 5.0)])
    rows = {tuple(np.round(np.r_[a, b], 9)) for a, b in zip(poly.A, poly.b)}
    rows_planar = {tuple(np.round(np.r_[a, b], 9)) for a, b in zip(planar.A, planar.b)}
    assert rows == rows_planar


@pytest.mark.parametrize("rank,points", [(1, 7), (2, 7), (3, 4), (4, 3)])
def test_keep_in_ellipsoid_of_any_rank(rank, points):
    rng = np.random.default_rng(rank)
    V, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    eig = np.zeros(4)
    eig[:rank] = 1.0 / rng.uniform(5.0, 40.0, rank) ** 2
    W = V @ np.diag(eig) @ V.T
    W = 0.5 * (W + W.T)
    p = rng.normal(scale=5.0, size=4)
    bar = KeepInEllipsoid(W, p)
    z = p + 0.05 * V[:, 0] / np.sqrt(eig[0])
    poly = approximate_safe_set(z, [bar], hull_points=points)
    At, _ = unit_sphere_hull(rank, points)
    assert poly.num_rows == len(At)
    np.testing.assert_allclose(np.linalg.norm(poly.A, axis=1), 1.0, atol=1e-12)
    assert poly.contains(z)
    # samples in the polytope are in the ellipsoid, sampled along its extent and beyond
    coef = rng.uniform(-1.3, 1.3, size=(40_000, rank)) / np.sqrt(eig[:rank])
    free = rng.normal(scale=100.0, size=(40_000, 4 - rank))
    pts = p + coef @ V[:, :rank].T + free @ V[:, rank:].T
    inside = pts[poly.contains(pts)]
    assert len(inside) > 1000
    assert np.all(bar.h(inside) >= -1e-9)
    # the rows only see the range of W
    np.testing.assert_allclose(poly.A @ V[:, rank:], 0.0, atol=1e-9)


def test_rotated_keep_in_ellipse_and_ellipsoid_agree():
    ell = KeepInEllipse((3.0, -4.0), (30.0, 12.0), 0.7)
    W, p = ell.ellipsoid(4)
    z = np.array([5.0, -3.0, 2.0, -1.0])
    a = approximate_safe_set(z, [ell])
    b = approximate_safe_set(z, [KeepInEllipsoid(W, p)])
    rng = np.random.default_rng(5)
    pts = np.concatenate([rng.uniform(-40, 40, (30_000, 2)), rng.normal(size=(30_000, 2))], 1)
    np.testing.assert_array_equal(a.contains(pts), b.contains(pts))
    assert np.all(ell.h(pts[a.contains(pts)]) >= -1e-12)


def test_state_in_thin_shell_is_not_an_error():
    # Mid-way between the hull vertices at 0 and atan(1/3) rad (normalised coordinates), at
    # 99.5% of the ellipse: inside the ellipse, outside the 24-gon (chord at cos(0.16) = 0.987).
    t = 0.5 * np.arctan(1.0 / 3.0)
    z = np.array([40.0 + 0.995 * 60.0 * np.cos(t), 0.995 * 45.0 * np.sin(t), 3.0, 0.0])
    assert ARENA.h(z) > 0.0
    poly = approximate_safe_set(z, [ARENA])
    assert not poly.contains(z)
    assert -1.0 < poly.h(z).min() < 0.0  # a shell well under a metre thick


# --------------------------------------------------------------------------------------------
# the stretch: more room along the motion
# --------------------------------------------------------------------------------------------


def test_extent_along_motion_grows_with_beta():
    z = np.array([0.0, 0.0, 6.0, 0.0])
    bars = [ARENA, Circle((15.0, 8.0), 4.0), Circle((25.0, -9.0), 5.0), Circle((30.0, 3.0), 3.0)]
    zhat = np.array([1.0, 0.0, 0.0, 0.0])
    ext = [_extent(approximate_safe_set(z, bars, beta), z, zhat) for beta in (1.0, 3.0, 6.0)]
    assert ext[0] < ext[1] < ext[2]
    assert ext[0] > 0.0


# --------------------------------------------------------------------------------------------
# reach
# --------------------------------------------------------------------------------------------


def test_reach_drops_only_far_rows():
    z = np.array([10.0, 0.0, 6.0, 1.0])
    bars = [ARENA, Circle((30.0, 0.0), 5.0), Circle((-10.0, 30.0), 4.0), Circle((18.0, -9.0), 3.0)]
    full = approximate_safe_set(z, bars)
    dist = full.h(z)
    for reach in (5.0, 15.0, 40.0, 1e3):
        cut = approximate_safe_set(z, bars, reach=reach)
        keep = dist <= reach
        np.testing.assert_array_equal(cut.A, full.A[keep])
        np.testing.assert_array_equal(cut.b, full.b[keep])
        np.testing.assert_array_equal(cut.source, full.source[keep])
    assert approximate_safe_set(z, bars, reach=1e3).num_rows == full.num_rows
    assert approximate_safe_set(z, bars, reach=15.0).num_rows < full.num_rows


# --------------------------------------------------------------------------------------------
# unit-sphere hull (eq. 10)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("c,m", [(1, 2), (2, 5), (2, 7), (3, 4), (3, 5), (4, 3)])
def test_unit_sphere_hull_inside_ball_and_covers_it(c, m):
    At, bt = unit_sphere_hull(c, m)
    assert At.shape[1] == c and bt.shape == (len(At),)
    np.testing.assert_allclose(np.linalg.norm(At, axis=1), 1.0, atol=1e-12)
    rng = np.random.default_rng(c * 10 + m)
    g = rng.uniform(-1.3, 1.3, size=(200_000, c))
    in_hull = np.all(g @ At.T <= bt, axis=1)
    assert np.all(np.linalg.norm(g[in_hull], axis=1) <= 1.0 + 1e-12)
    # covers the ball scaled by its smallest facet offset, and most of the ball's volume
    assert np.all(in_hull[np.linalg.norm(g, axis=1) <= bt.min() - 1e-12])
    if c >= 2:
        hs = HalfspaceIntersection(np.c_[At, -bt], np.zeros(c))
        vol = ConvexHull(hs.intersections).volume
        ball = {2: np.pi, 3: 4.0 / 3.0 * np.pi, 4: 0.5 * np.pi**2}[c]
        assert vol / ball > {2: 0.93, 3: 0.8, 4: 0.6}[c]


def test_default_hull_two_dozen_facets_cover_ellipse():
    At, bt = unit_sphere_hull(2, DEFAULT_HULL_POINTS)
    assert 20 <= len(At) <= 28
    hs = HalfspaceIntersection(np.c_[At, -bt], np.zeros(2))
    assert ConvexHull(hs.intersections).volume / np.pi > 0.97


def test_unit_sphere_hull_cached_read_only_and_validated():
    a1, b1 = unit_sphere_hull(2, 7)
    a2, b2 = unit_sphere_hull(2, 7)
    assert a1 is a2 and b1 is b2
    assert not a1.flags.writeable and not b1.flags.writeable
    with pytest.raises(ValueError, match="points_per_axis"):
        unit_sphere_hull(2, 1)
    with pytest.raises(ValueError, match="c must be >= 1"):
        unit_sphere_hull(0, 5)
    with pytest.raises(TypeError, match="c must be an integer"):
        unit_sphere_hull(2.0, 5)
    At, bt = unit_sphere_hull(1, 9)
    np.testing.assert_array_equal(np.sort(At.ravel()), [-1.0, 1.0])
    np.testing.assert_array_equal(bt, [1.0, 1.0])


# --------------------------------------------------------------------------------------------
# fallback rows (contact did not converge)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("max_iter", [0, 1])
def test_quadratic_fallback_row_is_valid(max_iter):
    d = np.array([0.0, 0.0, 6.0, 2.0])
    Q = stretch_matrix(d, 3.0)
    bars = [Circle((20.0, 7.0), 5.0), Ellipse((-8.0, 12.0), (2.0, 6.0), 1.0)]
    c = ss._quadratic_contacts(
        d,
        Q,
        np.array([b.center for b in bars]),
        np.array([b.E for b in bars]),
        np.array([b.scale for b in bars]),
        [0, 1],
        "d",
        max_iter=max_iter,
    )
    assert c.fallback.all() and np.all(np.isnan(c.lam))
    rng = np.random.default_rng(0)
    for i, bar in enumerate(bars):
        assert abs(float(bar.h(c.z_star[i]))) < 1e-9  # a boundary point
        assert c.b[i] - c.A[i] @ d > 0.0
        pts = _obstacle_points(bar, rng)
        assert np.all(pts @ c.A[i] >= c.b[i] - 1e-9)


@pytest.mark.parametrize("max_iter", [0, 1, 2])
def test_general_fallback_row_is_valid(max_iter):
    d = np.array([0.0, 0.0, 6.0, 2.0])
    Q = stretch_matrix(d, 3.0)
    rng = np.random.default_rng(1)
    for bar in [Capsule((12.0, 3.0), (20.0, 10.0), 2.0), _superellipse((15.0, -5.0), 3.0, 2.0)]:
        z_b, lam, a, b, fb = ss._general_contact(d, Q, bar, 0, "d", max_iter=max_iter)
        if not fb:  # converged within max_iter: must then be the true contact
            assert abs(float(bar.h(z_b))) < 1e-8 and lam > 0.0
        assert b - a @ d > 0.0
        assert abs(np.linalg.norm(a) - 1.0) < 1e-12
        c = z_b[:2]
        p = c + rng.uniform(-15, 15, size=(20_000, 2))
        pts = np.concatenate([p, np.zeros((20_000, 2))], axis=1)
        pts = pts[bar.h(pts) <= 0.0]
        assert len(pts) > 50
        assert np.all(pts @ a >= b - 1e-9)
    z_b, lam, a, b, fb = ss._general_contact(d, Q, Circle((9.0, 9.0), 2.0), 0, "d", max_iter=0)
    assert fb and np.isnan(lam)


def test_general_keep_out_on_boundary_gives_tangent_row():
    bar = _ball_keep_out(np.array([3.0, 0.0, 6.0, 0.0]), 3.0)
    d = np.array([0.0, 0.0, 6.0, 0.0])
    z_star, lam, a, b, fb = ss._general_contact(d, np.eye(4), bar, 0, "d")
    assert not fb and lam == 0.0
    np.testing.assert_allclose(z_star, d)
    np.testing.assert_allclose(a, [1.0, 0.0, 0.0, 0.0])
    assert abs(b - a @ d) < 1e-12


def test_general_keep_out_depending_on_velocity():
    """A keep-out ball in (p, v): the rows have velocity components, and the samples agree."""
    z = np.array([0.0, 0.0, 6.0, 0.0])
    ball = _ball_keep_out(np.array([8.0, 2.0, 9.0, -1.0]), 3.0)
    poly = approximate_safe_set(z, [ball, ARENA], 3.0)
    row = poly.A[poly.source == 0][0]
    assert np.linalg.norm(row[2:]) > 0.1
    assert not poly.fallback.any()
    # Q = I: the contact is the closest point of the ball, c + r (d - c) / |d - c|.
    z_star, _ = contact_points(z, np.eye(4), [ball])
    c = np.array([8.0, 2.0, 9.0, -1.0])
    np.testing.assert_allclose(z_star[0], c + 3.0 * (z - c) / np.linalg.norm(z - c), atol=1e-9)
    rng = np.random.default_rng(2)
    u = rng.normal(size=(3000, 4))
    pts = c + 3.0 * rng.uniform(0, 1, (3000, 1)) ** 0.25 * u / np.linalg.norm(u, axis=1)[:, None]
    assert np.all(poly.h(pts)[:, 0] <= 1e-9)


# --------------------------------------------------------------------------------------------
# input validation
# --------------------------------------------------------------------------------------------


def test_approximate_safe_set_errors():
    z = np.array([0.0, 0.0, 6.0, 0.0])
    ok = [ARENA, Circle((30.0, 0.0), 5.0)]
    with pytest.raises(ValueError, match="z is inside keep-out barrier 2"):
        approximate_safe_set(z, [ARENA, Circle((30.0, 0.0), 5.0), Circle((1.0, 0.0), 2.0)])
    with pytest.raises(ValueError, match="z is inside keep-out barrier 1"):
        approximate_safe_set(z, [ARENA, Capsule((-1.0, -1.0), (1.0, 1.0), 1.0)])
    with pytest.raises(ValueError, match="z is outside keep-in barrier 0"):
        approximate_safe_set(np.array([-30.0, 0.0, 1.0, 0.0]), ok)
    with pytest.raises(ValueError, match="beta"):
        approximate_safe_set(z, ok, beta=-1.0)
    with pytest.raises(ValueError, match="reach"):
        approximate_safe_set(z, ok, reach=0.0)
    with pytest.raises(ValueError, match="hull_points"):
        approximate_safe_set(z, ok, hull_points=1)
    with pytest.raises(TypeError, match="hull_points"):
        approximate_safe_set(z, ok, hull_points=7.0)
    with pytest.raises(ValueError, match="finite"):
        approximate_safe_set([0.0, np.inf, 6.0, 0.0], ok)
    with pytest.raises(ValueError, match="1-D"):
        approximate_safe_set(np.zeros((1, 4)), ok)
    with pytest.raises(ValueError, match="non-empty"):
        approximate_safe_set(z, [])
    with pytest.raises(TypeError, match="sequence"):
        approximate_safe_set(z, ARENA)
    with pytest.raises(TypeError, match="sequence"):
        approximate_safe_set(z, {ARENA})
    with pytest.raises(TypeError, match=r"barriers\[1\] must be a Barrier"):
        approximate_safe_set(z, [ARENA, (30.0, 0.0, 5.0)])
    moving = MovingBarrier(Circle((30.0, 0.0), 2.0), (30.0, 10.0), 8.0)
    with pytest.raises(TypeError, match=r"MovingBarrier: pass \.at\(t\)"):
        approximate_safe_set(z, [ARENA, moving])
    with pytest.raises(ValueError, match=r"barriers\[0\]"):
        approximate_safe_set(z[:3], [KeepInEllipsoid(np.eye(4) / 100.0, np.zeros(4))], output_dim=1)
    with pytest.raises(ValueError, match="multiple of output_dim"):
        approximate_safe_set(np.zeros(5) + 1.0, [Circle((30.0, 0.0), 5.0)])
    with pytest.raises(ValueError, match=r"barriers\[0\] is planar"):
        approximate_safe_set([1.0], [ARENA], output_dim=1)

    class Band(Barrier):  # a keep-in barrier that is not an ellipsoid
        keep_in = True

        def h(self, z):
            return 1.0 - np.asarray(z)[..., 1] ** 2

        def grad(self, z):
            return np.zeros_like(z)

        def hess(self, z):
            return np.zeros(np.shape(z) + (np.shape(z)[-1],))

    with pytest.raises(TypeError, match="keep-in barriers must be ellipsoids"):
        approximate_safe_set(z, [Band()])


def test_position_only_state_and_no_motion():
    """n = 2 (no velocity block) and F z = 0 (beta ignored) both work."""
    z2 = np.array([0.0, 0.0])
    poly = approximate_safe_set(z2, [ARENA, Circle((10.0, 0.0), 2.0)], output_dim=1)
    assert poly.dim == 2 and poly.contains(z2)
    z = np.array([0.0, 0.0, 0.0, 0.0])
    a = approximate_safe_set(z, [Circle((10.0, 3.0), 2.0)], beta=1.0)
    b = approximate_safe_set(z, [Circle((10.0, 3.0), 2.0)], beta=6.0)
    np.testing.assert_array_equal(a.A, b.A)
    # beta = 1: the contact is the Euclidean closest point of the circle
    c = np.array([10.0, 3.0])
    p_near = c - 2.0 * c / np.linalg.norm(c)
    np.testing.assert_allclose(a.A[0, :2], c / np.linalg.norm(c), atol=1e-12)
    np.testing.assert_allclose(a.b[0], a.A[0, :2] @ p_near, atol=1e-10)


# --------------------------------------------------------------------------------------------
# exact memos: keep-in facets, and the Polytope built without re-validation
# --------------------------------------------------------------------------------------------


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_keep_in_rows_memo_is_exact_and_sees_in_place_mutation():
    """The memoised facets equal the unmemoised computation bit for bit, for new objects with
    the same contents too; mutating the barrier's arrays in place gives the new barrier's
    facets, never the memoised old ones."""
    rng = np.random.default_rng(5)
    ellipse = KeepInEllipse((40.0, 1.0), (60.0, 45.0), 0.3)
    W = _random_spd(rng, 4)
    ellipsoid = KeepInEllipsoid(W, rng.normal(size=4))
    for bar in (ellipse, ellipsoid):
        for _ in range(2):  # the second call is served by the memo
            Ae, be = ss._keep_in_rows(bar, 4, 5)
            A0, b0 = ss._keep_in_rows_of(bar, 4, 5)
            assert _same_array(Ae, A0) and _same_array(be, b0)
            assert not Ae.flags.writeable and not be.flags.writeable
    copy = KeepInEllipse(ellipse.center.copy(), ellipse.semi_axes.copy(), ellipse.angle)
    assert ss._keep_in_rows(copy, 4, 5)[0] is ss._keep_in_rows(ellipse, 4, 5)[0]
    old = ss._keep_in_rows(ellipse, 4, 5)
    ellipse.center[1] = 3.0
    new = ss._keep_in_rows(ellipse, 4, 5)
    rebuilt = ss._keep_in_rows_of(KeepInEllipse((40.0, 3.0), (60.0, 45.0), 0.3), 4, 5)
    assert _same_array(new[1], rebuilt[1]) and not _same_array(new[1], old[1])
    ellipsoid.W[:] = 2.0 * ellipsoid.W
    new = ss._keep_in_rows(ellipsoid, 4, 5)
    rebuilt = ss._keep_in_rows_of(KeepInEllipsoid(2.0 * W, ellipsoid.p.copy()), 4, 5)
    assert _same_array(new[0], rebuilt[0]) and _same_array(new[1], rebuilt[1])

    class MyEllipse(KeepInEllipse):
        pass

    mine = MyEllipse((40.0, 1.0), (60.0, 45.0), 0.3)  # a subclass: not memoised
    assert ss._keep_in_rows(mine, 4, 5)[0].flags.writeable
    with pytest.raises(ValueError, match="dimension"):
        ss._keep_in_rows(ellipsoid, 3, 5)


def test_safe_set_polytope_equals_the_validated_one_and_owns_its_arrays():
    """The polytope ``approximate_safe_set`` builds without re-validation equals the one the
    validating constructor builds from the same rows (values, dtypes, strides), read-only;
    with only a keep-in barrier it does not share the memoised facets."""
    rng = np.random.default_rng(8)
    scene = [ARENA, Circle((30.0, 5.0), 4.0), Ellipse((55.0, -8.0), (5.0, 2.0), 0.4)]
    for k in range(20):
        z = np.array([rng.uniform(0, 20), rng.uniform(-20, 20), *rng.normal(0, 5, 2)])
        for bars, reach in ((scene, None), (scene, 15.0), ([ARENA], None)):
            poly = approximate_safe_set(z, bars, 3.0, reach=reach)
            ref = Polytope(poly.A, poly.b, poly.source, poly.fallback)
            for name in ("A", "b", "source", "fallback"):
                got, want = getattr(poly, name), getattr(ref, name)
                assert _same_array(got, want) and got.strides == want.strides
                assert not got.flags.writeable
    poly = approximate_safe_set(np.array([40.0, 0.0, 1.0, 0.0]), [ARENA], 3.0)
    assert not np.shares_memory(poly.A, ss._keep_in_rows(ARENA, 4, DEFAULT_HULL_POINTS)[0])


def test_unvalidated_polytope_path_still_rejects_bad_rows():
    """``Polytope._from_rows`` falls back to the validating constructor, with its errors,
    whenever a row is not finite or not unit."""
    A = np.array([[1.0, 0.0], [0.0, 1.0]])

    def rows(A, b):
        return np.array(A), np.array(b), np.zeros(len(b), np.int64), np.zeros(len(b), bool)

    with pytest.raises(ValueError, match="unit norm"):
        Polytope._from_rows(*rows(2.0 * A, [1.0, 1.0]))
    with pytest.raises(ValueError, match="finite"):
        Polytope._from_rows(*rows(A, [1.0, np.nan]))
    with pytest.raises(ValueError, match="finite"):
        Polytope._from_rows(*rows([[1.0, 0.0], [np.inf, 0.0]], [1.0, 1.0]))
    with pytest.raises(ValueError, match="finite"):
        Polytope._from_rows(*rows(A, [1.0, -np.inf]))
    empty = Polytope._from_rows(
        np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool)
    )
    assert empty.num_rows == 0 and empty.dim == 3

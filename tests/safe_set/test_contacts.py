"""Keep-out contact points and their rows (paper eq. 9; math.md section 5).

Truth used here is independent of the code under test: the KKT conditions, scipy's SLSQP on
the same contact problem, dense boundary sampling, and Monte Carlo sampling of each barrier's
unsafe region against its row.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from oracles import random_obstacle
from oracles import random_spd as _random_spd
from scipy.optimize import minimize

from fmpc_shield.barriers import Barrier, Capsule, Circle, Ellipse, KeepInEllipse, KeepOut, rotation
from fmpc_shield.errors import UnsupportedBarrierError
from fmpc_shield.safe_set import contacts
from fmpc_shield.safe_set.approximation import approximate_safe_set, contact_points, stretch_matrix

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
    for bar in (Circle((9.0, 0.0), 1.0), Capsule((5.0, 0.0), (6.0, 0.0), 1.0)):  # read d[:2]
        with pytest.raises(ValueError, match=r"barriers\[0\].*d must have dimension >= 2"):
            contact_points([0.0], [[1.0]], [bar])


def test_contact_solver_is_one_dispatch_with_a_uniform_error():
    """Every keep-out ``Barrier`` has a contact solver (the general one needs only ``h``, its
    gradient and Hessian): a user-defined kind gets contacts that satisfy the KKT conditions;
    a non-barrier gets ``UnsupportedBarrierError`` naming the capability."""

    class Ball(Barrier):  # a keep-out ball in the whole flat state, vectorised
        def __init__(self, center, radius):
            self.c, self.r = np.asarray(center, float), radius

        def h(self, z):
            e = np.asarray(z) - self.c
            return np.einsum("...i,...i->...", e, e) - self.r**2

        def grad(self, z):
            return 2.0 * (np.asarray(z) - self.c)

        def hess(self, z):
            return np.broadcast_to(2.0 * np.eye(self.c.size), np.shape(z) + (self.c.size,))

    d = np.array([0.0, 0.0, 6.0, 1.0])
    Q = stretch_matrix(d, 3.0)
    bars = [Ball([9.0, 3.0, 4.0, 0.0], 2.0), Circle((-8.0, 2.0), 3.0)]
    z_star, lam = contact_points(d, Q, bars)
    for bar, zs, mu in zip(bars, z_star, lam):
        assert abs(float(bar.h(zs))) < 1e-9 and mu > 0.0
        np.testing.assert_allclose(2.0 * Q @ (zs - d), -mu * bar.grad(zs), atol=1e-8)
    with pytest.raises(UnsupportedBarrierError, match=r"keep-out contact \(eq\. 9\)") as err:
        contacts.contact_solver("circle")
    assert isinstance(err.value, TypeError) and err.value.barrier_type is str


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
        bar = random_obstacle(rng, kind, c, (0.5, 6), (0.5, 6), 8, (0.5, 3))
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
# fallback rows (contact did not converge)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("max_iter", [0, 1])
def test_quadratic_fallback_row_is_valid(max_iter):
    d = np.array([0.0, 0.0, 6.0, 2.0])
    Q = stretch_matrix(d, 3.0)
    bars = [Circle((20.0, 7.0), 5.0), Ellipse((-8.0, 12.0), (2.0, 6.0), 1.0)]
    c = contacts._quadratic_contacts(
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
        z_b, lam, a, b, fb = contacts._general_contact(d, Q, bar, 0, "d", max_iter=max_iter)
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
    z_b, lam, a, b, fb = contacts._general_contact(
        d, Q, Circle((9.0, 9.0), 2.0), 0, "d", max_iter=0
    )
    assert fb and np.isnan(lam)


def test_general_keep_out_on_boundary_gives_tangent_row():
    bar = _ball_keep_out(np.array([3.0, 0.0, 6.0, 0.0]), 3.0)
    d = np.array([0.0, 0.0, 6.0, 0.0])
    z_star, lam, a, b, fb = contacts._general_contact(d, np.eye(4), bar, 0, "d")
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

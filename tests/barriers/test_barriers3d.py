"""3-D barriers (spheres, ellipsoids, capsules, the keep-in box, moving spheres) and the safe
set in 3-D, against independent truth: the definitions evaluated directly, finite differences,
dense sampling of the regions, and the polytope checked point by point."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    Ellipsoid,
    KeepInBox,
    KeepInEllipsoid,
    MovingBarrier,
    Sphere,
    rotation_zyx,
)
from fmpc_shield.safe_set.approximation import approximate_safe_set, contact_points

N = 9  # the quadrotor's flat dimension


def flat(points: np.ndarray, rest: np.ndarray | None = None) -> np.ndarray:
    """Positions ``(k, 3)`` as flat states ``(k, 9)`` (velocity and acceleration ``rest``)."""
    tail = np.zeros(N - 3) if rest is None else rest
    return np.column_stack([points, np.broadcast_to(tail, (len(points), N - 3))])


def numeric_grad(fn, z: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    return np.array([(fn(z + eps * e) - fn(z - eps * e)) / (2 * eps) for e in np.eye(z.size)])


BARRIERS = [
    Sphere([1.0, -2.0, 3.0], 1.5),
    Ellipsoid([0.5, 1.0, 2.0], [1.0, 2.0, 0.5], rotation_zyx(0.7, -0.4, 1.1)),
    Capsule([0.0, 0.0, 1.0], [3.0, -1.0, 4.0], 0.8),
    KeepInBox([-5.0, -4.0, 0.0], [6.0, 5.0, 8.0]),
]


@pytest.mark.parametrize("barrier", BARRIERS, ids=lambda b: type(b).__name__)
def test_gradients_and_hessians_are_the_derivatives_of_h(barrier):
    rng = np.random.default_rng(0)
    for z in rng.uniform(-4, 4, (20, N)):
        np.testing.assert_allclose(barrier.grad(z), numeric_grad(barrier.h, z), atol=1e-6)
        np.testing.assert_allclose(barrier.hess(z), numeric_grad(barrier.grad, z), atol=1e-5)
    zs = rng.uniform(-4, 4, (2, 5, N))
    assert barrier.h(zs).shape == (2, 5) and barrier.grad(zs).shape == (2, 5, N)
    assert barrier.hess(zs).shape == (2, 5, N, N) and barrier.min_flat_dim == 3


def test_h_is_the_definition_of_each_region():
    rng = np.random.default_rng(1)
    p = rng.uniform(-5, 5, (500, 3))
    z = flat(p, rng.normal(size=N - 3))  # velocity and acceleration are ignored
    sphere, ellipsoid, capsule, box = BARRIERS
    np.testing.assert_allclose(sphere.h(z), np.sum((p - sphere.center) ** 2, 1) - 1.5**2)
    local = (p - ellipsoid.center) @ ellipsoid.rotation  # coordinates along its axes
    np.testing.assert_allclose(ellipsoid.h(z), np.sum((local / [1.0, 2.0, 0.5]) ** 2, 1) - 1.0)
    seg = np.linspace(capsule.start, capsule.end, 20001)
    d = np.min(np.linalg.norm(p[:, None] - seg[None], axis=-1), axis=1)
    np.testing.assert_allclose(capsule.h(z), d**2 - 0.8**2, atol=2e-3)
    inside = np.all((p >= box.lower) & (p <= box.upper), axis=1)
    gap = np.minimum(p - box.lower, box.upper - p).min(axis=1)  # distance to the boundary inside
    assert np.all((box.h(z) >= 0.0) == inside)
    np.testing.assert_allclose(box.h(z)[inside], gap[inside])
    assert np.allclose(ellipsoid.translated([1.0, 0.0, 0.0]).h(z + np.eye(N)[0]), ellipsoid.h(z))


def test_a_planar_barrier_in_3d_is_a_vertical_cylinder():
    circle = Circle([1.0, 2.0], 1.0)
    z = np.zeros((3, N))
    z[:, :2] = [1.0, 2.5]
    z[:, 2] = [-100.0, 0.0, 100.0]
    np.testing.assert_allclose(circle.h(z), -0.75)
    assert circle.min_flat_dim == 2 and circle.grad(z).shape == (3, N)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_a_moving_sphere_stays_in_its_envelope(seed):
    rng = np.random.default_rng(seed)
    base = Sphere(rng.uniform(-5, 5, 3), rng.uniform(0.3, 2.0))
    moving = MovingBarrier(base, rng.uniform(-5, 5, 3), rng.uniform(1.0, 9.0), rng.uniform(0, 6))
    capsule = moving.envelope()
    assert isinstance(capsule, Capsule) and capsule.start.shape == (3,)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    for t in rng.uniform(0.0, 20.0, 10):
        now = moving.at(t)
        surface = now.center + now.radius * directions  # the region's boundary at time t
        assert np.all(capsule.h(flat(surface)) <= 1e-9)
    assert moving.max_speed == pytest.approx(np.pi * np.linalg.norm(moving.end - base.center)
                                             / moving.period)  # fmt: skip


def test_keep_in_box_facets_are_its_faces():
    box = BARRIERS[3]
    A, b = box.facets(N)
    assert A.shape == (6, N) and np.allclose(np.linalg.norm(A, axis=1), 1.0)
    rng = np.random.default_rng(2)
    z = flat(rng.uniform(-8, 10, (3000, 3)))
    np.testing.assert_array_equal(np.all(z @ A.T <= b, axis=1), box.h(z) >= 0.0)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_the_safe_set_in_3d_is_safe_and_holds_the_state(seed):
    """``approximate_safe_set`` on a 3-D scene (the existing dispatch: the batched quadratic
    contacts for spheres and ellipsoids, the general KKT Newton for capsules, the hull of a
    keep-in ellipsoid on the position): the state is inside the polytope, and no sampled point
    inside it is unsafe."""
    rng = np.random.default_rng(seed)
    W = np.zeros((N, N))
    W[:3, :3] = np.diag([1 / 16.0**2, 1 / 16.0**2, 1 / 6.0**2])
    scene = [KeepInEllipsoid(W, np.concatenate([[0.0, 0.0, 5.0], np.zeros(6)]))]
    for _ in range(5):
        c = rng.uniform([-12, -12, 1], [12, 12, 9])
        kind = rng.integers(3)
        if kind == 0:
            scene.append(Sphere(c, rng.uniform(0.5, 2.5)))
        elif kind == 1:
            R = rotation_zyx(*rng.uniform(-np.pi, np.pi, 3))
            scene.append(Ellipsoid(c, rng.uniform(0.5, 3.0, 3), R))
        else:
            scene.append(Capsule(c, c + rng.uniform(-4, 4, 3), rng.uniform(0.3, 1.5)))
    for _ in range(100):
        z = np.concatenate([rng.uniform([-10, -10, 1], [10, 10, 9]), rng.normal(size=6)])
        if all(float(b.h(z)) > 0.0 for b in scene):
            break
    P = approximate_safe_set(z, scene, beta=2.0, output_dim=3, hull_points=4)
    assert P.A.shape[1] == N and not P.fallback.any()
    assert np.all((P.b - P.A @ z)[: len(scene) - 1] > 0.0)  # the keep-out rows (a facet of the
    # keep-in hull may cut z off: the thin shell, math.md section 9)
    pts = np.column_stack([rng.uniform([-16, -16, -1], [16, 16, 11], (20000, 3)),
                           np.broadcast_to(z[3:], (20000, 6))])  # fmt: skip
    inside = np.all(pts @ P.A.T <= P.b, axis=1)
    unsafe = np.zeros(len(pts), bool)
    for barrier in scene:
        unsafe |= barrier.h(pts) < 0.0
    assert inside.any() and not np.any(inside & unsafe)


def test_contact_points_of_spheres_and_ellipsoids_are_kkt_points():
    """Eq. 9 in 3-D: the contact lies on the boundary and ``2 Q (z* - d)`` is parallel to
    ``-grad h`` there (stationarity with a positive multiplier)."""
    rng = np.random.default_rng(3)
    d = np.concatenate([[0.0, 0.0, 5.0], rng.normal(size=6)])
    A = rng.normal(size=(N, N))
    Q = A @ A.T + N * np.eye(N)
    bars = BARRIERS[:3]
    z_star, lam = contact_points(d, Q, bars)
    for barrier, zs, mu in zip(bars, z_star, lam, strict=True):
        assert abs(float(barrier.h(zs))) < 1e-8 and mu > 0.0
        np.testing.assert_allclose(2.0 * Q @ (zs - d), -mu * barrier.grad(zs), atol=1e-7)


def test_validation():
    with pytest.raises(ValueError, match="Sphere: center must have shape"):
        Sphere([0.0, 0.0], 1.0)
    with pytest.raises(ValueError, match="radius must be > 0"):
        Sphere([0.0, 0.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="semi_axes must be > 0"):
        Ellipsoid([0, 0, 0], [1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="rotation matrix"):
        Ellipsoid([0, 0, 0], [1.0, 1.0, 1.0], np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="lower must be < upper"):
        KeepInBox([0, 0, 0], [1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="upper must have shape"):
        KeepInBox([0, 0, 0], [1.0, 1.0])
    with pytest.raises(ValueError, match="Capsule: end must have shape"):
        Capsule([0, 0, 0], [1.0, 1.0], 1.0)
    with pytest.raises(ValueError, match="MovingBarrier: end must have shape"):
        MovingBarrier(Sphere([0, 0, 0], 1.0), [1.0, 1.0], 3.0)
    with pytest.raises(ValueError, match="dimension >= 3"):
        BARRIERS[3].facets(2)
    R = rotation_zyx(0.3, -1.2, 2.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) == pytest.approx(1.0)

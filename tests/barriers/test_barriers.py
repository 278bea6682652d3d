"""Barrier functions: values against geometry, derivatives against finite differences, errors."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
    KeepOut,
    MovingBarrier,
    rotation,
)

coord = st.floats(-20, 20)
axis = st.floats(0.5, 10)
angle = st.floats(-np.pi, np.pi)


def _barriers(cx, cy, a, b, th):
    return [
        Circle([cx, cy], a),
        Ellipse([cx, cy], [a, b], th),
        Capsule([cx, cy], [cx + a, cy - b], b),
        KeepInEllipse([cx, cy], [a, b], th),
        KeepInEllipsoid(np.diag([1 / a**2, 1 / b**2, 0.3, 0.0]), np.array([cx, cy, 0.1, 0.0])),
    ]


def _fd_grad(f, z, h=1e-6):
    return np.array([(f(z + h * e) - f(z - h * e)) / (2 * h) for e in np.eye(z.size)])


@settings(max_examples=40, deadline=None)
@given(coord, coord, axis, axis, angle, st.integers(0, 2**31 - 1))
def test_derivatives_match_finite_differences(cx, cy, a, b, th, seed):
    z = np.random.default_rng(seed).normal(scale=8.0, size=4) + [cx, cy, 0, 0]
    for bar in _barriers(cx, cy, a, b, th):
        if isinstance(bar, Capsule):
            d, t = bar._offset(z[:2])
            if np.linalg.norm(d) < 1e-3 or min(abs(t), abs(1 - t)) < 1e-3:
                continue  # kinks of the capsule's Hessian
        g = bar.grad(z)
        np.testing.assert_allclose(g, _fd_grad(lambda w: float(bar.h(w)), z), rtol=1e-5, atol=1e-5)
        H = bar.hess(z)
        np.testing.assert_allclose(H, _fd_grad(bar.grad, z).T, rtol=1e-4, atol=1e-4)


@settings(max_examples=30, deadline=None)
@given(coord, coord, axis, axis, angle, st.integers(0, 2**31 - 1))
def test_kind_and_min_flat_dim_say_what_each_barrier_reads(cx, cy, a, b, th, seed):
    """``min_flat_dim = 2``: ``h`` reads the position ``z[:2]`` only (the same on the position
    alone as with any tail); ``1``: the whole state. ``keep_in`` tells the two kinds apart."""
    rng = np.random.default_rng(seed)
    z = rng.normal(scale=8.0, size=4) + [cx, cy, 0, 0]
    other = np.concatenate([z[:2], rng.normal(scale=8.0, size=2)])
    ball = KeepOut(lambda w: float(w @ w - 1.0), lambda w: 2.0 * w, lambda w: 2.0 * np.eye(w.size))
    for bar in [*_barriers(cx, cy, a, b, th), ball]:
        assert bar.keep_in == isinstance(bar, KeepInEllipsoid)
        if bar.min_flat_dim == 2:
            assert float(bar.h(z)) == float(bar.h(other)) == float(bar.h(z[:2]))
        else:
            assert bar.min_flat_dim == 1 and isinstance(bar, (KeepOut, KeepInEllipsoid))
            assert not isinstance(bar, KeepInEllipse)
            assert float(bar.h(z)) != float(bar.h(other))  # reads z[2:] too


@settings(max_examples=40, deadline=None)
@given(coord, coord, axis, axis, angle, st.floats(0, 2 * np.pi))
def test_ellipse_boundary_points(cx, cy, a, b, th, t):
    """The parametric boundary c + R [a cos t, b sin t] is where h = 0."""
    p = np.array([cx, cy]) + rotation(th) @ np.array([a * np.cos(t), b * np.sin(t)])
    z = np.concatenate([p, [1.0, 2.0]])
    assert abs(Ellipse([cx, cy], [a, b], th).h(z)) < 1e-9
    assert abs(KeepInEllipse([cx, cy], [a, b], th).h(z)) < 1e-9
    inside = np.concatenate([np.array([cx, cy]) + 0.5 * (p - [cx, cy]), [0, 0]])
    assert Ellipse([cx, cy], [a, b], th).h(inside) < 0
    assert KeepInEllipse([cx, cy], [a, b], th).h(inside) > 0


def test_circle_value_and_batch():
    c = Circle([1.0, 2.0], 3.0)
    z = np.array([[1.0, 2.0, 0, 0], [4.0, 2.0, 5, 5], [1.0, 7.0, 0, 0]])
    np.testing.assert_allclose(c.h(z), [-9.0, 0.0, 16.0])
    assert c.h(z[None]).shape == (1, 3)
    assert c.bounding_radius == pytest.approx(3.0)
    assert Ellipse([0, 0], [4.0, 1.5], 0.3).bounding_radius == pytest.approx(4.0)


def test_keep_in_ellipse_is_the_padded_ellipsoid():
    ke = KeepInEllipse((40.0, 0.0), (60.0, 45.0))
    W, p = ke.ellipsoid(4)
    np.testing.assert_allclose(W, np.diag([1 / 60**2, 1 / 45**2, 0, 0]))
    general = KeepInEllipsoid(W, p)
    z = np.random.default_rng(3).normal(scale=50, size=(20, 4))
    np.testing.assert_allclose(ke.h(z), general.h(z))
    np.testing.assert_allclose(ke.grad(z), general.grad(z))


def test_capsule_distance():
    cap = Capsule([0.0, 0.0], [10.0, 0.0], 2.0)
    pts = np.array([[5.0, 3.0, 0, 0], [-3.0, 4.0, 0, 0], [12.0, 0.0, 0, 0]])
    np.testing.assert_allclose(cap.h(pts), [9 - 4, 25 - 4, 4 - 4])


def test_general_keep_out_matches_circle():
    c = Circle([2.0, -1.0], 1.5)
    k = KeepOut(lambda z: float(c.h(z)), c.grad, c.hess, name="circle")
    z = np.random.default_rng(4).normal(size=(5, 4))
    np.testing.assert_allclose(k.h(z), c.h(z))
    np.testing.assert_allclose(k.grad(z), c.grad(z))
    np.testing.assert_allclose(k.hess(z), c.hess(z))


def test_moving_barrier_stays_in_its_envelope():
    mb = MovingBarrier(Ellipse([0.0, 0.0], [3.0, 1.0], 0.4), end=[8.0, 6.0], period=10.0)
    env = mb.envelope()
    rng = np.random.default_rng(5)
    for t in np.linspace(0, 20, 41):
        bar = mb.at(t)
        # points of the moving ellipse's region are inside the envelope
        ang = rng.uniform(0, 2 * np.pi, 50)
        rad = np.sqrt(rng.uniform(0, 1, 50))
        local = np.column_stack([3.0 * rad * np.cos(ang), 1.0 * rad * np.sin(ang)])
        pts = bar.center + local @ rotation(0.4).T
        assert np.all(env.h(pts) <= 1e-9)
    np.testing.assert_allclose(mb.at(0.0).center, [0, 0])
    np.testing.assert_allclose(mb.at(5.0).center, [8, 6])
    assert mb.max_speed == pytest.approx(np.pi * 10.0 / 10.0)


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: Circle([0, 0], -1.0), "radius must be > 0"),
        (lambda: Circle([0, 0], 0.0), "radius must be > 0"),
        (lambda: Circle([0, np.nan], 1.0), "center must be finite"),
        (lambda: Circle([0, 0, 0], 1.0), r"center must have shape \(2,\)"),
        (lambda: Ellipse([0, 0], [1.0, -2.0]), "semi_axes must be > 0"),
        (lambda: Ellipse([0, 0], [1.0, 2.0], np.inf), "angle must be finite"),
        (lambda: KeepInEllipse([0, 0], [0.0, 2.0]), "semi_axes must be > 0"),
        (lambda: KeepInEllipsoid(-np.eye(2), [0, 0]), "positive semi-definite"),
        (lambda: KeepInEllipsoid([[1.0, 2.0], [0.0, 1.0]], [0, 0]), "symmetric"),
        (lambda: KeepInEllipsoid(np.ones((2, 3)), [0, 0]), "square"),
        (lambda: KeepInEllipsoid(np.eye(2), [0, 0, 0]), r"p must have shape \(2,\)"),
        (lambda: KeepInEllipsoid(np.zeros((2, 2)), [0, 0]), "must not be zero"),
        (lambda: Capsule([0, 0], [1, 1], -2.0), "radius must be > 0"),
        (lambda: MovingBarrier(Circle([0, 0], 1.0), [1, 1], 0.0), "period must be > 0"),
    ],
)
def test_bad_input_names_the_problem(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_type_errors():
    with pytest.raises(TypeError, match="radius must be a real number"):
        Circle([0, 0], "big")
    with pytest.raises(TypeError, match="h_fn must be callable"):
        KeepOut(1.0, lambda z: z, lambda z: z)
    with pytest.raises(TypeError, match="base must be a Circle, Ellipse, ConvexPolygon"):
        MovingBarrier(Capsule([0, 0], [1, 0], 1.0), [1, 1], 1.0)
    with pytest.raises(ValueError, match="dimension"):
        KeepInEllipsoid(np.eye(3), np.zeros(3)).h(np.zeros(4))

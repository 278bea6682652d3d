"""The quadrotor model: flat maps, the input polytope, and the plant's step, against truth.

Truth: the full rigid body (attitude as a rotation matrix, ``R' = R hat(w)``, yaw rate from the
yaw law) integrated by a fine RK4 here, with the inner loop's inputs recomputed at every stage;
finite differences of the model's own dynamics; the exact discretisation of the chain
(``discretize_chain``); sampling for the input polytope.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.models.flat import discretize_chain, rk4_step
from fmpc_shield.models.quadrotor import Quadrotor
from fmpc_shield.qp.input_set import InputSet

MODEL = Quadrotor()
G = MODEL.gravity
DT = 0.05
E3 = np.array([0.0, 0.0, 1.0])


def random_states(rng: np.random.Generator, n: int, accel: float = 4.0) -> np.ndarray:
    """States with flat accelerations in ``[-accel, accel]^3`` (tilt below 60 degrees)."""
    z = np.column_stack(
        [
            rng.uniform(-10, 10, (n, 3)),
            rng.uniform(-5, 5, (n, 3)),
            rng.uniform(-accel, accel, (n, 3)),
        ]
    )
    return MODEL.from_flat(z)


def random_inputs(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, (n, 3)) * MODEL.input_upper * scale


# ----------------------------------------------------------------------------- the rigid body


def hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rigid_body(s: np.ndarray, jerk: np.ndarray) -> np.ndarray:
    """``s = (p, v, R (row-major), c)``: the rigid body, the inner loop's inputs ``clip(psi^-1(z,
    j))`` from this state (its frame read from ``R``, not from the model's maps) and the yaw rate
    ``wz = wx b3x / b1x`` that holds ``b2 . e1 = 0``."""
    v, R, c = s[3:6], s[6:15].reshape(3, 3), s[15]
    b1, b2, b3 = R[:, 0], R[:, 1], R[:, 2]
    u = np.array([b3 @ jerk, -(b2 @ jerk) / c, (b1 @ jerk) / c])
    tau, wx, wy = np.clip(u, MODEL.input_lower, MODEL.input_upper)
    w = np.array([wx, wy, wx * b3[0] / b1[0]])
    return np.concatenate([v, c * b3 - G * E3, (R @ hat(w)).ravel(), [tau]])


def fly_rigid_body(x: np.ndarray, u: np.ndarray, dt: float, n: int = 2000) -> np.ndarray:
    """The inner loop tracking ``psi(x, u)`` for ``dt``, by RK4 at ``dt / n`` on the 16-state
    rigid body; returned as ``(p, v, R, c)``."""
    jerk = MODEL.flat_input(x, u)
    s = np.concatenate([x[:6], MODEL.attitude(x).ravel(), [x[8]]])
    for _ in range(n):
        s = rk4_step(lambda y, j: rigid_body(y, j), s, jerk, dt / n)
    return s


def test_attitude_is_a_rotation_with_the_heading_convention():
    R = MODEL.attitude(random_states(np.random.default_rng(0), 50))
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-14)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    np.testing.assert_allclose(R[:, 0, 1], 0.0, atol=1e-15)  # b2 . e1 = 0
    np.testing.assert_array_equal(MODEL.attitude(MODEL.hover([1.0, 2.0, 3.0])), np.eye(3))


def test_dynamics_is_the_rigid_body_with_the_yaw_law():
    """Along ``dynamics``, position, velocity and thrust move as the rigid body's, and the
    attitude's derivative (central differences) is ``R hat(w)`` with the yaw law's ``wz``."""
    rng = np.random.default_rng(1)
    for x, u in zip(random_states(rng, 20), random_inputs(rng, 20), strict=True):
        f = MODEL.dynamics(x, u)
        R = MODEL.attitude(x)
        w = MODEL.body_rates(x, u)
        eps = 1e-6
        dR = (MODEL.attitude(x + eps * f) - MODEL.attitude(x - eps * f)) / (2 * eps)
        np.testing.assert_allclose(dR, R @ hat(w), atol=1e-8)
        np.testing.assert_allclose(f[:3], x[3:6])
        np.testing.assert_allclose(f[3:6], x[8] * R[:, 2] - G * E3, atol=1e-14)
        assert f[8] == u[0]


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.0, 0.3, 1.0, 1.6]))
def test_step_is_the_rigid_body_under_the_inner_loop(seed, scale):
    """The 16-state rigid body under the inner loop, fine RK4, against ``step``: to 1e-10 when
    no input clips (the chain's exact step), and to 2e-7 with inputs at and beyond the corners
    of the box (the inner loop clips; ``step`` integrates it by RK4 at 1 ms, refined where a
    bound starts or stops clipping: 3e-8 at worst in 150 random cases)."""
    rng = np.random.default_rng(seed)
    x = random_states(rng, 1)[0]
    u = np.clip(random_inputs(rng, 1, scale)[0], MODEL.input_lower, MODEL.input_upper)
    s = fly_rigid_body(x, u, DT)
    x1 = MODEL.step(x, u, DT)
    tol = 1e-10 if scale <= 0.3 else 2e-7
    np.testing.assert_allclose(x1[:6], s[:6], atol=tol)
    np.testing.assert_allclose(x1[8], s[15], atol=tol)
    np.testing.assert_allclose(MODEL.attitude(x1), s[6:15].reshape(3, 3), atol=tol)
    assert abs(s[6 + 1]) < 1e-9  # R[0, 1] = b2 . e1: the yaw law held the heading


def test_an_unclipped_step_is_the_chains_exact_step():
    """With a jerk inside the least ball of ``V`` along the step, ``step`` is ``F_d z + G_d j``
    (eq. 6) to rounding, for any dt."""
    rng = np.random.default_rng(2)
    for dt in (0.01, DT, 0.3):
        Fd, Gd = discretize_chain(3, 3, dt)
        x = random_states(rng, 40, accel=3.0)
        u = random_inputs(rng, 40, 0.15)
        z1 = MODEL.to_flat(MODEL.step(x, u, dt))
        expected = MODEL.to_flat(x) @ Fd.T + MODEL.flat_input(x, u) @ Gd.T
        np.testing.assert_allclose(z1, expected, rtol=1e-12, atol=1e-11)


def test_the_inner_loop_keeps_the_inputs_in_the_box():
    """The jerk the plant flies, by differences of its own path at fine times, maps back into
    the input box at every time of a step whose reference leaves it (corner inputs)."""
    rng = np.random.default_rng(4)
    worst = 0.0
    for x in random_states(rng, 10):
        u = MODEL.input_upper * rng.choice([-1.0, 1.0], 3)
        t = np.linspace(0.0, DT, 26)
        path = MODEL.to_flat(np.array([MODEL.step(x, u, ti) for ti in t]))
        jerk = np.diff(path[:, 6:9], axis=0) / np.diff(t)[:, None]  # a' over each interval
        mid = MODEL.to_flat(np.array([MODEL.step(x, u, ti) for ti in 0.5 * (t[1:] + t[:-1])]))
        inputs = MODEL.physical_input(mid, jerk)
        worst = max(worst, float(np.max(np.abs(inputs) / MODEL.input_upper)))
    assert worst <= 1.0 + 1e-4  # the differences' own error
    assert worst > 0.99  # and the limits were reached


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_flat_maps_round_trip(seed):
    rng = np.random.default_rng(seed)
    x = random_states(rng, 20, accel=8.0)
    np.testing.assert_allclose(MODEL.from_flat(MODEL.to_flat(x)), x, atol=1e-12)
    z = MODEL.to_flat(x)
    np.testing.assert_allclose(MODEL.to_flat(MODEL.from_flat(z)), z, atol=1e-12)
    u = random_inputs(rng, 20, 2.0)
    j = MODEL.flat_input(x, u)
    np.testing.assert_allclose(MODEL.physical_input(z, j), u, atol=1e-12)
    np.testing.assert_allclose(MODEL.flat_input(x, MODEL.physical_input(z, j)), j, atol=1e-11)


def test_flat_input_is_the_jerk_of_the_dynamics():
    """``psi(x, u)`` is the derivative of the flat acceleration along ``dynamics`` (central
    differences of RK4 steps of the held-input body), and ``to_flat`` gives ``(p, p', p'')``."""
    rng = np.random.default_rng(5)
    for x, u in zip(random_states(rng, 10), random_inputs(rng, 10), strict=True):
        h = 1e-4
        fwd, back = rk4_step(MODEL.dynamics, x, u, h), rk4_step(MODEL.dynamics, x, u, -h)
        zf, zb, z = MODEL.to_flat(fwd), MODEL.to_flat(back), MODEL.to_flat(x)
        np.testing.assert_allclose((zf[6:9] - zb[6:9]) / (2 * h), MODEL.flat_input(x, u),
                                   rtol=1e-6, atol=1e-6)  # fmt: skip
        np.testing.assert_allclose((zf[:6] - zb[:6]) / (2 * h), z[3:9], rtol=1e-6, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_input_polytope_is_the_image_of_the_box(seed):
    """Sampled jerks lie in ``V(z)`` exactly when ``psi^-1`` maps them into the box; it is a
    parallelepiped whose vertices map to the box's corners."""
    rng = np.random.default_rng(seed)
    z = MODEL.to_flat(random_states(rng, 1, accel=6.0)[0])
    H, g = MODEL.input_polytope(z)
    reach = 1.2 * np.hypot(np.sqrt(2.0) * g[1], g[0])  # past the corners' distance from 0
    jerks = rng.uniform(-reach, reach, (4000, 3))
    u = MODEL.physical_input(np.broadcast_to(z, (4000, 9)), jerks)
    in_box = np.all(np.abs(u) <= MODEL.input_upper, axis=1)
    in_poly = np.all(jerks @ H.T <= g, axis=1)
    decided = np.min(np.abs(jerks @ H.T - g), axis=1) > 1e-9
    np.testing.assert_array_equal(in_box[decided], in_poly[decided])
    assert 0.01 < in_box.mean() < 0.99
    sets = InputSet.at(MODEL, z)
    assert sets.box is not None and sets.vertices.shape == (8, 3)
    corners = MODEL.physical_input(np.broadcast_to(z, (8, 9)), sets.vertices)
    np.testing.assert_allclose(np.abs(corners), np.broadcast_to(MODEL.input_upper, (8, 3)),
                               rtol=1e-12)  # fmt: skip


def test_hover_is_an_equilibrium_and_the_maps_broadcast():
    x = MODEL.hover([1.0, -2.0, 3.0])
    np.testing.assert_array_equal(MODEL.to_flat(x), [1.0, -2.0, 3.0, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(MODEL.step(x, np.zeros(3), DT), x)
    np.testing.assert_array_equal(MODEL.physical_input(MODEL.to_flat(x), np.zeros(3)), 0.0)
    rng = np.random.default_rng(6)
    xs = random_states(rng, 6).reshape(2, 3, 9)
    us = random_inputs(rng, 6, 1.2).reshape(2, 3, 3)
    batch = MODEL.step(xs, us, DT)
    assert batch.shape == (2, 3, 9)
    for i in range(2):
        for k in range(3):
            np.testing.assert_array_equal(batch[i, k], MODEL.step(xs[i, k], us[i, k], DT))
    np.testing.assert_array_equal(
        MODEL.step(xs, us[0, 0], DT)[1, 2], MODEL.step(xs[1, 2], us[0, 0], DT)
    )
    assert MODEL.flat_input(xs, us).shape == (2, 3, 3)
    assert MODEL.to_flat(xs).shape == (2, 3, 9)


def test_parameters_and_inputs_are_validated():
    for kwargs, match in [
        ({"gravity": 0.0}, "gravity must be > 0"),
        ({"thrust_range": (12.0, 20.0)}, "thrust_range"),
        ({"thrust_range": (0.0, 20.0)}, "thrust_range"),
        ({"tilt_max": math.pi / 2}, "tilt_max"),
        ({"body_rate_max": -1.0}, "body_rate_max must be > 0"),
        ({"thrust_rate_max": float("nan")}, "thrust_rate_max must be finite"),
        ({"substep": 0.0}, "substep must be > 0"),
    ]:
        with pytest.raises(ValueError, match=match):
            Quadrotor(**kwargs)
    with pytest.raises(ValueError, match="last dimension 9"):
        MODEL.to_flat(np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        MODEL.flat_input(np.full(9, np.nan), np.zeros(3))
    free_fall = np.array([0, 0, 0, 0, 0, 0, 0, 0, -G])
    with pytest.raises(ValueError, match="singular"):
        MODEL.physical_input(free_fall, np.zeros(3))
    with pytest.raises(ValueError, match="singular"):
        MODEL.input_polytope(np.array([0, 0, 0, 0, 0, 0, 5.0, 0, -G]))  # thrust along e1
    assert np.all(np.isfinite(MODEL.from_flat(free_fall)))  # phi itself is defined there

"""Tests of ``fmpc_shield.envs.quadrotor.path``: the path of a quadrotor step and the continuous
path check.

Truth is a dense simulation of the step: ``Quadrotor.step`` over ``dt / 1000`` a thousand
times, the jerk of the step's input held (``physical_input`` of it at each sub-step's state,
the inner loop's own reference), and every barrier's signed distance evaluated at every point:
spheres and the box in closed form, ellipsoids by projecting onto them (a bisection on the
multiplier, exact for points outside; inside, the lower bound ``(1 - rho) a_min`` on the
depth), moving barriers where they are at each point's time. The check must flag every path
deeper than ``DEPTH`` in a barrier and flag only paths that come within the dense spacing (and
the tube of a clipped step) of one.
"""

from __future__ import annotations

import numpy as np
import pytest
from env_truth import quadrotor_dense_path
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.barriers import (
    Capsule,
    Ellipsoid,
    KeepInBox,
    KeepOut,
    MovingBarrier,
    Sphere,
    rotation_zyx,
)
from fmpc_shield.envs.quadrotor.path import DEPTH, TUBE, FlightPath, QuadrotorPathBarriers
from fmpc_shield.errors import UnsupportedBarrierError
from fmpc_shield.models.quadrotor import Quadrotor

MODEL = Quadrotor()
N_DENSE = 1000
FAST = settings(max_examples=25, deadline=None)


def ellipsoid_signed_distance(b, p):
    """Signed distance (m) from points ``p (n, 3)``: exact outside (the projection onto the
    ellipsoid, ``y = c + (I + lam E)^-1 (p - c)`` with ``lam`` bisected), ``-(1 - rho) a_min``
    (at least the depth) inside."""
    vals, vecs = np.linalg.eigh(b.E)  # 1 / a^2
    w = (p - b.center) @ vecs
    rho = np.sqrt(np.einsum("ni,i,ni->n", w, vals, w))
    lo, hi = np.zeros(len(p)), np.full(len(p), 1e12)
    for _ in range(200):
        lam = 0.5 * (lo + hi)
        y = w / (1.0 + lam[:, None] * vals)
        outside = np.einsum("ni,i,ni->n", y, vals, y) > 1.0
        lo, hi = np.where(outside, lam, lo), np.where(outside, hi, lam)
    y = w / (1.0 + hi[:, None] * vals)
    a_min = 1.0 / np.sqrt(vals.max())
    return np.where(rho > 1.0, np.linalg.norm(w - y, axis=1), -(1.0 - rho) * a_min)


def signed_distance(b, p):
    if isinstance(b, Sphere):
        return np.linalg.norm(p - b.center, axis=1) - b.radius
    if isinstance(b, KeepInBox):
        inside = np.all((p > b.lower) & (p < b.upper), axis=1)
        outside = np.linalg.norm(p - np.clip(p, b.lower, b.upper), axis=1)
        return np.where(inside, b.h(p), -outside)
    return ellipsoid_signed_distance(b, p)


def truth(x, u, dt, t0, static=(), moving=()):
    """Least signed distance over the dense path, and the dense spacing (m) of that path
    relative to each barrier (the quadrotor's, plus the barrier's own motion)."""
    times, states = quadrotor_dense_path(x, u, dt, N_DENSE)
    p = states[:, :3]
    worst, spacing = np.inf, np.max(np.linalg.norm(np.diff(p, axis=0), axis=1))
    for b in static:
        worst = min(worst, float(signed_distance(b, p).min()))
    for m in moving:
        shift = m.center_at(t0 + times[:, None]) - m.start
        worst = min(worst, float(signed_distance(m.base, p - shift).min()))
        spacing += m.max_speed * dt / N_DENSE
    return worst, spacing


def check_against_truth(x, u, dt, t0, static=(), moving=()):
    path = FlightPath.of(MODEL, x, u, dt)
    flagged = QuadrotorPathBarriers(static, moving).violated(path, t0)
    worst, spacing = truth(x, u, dt, t0, static, moving)
    if worst < -DEPTH - 1e-9:
        assert flagged, f"a path {-worst * 1e3:.3f} mm deep was not flagged"
    if flagged:  # a path point within TUBE of a sample is inside: a dense point near it
        tol = spacing / 2 + (0.0 if path.exact else TUBE) + 1e-8
        assert worst < tol, f"flagged, but the path stays {worst:.2e} m out"
    return flagged, worst, path


# states in the flight envelope (tilts up to ~35 degrees), inputs anywhere in the box and at
# its corners, where the inner loop clips
states = st.tuples(
    st.lists(st.floats(-6.0, 6.0), min_size=3, max_size=3),
    st.floats(-0.6, 0.6),
    st.floats(-0.6, 0.6),
    st.floats(4.0, 18.0),
).map(lambda s: np.array([1.0, -2.0, 3.0, *s[0], s[1], s[2], s[3]]))
unit = st.floats(-1.0, 1.0)
inputs = st.one_of(
    st.tuples(unit, unit, unit),
    st.tuples(*(st.sampled_from([-1.0, 1.0]),) * 3),
).map(lambda a: np.array(a) * MODEL.input_upper)
periods = st.sampled_from([0.02, 0.05, 0.1])


def _point_at(x, u, dt, fraction):
    """The dense path's point at ``fraction`` of the step, and its time."""
    times, states = quadrotor_dense_path(x, u, dt, N_DENSE)
    k = round(fraction * N_DENSE)
    return states[k, :3], times[k]


def _side(x, u, dt, fraction, n, tangent):
    """``n``, or with ``tangent`` its part across the path's velocity at ``fraction`` (a
    surface with this normal there touches the path: the borderline cases)."""
    _, states = quadrotor_dense_path(x, u, dt, N_DENSE)
    v = states[round(fraction * N_DENSE), 3:6]
    speed = np.linalg.norm(v)
    if not tangent or speed < 1e-6:
        return n
    across = n - (n @ v) * v / speed**2
    norm = np.linalg.norm(across)
    return across / norm if norm > 1e-6 else n


def _normal(yaw, pitch):
    return np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])


directions = st.tuples(st.floats(-np.pi, np.pi), st.floats(-1.5, 1.5)).map(lambda a: _normal(*a))


# ----------------------------------------------------------------------------------- path


@FAST
@given(x=states, u=inputs, dt=periods)
def test_the_pieces_are_the_path_the_plant_flies(x, u, dt):
    path = FlightPath.of(MODEL, x, u, dt)
    pc = path.pieces
    times, states = quadrotor_dense_path(x, u, dt, N_DENSE)
    k = np.clip(np.searchsorted(pc.start, times, side="right") - 1, 0, len(pc.start) - 1)
    s = (times - pc.start[k])[:, None]
    poly = pc.p[k] + s * (pc.v[k] + s * (0.5 * pc.a[k] + s * pc.jerk[k] / 6.0))
    error = np.linalg.norm(poly - states[:, :3], axis=1).max()
    assert error <= pc.tube + 1e-7
    assert pc.tube <= TUBE and (pc.tube == 0.0) is path.exact
    speeds = np.linalg.norm(states[:, 3:6], axis=1)
    assert np.all(speeds <= pc.speed[k] + 1e-9)  # the pieces' speed bounds hold on the path
    assert np.linalg.norm(states[:, :3] - x[:3], axis=1).max() <= path.reach + 1e-9
    if path.exact:  # the ball test's promise: the plant's step is the chain's cubic
        z = MODEL.to_flat(x)
        j = MODEL.flat_input(x, u)
        end = z[:3] + dt * (z[3:6] + dt * (0.5 * z[6:9] + dt * j / 6.0))
        np.testing.assert_allclose(MODEL.step(x, u, dt)[:3], end, rtol=0, atol=1e-10)
        assert error <= 1e-9


def test_both_kinds_of_step_occur():
    x = MODEL.hover(np.zeros(3))
    assert FlightPath.of(MODEL, x, np.array([5.0, 0.5, -0.5]), 0.05).exact
    # thrust falling at full rate while tilting at full rate: the box V(z) shrinks under j
    clipped = FlightPath.of(MODEL, x, -MODEL.input_upper, 0.05)
    assert not clipped.exact and len(clipped.pieces.start) > 1


# ---------------------------------------------------------------------------- the check


@FAST
@given(
    x=states,
    u=inputs,
    dt=periods,
    fraction=st.floats(0.0, 1.0),
    radius=st.floats(0.05, 3.0),
    n=directions,
    tangent=st.booleans(),
    offset=st.floats(-5e-3, 5e-3),
)
def test_spheres_within_the_bound(x, u, dt, fraction, radius, n, tangent, offset):
    p, _ = _point_at(x, u, dt, fraction)
    n = _side(x, u, dt, fraction, n, tangent)
    sphere = Sphere(p + (radius + offset) * n, radius)  # its surface `offset` from a path point
    flagged, worst, _ = check_against_truth(x, u, dt, 0.0, (sphere,))
    if offset < -DEPTH - 1e-6:
        assert flagged and worst < 0.0


@FAST
@given(
    x=states,
    u=inputs,
    dt=periods,
    fraction=st.floats(0.0, 1.0),
    axes=st.lists(st.floats(0.3, 5.0), min_size=3, max_size=3),
    angles=st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3),
    n=directions,
    tangent=st.booleans(),
    offset=st.floats(-5e-3, 5e-3),
)
def test_rotated_ellipsoids_within_the_bound(x, u, dt, fraction, axes, angles, n, tangent, offset):
    p, _ = _point_at(x, u, dt, fraction)
    n = _side(x, u, dt, fraction, n, tangent)
    a, R = np.array(axes), rotation_zyx(*angles)
    inverse = R @ np.diag(a**2) @ R.T  # E^-1
    surface = inverse @ n / np.sqrt(n @ inverse @ n)  # the surface point whose normal is n
    # the path point lies `offset` outside along the normal (the least radius of curvature,
    # a_min^2 / a_max >= 18 mm, exceeds |offset|: its depth inside is -offset exactly)
    ellipsoid = Ellipsoid(p - surface - offset * n, a, R)
    flagged, _, _ = check_against_truth(x, u, dt, 0.0, (ellipsoid,))
    if offset < -DEPTH - 1e-6:
        assert flagged


@FAST
@given(
    x=states,
    u=inputs,
    dt=periods,
    fraction=st.floats(0.0, 1.0),
    axis=st.integers(0, 2),
    upper=st.booleans(),
    offset=st.floats(-5e-3, 5e-3),
)
def test_the_arena_box_within_the_bound(x, u, dt, fraction, axis, upper, offset):
    p, _ = _point_at(x, u, dt, fraction)
    lower, high = p - 50.0, p + 50.0
    if upper:  # the face `offset` beyond the path point (inside the box for offset > 0)
        high[axis] = p[axis] + offset
    else:
        lower[axis] = p[axis] - offset
    flagged, _, _ = check_against_truth(x, u, dt, 0.0, (KeepInBox(lower, high),))
    if offset < -DEPTH - 1e-6:
        assert flagged


@FAST
@given(
    x=states,
    u=inputs,
    dt=periods,
    fraction=st.floats(0.0, 1.0),
    radius=st.floats(0.05, 2.0),
    heading=directions,
    side=directions,
    tangent=st.booleans(),
    length=st.floats(0.5, 10.0),
    speed=st.floats(0.2, 3.0),
    offset=st.floats(-5e-3, 5e-3),
    t0=st.floats(0.0, 30.0),
)
def test_moving_spheres_by_their_relative_motion(
    x, u, dt, fraction, radius, heading, side, tangent, length, speed, offset, t0
):
    p, t = _point_at(x, u, dt, fraction)
    side = _side(x, u, dt, fraction, side, tangent)  # across the quadrotor's own velocity
    segment = length * heading
    period = np.pi * length / speed
    frac = 0.5 * (1.0 - np.cos(2.0 * np.pi * (t0 + t) / period))
    there = p + (radius + offset) * side  # where the sphere is at time t0 + t
    mover = MovingBarrier(Sphere(there - frac * segment, radius), there + (1 - frac) * segment,
                          period=period)  # fmt: skip
    np.testing.assert_allclose(mover.center_at(t0 + t), there, atol=1e-9)
    flagged, _, _ = check_against_truth(x, u, dt, t0, moving=(mover,))
    if offset < -DEPTH - 1e-6:
        assert flagged


class CountingSphere(Sphere):
    """A sphere that counts the calls of its ``h``."""

    calls = 0

    def h(self, z):
        CountingSphere.calls += 1
        return super().h(z)


def test_barriers_out_of_reach_are_not_sampled():
    x = MODEL.hover(np.zeros(3))
    x[3] = 10.0  # 10 m/s along x: the step's path is within 0.5 m of the start
    path = FlightPath.of(MODEL, x, np.zeros(3), 0.05)
    assert path.exact and path.reach == pytest.approx(0.5)
    CountingSphere.calls = 0
    far = CountingSphere(np.array([0.0, 3.0, 0.0]), 2.0)  # its ball 1 m from the start
    assert not QuadrotorPathBarriers((far,), ()).violated(path, 0.0)
    assert CountingSphere.calls == 0
    near = CountingSphere(np.array([0.25, 2.4, 0.0]), 2.0)  # in reach, 0.4 m off the path
    assert not QuadrotorPathBarriers((near,), ()).violated(path, 0.0)
    assert CountingSphere.calls > 0
    hit = Sphere(np.array([0.25, 2.0 - 2e-3, 0.0]), 2.0)  # 2 mm into the path
    assert QuadrotorPathBarriers((hit,), ()).violated(path, 0.0)
    box = KeepInBox(np.full(3, -10.0), np.array([0.49, 10.0, 10.0]))  # flown out of mid-step
    assert QuadrotorPathBarriers((box,), ()).violated(path, 0.0)


def test_appeared_barriers_are_checked_and_unsupported_ones_named():
    x = MODEL.hover(np.zeros(3))
    path = FlightPath.of(MODEL, x, np.array([30.0, 0.0, 0.0]), 0.05)
    check = QuadrotorPathBarriers((), ())
    assert not check.violated(path, 0.0)
    check.add(Sphere(np.zeros(3), 1.0))
    assert check.violated(path, 0.0)
    with pytest.raises(UnsupportedBarrierError, match=r"3-D path check.*Capsule"):
        QuadrotorPathBarriers((Capsule(np.zeros(3), np.ones(3), 1.0),), ())
    keep_out = KeepOut(lambda z: 1.0, lambda z: np.zeros(3), lambda z: np.zeros((3, 3)))
    with pytest.raises(UnsupportedBarrierError, match="KeepOut"):
        check.add(keep_out)

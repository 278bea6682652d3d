"""Tests of ``fmpc_shield.envs.car.path``: the step's arc and the continuous path check.

Truth is a dense simulation of the step: ``model.step`` (the exact step) over ``dt / 10000``
ten thousand times, and each barrier's signed distance evaluated at every point (circles in
closed form, ellipses with ``distance_to_ellipse``, itself checked against sampled boundaries
in ``test_geometry``), moving barriers where they are at each point's time. With ``delta``
the check's sample spacing, the check must flag every path deeper than ``delta / 2`` in a
barrier, flag only paths that enter one, and judge static discs exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from env_truth import car_dense_path
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepOut,
    MovingBarrier,
    rotation,
)
from fmpc_shield.envs import distance_to_ellipse
from fmpc_shield.envs.car.path import RESOLUTION, PathBarriers, StepArc, least_h
from fmpc_shield.errors import UnsupportedBarrierError
from fmpc_shield.models.ackermann import Ackermann

MODEL = Ackermann()
N_DENSE = 10_000
FAST = settings(max_examples=25, deadline=None)


def signed_distance(barrier, p):
    """Signed distance (m) from points ``p (n, 2)`` to the boundary, positive on the safe side."""
    if isinstance(barrier, Circle):
        return np.linalg.norm(p - barrier.center, axis=1) - barrier.radius
    d = distance_to_ellipse(p, barrier.center, barrier.semi_axes, barrier.angle)
    return np.where(barrier.h(p) >= 0.0, d, -d)


def truth(x, u, dt, t0, static=(), moving=()):
    """Least signed distance over the dense path, and the dense spacing (m) of that path
    relative to each barrier (the car's, plus the barrier's own motion)."""
    times, p = car_dense_path(x, u, dt, N_DENSE)
    worst, spacing = np.inf, np.max(np.linalg.norm(np.diff(p, axis=0), axis=1))
    for b in static:
        worst = min(worst, float(signed_distance(b, p).min()))
    for m in moving:
        shift = m.center_at(t0 + times[:, None]) - m.start
        worst = min(worst, float(signed_distance(m.base, p - shift).min()))
        spacing += m.max_speed * dt / N_DENSE
    return worst, spacing


def check_against_truth(x, u, dt, t0, static=(), moving=(), exact=False):
    flagged = PathBarriers(static, moving).violated(StepArc.of(MODEL, x, u, dt), t0)
    worst, spacing = truth(x, u, dt, t0, static, moving)
    if worst < -RESOLUTION / 2 - 1e-9:
        assert flagged, f"a path {-worst * 1e3:.3f} mm deep was not flagged"
    if flagged:  # some path point is inside: a dense point lies within spacing / 2 of it
        assert worst < spacing / 2 + 1e-9, f"flagged, but the path stays {worst:.2e} m out"
    if exact and worst < -1e-9:
        assert flagged, f"a disc entered {-worst * 1e3:.4f} mm deep was not flagged"
    return flagged, worst


states = st.tuples(st.floats(-np.pi, np.pi), st.floats(3.0, 12.0)).map(
    lambda v: np.array([1.0, -2.0, v[0], v[1]])
)
inputs = st.tuples(st.floats(3.0, 12.0), st.floats(-0.1, 0.1)).map(np.array)
periods = st.floats(0.01, 0.6)


def _point_at(x, u, dt, fraction):
    """The dense path's point at ``fraction`` of the step, and its time."""
    times, p = car_dense_path(x, u, dt, N_DENSE)
    k = round(fraction * N_DENSE)
    return p[k], times[k]


# ----------------------------------------------------------------------------------- arc


@FAST
@given(x=states, u=inputs, dt=periods)
def test_the_arc_is_the_path_the_car_drives(x, u, dt):
    arc = StepArc.of(MODEL, x, u, dt)
    times, p = car_dense_path(x, u, dt, N_DENSE)
    k = np.arange(0, N_DENSE + 1, 500)
    np.testing.assert_allclose(arc.points(arc.arc_length(times[k])), p[k], rtol=0, atol=1e-9)
    assert arc.length == pytest.approx(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    end = MODEL.step(x, u, dt)
    np.testing.assert_allclose(arc.points(np.array(arc.length)), end[:2], rtol=0, atol=1e-9)
    speeds = [MODEL.step(x, u, t)[3] for t in times[k][1:]]
    assert max(x[3], *speeds) <= arc.max_speed + 1e-12


def test_a_straight_arc_and_a_full_circle():
    x = np.array([0.0, 0.0, 0.0, 6.0])
    arc = StepArc.of(MODEL, x, np.array([6.0, 0.0]), 0.5)
    np.testing.assert_allclose(arc.points(np.array([0.0, 1.5, 3.0])), [[0, 0], [1.5, 0], [3, 0]])
    # 6 s at 12 m/s on a 10 m circle: more than a full turn; a disc on the far side is hit
    x = np.array([0.0, 0.0, 0.0, 12.0])
    u = np.array([12.0, 0.1])
    far = Circle(np.array([0.0, 20.0 + 0.5 - 5e-4]), 0.5)  # 0.5 mm into the ring's top
    assert PathBarriers((far,), ()).violated(StepArc.of(MODEL, x, u, 6.0), 0.0)
    clear = Circle(np.array([0.0, 20.0 + 0.5 + 5e-4]), 0.5)
    assert not PathBarriers((clear,), ()).violated(StepArc.of(MODEL, x, u, 6.0), 0.0)
    assert not PathBarriers((far,), ()).violated(StepArc.of(MODEL, x, u, 1.0), 0.0)


# --------------------------------------------------------------------------- the check


@FAST
@given(
    x=states,
    u=inputs,
    dt=periods,
    fraction=st.floats(0.0, 1.0),
    radius=st.floats(0.01, 5.0),
    direction=st.floats(-np.pi, np.pi),
    offset=st.floats(-5e-3, 5e-3),
)
def test_static_discs_are_judged_exactly(x, u, dt, fraction, radius, direction, offset):
    p, _ = _point_at(x, u, dt, fraction)
    n = np.array([np.cos(direction), np.sin(direction)])
    disc = Circle(p + (radius + offset) * n, radius)  # its boundary `offset` from a path point
    flagged, worst = check_against_truth(x, u, dt, 0.0, (disc,), exact=True)
    if offset < -1e-6:
        assert flagged and worst < 0.0


def _ellipse_through(point, semi_axes, angle, phi, offset, keep_in):
    """An ellipse whose boundary passes ``offset`` (m) from ``point`` along its normal there
    (``point`` outside it for ``offset > 0``), at parameter ``phi`` of the boundary."""
    R = rotation(angle)
    local = semi_axes * np.array([np.cos(phi), np.sin(phi)])
    normal = R @ (local / semi_axes**2)
    normal /= np.linalg.norm(normal)  # outward
    sign = -1.0 if keep_in else 1.0
    center = point - R @ local - sign * offset * normal
    cls = KeepInEllipse if keep_in else Ellipse
    return cls(center=center, semi_axes=semi_axes, angle=angle)


ellipses = st.tuples(
    st.floats(0.05, 8.0),
    st.floats(0.05, 8.0),
    st.floats(-np.pi, np.pi),
    st.floats(-np.pi, np.pi),
)


@FAST
@given(
    x=states,
    u=inputs,
    dt=periods,
    fraction=st.floats(0.0, 1.0),
    shape=ellipses,
    offset=st.floats(-5e-3, 5e-3),
    keep_in=st.booleans(),
)
def test_ellipses_and_the_arena_within_the_bound(x, u, dt, fraction, shape, offset, keep_in):
    a, b, angle, phi = shape
    p, _ = _point_at(x, u, dt, fraction)
    axes = np.array([a, b]) * (60.0 if keep_in else 1.0)  # an arena is large
    barrier = _ellipse_through(p, axes, angle, phi, offset, keep_in)
    flagged, _ = check_against_truth(x, u, dt, 0.0, (barrier,))
    if offset < -RESOLUTION:
        assert flagged


@FAST
@given(
    x=states,
    u=inputs,
    dt=periods,
    fraction=st.floats(0.0, 1.0),
    radius=st.floats(0.02, 3.0),
    heading=st.floats(-np.pi, np.pi),
    length=st.floats(0.5, 15.0),
    speed=st.floats(0.2, 3.0),
    offset=st.floats(-5e-3, 5e-3),
    t0=st.floats(0.0, 30.0),
    ellipse=st.booleans(),
)
def test_moving_barriers_by_their_relative_motion(
    x, u, dt, fraction, radius, heading, length, speed, offset, t0, ellipse
):
    p, t = _point_at(x, u, dt, fraction)
    segment = length * np.array([np.cos(heading), np.sin(heading)])
    period = np.pi * length / speed
    frac = 0.5 * (1.0 - np.cos(2.0 * np.pi * (t0 + t) / period))
    side = np.array([-np.sin(heading), np.cos(heading)])
    if ellipse:
        shape = _ellipse_through(p, np.array([radius, 2 * radius]), heading, 1.0, offset, False)
    else:
        shape = Circle(p + (radius + offset) * side, radius)  # there at time t0 + t
    base = shape.translated(-frac * segment)  # placed at the segment's start
    mover = MovingBarrier(base, base.center + segment, period=period)
    np.testing.assert_allclose(mover.center_at(t0 + t), shape.center, atol=1e-9)
    flagged, _ = check_against_truth(x, u, dt, t0, moving=(mover,))
    if offset < -RESOLUTION:
        assert flagged


class CountingEllipse(Ellipse):
    """An ellipse that counts the points its ``h`` is evaluated at."""

    calls = 0

    def h(self, z):
        CountingEllipse.calls += 1
        return super().h(z)


def test_barriers_out_of_reach_are_not_sampled():
    x = np.array([0.0, 0.0, 0.0, 12.0])
    arc = StepArc.of(MODEL, x, np.array([12.0, 0.1]), 0.05)  # 0.6 m long
    axes = np.array([1.0, 2.0])  # bounding radius 2, 1 m wide along the path
    far = CountingEllipse(np.array([3.5, 0.0]), axes, 0.0)  # its bounding disc out of reach
    CountingEllipse.calls = 0
    assert not PathBarriers((far,), ()).violated(arc, 0.0)
    assert CountingEllipse.calls == 0
    near = CountingEllipse(np.array([2.0, 0.0]), axes, 0.0)  # its disc in reach, itself 0.4 m off
    assert not PathBarriers((near,), ()).violated(arc, 0.0)
    assert CountingEllipse.calls > 0
    inside = CountingEllipse(np.array([1.5, 0.0]), axes, 0.0)
    assert PathBarriers((inside,), ()).violated(arc, 0.0)


def test_unsupported_barriers_are_named():
    with pytest.raises(UnsupportedBarrierError, match=r"path check.*Capsule"):
        PathBarriers((Capsule(np.zeros(2), np.ones(2), 1.0),), ())
    keep_out = KeepOut(lambda z: 1.0, lambda z: np.zeros(2), lambda z: np.zeros((2, 2)))
    with pytest.raises(UnsupportedBarrierError, match="KeepOut"):
        PathBarriers((), ()).add(keep_out)


def test_least_h_is_the_least_of_the_barriers_own_h():
    """The screened minimum is ``min(float(b.h(z)))``, the same float, over random scenes of
    every kind (a subclass of a screened type and a capsule are evaluated as given), states
    anywhere, on a circle's boundary or an ellipse's."""

    class Tilted(Circle):  # a subclass may redefine h: never screened
        def h(self, z):
            return super().h(z) - 0.5

    rng = np.random.default_rng(8)
    for k in range(3000):
        scene = [KeepInEllipse(rng.uniform(-5, 5, 2), rng.uniform(10, 60, 2), rng.uniform(-3, 3))]
        for _ in range(rng.integers(0, 9)):
            kind, c = rng.integers(4), rng.uniform(-30, 30, 2)
            if kind == 0:
                scene.append(Circle(c, rng.uniform(0.5, 6.0)))
            elif kind == 1:
                scene.append(Ellipse(c, rng.uniform(0.5, 7.0, 2), rng.uniform(-3, 3)))
            elif kind == 2:
                scene.append(Capsule(c, rng.uniform(-30, 30, 2), rng.uniform(0.5, 3.0)))
            else:
                scene.append(Tilted(c, rng.uniform(0.5, 6.0)))
        rng.shuffle(scene)
        z = np.concatenate([rng.uniform(-40, 40, 2), rng.uniform(-10, 10, 2)])
        circles = [b for b in scene if type(b) is Circle]
        if k % 3 == 0 and circles:  # on a boundary: h near zero, ties with the arena likely
            a = rng.uniform(0, 2 * np.pi)
            z[:2] = circles[0].center + circles[0].radius * np.array([np.cos(a), np.sin(a)])
        want = min(float(b.h(z)) for b in scene)
        assert np.float64(least_h(z, scene)).tobytes() == np.float64(want).tobytes()

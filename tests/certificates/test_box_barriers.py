"""Keep-out boxes (``Box``) and convex polygons (vertical prisms) in the braking certificates.

Truth: the exact distance between two convex polytopes, computed independently of the kernels:
for two boxes the bounded least-squares problem ``min |p - (c + R s)|^2`` over ``p`` in the
axis-aligned box and ``|s| <= h`` (``scipy.optimize.lsq_linear``, an active-set solver that is
exact for this convex QP); for a rectangle and a polygon the distance from the origin to their
Minkowski difference, the convex hull of the vertex differences. End to end: the braking law
flown by the plant (``Quadrotor.step``, sampled within each step) and each box's own signed
distance ``h``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from fmpc_shield.barriers import (
    Box,
    ConvexPolygon,
    KeepInBox,
    KnownMotion,
    MovingBarrier,
    rotation_zyx,
)
from fmpc_shield.barriers.polygons import convex_hull
from fmpc_shield.certificates.backup import default_backup
from fmpc_shield.certificates.box_clearance import box_clearance, compile_scene
from fmpc_shield.certificates.braking import BrakingBackup
from fmpc_shield.certificates.hover_braking import HoverBraking
from fmpc_shield.certificates.hover_paths import step_boxes
from fmpc_shield.errors import UnsupportedBarrierError
from fmpc_shield.models.double_integrator import DoubleIntegrator
from fmpc_shield.models.quadrotor import Quadrotor

MODEL = Quadrotor()
DT = 0.05
BACKUP = default_backup(MODEL, dt=DT)  # the quadrotor's default certificate (margin 0.2 m)
SETTINGS = settings(max_examples=150, deadline=None)


# ----------------------------------------------------------------------------------- oracles


def box_distance(lo, hi, box: Box) -> float:
    """``min |p - (c + R s)|`` over ``lo <= p <= hi``, ``|s| <= h``: bounded least squares (a
    flat side of ``[lo, hi]`` is a constant, the solver wants ``lower < upper``)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    free = hi > lo
    A = np.hstack([np.eye(3)[:, free], -box.rotation])
    rhs = box.center - lo
    lower = np.concatenate([np.zeros(free.sum()), -box.half])
    upper = np.concatenate([(hi - lo)[free], box.half])
    sol = lsq_linear(A, rhs, bounds=(lower, upper), method="bvls", tol=1e-15)
    return float(np.linalg.norm(A @ sol.x - rhs))


def polygon_distance(lo, hi, poly: ConvexPolygon) -> float:
    """The distance of the rectangle ``[lo, hi]`` (``(2,)``) from the polygon: that of the origin
    from the convex hull of the differences of their vertices (0 inside)."""
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    hull = convex_hull((poly.vertices[:, None, :] - corners[None]).reshape(-1, 2))
    edges = np.roll(hull, -1, axis=0) - hull
    if np.all(edges[:, 0] * -hull[:, 1] - edges[:, 1] * -hull[:, 0] >= 0.0):
        return 0.0  # the origin is left of every counter-clockwise edge
    length2 = (edges * edges).sum(1)
    t = np.clip(-(hull * edges).sum(1) / np.where(length2 > 0.0, length2, 1.0), 0.0, 1.0)
    return float(np.min(np.linalg.norm(hull + t[:, None] * edges, axis=1)))


def clearance(lo, hi, barriers) -> float:
    lo, hi = np.asarray(lo, float)[None], np.asarray(hi, float)[None]
    return float(box_clearance(lo, hi, compile_scene(barriers, 9))[0])


# -------------------------------------------------------------------------------- strategies


def _rotation(q) -> np.ndarray:
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


quaternions = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1
)
quarter = st.sampled_from([0.0, math.pi / 4, math.pi / 2, -math.pi / 2, math.pi, 0.3])
rotations = st.one_of(
    quaternions.map(_rotation),
    st.tuples(quarter, quarter, quarter).map(lambda a: rotation_zyx(*a)),  # ties, parallel edges
    st.floats(-math.pi, math.pi).map(rotation_zyx),  # a yawed building
)
vec = st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3).map(np.array)
sides = st.lists(st.floats(0.05, 6.0), min_size=3, max_size=3).map(np.array)
# an axis-aligned box, some sides flat (a braking box at rest along an axis is a point)
extents = st.lists(st.sampled_from([0.0, 0.5, 2.0]) | st.floats(0.0, 4.0), min_size=3,
                   max_size=3).map(np.array)  # fmt: skip
boxes = st.builds(Box, vec, sides, rotations)


@SETTINGS
@given(box=boxes, lo=vec, size=extents)
def test_box_clearance_is_the_exact_distance_apart_and_at_most_zero_meeting(box, lo, size):
    hi = lo + size
    value, truth = clearance(lo, hi, [box]), box_distance(lo, hi, box)
    assert value <= truth + 1e-9
    if truth > 1e-9:
        assert value == pytest.approx(truth, abs=1e-9)
    elif truth < 1e-12:  # they meet
        assert value <= 1e-12


@SETTINGS
@given(box=boxes, lo=vec, size=extents, cut=st.lists(st.floats(0.0, 1.0), min_size=6,
                                                      max_size=6))  # fmt: skip
def test_box_clearance_is_monotone(box, lo, size, cut):
    """A box inside another gets at least its clearance (the braking induction)."""
    hi = lo + size
    a, b = np.sort(np.reshape(cut, (2, 3)), axis=0)
    inner_lo, inner_hi = lo + a * size, lo + b * size
    assert clearance(inner_lo, inner_hi, [box]) >= clearance(lo, hi, [box]) - 1e-12


polygons = st.lists(st.tuples(st.floats(-4.0, 4.0), st.floats(-4.0, 4.0)), min_size=3,
                    max_size=9).map(convex_hull).filter(lambda v: len(v) >= 3)  # fmt: skip


def _polygon(vertices) -> ConvexPolygon | None:
    try:
        return ConvexPolygon(vertices)
    except ValueError:  # a sliver the class refuses (short edge, collinear)
        return None


@SETTINGS
@given(vertices=polygons, lo=vec, size=extents)
def test_a_polygon_is_a_vertical_prism_cleared_exactly(vertices, lo, size):
    poly = _polygon(vertices)
    if poly is None:
        return
    hi = lo + size
    value, truth = clearance(lo, hi, [poly]), polygon_distance(lo[:2], hi[:2], poly)
    assert value <= truth + 1e-9
    if truth > 1e-9:
        assert value == pytest.approx(truth, abs=1e-9)
    elif truth < 1e-12:  # they meet
        assert value <= 1e-12


def test_stacked_kinds_give_the_least_of_each_bit_for_bit():
    """Boxes and polygons of different vertex counts compiled together (padded rows) give
    exactly the least of each one alone."""
    rng = np.random.default_rng(0)
    for _ in range(30):
        scene = []
        for _ in range(6):
            if rng.uniform() < 0.5:
                pts = rng.uniform(-3.0, 3.0, (rng.integers(3, 10), 2)) + rng.uniform(-10, 10, 2)
                scene.append(ConvexPolygon(convex_hull(pts)))
            else:
                R = rotation_zyx(*rng.uniform(-np.pi, np.pi, 3))
                scene.append(Box(rng.uniform(-10, 10, 3), rng.uniform(0.2, 5.0, 3), R))
        lo = rng.uniform(-12.0, 12.0, (25, 3))
        hi = lo + rng.uniform(0.0, 4.0, (25, 3))
        together = box_clearance(lo, hi, compile_scene(scene, 9))
        alone = np.min([box_clearance(lo, hi, compile_scene([b], 9)) for b in scene], axis=0)
        np.testing.assert_array_equal(together, alone)


# ------------------------------------------------------------------------ end to end, flown


def fly(x, backup: HoverBraking = BACKUP, steps: int = 120, samples: int = 8) -> np.ndarray:
    """Positions of the braking law flown by the plant, ``samples`` per step (``step(x, u, t)``
    within a step: the inner loop holds the step's reference)."""
    t = np.linspace(0.0, backup.dt, samples + 1)[1:]
    out = [x[None, :3]]
    for _ in range(steps):
        u = backup.command(x, 0)
        out.append(np.array([MODEL.step(x, u, s)[:3] for s in t]))
        x = MODEL.step(x, u, backup.dt)
    return np.concatenate(out)


def test_braking_into_a_building_is_refused_and_room_is_certified():
    """At 8 m/s toward a yawed building: the flown braking path enters it when its face is
    within the braking distance (refused), and keeps the margin when there is room
    (certified)."""
    x = MODEL.hover(np.array([0.0, 0.0, 10.0]))
    x[3] = 8.0
    reach = float(fly(x)[:, 0].max())  # where the braking law comes to rest along x
    assert 4.0 < reach < 15.0
    R = rotation_zyx(0.4)
    size = np.array([10.0, 12.0, 30.0])

    def building(face_x: float) -> Box:
        # the box whose nearest point to the path (at y = 0, z = 10) has x = face_x
        probe = Box(np.zeros(3), size, R)
        q = np.array([-1.0, 0.0, 0.0]) @ R  # the corner pointing at -x, in the box's frame
        corner = R @ (np.sign(q) * probe.half)
        return Box(np.array([face_x - corner[0], -corner[1], 10.0]), size, R)

    near = [KeepInBox([-50, -50, 0], [80, 50, 40]), building(reach - 1.0)]
    path = fly(x)
    assert near[1].h(path).min() < 0.0  # the braking path hits it
    assert not BACKUP.certify(x, near)[0]
    room = [near[0], building(reach + BACKUP.margin + 0.5)]
    assert BACKUP.certify(x, room)[0]
    assert room[1].h(path).min() >= BACKUP.margin


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_certified_states_brake_clear_of_rotated_boxes(seed):
    """Random rotated boxes and states: a certified state's braking, flown, keeps every box at
    least the margin away (``h`` is the exact distance), and one braking step lands on a state
    certified with at least its clearance (the induction, by monotonicity)."""
    rng = np.random.default_rng(seed)
    scene = [KeepInBox([-30.0, -30.0, 0.0], [30.0, 30.0, 30.0])]
    for _ in range(6):
        R = rotation_zyx(*rng.uniform(-np.pi, np.pi, 3))
        scene.append(Box(rng.uniform([-20, -20, 2], [20, 20, 28]), rng.uniform(1, 10, 3), R))
    p = rng.uniform([-25, -25, 2], [25, 25, 28], (8, 3))
    accel = rng.uniform(-1.0, 1.0, (8, 3)) * BACKUP.accel_max
    xs = MODEL.from_flat(np.column_stack([p, rng.uniform(-6, 6, (8, 3)), accel]))
    clr = BACKUP.clearance(xs, scene)[:, 0]
    for x, c in zip(xs, clr, strict=True):
        if c < 0.0:
            continue
        path = fly(x, steps=100, samples=4)
        for b in scene[1:]:
            assert b.h(path).min() >= BACKUP.margin - 1e-9
        nxt = MODEL.step(x, BACKUP.command(x, 0), DT)
        assert BACKUP.clearance(nxt, scene)[0] >= c - 1e-12


# --------------------------------------------------------------------------- boxes in motion


def test_a_moving_box_is_held_in_the_capsule_of_its_bounding_ball():
    """A ``KnownMotion`` of a box: braking clears its envelope, the capsule of the bounding
    ball (``Box.sweep``), and each held step the capsule over the centres it can reach in the
    step; both are below the exact distance to the box wherever it is then (conservative)."""
    base = Box(np.array([12.0, 0.0, 10.0]), np.array([3.0, 4.0, 5.0]), rotation_zyx(0.7, 0.2))
    mover = MovingBarrier(base, np.array([12.0, 9.0, 10.0]), period=6.0, phase=0.4)
    timed = KnownMotion(mover, now=1.3)
    envelope = timed.envelope()
    assert envelope.radius == base.bounding_radius  # the capsule of the bounding ball
    rng = np.random.default_rng(3)
    p = rng.uniform([-2, -6, 6], [6, 6, 14], (30, 3))
    xs = MODEL.from_flat(np.column_stack([p, rng.uniform(-4, 4, (30, 3)), np.zeros((30, 3))]))
    ours = BACKUP.clearance(xs, [timed])[:, 0]
    np.testing.assert_array_equal(ours, BACKUP.clearance(xs, [envelope])[:, 0])
    lo, hi = BACKUP.box(xs)
    for i in range(len(xs)):
        where = [mover.at(t) for t in np.linspace(0.0, mover.period, 60)]
        truth = min(box_distance(lo[i], hi[i], b) for b in where)
        assert ours[i] + BACKUP.margin <= truth + 1e-9
    # held steps: against the box where it is during each step
    x = xs[0]
    inputs = rng.uniform(-1, 1, (20, 3)) * MODEL.input_upper
    states = BACKUP.rollout(x, inputs, DT)
    step = BACKUP.step_clearance(states, inputs, DT, [timed], 0.0)
    s_lo, s_hi, _ = step_boxes(MODEL, states, inputs, DT)
    for i in np.flatnonzero(np.isfinite(step)):
        times = timed.now + DT * (i + np.linspace(0.0, 1.0, 11))
        truth = min(box_distance(s_lo[i], s_hi[i], mover.at(t)) for t in times)
        assert step[i] + BACKUP.margin <= truth + 1e-9


# ----------------------------------------------------------------------- the point mass (2-D)


@SETTINGS
@given(vertices=polygons, p=st.tuples(st.floats(-8, 8), st.floats(-8, 8)),
       v=st.tuples(st.floats(-5, 5), st.floats(-5, 5)), margin=st.floats(0.0, 0.5))  # fmt: skip
def test_the_point_mass_clears_a_polygon_exactly(vertices, p, v, margin):
    poly = _polygon(vertices)
    if poly is None:
        return
    backup = BrakingBackup(DoubleIntegrator(), dt=DT, margin=margin)
    x = np.array([*p, *v])
    lo, hi = backup.box(x)
    value = float(backup.clearance(x, [poly])[0]) + margin
    truth = polygon_distance(lo, hi, poly)
    assert value <= truth + 1e-9
    if truth > 1e-9:
        assert value == pytest.approx(truth, abs=1e-9)


def test_a_moving_polygon_is_cleared_by_the_polygon_it_sweeps():
    backup = BrakingBackup(DoubleIntegrator(), dt=DT)
    poly = ConvexPolygon.box([6.0, 0.0], [2.0, 1.0], 0.3)
    mover = MovingBarrier(poly, np.array([6.0, 5.0]), period=4.0)
    xs = np.array([[0.0, 0.0, 2.0, 0.0], [0.0, 2.0, 1.0, 1.0], [10.0, 8.0, 0.0, -3.0]])
    ours = backup.clearance(xs, [KnownMotion(mover)])
    np.testing.assert_array_equal(ours, backup.clearance(xs, [mover.envelope()]))
    lo, hi = backup.box(xs)
    for i in range(len(xs)):
        truth = min(polygon_distance(lo[i], hi[i], mover.at(t)) for t in np.linspace(0, 4, 41))
        assert ours[i, 0] + backup.margin <= truth + 1e-9


def test_a_box_in_the_plane_is_refused_with_the_uniform_error():
    backup = BrakingBackup(DoubleIntegrator(), dt=DT)
    with pytest.raises(UnsupportedBarrierError, match=r"braking-box clearance.*ConvexPolygon"):
        backup.clearance(np.zeros(4), [Box(np.ones(3), np.ones(3))])

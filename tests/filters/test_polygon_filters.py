"""The filters in scenes of convex polygons (the car) and boxes (the quadrotor).

Independent truth: each barrier's own ``h`` on the plans and on the plant flown by its own
step, the polytope's rows on every planned flat state, ``any(h < 0)`` for the unsafe-state
test, and, for the ECBF's edge-by-edge keep-in polygon, the half-planes' derivatives written out
from the flat input map of ``oracles.psi`` (``psi(x, u)`` is affine in ``u``).
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from oracles import flat_state, psi

from fmpc_shield.barriers import (
    Box,
    Circle,
    ConvexPolygon,
    KeepInBox,
    KeepInPolygon,
    Sphere,
    rotation_zyx,
)
from fmpc_shield.barriers.polygons import regular_polygon
from fmpc_shield.filters.ecbf import ECBF
from fmpc_shield.filters.fallback import violates
from fmpc_shield.filters.fmpc import FMPCCBF
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.lqr import LQRController
from fmpc_shield.models.quadrotor import Quadrotor

DT = 0.05
CAR, QUAD = Ackermann(), Quadrotor()
CAR_ARENA = KeepInPolygon(np.array([[-15, -40], [95, -45], [110, 10], [70, 45], [-10, 35]], float))
CAR_SCENE = (
    CAR_ARENA,
    ConvexPolygon.box((30.0, 2.0), (3.0, 24.0), 0.1),  # a wall across the way to the goal
    ConvexPolygon(regular_polygon((55.0, -12.0), 5.0, 5, 0.3)),
    ConvexPolygon([[50.0, 16.0], [60.0, 14.0], [56.0, 24.0]]),
)
QUAD_SCENE = (
    KeepInBox([0.0, 0.0, 0.0], [30.0, 30.0, 12.0]),
    Box(np.array([15.0, 14.0, 6.0]), np.array([4.0, 6.0, 8.0]), rotation_zyx(0.4)),
    Box(np.array([21.0, 22.0, 5.0]), np.array([3.0, 3.0, 3.0]), rotation_zyx(0.2, 0.3, 0.1)),
    ConvexPolygon.box((8.0, 20.0), (3.0, 3.0), 0.3),  # a vertical prism
)


class Hold:
    """A backup that keeps the nominal input: the scenes here are solved without one (a
    fallback would show in the statuses), and the certificates are tested elsewhere."""

    def __init__(self, model) -> None:
        self.model = model

    def best_option(self, x, barriers):
        return 0

    def command(self, x, option, u_hint=None):
        return np.zeros(self.model.input_dim) if u_hint is None else u_hint


def lqr(model, goal, weights):
    Fd, Gd = model.discretization(DT)
    m = model.output_dim
    return LQRController(Fd, Gd, goal, Q=np.diag(weights), R=3.0 * np.eye(m))


def fly(filt, model, x, nominal, scene, steps):
    """The closed loop; checks every plan against its polytope and every barrier, and every
    state reached against every barrier; returns the statuses and the least ``h`` reached."""
    statuses: Counter = Counter()
    least = np.full(len(scene), np.inf)
    sources: set[int] = set()
    for _ in range(steps):
        z = model.to_flat(x)
        res = filt.filter_flat(z, nominal(z), scene)
        assert isinstance(res.status, FilterStatus)
        statuses[res.status] += 1
        if res.z_plan is not None:
            P = res.polytope
            sources.update(P.source.tolist())
            assert np.all(res.z_plan @ P.A.T <= P.b + 1e-6)  # every planned state in the set
            for bar in scene:  # the set lies in the safe set
                assert np.all(bar.h(res.z_plan) >= -1e-6), type(bar).__name__
        x = model.step(x, res.u, DT)
        least = np.minimum(least, [float(bar.h(model.to_flat(x))) for bar in scene])
    return statuses, least, sources


def test_the_fmpc_filter_drives_the_car_around_polygons_inside_a_polygon():
    nominal = lqr(CAR, np.array([85.0, 0.0, 0.0, 0.0]), [2.0, 2.0, 1.0, 1.0])
    filt = FMPCCBF(CAR, DT, backup=Hold(CAR))
    statuses, least, sources = fly(filt, CAR, np.array([0.0, 0.0, 0.0, 6.0]), nominal,
                                   CAR_SCENE, 250)  # fmt: skip
    assert statuses[FilterStatus.OPTIMAL] == 250
    assert np.all(least > 0.0)
    assert {0, 1, 2} <= sources  # the arena's edges and the polygons gave rows


def test_the_fmpc_filter_flies_the_quadrotor_around_boxes():
    goal = np.concatenate([[26.0, 25.0, 6.0], np.zeros(6)])
    nominal = lqr(QUAD, goal, [2.0] * 3 + [1.0] * 3 + [0.5] * 3)
    filt = FMPCCBF(QUAD, DT, backup=Hold(QUAD))
    statuses, least, sources = fly(filt, QUAD, QUAD.hover([4.0, 4.0, 5.0]), nominal,
                                   QUAD_SCENE, 120)  # fmt: skip
    assert statuses[FilterStatus.OPTIMAL] == 120
    assert np.all(least > 0.0)
    assert {0, 1} <= sources


def test_pruning_leaves_the_polygon_scenes_optimum_unchanged():
    """The row pruner is exact whatever kind gave a row: with and without it, the same
    inputs along a stretch of the car's loop past the wall."""
    nominal = lqr(CAR, np.array([85.0, 0.0, 0.0, 0.0]), [2.0, 2.0, 1.0, 1.0])
    pruned = FMPCCBF(CAR, DT, backup=Hold(CAR))
    every = FMPCCBF(CAR, DT, backup=Hold(CAR), prune=False)
    x = np.array([0.0, 0.0, 0.0, 6.0])
    dropped = 0
    for _ in range(60):
        z = CAR.to_flat(x)
        a, b = (
            pruned.filter_flat(z, nominal(z), CAR_SCENE),
            every.filter_flat(z, nominal(z), CAR_SCENE),
        )
        assert a.status is b.status is FilterStatus.OPTIMAL
        np.testing.assert_allclose(a.u, b.u, atol=1e-6)
        dropped += pruned.last_timing.rows < every.last_timing.rows
        x = CAR.step(x, b.u, DT)
    assert dropped > 0


def test_the_ecbf_keeps_the_car_clear_of_polygons():
    nominal = lqr(CAR, np.array([85.0, 0.0, 0.0, 0.0]), [2.0, 2.0, 1.0, 1.0])
    filt, x = ECBF(CAR), np.array([0.0, 0.0, 0.0, 6.0])
    for _ in range(300):
        z = CAR.to_flat(x)
        res = filt.filter_flat(z, nominal(z), CAR_SCENE)
        assert res.status is FilterStatus.OPTIMAL
        x = CAR.step(x, res.u, DT)
        assert all(float(bar.h(CAR.to_flat(x))) > 0.0 for bar in CAR_SCENE)


@settings(max_examples=40, deadline=None)
@given(
    st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-np.pi, np.pi), st.floats(3, 12))
    .map(np.array),
)  # fmt: skip
def test_the_ecbf_constrains_a_keep_in_polygon_edge_by_edge(x):
    """Its terms: one row per edge, ``h_i = c_i - n_i . p`` and its derivatives along the car's
    flat dynamics (``pdot = z[2:]``, ``pddot = psi(x, u)``, affine in ``u``)."""
    arena = KeepInPolygon(regular_polygon((0.0, 0.0), 40.0, 7, 0.2))
    circle = Circle((30.0, 30.0), 2.0)
    terms = ECBF(CAR).terms(x, (circle, arena))
    m = arena.offsets.size
    assert terms.h.shape == (1 + m,) and terms.gain.shape == (1 + m, 2)
    z = flat_state(x)
    c0 = psi(x, np.zeros(2))
    D = np.stack([psi(x, e) - c0 for e in np.eye(2)], axis=1)
    n, c = arena.normals, arena.offsets
    np.testing.assert_allclose(terms.h[1:], c - n @ z[:2], atol=1e-12)
    np.testing.assert_allclose(terms.h_dot[1:], -n @ z[2:], atol=1e-12)
    np.testing.assert_allclose(terms.drift[1:], -n @ c0, atol=1e-9)
    np.testing.assert_allclose(terms.gain[1:], -n @ D, atol=1e-9)
    assert terms.h[1:].min() == pytest.approx(float(arena.h(z)), abs=1e-12)
    # the circle's row is what it was: its own h
    assert terms.h[0] == float(circle.h(z))


def test_the_ecbf_names_the_barrier_a_velocity_dependence_comes_from():
    box = Box(np.array([10.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0]))  # reads z[2], a velocity
    with pytest.raises(ValueError, match=r"barrier 2 \(Box\) has a velocity dependence"):
        ECBF(CAR).terms(np.array([0.0, 0.0, 0.0, 5.0]), (CAR_ARENA, CAR_SCENE[1], box))


# ------------------------------------------------------------------ the unsafe-state test


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_violates_is_any_h_below_zero(seed):
    """Points inside, outside, on the vertices and within 1e-12 of the boundary."""
    rng = np.random.default_rng(seed)
    planar = [
        ConvexPolygon(regular_polygon(rng.uniform(-5, 5, 2), rng.uniform(0.5, 3), k, 0.1))
        for k in (3, 4, 7)
    ]
    planar.append(ConvexPolygon.box(rng.uniform(-5, 5, 2), (2.0, 1.0), 0.7))
    spatial: list = [
        Box(rng.uniform(-5, 5, 3), rng.uniform(0.5, 3, 3), rotation_zyx(*rng.normal(size=3)))
        for _ in range(3)
    ]
    spatial.append(Sphere(rng.uniform(-5, 5, 3), 1.0))
    for scene, dim, n in ((planar + [Circle((0.0, 0.0), 1.0)], 2, 4), (spatial, 3, 9)):
        pts = [rng.uniform(-8, 8, dim) for _ in range(30)]
        for bar in scene:
            V = getattr(bar, "vertices", None)
            if V is not None:
                pts += [v + s * 1e-12 * rng.normal(size=dim) for v in V for s in (0.0, 1.0)]
        for p in pts:
            z = np.concatenate([p, rng.normal(size=n - dim)])
            assert violates(z, tuple(scene)) == any(float(b.h(z)) < 0.0 for b in scene)
            for bar in scene:
                assert violates(z, (bar,)) == (float(bar.h(z)) < 0.0)

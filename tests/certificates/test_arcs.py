"""The arc clearances of ``fmpc_shield.certificates.arcs`` against dense sampling of the arc.

Independent truth: points of the arc integrated numerically from the car's kinematics (the
trapezoid rule on a grid 40 times finer: error below 1e-7 m here), distances computed directly
with numpy; for ellipses the sign of ``h`` at the samples and the distance to a dense
sampling of the boundary. Every clearance must be a lower bound of the sampled one (less the
sampling's own resolution), and a closed form must be tight.
"""

from __future__ import annotations

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fmpc_shield.barriers import Ellipse, KeepInEllipse
from fmpc_shield.certificates.arcs import arc_clearance, point_arc, segment_arc
from fmpc_shield.certificates.ring_kernels import ellipse_consts

N = 4001
EMPTY = (np.empty((0, 3)), np.empty((0, 5)))
coord = st.floats(-20, 20)
curvature = st.one_of(st.sampled_from([0.0, 1e-7, -1e-7, 0.1, -0.1]), st.floats(-0.5, 0.5))


def arc_points(px, py, th, kappa, L, n=N):
    """The arc by integrating the car's kinematics ``p' = (cos, sin)(theta)``, ``theta' =
    kappa`` per unit arc length with the trapezoid rule on a fine grid (independent of the
    closed forms), at ``n`` points."""
    fine = 40 * (n - 1) + 1
    s = np.linspace(0.0, L, fine)
    theta = th + kappa * s
    ds = L / (fine - 1)
    c, si = np.cos(theta), np.sin(theta)
    x = px + np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * ds)])
    y = py + np.concatenate([[0.0], np.cumsum(0.5 * (si[1:] + si[:-1]) * ds)])
    return np.column_stack([x, y])[::40]


def seg_dist(P, a, b):
    d = b - a
    t = np.clip((P - a) @ d / max(float(d @ d), 1e-300), 0, 1)
    return np.hypot(*(P - (a + t[:, None] * d)).T)


@settings(max_examples=150, deadline=None)
@given(coord, coord, st.floats(-4, 4), curvature, st.floats(0.01, 60), coord, coord)
def test_point_to_arc_is_the_distance(px, py, th, kappa, L, qx, qy):
    P = arc_points(px, py, th, kappa, L)
    true = float(np.hypot(*(P - [qx, qy]).T).min())
    d = point_arc(qx, qy, px, py, th, kappa, L)
    assert d <= true + 1e-6
    assert d >= true - L / (N - 1) - 1e-6  # tight to the sampling


@settings(max_examples=150, deadline=None)
@given(coord, coord, st.floats(-4, 4), curvature, st.floats(0.01, 60), coord, coord, coord, coord)
def test_segment_to_arc_is_the_distance(px, py, th, kappa, L, ax, ay, bx, by):
    P = arc_points(px, py, th, kappa, L)
    a, b = np.array([ax, ay]), np.array([bx, by])
    true = float(seg_dist(P, a, b).min())
    d = segment_arc(ax, ay, bx, by, px, py, th, kappa, L)
    assert d <= true + 1e-6
    assert d >= true - L / (N - 1) - 1e-6


def boundary(E, n=2000):
    lam, V = np.linalg.eigh(E.E)
    a = np.linspace(0, 2 * np.pi, n)
    return E.center + np.stack([np.cos(a) / np.sqrt(lam[0]), np.sin(a) / np.sqrt(lam[1])], 1) @ V.T


@settings(max_examples=80, deadline=None)
@given(
    coord, coord, st.floats(-4, 4), st.sampled_from([0.0, 0.1, -0.1, 0.3]), st.floats(0.1, 40),
    coord, coord, st.floats(0.3, 5), st.floats(0.3, 5), st.floats(-3, 3),
)  # fmt: skip
def test_ellipse_clearance_is_a_lower_bound_and_resolves(px, py, th, kappa, L, cx, cy, a, b, ang):
    E = Ellipse((cx, cy), (a, b), ang)
    row = np.array([[*E.center, *E.E.ravel(), 0.0]])
    consts, bad = ellipse_consts(row)
    assert bad < 0
    margin = 0.2
    v = arc_clearance(px, py, th, kappa, L, 0.0, 1.0, margin, *EMPTY, row, consts, np.empty((0, 8)))
    P = arc_points(px, py, th, kappa, L, 1501)
    if (E.h(np.column_stack([P, np.zeros((len(P), 2))])) < 0).any():
        assert v < 0  # the arc enters the ellipse
        return
    B = boundary(E)
    sampled = float(np.min(np.hypot(*(P[:, None, :] - B[None, :, :]).transpose(2, 0, 1))))
    # the sampled distance over-estimates the true one by at most the two samplings' spacing
    slack = L / 1500 + np.pi * max(a, b) * 2 / 2000
    if v >= 0:
        assert v <= sampled - margin + 1e-6
    if sampled - margin > 0.01 + slack:
        assert v >= 0 and v >= (sampled - margin - slack) / 2 - 1e-3  # the bisection resolves


def arena_rows(a, b, ang=0.0):
    """A keep-in arena about the origin and its kernel rows ``(arena, row, consts)``."""
    arena = KeepInEllipse((0.0, 0.0), (a, b), ang)
    row = np.array([[*arena.center, *arena.E.ravel(), 1.0]])
    return arena, row, ellipse_consts(row)[0]


def sampled_depth(arena, P):
    """The sampled arc ``P``'s least depth in ``arena``, or None where a sample leaves it."""
    if (arena.h(np.column_stack([P, np.zeros((len(P), 2))])) < 0).any():
        return None
    return float(np.min(np.hypot(*(P[:, None, :] - boundary(arena)[None]).transpose(2, 0, 1))))


def test_the_arena_depth_along_an_arc():
    arena, row, consts = arena_rows(30.0, 20.0)
    inside = arc_clearance(0, 0, 0.0, 0.1, 20.0, 0, 1, 0.2, *EMPTY, row, consts, np.empty((0, 8)))
    leaving = arc_clearance(0, 0, 0.0, 0.0, 40.0, 0, 1, 0.2, *EMPTY, row, consts, np.empty((0, 8)))
    P = arc_points(0, 0, 0.0, 0.1, 20.0)
    depth = float(np.min(np.hypot(*(P[:, None, :] - boundary(arena)[None]).transpose(2, 0, 1))))
    assert 0.0 <= inside <= depth - 0.2 + 1e-9
    assert leaving < 0.0  # a 40 m straight from the centre leaves the 30 m arena


@settings(max_examples=80, deadline=None)
@given(
    st.floats(-10, 10), st.floats(-10, 10), st.floats(-4, 4), st.sampled_from([0.0, 0.1, -0.1]),
    st.floats(0.5, 45), st.floats(15, 40), st.floats(10, 30), st.floats(-1.5, 1.5),
)  # fmt: skip
def test_keep_in_depth_along_long_arcs_is_a_lower_bound_and_resolves(
    px, py, th, kappa, L, a, b, ang
):
    arena, row, consts = arena_rows(a, b, ang)
    v = arc_clearance(px, py, th, kappa, L, 0, 1, 0.2, *EMPTY, row, consts, np.empty((0, 8)))
    depth = sampled_depth(arena, arc_points(px, py, th, kappa, L, 1501))
    if depth is None:
        assert v < 0  # the arc leaves the arena
        return
    slack = L / 1500 + np.pi * max(a, b) * 2 / 2000
    if v >= 0:
        assert v <= depth - 0.2 + 1e-6
    if depth - 0.2 > 0.01 + slack:
        assert v >= 0 and v >= (depth - 0.2 - slack) / 2 - 1e-3


@settings(max_examples=120, deadline=None)
@given(
    st.floats(-10, 10), st.floats(-10, 10), st.floats(-4, 4), curvature, st.floats(0.05, 45),
    coord, coord, st.floats(0.3, 4), st.floats(15, 40), st.floats(10, 30), st.floats(-1.5, 1.5),
)  # fmt: skip
@example(0.0, -4.75, 0.0, -0.1, 34.0, 0.0, 0.0, 1.0, 24.0, 27.0, 0.9375)  # the found case
def test_the_arena_beside_a_disc_keeps_the_lower_bound_and_the_disc_exact(
    px, py, th, kappa, L, cx, cy, r, a, b, ang
):
    """The arena's depth is skipped where a bound shows it cannot lower a nearer disc's
    clearance: the scene's value stays a lower bound of the sampled one where it certifies
    (negative, only where a barrier is within the margin), never below either barrier's own,
    and is the disc's exactly when the arena is sampled deeper than that. (Hypothesis found
    px=0, py=-4.75, th=0, kappa=-0.1, L=34, a disc r=1 at the origin, arena 24 x 27 at
    0.9375 rad: -0.083 against the sampled -0.109, both refusing the arc.)"""
    arena, row, consts = arena_rows(a, b, ang)
    disc = np.array([[cx, cy, r]])
    none = np.empty((0, 8))
    args = (px, py, th, kappa, L, 0, 1, 0.2)
    v = arc_clearance(*args, disc, EMPTY[1], row, consts, none)
    v_disc = arc_clearance(*args, disc, EMPTY[1], row[:0], consts[:0], none)
    v_arena = arc_clearance(*args, *EMPTY, row, consts, none)
    assert v >= min(v_disc, v_arena)
    assert v <= v_disc
    depth = sampled_depth(arena, arc_points(px, py, th, kappa, L, 1501))
    if depth is None:
        assert v < 0  # the arc leaves the arena
        return
    slack = L / 1500 + np.pi * max(a, b) * 2 / 2000
    if v >= 0:  # where it certifies, a lower bound (a negative value stops the scan: no bound)
        assert v <= depth - 0.2 + 1e-6
    else:
        assert v_disc < 0 or depth - 0.2 <= 0.01 + slack  # only where a barrier is that near
    if (depth - 0.2 - slack) / 2 - 1e-3 > v_disc:  # what the arena's bisection resolves
        assert v == v_disc


def least_alone(args, circles, capsules):
    """The least of each disc's and capsule's own ``arc_clearance``."""
    none = (np.empty((0, 7)), np.empty((0, 6)), np.empty((0, 8)))
    each = [arc_clearance(*args, circles[i : i + 1], capsules[:0], *none)
            for i in range(len(circles))]  # fmt: skip
    each += [arc_clearance(*args, circles[:0], capsules[i : i + 1], *none)
             for i in range(len(capsules))]  # fmt: skip
    return min(each)


disc_row = st.tuples(coord, coord, st.floats(0.1, 3))
capsule_row = st.tuples(coord, coord, coord, coord, st.floats(0.1, 2))


@settings(max_examples=150, deadline=None)
@given(
    coord, coord, st.floats(-4, 4), curvature, st.floats(0.01, 30),
    st.lists(disc_row, min_size=1, max_size=6), st.lists(capsule_row, max_size=3),
)  # fmt: skip
def test_a_scene_of_discs_and_capsules_is_the_least_of_its_barriers(
    px, py, th, kappa, L, discs, capsules
):
    """Barriers skipped by their distance from the start (the bound that they cannot lower
    the least) leave the scene's clearance the least of each barrier's own, to rounding."""
    circles, caps = np.array(discs, dtype=float), np.array(capsules, dtype=float).reshape(-1, 5)
    none_e, none_c, none_t = np.empty((0, 7)), np.empty((0, 6)), np.empty((0, 8))
    args = (px, py, th, kappa, L, 0, 1, 0.2)
    v = arc_clearance(*args, circles, caps, none_e, none_c, none_t)
    least = least_alone(args, circles, caps)
    assert least <= v <= least + 1e-9


near_disc = st.tuples(st.floats(0, 1), st.floats(0, 4), st.floats(-np.pi, np.pi), st.floats(0.1, 2))


@settings(max_examples=200, deadline=None)
@given(
    coord, coord, st.floats(-4, 4), st.floats(-0.5, 0.5), st.floats(0.5, 45),
    st.lists(near_disc, min_size=2, max_size=6),
)  # fmt: skip
def test_discs_beside_the_arc_are_the_least_of_their_own(px, py, th, kappa, L, discs):
    """The same with every disc placed near a point of the arc (where the skipping bounds,
    from the start and from the arc's circle, are tight)."""
    P = arc_points(px, py, th, kappa, L, 201)
    rows = []
    for frac, off, ang, r in discs:
        q = P[round(frac * 200)]
        rows.append([q[0] + (off + r) * np.cos(ang), q[1] + (off + r) * np.sin(ang), r])
    circles, caps = np.array(rows), np.empty((0, 5))
    args = (px, py, th, kappa, L, 0, 1, 0.2)
    v = arc_clearance(*args, circles, caps, np.empty((0, 7)), np.empty((0, 6)), np.empty((0, 8)))
    least = least_alone(args, circles, caps)
    assert least <= v <= least + 1e-9

"""The car's certificate clearances from convex polygons (``polygon_rows``, ``polygon_arcs``,
``ring_kernels``) against an exact oracle, and the certificates end to end.

Independent truth, none of it reads the certificate's kernels:

* the region ``Q`` a polygon occupies: the convex hull (scipy's Qhull) of its vertices at the
  two ends of the centre parameters it can reach, those ends from its law written out here;
* the signed distance of a point to ``Q`` by enumerating ``Q``'s edges (the distance to the
  nearest edge, negative inside, inside told by the cross products with the edges);
* along an arc (the car's path of constant curvature, ``p(s)`` in closed form) or a ring, the
  least signed distance by a grid of 2001 points refined with ``minimize_scalar`` (bounded, to
  1e-12) about each of the grid's lowest local minima;
* end to end: each backup option flown by the plant's own step (``Ackermann.step``) at fine
  time steps, and each polygon's ``h`` along it (a moving polygon where it really is).

A clearance must equal the oracle's where the path lies outside the polygon (within 1e-7 m,
and twice the sagitta of an arc so straight that it is taken as its chord), never exceed it,
and be negative whenever the path meets or lies inside the polygon.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar
from scipy.spatial import ConvexHull, QhullError

from fmpc_shield.barriers import (
    Box,
    Circle,
    ConvexPolygon,
    Ellipse,
    KeepInPolygon,
    KnownMotion,
    MovingBarrier,
    SpeedBoundedBarrier,
)
from fmpc_shield.certificates import BackupArcs, BackupCircles, Gatekeeper
from fmpc_shield.certificates.planar_scene import compile_planar
from fmpc_shield.certificates.polygon_arcs import arc_scene_clearance
from fmpc_shield.certificates.ring_kernels import ring_one
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.models.ackermann import Ackermann

CAR = Ackermann()
DT = 0.05
#: The other kinds' rows, empty: circles, capsules, ellipses, their constants, timed.
NONE = (np.empty((0, 3)), np.empty((0, 5)), np.empty((0, 7)), np.empty((0, 6)), np.empty((0, 8)))
#: Agreement (m) of a kernel with the oracle where the path is outside.
TOL = 1e-7
#: The arcs' straightness threshold (``arcs.STRAIGHT``), written out: below this sagitta an
#: arc is taken as its chord, so its clearance may be low by twice the sagitta.
STRAIGHT = 1e-6

coord = st.floats(-20, 20)
curvature = st.one_of(st.sampled_from([0.0, 0.1, -0.1, 1e-7, -1e-9]), st.floats(-0.1, 0.1))
margins = st.sampled_from([0.0, 0.2, 0.5])


# ------------------------------------------------------------------ the oracle


def hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise vertices of the convex hull of ``points`` (Qhull)."""
    return points[ConvexHull(points).vertices]


def signed_distance(P: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Signed distance of the points ``P (k, 2)`` to the convex polygon of counter-clockwise
    vertices ``V``: to the nearest edge, negative inside (left of every edge)."""
    E = np.roll(V, -1, axis=0) - V
    rel = P[:, None, :] - V[None, :, :]
    t = np.clip(np.einsum("kmi,mi->km", rel, E) / np.einsum("mi,mi->m", E, E), 0.0, 1.0)
    d = np.hypot(*(rel - t[..., None] * E[None]).transpose(2, 0, 1)).min(axis=1)
    cross = E[None, :, 0] * rel[..., 1] - E[None, :, 1] * rel[..., 0]
    return np.where((cross >= 0.0).all(axis=1), -d, d)


def depth(P: np.ndarray, V: np.ndarray) -> np.ndarray:
    """``min_i (c_i - n_i . p)`` of the keep-in polygon ``V`` (counter-clockwise), its edges'
    unit outward normals computed here."""
    E = np.roll(V, -1, axis=0) - V
    n = np.column_stack([E[:, 1], -E[:, 0]]) / np.hypot(E[:, 0], E[:, 1])[:, None]
    return ((V * n).sum(1)[None, :] - P @ n.T).min(axis=1)


def arc_at(px, py, th, kappa, s) -> np.ndarray:
    """Points ``(k, 2)`` at arc lengths ``s`` of the path of curvature ``kappa`` from the pose:
    the chord ``2 sin(kappa s / 2) / kappa`` at the mean heading (``sinc``: no branch)."""
    s = np.atleast_1d(np.asarray(s, dtype=float))
    chord = s * np.sinc(kappa * s / (2.0 * np.pi))
    mid = th + 0.5 * kappa * s
    return np.column_stack([px + chord * np.cos(mid), py + chord * np.sin(mid)])


def least(F, lo: float, hi: float, n: int = 2001) -> float:
    """The least value of ``F`` (vectorised) over ``[lo, hi]``: a grid, then the bounded
    Brent minimisation about each of the 24 lowest local minima of the grid."""
    s = np.linspace(lo, hi, n)
    f = F(s)
    best = float(f.min())
    if hi <= lo:
        return best
    left = np.concatenate([[np.inf], f[:-1]])
    right = np.concatenate([f[1:], [np.inf]])
    local = np.flatnonzero((f <= left) & (f <= right))
    for i in local[np.argsort(f[local])][:24]:
        a, b = s[max(i - 1, 0)], s[min(i + 1, n - 1)]
        r = minimize_scalar(
            lambda x: float(F(np.array([x]))[0]),
            bounds=(a, b),
            method="bounded",
            options={"xatol": 1e-12},
        )
        best = min(best, float(r.fun))
    return best


def arc_least(V, px, py, th, kappa, L, of=signed_distance) -> float:
    return least(lambda s: of(arc_at(px, py, th, kappa, s), V), 0.0, L)


def ring_least(V, ox, oy, R, of=signed_distance) -> float:
    ring = lambda phi: np.column_stack([ox + R * np.cos(phi), oy + R * np.sin(phi)])  # noqa: E731
    return least(lambda phi: of(ring(phi), V), 0.0, 2.0 * np.pi)


def shuttle_range(m: MovingBarrier, now: float, t0: float, t1: float) -> tuple[float, float]:
    """The range of ``(1 - cos(2 pi t / period + phase)) / 2`` over ``[now + t0, now + t1]``:
    its ends and the multiples of ``pi`` of the argument inside."""
    g0 = 2.0 * np.pi * (now + t0) / m.period + m.phase
    g1 = 2.0 * np.pi * (now + t1) / m.period + m.phase
    g = [g0, g1] + [k * np.pi for k in range(math.ceil(g0 / np.pi), math.floor(g1 / np.pi) + 1)]
    f = 0.5 * (1.0 - np.cos(np.array(g)))
    return float(f.min()), float(f.max())


def swept(V0: np.ndarray, S: np.ndarray, f_lo: float, f_hi: float) -> np.ndarray:
    """The hull of ``V0 + f S`` over ``[f_lo, f_hi]``: of its two ends."""
    if (f_hi - f_lo) * float(np.hypot(*S)) < 1e-9:
        return V0 + 0.5 * (f_lo + f_hi) * S
    return hull(np.vstack([V0 + f_lo * S, V0 + f_hi * S]))


def check(kernel: float, truth: float, margin: float, slack: float = 0.0) -> None:
    """``kernel`` against the oracle's least signed distance ``truth`` (module docstring)."""
    if truth <= 0.0:  # meets or lies inside
        assert kernel < 0.0, (kernel, truth)
        return
    assert kernel <= truth - margin + 1e-9, (kernel, truth)  # never above the truth
    if truth > 1e-6:
        assert kernel >= truth - margin - TOL - slack, (kernel, truth)


# ------------------------------------------------------------------ random shapes


@st.composite
def polygons(draw, spread: float = 20.0, size: float = 12.0) -> ConvexPolygon:
    """A box at a random angle, or the hull of 3 to 9 random points."""
    c = np.array([draw(st.floats(-spread, spread)), draw(st.floats(-spread, spread))])
    if draw(st.booleans()):
        dims = (draw(st.floats(0.2, size)), draw(st.floats(0.2, size)))
        return ConvexPolygon.box(c, dims, draw(st.floats(-np.pi, np.pi)))
    pts = draw(
        st.lists(
            st.tuples(st.floats(-size / 2, size / 2), st.floats(-size / 2, size / 2)),
            min_size=3,
            max_size=9,
        )
    )
    try:
        return ConvexPolygon(hull(c + np.array(pts)))
    except (QhullError, InvalidArgumentError):  # collinear, or edges too short
        assume(False)
        raise


def rows(barriers, flat_dim: int = 4):
    return compile_planar(barriers, flat_dim, "test").polygon_arrays()


def kernel_arc(barriers, px, py, th, kappa, L, margin, t0=0.0, t1=1.0) -> float:
    verts, polys = rows(barriers)
    return arc_scene_clearance(px, py, th, kappa, L, t0, t1, margin, *NONE, verts, polys)


def kernel_ring(barriers, ox, oy, R, margin) -> float:
    verts, polys = rows(barriers)
    return ring_one(ox, oy, R, margin, *NONE, verts, polys, math.inf)


def sagitta(kappa: float, L: float) -> float:
    sag = abs(kappa) * L * L / 8.0
    return 2.0 * sag if sag < STRAIGHT else 0.0


# ------------------------------------------------------------------ arcs


@settings(max_examples=150, deadline=None)
@given(polygons(), coord, coord, st.floats(-4, 4), curvature, st.floats(0.1, 40), margins)
def test_arc_clearance_of_a_static_polygon_is_exact(poly, px, py, th, kappa, L, margin):
    got = kernel_arc([poly], px, py, th, kappa, L, margin)
    truth = arc_least(poly.vertices, px, py, th, kappa, L)
    check(got, truth, margin, sagitta(kappa, L))


@settings(max_examples=80, deadline=None)
@given(polygons(size=20.0), st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(-4, 4),
       curvature, st.floats(0.1, 6), margins)  # fmt: skip
def test_an_arc_inside_a_polygon_is_refused(poly, u, w, th, kappa, L, margin):
    """Arcs from a point inside (a convex combination of vertices), short: often wholly in."""
    V = poly.vertices
    p = (1 - u) * ((1 - w) * V[0] + w * V[1]) + u * V[2]
    p = 0.98 * p + 0.02 * V.mean(axis=0)  # strictly inside
    got = kernel_arc([poly], *p, th, kappa, L, margin)
    assert got < 0.0
    truth = arc_least(V, *p, th, kappa, L)
    assert truth < 0.0


@st.composite
def moving_polygons(draw):
    """A polygon moving along a segment, known by its law (``KnownMotion``) or by a speed
    bound (``SpeedBoundedBarrier``), with the centre range it can reach during ``[t0, t1]``
    computed here: ``(barrier, V0, S, (f_lo, f_hi), (t0, t1))``."""
    poly = draw(polygons(spread=15.0, size=8.0))
    S = np.array([draw(st.floats(-15, 15)), draw(st.floats(-15, 15))])
    t0 = draw(st.floats(0.0, 4.0))
    t1 = t0 + draw(st.floats(0.0, 3.0))
    V0 = poly.vertices  # the polygon with its centre at start
    start = poly.center
    if draw(st.booleans()):
        m = MovingBarrier(poly, start + S, draw(st.floats(1.0, 20.0)), draw(st.floats(-7, 7)))
        now = draw(st.floats(0.0, 30.0))
        return KnownMotion(m, now), V0, S, shuttle_range(m, now, t0, t1), (t0, t1)
    length = float(np.hypot(*S))
    assume(length > 1e-3)
    f_now = draw(st.floats(0.0, 1.0))
    speed = draw(st.floats(0.1, 6.0))
    current = poly.translated(f_now * S)
    bar = SpeedBoundedBarrier(current, start, start + S, speed)
    reach = speed * t1 / length
    return bar, V0, S, (max(0.0, f_now - reach), min(1.0, f_now + reach)), (t0, t1)


@settings(max_examples=120, deadline=None)
@given(moving_polygons(), coord, coord, st.floats(-4, 4), curvature, st.floats(0.1, 40),
       margins)  # fmt: skip
def test_arc_clearance_of_a_moving_polygon_is_exact_over_its_interval(
    moving, px, py, th, kappa, L, margin
):
    bar, V0, S, (f_lo, f_hi), (t0, t1) = moving
    got = kernel_arc([bar], px, py, th, kappa, L, margin, t0, t1)
    truth = arc_least(swept(V0, S, f_lo, f_hi), px, py, th, kappa, L)
    # the kernel's range is widened by 1e-12 (rounding of the cosine): up to 1e-12 |S| lower
    check(got, truth, margin, sagitta(kappa, L) + 1e-10)


@settings(max_examples=100, deadline=None)
@given(polygons(spread=5.0, size=40.0), st.floats(-60, 60), st.floats(-60, 60),
       st.floats(-4, 4), curvature, st.floats(0.1, 40), margins)  # fmt: skip
def test_arc_depth_in_a_keep_in_polygon_is_exact(shape, px, py, th, kappa, L, margin):
    arena = KeepInPolygon(shape.vertices * 3.0)
    got = kernel_arc([arena], px, py, th, kappa, L, margin)
    truth = arc_least(arena.vertices, px, py, th, kappa, L, of=depth) - margin
    assert got <= truth + 1e-9
    assert got >= truth - TOL - sagitta(kappa, L)


# ------------------------------------------------------------------ rings


rings = st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.floats(1.0, 40.0))


@settings(max_examples=150, deadline=None)
@given(polygons(), rings, margins)
def test_ring_clearance_of_a_static_polygon_is_exact(poly, ring, margin):
    got = kernel_ring([poly], *ring, margin)
    check(got, ring_least(poly.vertices, *ring), margin)


@settings(max_examples=100, deadline=None)
@given(moving_polygons(), rings, margins)
def test_ring_clearance_of_a_moving_polygon_clears_its_whole_envelope(moving, ring, margin):
    bar, V0, S, _, _ = moving
    got = kernel_ring([bar], *ring, margin)
    check(got, ring_least(swept(V0, S, 0.0, 1.0), *ring), margin)


@settings(max_examples=60, deadline=None)
@given(polygons(size=30.0), st.floats(0.0, 1.0), st.floats(1.0, 15.0), margins)
def test_rings_about_a_point_inside_a_polygon(poly, u, R, margin):
    V = poly.vertices
    o = (1 - u) * V[0] + u * V[1]
    o = 0.5 * o + 0.5 * V.mean(axis=0)
    got = kernel_ring([poly], *o, R, margin)
    truth = ring_least(V, *o, R)
    check(got, truth, margin)


@settings(max_examples=100, deadline=None)
@given(polygons(spread=5.0, size=40.0), rings, margins)
def test_ring_depth_in_a_keep_in_polygon_is_exact(shape, ring, margin):
    arena = KeepInPolygon(shape.vertices * 3.0)
    got = kernel_ring([arena], *ring, margin)
    truth = ring_least(arena.vertices, *ring, of=depth) - margin
    assert abs(got - truth) <= TOL


# ------------------------------------------------------------------ the scene's rows


def test_a_polygon_that_cannot_lower_the_clearance_leaves_its_bits():
    """The other kinds' numbers are unchanged by a far polygon (it is skipped or loses)."""
    rng = np.random.default_rng(3)
    scene = [Circle((30.0, 5.0), 2.0), Ellipse((10.0, -20.0), (4.0, 2.0), 0.3)]
    far = [*scene, ConvexPolygon.box((900.0, 900.0), (4.0, 2.0), 0.2),
           KeepInPolygon.box((0.0, 0.0), (5000.0, 5000.0))]  # fmt: skip
    X = np.column_stack([rng.uniform(-20, 20, (20, 2)), rng.uniform(-3, 3, 20),
                         rng.uniform(3, 12, 20)])  # fmt: skip
    for backup in (BackupCircles(CAR), BackupArcs(CAR, dt=DT)):
        assert np.array_equal(backup.clearance(X, scene), backup.clearance(X, far))


def test_barriers_in_time_keep_their_rows_and_a_box_is_refused():
    m = MovingBarrier(Circle((0.0, 0.0), 1.0), (5.0, 0.0), 4.0)
    parts = compile_planar([KnownMotion(m, 1.0)], 4, "test")
    assert len(parts.timed) == 8 and parts.polygon_arrays()[1].shape == (0, 11)
    poly = ConvexPolygon.box((0.0, 0.0), (2.0, 1.0), 0.4)
    parts = compile_planar([KnownMotion(MovingBarrier(poly, (5.0, 0.0), 4.0), 1.0)], 4, "t")
    verts, polys = parts.polygon_arrays()
    assert parts.timed == [] and verts.shape == (4, 5) and polys.shape == (1, 11)
    box = Box((0.0, 0.0, 1.0), (2.0, 1.0, 1.0))
    cube = SpeedBoundedBarrier(box, np.zeros(3) + box.center, box.center + [4.0, 0.0, 0.0], 1.0)
    with pytest.raises(ArgumentTypeError, match="planar"):
        BackupArcs(CAR, dt=DT).clearance(np.array([20.0, 0.0, 0.0, 5.0]), [cube])


# ------------------------------------------------------------------ end to end


def polygon_scene(rng: np.random.Generator) -> list:
    """A rotated rectangular arena about (40, 0) with three to six boxes and hulls."""
    centre = np.array([40.0, 0.0]) + rng.uniform(-5, 5, 2)
    arena = KeepInPolygon.box(centre, (rng.uniform(100, 130), rng.uniform(75, 100)),
                              rng.uniform(-0.4, 0.4))  # fmt: skip
    scene: list = [arena]
    for _ in range(rng.integers(3, 7)):
        c = centre + rng.uniform([-40, -30], [40, 30])
        if rng.random() < 0.5:
            scene.append(ConvexPolygon.box(c, rng.uniform(1, 10, 2), rng.uniform(-np.pi, np.pi)))
        else:
            scene.append(ConvexPolygon(hull(c + rng.uniform(-5, 5, (7, 2)))))
    return scene


def states(rng, scene, n) -> np.ndarray:
    c = scene[0].center
    p = c + rng.uniform([-45, -32], [45, 32], (n, 2))
    return np.column_stack([p, rng.uniform(-np.pi, np.pi, n), rng.uniform(3.0, 12.0, n)])


#: Fine time step (s) of the flights: at most 12 m/s x 5 ms = 6 cm between samples.
FINE = 0.005
SPACING = 12.0 * FINE


def fly(backup, x: np.ndarray, option: int) -> tuple[np.ndarray, np.ndarray]:
    """The option flown by the plant: its hold's inputs (``expand``) sub-stepped, then its
    ring's command held for a full turn. Positions ``(k, 2)`` and their times."""
    P, T, t = [x[:2]], [0.0], 0.0
    if isinstance(backup, BackupArcs):
        hold, tail = backup.expand(x, option, DT)
        sub = round(DT / FINE)
        for u in hold:
            for j in range(1, sub + 1):
                P.append(CAR.step(x, u, j * DT / sub)[:2])
                T.append(t + j * DT / sub)
            x, t = CAR.step(x, u, DT), t + DT
    else:
        tail = option
    u = np.asarray(backup.command(x, tail), dtype=float)
    turn = 0.0
    while turn < 2.0 * np.pi + 0.01:
        nxt = CAR.step(x, u, FINE)
        turn += abs(nxt[2] - x[2])
        x, t = nxt, t + FINE
        P.append(x[:2])
        T.append(t)
    return np.array(P), np.array(T)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("kind", ["circles", "arcs"])
def test_certificates_are_the_least_h_along_the_flown_backup(seed, kind):
    """Certified options fly clear of every polygon by the margin; refused ones come within
    it; and the clearance is the least ``h`` along the flight (to the samples' spacing)."""
    rng = np.random.default_rng(seed)
    scene = polygon_scene(rng)
    margin = 0.2
    arcs = kind == "arcs"
    backup = BackupArcs(CAR, dt=DT, margin=margin) if arcs else BackupCircles(CAR, margin)
    X = states(rng, scene, 2 if arcs else 6)
    C = backup.clearance(X, scene)
    seen = {True: 0, False: 0}
    for x, clr in zip(X, C):
        for o in range(backup.num_options):
            P, _ = fly(backup, x, o)
            sampled = min(float(b.h(P).min()) for b in scene) - margin
            seen[bool(clr[o] >= 0.0)] += 1
            if clr[o] >= 0.0:
                assert clr[o] <= sampled + 1e-9
                assert clr[o] >= sampled - SPACING
            else:
                assert sampled <= SPACING  # it does come within the margin
    assert seen[True] and seen[False]


@pytest.mark.parametrize("seed", range(2))
def test_certified_arcs_clear_a_moving_polygon_where_it_really_is(seed):
    rng = np.random.default_rng(10 + seed)
    scene = polygon_scene(rng)
    c = scene[0].center
    base = ConvexPolygon.box(c + rng.uniform(-20, 20, 2), rng.uniform(2, 6, 2), rng.uniform(-3, 3))
    m = MovingBarrier(base, base.center + rng.uniform(-20, 20, 2), rng.uniform(4, 12),
                      rng.uniform(0, 6))  # fmt: skip
    now = float(rng.uniform(0, 10))
    backup = BackupArcs(CAR, dt=DT, margin=0.2)
    S = m.end - m.start
    checked = 0
    for x in states(rng, scene, 4):
        clr = backup.clearance(x, [*scene, KnownMotion(m, now)])
        for o in np.flatnonzero(clr >= 0.0):
            P, T = fly(backup, x, int(o))
            f = 0.5 * (1.0 - np.cos(2.0 * np.pi * (now + T) / m.period + m.phase))
            h = base.h(P - f[:, None] * S)  # the polygon where it is at each sample's time
            assert float(h.min()) >= 0.2 - 1e-9
            checked += 1
    assert checked


@pytest.mark.parametrize("seed", range(2))
def test_committed_trajectories_in_a_polygon_scene_never_touch(seed):
    """The gatekeeper's committed trajectories (``BackupArcs``), random candidates, every held
    step sub-sampled against the static polygons and the moving one where it is."""
    rng = np.random.default_rng(20 + seed)
    scene = polygon_scene(rng)
    c = scene[0].center
    base = ConvexPolygon.box(c + rng.uniform(-20, 20, 2), rng.uniform(2, 6, 2), 0.3)
    m = MovingBarrier(base, base.center + rng.uniform(-15, 15, 2), rng.uniform(5, 12))
    backup = BackupArcs(CAR, dt=DT, margin=0.2)
    gate = Gatekeeper(CAR, backup, DT)
    x = next(x for x in states(rng, scene, 300)
             if backup.certify(x, [*scene, KnownMotion(m, 0.0)]).any())  # fmt: skip
    S, sub = m.end - m.start, 8
    for k in range(150):
        t = k * DT
        u = np.array([rng.uniform(3, 12), rng.uniform(-0.1, 0.1)])
        res = gate.step(x, u, [*scene, KnownMotion(m, t)])
        assert res.certified
        taus = np.arange(1, sub + 1) * DT / sub
        P = np.array([CAR.step(x, res.u, tau)[:2] for tau in taus])
        f = 0.5 * (1.0 - np.cos(2.0 * np.pi * (t + taus) / m.period + m.phase))
        assert float(base.h(P - f[:, None] * S).min()) >= 0.2 - 1e-9
        assert min(float(b.h(P).min()) for b in scene) >= 0.2 - 1e-9
        x = CAR.step(x, res.u, DT)

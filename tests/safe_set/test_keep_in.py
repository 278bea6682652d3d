"""Keep-in facets (paper eq. 10; math.md section 5).

Truth: Monte Carlo sampling of the polytope against the ellipsoid, the unit ball's volume
against scipy's half-space intersection, the null space of ``W``, and the unmemoised
computation for the memo.
"""

from __future__ import annotations

import numpy as np
import pytest
from oracles import random_spd as _random_spd
from scipy.spatial import ConvexHull, HalfspaceIntersection

from fmpc_shield.barriers import Circle, KeepInEllipse, KeepInEllipsoid
from fmpc_shield.errors import UnsupportedBarrierError
from fmpc_shield.safe_set import keep_in
from fmpc_shield.safe_set.approximation import approximate_safe_set
from fmpc_shield.safe_set.keep_in import DEFAULT_HULL_POINTS, unit_sphere_hull

ARENA = KeepInEllipse((40.0, 0.0), (60.0, 45.0))


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


# --------------------------------------------------------------------------------------------
# keep-in ellipsoids of any rank
# --------------------------------------------------------------------------------------------


def test_rank_deficient_keep_in_paper_arena_any_velocity():
    W = np.diag([1 / 60**2, 1 / 45**2, 0.0, 0.0])
    arena = KeepInEllipsoid(W, np.array([40.0, 0.0, 0.0, 0.0]))
    z = np.array([0.0, 0.0, 6.0, 0.0])
    poly = approximate_safe_set(z, [arena, Circle((30.0, 2.0), 5.0)])
    assert poly.num_rows == 25
    np.testing.assert_array_equal(poly.source, [1] + [0] * 24)
    np.testing.assert_allclose(poly.A[:, 2:], 0.0, atol=1e-12)  # null space of W: unbounded
    rng = np.random.default_rng(3)
    pts = np.concatenate(
        [rng.uniform([-25, -50], [105, 50], size=(20_000, 2)), rng.normal(0, 1e4, (20_000, 2))],
        axis=1,
    )
    inside = pts[poly.contains(pts)]
    assert np.all(arena.h(inside) >= -1e-12)
    # the same set as the planar KeepInEllipse (hull symmetric under the eigenvector choice)
    planar = approximate_safe_set(z, [ARENA, Circle((30.0, 2.0), 5.0)])
    rows = {tuple(np.round(np.r_[a, b], 9)) for a, b in zip(poly.A, poly.b)}
    rows_planar = {tuple(np.round(np.r_[a, b], 9)) for a, b in zip(planar.A, planar.b)}
    assert rows == rows_planar


@pytest.mark.parametrize("rank,points", [(1, 7), (2, 7), (3, 4), (4, 3)])
def test_keep_in_ellipsoid_of_any_rank(rank, points):
    rng = np.random.default_rng(rank)
    V, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    eig = np.zeros(4)
    eig[:rank] = 1.0 / rng.uniform(5.0, 40.0, rank) ** 2
    W = V @ np.diag(eig) @ V.T
    W = 0.5 * (W + W.T)
    p = rng.normal(scale=5.0, size=4)
    bar = KeepInEllipsoid(W, p)
    z = p + 0.05 * V[:, 0] / np.sqrt(eig[0])
    poly = approximate_safe_set(z, [bar], hull_points=points)
    At, _ = unit_sphere_hull(rank, points)
    assert poly.num_rows == len(At)
    np.testing.assert_allclose(np.linalg.norm(poly.A, axis=1), 1.0, atol=1e-12)
    assert poly.contains(z)
    # samples in the polytope are in the ellipsoid, sampled along its extent and beyond
    coef = rng.uniform(-1.3, 1.3, size=(40_000, rank)) / np.sqrt(eig[:rank])
    free = rng.normal(scale=100.0, size=(40_000, 4 - rank))
    pts = p + coef @ V[:, :rank].T + free @ V[:, rank:].T
    inside = pts[poly.contains(pts)]
    assert len(inside) > 1000
    assert np.all(bar.h(inside) >= -1e-9)
    # the rows only see the range of W
    np.testing.assert_allclose(poly.A @ V[:, rank:], 0.0, atol=1e-9)


def test_rotated_keep_in_ellipse_and_ellipsoid_agree():
    ell = KeepInEllipse((3.0, -4.0), (30.0, 12.0), 0.7)
    W, p = ell.ellipsoid(4)
    z = np.array([5.0, -3.0, 2.0, -1.0])
    a = approximate_safe_set(z, [ell])
    b = approximate_safe_set(z, [KeepInEllipsoid(W, p)])
    rng = np.random.default_rng(5)
    pts = np.concatenate([rng.uniform(-40, 40, (30_000, 2)), rng.normal(size=(30_000, 2))], 1)
    np.testing.assert_array_equal(a.contains(pts), b.contains(pts))
    assert np.all(ell.h(pts[a.contains(pts)]) >= -1e-12)


def test_state_in_thin_shell_is_not_an_error():
    # Mid-way between the hull vertices at 0 and atan(1/3) rad (normalised coordinates), at
    # 99.5% of the ellipse: inside the ellipse, outside the 24-gon (chord at cos(0.16) = 0.987).
    t = 0.5 * np.arctan(1.0 / 3.0)
    z = np.array([40.0 + 0.995 * 60.0 * np.cos(t), 0.995 * 45.0 * np.sin(t), 3.0, 0.0])
    assert ARENA.h(z) > 0.0
    poly = approximate_safe_set(z, [ARENA])
    assert not poly.contains(z)
    assert -1.0 < poly.h(z).min() < 0.0  # a shell well under a metre thick


# --------------------------------------------------------------------------------------------
# unit-sphere hull (eq. 10)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("c,m", [(1, 2), (2, 5), (2, 7), (3, 4), (3, 5), (4, 3)])
def test_unit_sphere_hull_inside_ball_and_covers_it(c, m):
    At, bt = unit_sphere_hull(c, m)
    assert At.shape[1] == c and bt.shape == (len(At),)
    np.testing.assert_allclose(np.linalg.norm(At, axis=1), 1.0, atol=1e-12)
    rng = np.random.default_rng(c * 10 + m)
    g = rng.uniform(-1.3, 1.3, size=(200_000, c))
    in_hull = np.all(g @ At.T <= bt, axis=1)
    assert np.all(np.linalg.norm(g[in_hull], axis=1) <= 1.0 + 1e-12)
    # covers the ball scaled by its smallest facet offset, and most of the ball's volume
    assert np.all(in_hull[np.linalg.norm(g, axis=1) <= bt.min() - 1e-12])
    if c >= 2:
        hs = HalfspaceIntersection(np.c_[At, -bt], np.zeros(c))
        vol = ConvexHull(hs.intersections).volume
        ball = {2: np.pi, 3: 4.0 / 3.0 * np.pi, 4: 0.5 * np.pi**2}[c]
        assert vol / ball > {2: 0.93, 3: 0.8, 4: 0.6}[c]


def test_default_hull_two_dozen_facets_cover_ellipse():
    At, bt = unit_sphere_hull(2, DEFAULT_HULL_POINTS)
    assert 20 <= len(At) <= 28
    hs = HalfspaceIntersection(np.c_[At, -bt], np.zeros(2))
    assert ConvexHull(hs.intersections).volume / np.pi > 0.97


def test_unit_sphere_hull_cached_read_only_and_validated():
    a1, b1 = unit_sphere_hull(2, 7)
    a2, b2 = unit_sphere_hull(2, 7)
    assert a1 is a2 and b1 is b2
    assert not a1.flags.writeable and not b1.flags.writeable
    with pytest.raises(ValueError, match="points_per_axis"):
        unit_sphere_hull(2, 1)
    with pytest.raises(ValueError, match="c must be >= 1"):
        unit_sphere_hull(0, 5)
    with pytest.raises(TypeError, match="c must be an integer"):
        unit_sphere_hull(2.0, 5)
    At, bt = unit_sphere_hull(1, 9)
    np.testing.assert_array_equal(np.sort(At.ravel()), [-1.0, 1.0])
    np.testing.assert_array_equal(bt, [1.0, 1.0])


# --------------------------------------------------------------------------------------------
# the exact memo
# --------------------------------------------------------------------------------------------


def test_keep_in_rows_memo_is_exact_and_sees_in_place_mutation():
    """The memoised facets equal the unmemoised computation bit for bit, for new objects with
    the same contents too; mutating the barrier's arrays in place gives the new barrier's
    facets, never the memoised old ones."""
    rng = np.random.default_rng(5)
    ellipse = KeepInEllipse((40.0, 1.0), (60.0, 45.0), 0.3)
    W = _random_spd(rng, 4)
    ellipsoid = KeepInEllipsoid(W, rng.normal(size=4))
    for bar in (ellipse, ellipsoid):
        for _ in range(2):  # the second call is served by the memo
            Ae, be = keep_in.keep_in_rows(bar, 4, 5)
            A0, b0 = keep_in.keep_in_facets(bar, 4, 5)
            assert _same_array(Ae, A0) and _same_array(be, b0)
            assert not Ae.flags.writeable and not be.flags.writeable
    copy = KeepInEllipse(ellipse.center.copy(), ellipse.semi_axes.copy(), ellipse.angle)
    assert keep_in.keep_in_rows(copy, 4, 5)[0] is keep_in.keep_in_rows(ellipse, 4, 5)[0]
    old = keep_in.keep_in_rows(ellipse, 4, 5)
    ellipse.center[1] = 3.0
    new = keep_in.keep_in_rows(ellipse, 4, 5)
    rebuilt = keep_in.keep_in_facets(KeepInEllipse((40.0, 3.0), (60.0, 45.0), 0.3), 4, 5)
    assert _same_array(new[1], rebuilt[1]) and not _same_array(new[1], old[1])
    ellipsoid.W[:] = 2.0 * ellipsoid.W
    new = keep_in.keep_in_rows(ellipsoid, 4, 5)
    rebuilt = keep_in.keep_in_facets(KeepInEllipsoid(2.0 * W, ellipsoid.p.copy()), 4, 5)
    assert _same_array(new[0], rebuilt[0]) and _same_array(new[1], rebuilt[1])

    class MyEllipse(KeepInEllipse):
        pass

    mine = MyEllipse((40.0, 1.0), (60.0, 45.0), 0.3)  # a subclass: not memoised
    assert keep_in.keep_in_rows(mine, 4, 5)[0].flags.writeable
    with pytest.raises(ValueError, match="dimension"):
        keep_in.keep_in_rows(ellipsoid, 3, 5)


def test_keep_in_facets_dispatch_names_what_it_supports():
    """Keep-in facets exist for the ellipsoid kinds only; any other kind gets the uniform
    ``UnsupportedBarrierError`` (a ``TypeError``) naming the type and the capability."""
    with pytest.raises(UnsupportedBarrierError, match=r"keep-in facets \(eq\. 10\).*Circle") as err:
        keep_in.keep_in_facets(Circle((0.0, 0.0), 1.0), 4, 7)
    assert isinstance(err.value, TypeError) and err.value.barrier_type is Circle
    assert set(err.value.supported) == {
        "KeepInBox",
        "KeepInEllipse",
        "KeepInEllipsoid",
        "KeepInPolygon",
    }

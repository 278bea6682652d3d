"""The backup-circle certificate's clearance of each barrier kind, and the soundness of the
options it certifies, checked against independent truth.

Truth here is physics and sampling, never the code's own output: the car flown with the backup
command by its exact step (``model.step``, checked against RK4 in ``test_flat.py``;
``oracles.fly``) and the barriers' own ``h`` along it; dense sampling of the ring
(``oracles.ring_points``) and of each barrier's boundary (``oracles.ellipse_boundary``: a
sampled minimum never undercuts the true one, so a sound certificate can never exceed it);
analytic formulas for discs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from oracles import ellipse_boundary, fly, ring_points
from plants import car_states as random_states
from plants import ring_scene as random_scene

from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
)
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.models.ackermann import Ackermann

MODEL = Ackermann()
RADIUS = MODEL.min_turn_radius  # 10 m
HIT = 1e-9  # a ring sample with h below -HIT clearly hits the barrier (not rounding at h = 0)


# ----------------------------------------------------------------------------- helpers
def sampling_error(d: np.ndarray, boundary: np.ndarray, kappa: float) -> np.ndarray:
    """Bound (with a factor 2 of slack) on how far the nearest or farthest of the closed
    polygon's vertices ``boundary`` can be off the true nearest distance ``d`` (or farthest
    distance) to the curve through them, of curvature at most ``kappa``: the optimal curve point
    lies within half the largest vertex spacing ``s`` of a vertex, and along the curve the
    squared distance grows by at most ``sigma^2 (1 + d kappa)`` (shrinks by at most
    ``sigma^2 d kappa`` near the farthest point) at arc length ``sigma``."""
    s = np.linalg.norm(np.diff(boundary, axis=0, append=boundary[:1]), axis=-1).max()
    near = np.sqrt(d**2 + (s / 2) ** 2 * (1.0 + d * kappa)) - d
    return 2.0 * near + (s / 2) ** 2 * kappa + 1e-9


def segment_points(start, end, n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1.0 - t) * np.asarray(start) + t * np.asarray(end)


def min_dist(points: np.ndarray, samples: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Distance from each point ``(n, 2)`` to the nearest of ``samples`` ``(m, 2)``."""
    out = np.empty(len(points))
    s = samples[:, 0] + 1j * samples[:, 1]
    p = points[:, 0] + 1j * points[:, 1]
    for i in range(0, len(p), chunk):
        out[i : i + chunk] = np.abs(p[i : i + chunk, None] - s[None, :]).min(axis=1)
    return out


def flat(points: np.ndarray) -> np.ndarray:
    """Positions ``(..., 2)`` as flat states with a unit velocity (barriers read ``z[:2]``)."""
    z = np.zeros(points.shape[:-1] + (4,))
    z[..., :2] = points
    z[..., 2] = 1.0
    return z


def sampled_clearance(barrier: Barrier, ring: np.ndarray, boundary: np.ndarray, margin: float):
    """Brute-force clearance of one ring ``(n, 2)``: the smallest signed distance of its sample
    points to the barrier's boundary (positive on the safe side), minus the margin. Each sampled
    distance is at least the true one, so on a ring whose samples are all on the safe side this
    is at least the true clearance."""
    depth = min_dist(ring, boundary)
    safe = barrier.h(flat(ring)) >= 0.0
    return float(np.min(np.where(safe, depth, -depth))) - margin


# ----------------------------------------------------------------------------- clearance per kind


@settings(max_examples=40, deadline=None)
@given(
    st.floats(-30, 30),
    st.floats(-30, 30),
    st.floats(-np.pi, np.pi),
    st.floats(0.5, 8.0),
    st.floats(0.0, 0.5),
)
def test_circle_clearance_matches_ring_sampling(px, py, theta, r, margin):
    """Disc: the clearance equals the sampled minimum over the ring of ``|p - c| - r``, minus
    the margin (this is exact for a disc, whether the ring passes outside, encloses or crosses
    it), and never exceeds it."""
    backup = BackupCircles(MODEL, margin=margin)
    x = np.array([px, py, theta, 5.0])
    disc = Circle((3.0, -2.0), r)
    ring = ring_points(backup, x, 4000)
    sampled = np.linalg.norm(ring - disc.center, axis=-1).min(axis=1) - r - margin
    clr = backup.clearance(x, [disc])
    assert np.all(clr <= sampled + 1e-9)
    # The distance to c changes by at most R per radian along the ring: a sampled minimum is
    # within R * (pi / n) of the true one.
    np.testing.assert_allclose(clr, sampled, atol=RADIUS * np.pi / 4000)


ELLIPSE_CASES = dict(
    cx=st.floats(-5, 5),
    cy=st.floats(-5, 5),
    a=st.floats(1.0, 12.0),
    b=st.floats(1.0, 12.0),
    angle=st.floats(-np.pi, np.pi),
    px=st.floats(-30, 30),
    py=st.floats(-30, 30),
    theta=st.floats(-np.pi, np.pi),
    margin=st.floats(0.0, 0.5),
)


def check_against_sampling(backup, x, barrier, boundary, tol=0.02):
    """Sound (never above the sampled clearance of a ring whose samples are all on the safe
    side), tight (within the sampling error of it), and never certifying a ring that a sample
    shows crossing the barrier."""
    clr = backup.clearance(x, [barrier])
    rings = ring_points(backup, x, 1000)
    for k in range(2):
        sampled = sampled_clearance(barrier, rings[k], boundary, backup.margin)
        if sampled >= 0.0:
            assert clr[k] <= sampled + 1e-9
            assert clr[k] >= sampled - tol
        if np.any(barrier.h(flat(rings[k])) < -HIT):
            assert clr[k] < 0.0
        if sampled < -tol:
            assert clr[k] < 0.0
    return clr


@settings(max_examples=40, deadline=None)
@given(**ELLIPSE_CASES)
def test_ellipse_clearance_matches_ring_sampling(cx, cy, a, b, angle, px, py, theta, margin):
    backup = BackupCircles(MODEL, margin=margin)
    ell = Ellipse((cx, cy), (a, b), angle)
    boundary = ellipse_boundary((cx, cy), (a, b), angle, 4000)
    check_against_sampling(backup, np.array([px, py, theta, 5.0]), ell, boundary)


@settings(max_examples=40, deadline=None)
@given(**ELLIPSE_CASES)
def test_ellipse_distances_exact(cx, cy, a, b, angle, px, py, theta, margin):
    """The clearance is the stated formula, ``max(sd - R - m, R - m - d_max)``, with the signed
    distance to the boundary ``sd`` and the farthest-point distance ``d_max`` of each ring centre
    from 200k boundary samples, to within their sampling error; sound against them."""
    backup = BackupCircles(MODEL, margin=margin)
    ell = Ellipse((cx, cy), (a, b), angle)
    x = np.array([px, py, theta, 5.0])
    centres, radii = backup.circles(x)
    boundary = ellipse_boundary((cx, cy), (a, b), angle, 200_000)
    d = np.abs((centres[:, 0] + 1j * centres[:, 1])[:, None] - (boundary @ [1, 1j])[None])
    inside = ell.h(flat(centres)) < 0.0
    sd = np.where(inside, -d.min(axis=1), d.min(axis=1))
    expected = np.maximum(sd - radii - margin, radii - margin - d.max(axis=1))
    clr = backup.clearance(x, [ell])
    # Where `expected >= 0` it comes from a ring centre outside with a sampled distance (an
    # overestimate) or from a sampled farthest distance (an underestimate): both push it up.
    sound = expected >= 0.0
    assert np.all(clr[sound] <= expected[sound] + 1e-9)
    err = sampling_error(np.abs(sd), boundary, max(a, b) / min(a, b) ** 2)
    assert np.all(np.abs(clr - expected) <= err)


@settings(max_examples=40, deadline=None)
@given(
    st.floats(-10, 10),
    st.floats(-10, 10),
    st.floats(-15, 15),
    st.floats(-15, 15),
    st.floats(0.5, 4.0),
    st.floats(-30, 30),
    st.floats(-30, 30),
    st.floats(-np.pi, np.pi),
    st.floats(0.0, 0.5),
)
def test_capsule_clearance_matches_ring_sampling(sx, sy, dx, dy, r, px, py, theta, margin):
    backup = BackupCircles(MODEL, margin=margin)
    cap = Capsule((sx, sy), (sx + dx, sy + dy), r)
    x = np.array([px, py, theta, 5.0])
    seg = segment_points(cap.start, cap.end, 3000)
    clr = backup.clearance(x, [cap])
    rings = ring_points(backup, x, 1500)
    for k in range(2):
        sampled = float((min_dist(rings[k], seg) - r).min()) - margin
        # Exact for a capsule when the ring clears it: the closed form is the truth.
        if sampled >= 0.0:
            assert clr[k] <= sampled + 1e-9
            assert clr[k] >= sampled - 0.01
        if np.any(cap.h(flat(rings[k])) < -HIT) or sampled < -0.01:
            assert clr[k] < 0.0


def test_point_capsule_equals_circle():
    backup = BackupCircles(MODEL)
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.uniform(-20, 20, (50, 2)), rng.uniform(-3, 3, 50), np.full(50, 5.0)])
    np.testing.assert_allclose(
        backup.clearance(x, [Capsule((1.0, 2.0), (1.0, 2.0), 3.0)]),
        backup.clearance(x, [Circle((1.0, 2.0), 3.0)]),
        atol=1e-12,
    )


@settings(max_examples=40, deadline=None)
@given(
    st.floats(35, 45),
    st.floats(-5, 5),
    st.floats(20, 65),
    st.floats(15, 50),
    st.floats(-np.pi, np.pi),
    st.floats(-30, 110),
    st.floats(-60, 60),
    st.floats(-np.pi, np.pi),
    st.floats(0.0, 0.5),
)
def test_keep_in_ellipse_clearance(cx, cy, a, b, angle, px, py, theta, margin):
    """Keep-in: ring-sampling soundness and tightness, and the formula ``-sd - R - m`` with
    ``sd`` from 200k boundary samples."""
    backup = BackupCircles(MODEL, margin=margin)
    arena = KeepInEllipse((cx, cy), (a, b), angle)
    x = np.array([px, py, theta, 5.0])
    clr = check_against_sampling(
        backup, x, arena, ellipse_boundary((cx, cy), (a, b), angle, 6000), tol=0.02
    )
    centres, radii = backup.circles(x)
    boundary = ellipse_boundary((cx, cy), (a, b), angle, 100_000)
    d = min_dist(centres, boundary)
    expected = np.where(arena.h(flat(centres)) > 0.0, d, -d) - radii - margin
    sound = expected >= 0.0  # from a centre inside: the sampled distance overestimates
    assert np.all(clr[sound] <= expected[sound] + 1e-9)
    assert np.all(np.abs(clr - expected) <= sampling_error(d, boundary, max(a, b) / min(a, b) ** 2))


def test_circle_shaped_ellipse_equals_circle():
    backup = BackupCircles(MODEL)
    rng = np.random.default_rng(4)
    x = np.column_stack(
        [rng.uniform(-20, 20, (200, 2)), rng.uniform(-3, 3, 200), np.full(200, 5.0)]
    )
    np.testing.assert_allclose(
        backup.clearance(x, [Ellipse((1.0, 2.0), (4.0, 4.0), 0.3)]),
        backup.clearance(x, [Circle((1.0, 2.0), 4.0)]),
        atol=1e-9,
    )


def test_hard_cases_on_the_axes():
    """Ring centres on an ellipse's axes (and at its centre): the secular equation's hard case,
    against dense sampling."""
    backup = BackupCircles(MODEL, margin=0.0)
    ell = Ellipse((0.0, 0.0), (12.0, 2.0), 0.0)
    boundary = ellipse_boundary((0, 0), (12, 2), 0.0, 400_000)
    for cx, cy in [(0.0, 0.0), (5.0, 0.0), (11.0, 0.0), (20.0, 0.0), (0.0, 1.0), (0.0, 30.0)]:
        for option, sign in ((0, -1.0), (1, 1.0)):
            # Put the option's ring centre at (cx, cy): heading +x, centre p +- R (0, 1).
            x = np.array([cx, cy + sign * RADIUS, 0.0, 5.0])
            centre = backup.circles(x)[0][option]
            np.testing.assert_allclose(centre, [cx, cy], atol=1e-12)
            d = min_dist(centre[None], boundary)[0]
            far = np.abs(boundary @ [1, 1j] - complex(cx, cy)).max()
            sd = -d if ell.h(flat(centre)) < 0 else d
            expected = max(sd - RADIUS, RADIUS - far)
            clr = backup.clearance(x, [ell])[option]
            assert clr <= expected + 1e-9
            assert clr == pytest.approx(expected, abs=1e-6)


def test_keep_in_ellipsoid_on_the_position_equals_keep_in_ellipse():
    backup = BackupCircles(MODEL)
    W = np.diag([1 / 60**2, 1 / 45**2, 0.0, 0.0])
    ellipsoid = KeepInEllipsoid(W, np.array([40.0, 0.0, 3.0, -1.0]))
    rng = np.random.default_rng(5)
    x = np.column_stack(
        [
            rng.uniform(-30, 100, 100),
            rng.uniform(-50, 50, 100),
            rng.uniform(-3, 3, 100),
            np.full(100, 5.0),
        ]
    )
    np.testing.assert_allclose(
        backup.clearance(x, [ellipsoid]),
        backup.clearance(x, [KeepInEllipse((40.0, 0.0), (60.0, 45.0))]),
        atol=1e-9,
    )


def test_min_over_barriers_and_batch():
    backup = BackupCircles(MODEL)
    rng = np.random.default_rng(6)
    scene = random_scene(rng)
    x = random_states(rng, scene, 30)
    together = backup.clearance(x, scene)
    each = np.stack([backup.clearance(x, [b]) for b in scene])
    np.testing.assert_allclose(together, each.min(axis=0), atol=1e-9)
    singles = np.stack([backup.clearance(xi, scene) for xi in x])
    np.testing.assert_allclose(together, singles, atol=1e-9)
    np.testing.assert_array_equal(backup.certify(x, scene), together >= 0.0)
    for xi, c in zip(x[:5], together[:5]):
        assert backup.best_option(xi, scene) == int(np.argmax(c))
    assert np.all(backup.clearance(x, []) == np.inf)


# ----------------------------------------------------------------------------- soundness by flight


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_certified_states_are_safe_for_a_full_lap(seed):
    """Random scenes: every certified option, flown for a lap and more at a random speed
    command, keeps ``h >= 0`` for every barrier at every step; no option whose ring samples hit
    a barrier is certified."""
    rng = np.random.default_rng(seed)
    scene = random_scene(rng)
    backup = BackupCircles(MODEL, margin=0.05)
    x = random_states(rng, scene, 24)
    cert = backup.certify(x, scene)
    for i in range(len(x)):
        pts = ring_points(backup, x[i], 2000)
        for k in range(2):
            if any(np.any(b.h(flat(pts[k])) < -HIT) for b in scene):
                assert not cert[i, k]
    idx, opt = np.nonzero(cert)
    if idx.size == 0:
        return
    pos, _ = fly(backup, x[idx], opt, rng.uniform(0.0, 15.0, idx.size))
    z = flat(pos)
    for b in scene:
        assert np.all(b.h(z) >= 0.0), type(b).__name__


def test_soundness_search_covers_both_outcomes():
    """The random scenes of the flight test give many certified and many rejected options."""
    backup = BackupCircles(MODEL, margin=0.05)
    certified = rejected = 0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        scene = random_scene(rng)
        cert = backup.certify(random_states(rng, scene, 24), scene)
        certified += int(cert.sum())
        rejected += int((~cert).sum())
    assert certified > 200 and rejected > 200


def test_tight_ring_is_certified_and_safe():
    """A disc placed so that the ring clears it by 1 cm more than the margin: certified, and
    the flight keeps the margin to rounding."""
    backup = BackupCircles(MODEL, margin=0.2)
    x0 = np.array([0.0, 0.0, 0.4, 7.0])
    centre = backup.circles(x0)[0][0]
    gap = RADIUS + 0.2 + 0.01
    disc = Circle(centre + (gap + 2.0) * np.array([math.cos(1.0), math.sin(1.0)]), 2.0)
    clr = backup.clearance(x0, [disc])
    assert clr[0] == pytest.approx(0.01, abs=1e-9)
    pos, _ = fly(backup, x0[None], np.array([0]), np.array([7.0]))
    gaps = np.linalg.norm(pos[:, 0] - disc.center, axis=-1) - disc.radius
    assert gaps.min() >= 0.2 + 0.01 - 1e-11

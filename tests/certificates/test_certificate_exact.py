"""Every certificate clearance is the minimum of the exact per-barrier clearances.

State by state, in mixed scenes (the arena, circles, capsules, ellipses, the envelopes of
moving barriers, a keep-in ellipsoid), the clearance a backup policy reports must equal the
minimum over the barriers of each barrier's clearance computed here independently: so every
shortcut in the certificate (quick lower bounds that skip the exact ellipse solve, the scene
memo, the batch path) is held to the exact answer, not only to a bound.

Independent truth: ring centres from the state by hand; distances to an ellipse's boundary
(nearest and farthest point) by dense sampling of its parametrisation refined by a bounded
scalar minimiser; distances to boxes and segments in closed form or by a bounded scalar
minimiser of a convex function. The per-barrier clearances are those of safety.md (rings)
and braking.md (the braking box).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from plants import car_scene, car_states, point_scene, point_states
from scipy.optimize import minimize_scalar

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
    MovingBarrier,
)
from fmpc_shield.certificates.braking import BrakingBackup
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.double_integrator import DoubleIntegrator

TOL = 1e-9  # metres: the Newton solve's bounds are tight to far below this
SAMPLES = 720


def boundary_extremes(center, semi_axes, angle, point) -> tuple[float, float]:
    """(nearest, farthest) distance from ``point`` to the ellipse's boundary: dense samples of
    ``phi -> center + rot(angle) (a cos phi, b sin phi)``, each of the best few refined by a
    bounded scalar minimiser between its neighbours."""
    a, b = semi_axes
    c, s = math.cos(angle), math.sin(angle)
    px, py = point[0] - center[0], point[1] - center[1]
    qx, qy = c * px + s * py, -s * px + c * py  # the point in the ellipse's frame

    def dist(phi: float) -> float:
        return math.hypot(a * math.cos(phi) - qx, b * math.sin(phi) - qy)

    phis = np.linspace(0.0, 2.0 * np.pi, SAMPLES, endpoint=False)
    d = np.hypot(a * np.cos(phis) - qx, b * np.sin(phis) - qy)
    h = 2.0 * np.pi / SAMPLES
    out = []
    for sign in (1.0, -1.0):
        best = np.inf
        for i in np.argsort(sign * d)[:4]:
            res = minimize_scalar(
                lambda t: sign * dist(t),
                bounds=(phis[i] - h, phis[i] + h),
                method="bounded",
                options={"xatol": 1e-12},
            )
            best = min(best, res.fun, sign * d[i])  # of sign * distance
        out.append(sign * best)
    return out[0], out[1]


def inside(center, semi_axes, angle, point) -> bool:
    c, s = math.cos(angle), math.sin(angle)
    px, py = point[0] - center[0], point[1] - center[1]
    qx, qy = c * px + s * py, -s * px + c * py
    return (qx / semi_axes[0]) ** 2 + (qy / semi_axes[1]) ** 2 < 1.0


def shape(barrier) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre, semi-axes and angle of an ellipse-shaped barrier (the ellipsoid's planar part
    from its eigen-decomposition)."""
    if isinstance(barrier, KeepInEllipsoid):
        lam, vec = np.linalg.eigh(barrier.W[:2, :2])
        return barrier.p[:2], 1.0 / np.sqrt(lam), math.atan2(vec[1, 0], vec[0, 0])
    return barrier.center, barrier.semi_axes, barrier.angle


# ----------------------------------------------------------------------------- backup circles


def ring_clearance(barrier, O: np.ndarray, R: float, m: float) -> float:
    """Clearance of the ring ``(O, R)`` grown by ``m`` from one barrier (safety.md): a keep-out
    set is passed outside (``sd(O) - R - m``) or enclosed (``R - m - d_max(O)``), whichever is
    larger; a keep-in ellipse holds the ring ``-sd(O) - R - m`` deep."""
    if isinstance(barrier, Circle):
        d = float(np.linalg.norm(O - barrier.center))
        return max(d - barrier.radius - R - m, R - m - d - barrier.radius)
    if isinstance(barrier, Capsule):
        a, b = barrier.start, barrier.end
        seg = b - a
        t = np.clip((O - a) @ seg / max(seg @ seg, 1e-300), 0.0, 1.0)
        d_seg = float(np.linalg.norm(O - a - t * seg))
        d_far = max(np.linalg.norm(O - a), np.linalg.norm(O - b)) + barrier.radius
        return max(d_seg - barrier.radius - R - m, R - m - d_far)
    center, axes, angle = shape(barrier)
    near, far = boundary_extremes(center, axes, angle, O)
    sd = -near if inside(center, axes, angle, O) else near
    if barrier.keep_in:
        return -sd - R - m
    return max(sd - R - m, R - m - far)


def exact_ring_clearances(model: Ackermann, x: np.ndarray, scene, margin: float) -> np.ndarray:
    out = []
    for kappa in (model.curvature_range[1], model.curvature_range[0]):
        normal = np.array([-math.sin(x[2]), math.cos(x[2])])
        O = x[:2] + normal / kappa
        out.append(min(ring_clearance(b, O, 1.0 / abs(kappa), margin) for b in scene))
    return np.array(out)


def mixed_scene(rng, base, states, n_moving: int = 2):
    """``base(rng)`` (an arena and mixed obstacles) with the envelopes of moving discs, and the
    arena once more as a keep-in ellipsoid on the position."""
    scene = base(rng)
    arena = scene[0]
    for _ in range(n_moving):
        start = arena.center + rng.uniform(-0.5, 0.5, 2) * arena.semi_axes
        end = start + rng.uniform(-0.3, 0.3, 2) * arena.semi_axes
        radius = rng.uniform(0.02, 0.1) * arena.semi_axes.min()
        scene.append(MovingBarrier(Circle(start, radius), end, period=5.0).envelope())
    W = np.zeros((4, 4))
    W[:2, :2] = 1.02 * arena.E  # slightly inside the arena: both keep-in sets can bind
    scene.append(KeepInEllipsoid(W, np.concatenate([arena.center, [1.0, -2.0]])))
    return scene, states(rng, scene, 40)


CARS = [Ackermann(), Ackermann(curvature_range=(-0.05, 0.2))]


@pytest.mark.parametrize("car", range(len(CARS)))
@pytest.mark.parametrize("seed", range(6))
def test_ring_clearance_is_the_exact_minimum(car, seed):
    model = CARS[car]
    rng = np.random.default_rng(seed)
    scene, xs = mixed_scene(rng, car_scene, car_states)
    kinds = {type(b) for b in scene}
    assert {Circle, Ellipse, Capsule, KeepInEllipse, KeepInEllipsoid} <= kinds or seed > 0
    margin = float(rng.uniform(0.0, 0.5))
    backup = BackupCircles(model, margin=margin)
    batch = backup.clearance(xs, scene)
    for x, together in zip(xs, batch):
        exact = exact_ring_clearances(model, x, scene, margin)
        np.testing.assert_allclose(backup.clearance(x, scene), exact, rtol=0, atol=TOL)
        np.testing.assert_allclose(backup.clearance(x, scene), exact, rtol=0, atol=TOL)  # memo
        np.testing.assert_allclose(together, exact, rtol=0, atol=TOL)


def test_single_barrier_scenes_are_exact_too():
    """Each barrier alone, at states around it, so no other barrier hides an ellipse term."""
    model = CARS[0]
    rng = np.random.default_rng(11)
    scene, xs = mixed_scene(rng, car_scene, car_states)
    backup = BackupCircles(model, margin=0.1)
    for b in scene:
        for x in xs[:15]:
            exact = exact_ring_clearances(model, x, [b], 0.1)
            np.testing.assert_allclose(backup.clearance(x, [b]), exact, rtol=0, atol=TOL)


def quick_bound(barrier, O: np.ndarray, R: float, m: float) -> float:
    """The cheap lower bound on an ellipse's ring clearance (the circumscribed disc of a
    keep-out ellipse; ``(1 - rho)`` times a semi-axis for the depth inside a keep-in one)."""
    center, axes, angle = shape(barrier)
    if not barrier.keep_in:
        return abs(np.linalg.norm(O - center) - R) - (max(axes) + m)
    c, s = math.cos(angle), math.sin(angle)
    rel = O - center
    rho = math.hypot((c * rel[0] + s * rel[1]) / axes[0], (-s * rel[0] + c * rel[1]) / axes[1])
    return (1.0 - rho) * (min(axes) if rho < 1.0 else max(axes)) - R - m


def test_the_quick_bounds_are_exercised():
    """In the scenes above, many single-state calls can skip the exact ellipse solve (every
    ellipse's quick bound at or above the other barriers' minimum) and many cannot: both paths
    are held to the exact answer by the tests above."""
    model = CARS[0]
    quick = solved = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        scene, xs = mixed_scene(rng, car_scene, car_states)
        ellipses = [b for b in scene if isinstance(b, (Ellipse, KeepInEllipse))]
        others = [b for b in scene if b not in ellipses]
        for x in xs:
            normal = np.array([-math.sin(x[2]), math.cos(x[2])])
            skip = True
            for kappa in model.curvature_range:
                O, R = x[:2] + normal / kappa, 1.0 / abs(kappa)
                known = min(ring_clearance(b, O, R, 0.2) for b in others)
                skip &= min(quick_bound(b, O, R, 0.2) for b in ellipses) >= known
            quick += skip
            solved += not skip
    assert quick > 20 and solved > 20


# ----------------------------------------------------------------------------- braking box


def box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(np.linalg.norm(p - np.clip(p, lo, hi)))


def segment_box_distance(a, b, lo, hi) -> float:
    """Least distance from the segment ``[a, b]`` to the box: the distance to a convex set is
    convex along the segment, so a bounded scalar minimiser finds it."""
    f = lambda t: box_distance(a + t * (b - a), lo, hi)  # noqa: E731
    res = minimize_scalar(f, bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-13})
    return min(res.fun, f(0.0), f(1.0))


def corner_depth(barrier, q: np.ndarray) -> float:
    """Depth of a corner inside a keep-in ellipse (its distance to the boundary); outside, the
    braking.md convention ``-|q - c| (1 - 1 / rho)``."""
    center, axes, angle = shape(barrier)
    if inside(center, axes, angle, q):
        return boundary_extremes(center, axes, angle, q)[0]
    c, s = math.cos(angle), math.sin(angle)
    rel = q - center
    rho = math.hypot((c * rel[0] + s * rel[1]) / axes[0], (-s * rel[0] + c * rel[1]) / axes[1])
    return -float(np.linalg.norm(rel)) * (1.0 - 1.0 / rho)


def box_clearance(barrier, lo: np.ndarray, hi: np.ndarray) -> float:
    """Clearance of the braking box from one barrier, before the margin (braking.md)."""
    if isinstance(barrier, Circle):
        return box_distance(barrier.center, lo, hi) - barrier.radius
    if isinstance(barrier, Capsule):
        return segment_box_distance(barrier.start, barrier.end, lo, hi) - barrier.radius
    if not barrier.keep_in:  # a keep-out ellipse by its circumscribed disc
        return box_distance(barrier.center, lo, hi) - float(np.max(barrier.semi_axes))
    corners = [np.array([cx, cy]) for cx in (lo[0], hi[0]) for cy in (lo[1], hi[1])]
    return min(corner_depth(barrier, q) for q in corners)


def exact_box_clearance(model, dt, x, scene, margin) -> float:
    p, v = x[:2], x[2:]
    extent = v * v / (2.0 * model.accel_max) + np.abs(v) * dt / 2.0
    far = p + np.sign(v) * extent
    lo, hi = np.minimum(p, far), np.maximum(p, far)
    return min(box_clearance(b, lo, hi) for b in scene) - margin


@pytest.mark.parametrize("seed", range(6))
def test_braking_clearance_is_the_exact_minimum(seed):
    rng = np.random.default_rng(100 + seed)
    model = DoubleIntegrator(float(rng.uniform(0.5, 4.0)))
    dt = float(rng.uniform(0.02, 0.2))
    scene, xs = mixed_scene(rng, point_scene, point_states)
    margin = float(rng.uniform(0.0, 0.5))
    backup = BrakingBackup(model, dt=dt, margin=margin)
    batch = backup.clearance(xs, scene)
    for x, together in zip(xs, batch):
        exact = exact_box_clearance(model, dt, x, scene, margin)
        np.testing.assert_allclose(backup.clearance(x, scene), [exact], rtol=0, atol=TOL)
        np.testing.assert_allclose(together, [exact], rtol=0, atol=TOL)

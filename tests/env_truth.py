"""Independent truth for the environment tests (sampled boundaries, ray marching, sampled
backup rings) and a stub certificate.

Nothing here calls the code it checks except where a docstring says so.
"""

from __future__ import annotations

import functools

import numpy as np
from oracles import ellipse_boundary
from scipy.optimize import minimize_scalar

from fmpc_shield.barriers import Capsule, Circle, Ellipse, rotation
from fmpc_shield.envs import distance_to_ellipse
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.quadrotor import Quadrotor

CAR = Ackermann()
QUADROTOR = Quadrotor()


def outline(barrier, n=400):
    """Boundary points of a planar barrier region."""
    if isinstance(barrier, Circle):
        return ellipse_boundary(barrier.center, np.full(2, barrier.radius), 0.0, n)
    if isinstance(barrier, Ellipse):
        return ellipse_boundary(barrier.center, barrier.semi_axes, barrier.angle, n)
    if isinstance(barrier, Capsule):
        seg = barrier.end - barrier.start
        k = np.linspace(0.0, 1.0, n // 4)[:, None]
        normal = np.array([-seg[1], seg[0]]) / max(np.linalg.norm(seg), 1e-12)
        sides = np.vstack(
            [
                barrier.start + k * seg + barrier.radius * normal,
                barrier.start + k * seg - barrier.radius * normal,
            ]
        )
        caps = np.vstack(
            [
                ellipse_boundary(barrier.start, np.full(2, barrier.radius), 0.0, n // 2),
                ellipse_boundary(barrier.end, np.full(2, barrier.radius), 0.0, n // 2),
            ]
        )
        pts = np.vstack([sides, caps])
        return pts[barrier.h(pts) >= -1e-6]  # keep the outer boundary only
    raise TypeError(barrier)


def true_distance_to_ellipse(point, center, semi_axes, angle):
    """Dense sampling of the boundary parameter, refined by a bounded 1-D minimisation."""
    R = rotation(angle)

    def dist(phi):
        q = np.asarray(center) + R @ (semi_axes * np.array([np.cos(phi), np.sin(phi)]))
        return float(np.linalg.norm(q - point))

    grid = np.linspace(0.0, 2.0 * np.pi, 4000, endpoint=False)
    pts = ellipse_boundary(center, semi_axes, angle, 4000)
    k = int(np.argmin(np.linalg.norm(pts - point, axis=1)))
    step = grid[1] - grid[0]
    res = minimize_scalar(
        dist,
        bounds=(grid[k] - step, grid[k] + step),
        method="bounded",
        options={"xatol": 1e-12},
    )
    return min(res.fun, dist(grid[k]))


def ring_clearance(x, barriers, radius=10.0, n=720):
    """Smallest signed clearance (m) of each backup ring, over samples of the ring.

    Distances from the samples: circles and capsules in closed form, ellipses (and the arena
    wall) with ``distance_to_ellipse``, itself checked against sampled boundaries in
    ``test_geometry``.
    """
    n_left = np.array([-np.sin(x[2]), np.cos(x[2])])
    phi = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    out = []
    for sign in (1.0, -1.0):
        centre = x[:2] + sign * radius * n_left
        ring = centre + radius * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        worst = np.inf
        for b in barriers:
            if isinstance(b, Circle):
                d = np.linalg.norm(ring - b.center, axis=1) - b.radius
            elif isinstance(b, Capsule):
                d = np.sqrt(b.h(ring) + b.radius**2) - b.radius
            else:  # Ellipse or KeepInEllipse: positive on the safe side
                d = distance_to_ellipse(ring, b.center, b.semi_axes, b.angle)
                d = np.where(b.h(ring) >= 0.0, d, -d)
            worst = min(worst, float(d.min()))
        out.append(worst)
    return np.array(out)


def _violated(barriers, pts):
    bad = np.zeros(len(pts), dtype=bool)
    for b in barriers:
        bad |= b.h(pts) < 0.0
    return bad


def march(origin, angle, barriers, max_range, step=2e-3, refine=False):
    """First distance along the ray at which a barrier is violated (brute force), capped at
    ``max_range``; ``refine`` bisects ``h`` between the last safe and the first unsafe sample
    (to 1e-12 m)."""
    direction = np.array([np.cos(angle), np.sin(angle)])
    t = np.arange(0.0, max_range + step, step)
    hit = np.flatnonzero(_violated(barriers, origin + t[:, None] * direction))
    if not len(hit):
        return max_range
    k = int(hit[0])
    if k == 0 or not refine:
        return min(float(t[k]), max_range)
    lo, hi = float(t[k - 1]), float(t[k])
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        if _violated(barriers, (origin + mid * direction)[None])[0]:
            hi = mid
        else:
            lo = mid
    return min(hi, max_range)


class CertifiesEverything:
    """A backup policy that certifies every option against anything, keeping ``margin``."""

    num_options = 2

    def __init__(self, margin: float) -> None:
        self.margin = margin

    def clearance(self, x, barriers):
        return np.full(2, np.inf)

    def certify(self, x, barriers):
        return np.ones(2, dtype=bool)

    def best_option(self, x, barriers):
        return 0

    def command(self, x, option, u_hint=None):
        return np.array([3.0, 0.1])

    def step_deviation(self, dt):
        return 0.0


def car_dense_path(x, u, dt, n=10_000):
    """``(times, positions)`` of the default car holding ``u`` from ``x``: ``n`` exact steps of
    ``dt / n`` (``Ackermann.step``, whose one step is the exact arc), and the start."""
    return _car_dense(np.asarray(x, float).tobytes(), np.asarray(u, float).tobytes(), dt, n)


@functools.lru_cache(maxsize=8)
def _car_dense(x_bytes, u_bytes, dt, n):
    x, u = np.frombuffer(x_bytes), np.frombuffer(u_bytes)
    points = [x[:2].copy()]
    for _ in range(n):
        x = CAR.step(x, u, dt / n)
        points.append(x[:2].copy())
    return np.linspace(0.0, dt, n + 1), np.array(points)


def quadrotor_dense_path(x, u, dt, n=1000):
    """``(times, states)`` of the default quadrotor holding the flat input of ``u`` at ``x``
    (its jerk, ``flat_input``) over ``dt``, in ``n`` steps of ``dt / n``, and the start."""
    return _quadrotor_dense(np.asarray(x, float).tobytes(), np.asarray(u, float).tobytes(), dt, n)


@functools.lru_cache(maxsize=8)
def _quadrotor_dense(x_bytes, u_bytes, dt, n):
    x, u = np.frombuffer(x_bytes), np.frombuffer(u_bytes)
    j = QUADROTOR.flat_input(x, u)
    states = [x]
    for _ in range(n):
        x = QUADROTOR.step(x, QUADROTOR.physical_input(QUADROTOR.to_flat(x), j), dt / n)
        states.append(x)
    return np.linspace(0.0, dt, n + 1), np.array(states)

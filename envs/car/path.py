"""The car's continuous path over one step, and whether it or its state violates a barrier.

``PathBarriers.violated`` judges the path (``info["cost"]``), ``least_h`` the state at the step's
end (``info["min_barrier"]``, ``info["sample_cost"]``).

**The path.** With the input ``u = (s_c, kappa)`` held for a step of ``dt`` (eq. 13), the heading
turns at ``d theta / d sigma = kappa`` per metre of arc length ``sigma``, whatever the speed
does, so the car drives exactly along the circular arc (a segment when ``kappa = 0``) of
curvature ``kappa`` tangent to its heading ``theta_0`` at ``p_0``:

    p(sigma) = p_0 + sigma sinc(kappa sigma / 2) (cos, sin)(theta_0 + kappa sigma / 2),

``sinc(y) = sin(y) / y`` (no branch at ``kappa = 0``), the form ``Ackermann.step`` uses. The
speed relaxes exponentially to ``s_ss = -(b_s / a_s) s_c``, so the arc length after ``tau``
seconds is ``sigma(tau) = s_ss tau + (s_0 - s_ss) expm1(a_s tau) / a_s`` and the speed is
monotone over the step: it is at most ``max(s_0, s(dt))`` (``StepArc``).

**The check** (``PathBarriers.violated``) flags a step whose path, at its time, enters a
barrier present during the step (moving ones where they are at each instant). Write the
*depth* of a point inside a barrier for its distance to the barrier's safe side.

* Keep-out circles, static: exact. The squared distance from a centre ``c`` to ``p(sigma)`` is
  smooth in ``sigma``; inside ``[0, L]`` it is stationary only where ``c`` lies on the normal
  of the arc, i.e. where the arc's turn ``kappa sigma`` equals ``phi* = atan2(kappa c_x, 1 -
  kappa c_y)`` modulo ``2 pi`` (``c`` in the car's frame at ``p_0``; the nearest point of the
  circle through the arc; the farthest one is never a minimum), ``sigma* = c_x`` when
  ``kappa = 0``. So the least distance over the arc is the least over ``sigma = 0, L`` and
  ``(phi* + 2 pi k) / kappa``, ``k = -1, 0, 1``, clipped into ``[0, L]`` (for
  ``|kappa| L < 2 pi`` at most one of them is inside; otherwise the whole circle is flown and
  one of them is its nearest point). Every candidate is a point of the path, so the minimum
  is exact up to rounding: the step is flagged iff the path enters the disc.
* Convex polygons, static, keep-out or keep-in (an arena): exact. The least of the
  polygon's ``h`` over the arc is found at a finite set of points of the arc that holds a
  minimiser (its ends, its nearest points to each vertex, where it runs parallel to an edge,
  where it crosses the tie line of two edges: ``fmpc_shield.envs.car.arc_polygon``); the step
  is flagged iff that least is negative: iff the path enters the polygon (leaves the keep-in).
* Other barriers, static (ellipses, the keep-in ellipse): samples along the arc, at most
  ``delta`` apart in arc length. Every point of the path is then within ``delta / 2`` of a
  sample (the chord is no longer than the arc). The depth is 1-Lipschitz in the point, so a
  point at depth ``d > delta / 2`` puts the sample next to it at depth ``> d - delta / 2 > 0``:
  inside (``h < 0``). Every flagged step has a path point with ``h < 0``.
* Moving barriers: the relative motion. The barrier at time ``t`` is its base translated by
  ``c(t) - c(0)`` (``MovingBarrier.at``), so the car is inside it iff ``r(t) = p(t) - (c(t) -
  c(0))`` is inside the base. ``|r'| <= v_car + v_barrier = V`` (the car's speed bound above,
  the barrier's ``max_speed``), so samples in time ``delta / V`` apart put every point of
  ``r`` within ``delta / 2`` of a sample, and the argument above applies to ``r`` and the base.

With ``delta = RESOLUTION = 2 mm``: **every step whose path goes deeper than 1 mm into a
barrier is flagged, every flagged step did enter one (h < 0 at a point of its path), and a
static disc or convex polygon is judged exactly.**

**Cheap when nothing is near.** The arc is cut into chunks of at most ``CHUNK`` m; every
point of a chunk of length ``l`` lies within ``l / 2`` of its middle ``m``. A keep-out region
within its bounding disc ``(c, R_b)`` is out of reach when ``|m - c| - R_b > l / 2``, a moving
one when a disc holding the capsule it sweeps over all time (``MovingBarrier.envelope``) is;
the keep-in ellipse
when the depth of ``m`` inside it is more than ``l / 2``, with the lower bound
``(1 - rho) a_minor`` on that depth (``rho = sqrt((m - c)^T E (m - c)) < 1``: the disc of
radius ``(1 - rho) a_minor`` about ``m`` lies in ``rho K + (1 - rho) K = K``). Only chunks within
reach are sampled (circles: solved exactly); for a moving barrier within reach, the relative
path ``r`` is cut into chunks in time the same way (``|r(t) - r(t_m)| <= V |t - t_m|``). These
reach tests are compiled (``_reach_tests``); they only choose what to sample and hold with the
slack ``_SLACK`` far above their rounding, so no verdict depends on how they round.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.barriers import (
    Barrier,
    Circle,
    ConvexPolygon,
    KeepInEllipse,
    KeepInPolygon,
    MovingBarrier,
    QuadraticKeepOut,
)
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.envs.car.arc_polygon import arc_keep_in_clearance, arc_polygon_clearance
from fmpc_shield.envs.car.state_check import least_h
from fmpc_shield.envs.path import FiledBarriers
from fmpc_shield.models.ackermann import Ackermann

__all__ = ["CHUNK", "RESOLUTION", "PathBarriers", "StepArc", "least_h"]  # least_h: re-exported

Array = NDArray[np.float64]

#: Sample spacing ``delta`` (m): a path deeper than ``delta / 2`` = 1 mm in a barrier is flagged.
RESOLUTION = 2e-3
#: Longest chunk (m) of the path tested against a bounding disc before sampling.
CHUNK = 1.0
#: Slack (m) on the out-of-reach test, far above its rounding (distances of at most km).
_SLACK = 1e-9


@dataclass(frozen=True)
class StepArc:
    """The path of one step: the arc from ``(p_0, theta_0)`` of curvature ``kappa`` (module doc).

    Attributes:
        start: ``p_0`` (m), shape ``(2,)``.
        heading: ``theta_0`` (rad).
        kappa: the held curvature command (1/m).
        speed: ``s_0`` (m/s).
        steady_speed: ``s_ss = -(b_s / a_s) s_c`` (m/s).
        a_s: the speed loop's pole (1/s), ``< 0``.
        dt: the step's duration (s).
        length: ``L``, the arc length driven in ``dt`` (m).
        max_speed: the largest speed over the step, ``max(s_0, s(dt))`` (m/s).
    """

    start: Array
    heading: float
    kappa: float
    speed: float
    steady_speed: float
    a_s: float
    dt: float
    length: float = field(init=False)
    max_speed: float = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "length", float(self.arc_length(np.array(self.dt))))
        end_speed = self.steady_speed + (self.speed - self.steady_speed) * math.exp(
            self.a_s * self.dt
        )
        object.__setattr__(self, "max_speed", max(self.speed, end_speed))

    @cached_property
    def row(self) -> Array:
        """``(p_0x, p_0y, theta_0, kappa, L)``: what the compiled polygon checks read."""
        return np.array([self.start[0], self.start[1], self.heading, self.kappa, self.length])

    @classmethod
    def of(cls, model: Ackermann, x: Array, u: Array, dt: float) -> StepArc:
        """The arc driven from state ``x`` with input ``u`` held for ``dt`` (trusted)."""
        steady = -model.b_s / model.a_s * float(u[0])
        return cls(x[:2].copy(), float(x[2]), float(u[1]), float(x[3]), steady, model.a_s, dt)

    def arc_length(self, tau: Array) -> Array:
        """Arc length (m) after ``tau`` seconds (broadcast), ``0 <= tau <= dt``."""
        s_ss = self.steady_speed
        return s_ss * tau + (self.speed - s_ss) * (np.expm1(self.a_s * tau) / self.a_s)

    def points(self, sigma: Array) -> Array:
        """Positions ``(..., 2)`` after arc lengths ``sigma`` (m)."""
        half = 0.5 * self.kappa * np.asarray(sigma, float)
        sinc = np.divide(np.sin(half), half, out=np.ones_like(half), where=half != 0.0)
        chord = sigma * sinc
        mid = self.heading + half
        out = np.empty((*half.shape, 2))
        out[..., 0] = self.start[0] + chord * np.cos(mid)
        out[..., 1] = self.start[1] + chord * np.sin(mid)
        return out

    def nearest_to(self, centers: Array) -> Array:
        """The least distance (m) from each of ``centers (k, 2)`` to the arc (exact)."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        rel = centers - self.start
        cx = rel[:, 0] * c + rel[:, 1] * s  # the centres in the car's frame at p_0
        cy = rel[:, 1] * c - rel[:, 0] * s
        k, L = self.kappa, self.length
        phi = np.arctan2(k * cx, 1.0 - k * cy)
        candidates = cx[:, None]  # the segment's nearest point: exact where k * cx is subnormal
        if k != 0.0:  # a tiny kappa overflows the k = +-1 candidates to +-inf: clipped to an end
            with np.errstate(over="ignore"):
                turns = (phi[:, None] + 2.0 * np.pi * np.array([-1.0, 0.0, 1.0])) / k
            candidates = np.concatenate([turns, candidates], 1)
        sigma = np.concatenate(
            [np.clip(candidates, 0.0, L), np.zeros((len(cx), 1)), np.full((len(cx), 1), L)], 1
        )
        return np.linalg.norm(self.points(sigma) - centers[:, None, :], axis=-1).min(axis=1)


@dataclass
class _Parts:
    """Static barriers by how the check treats them: keep-out ones (circles exactly, others
    sampled) with the centre and radius of a disc holding each, keep-in ones sampled."""

    keep_out: list[QuadraticKeepOut] = field(default_factory=list)
    centres: list[Array] = field(default_factory=list)
    reach: list[float] = field(default_factory=list)
    is_circle: list[bool] = field(default_factory=list)
    keep_in: list[tuple[KeepInEllipse, float]] = field(default_factory=list)  # with a_minor
    is_polygon: list[bool] = field(default_factory=list)  # per keep-out: judged exactly
    keep_in_polygons: list[KeepInPolygon] = field(default_factory=list)  # judged exactly


@barrier_capability("path check")
def _add_barrier(barrier: Barrier, parts: _Parts) -> None:
    """File ``barrier`` under the part of the check that handles it."""


def _keep_out(parts: _Parts, barrier: Barrier, reach: float, circle: bool, polygon: bool) -> None:
    """File a keep-out with the disc about its centre, of radius ``reach``, that holds it."""
    parts.keep_out.append(barrier)
    parts.centres.append(barrier.center)
    parts.reach.append(reach)
    parts.is_circle.append(circle)
    parts.is_polygon.append(polygon)


@_add_barrier.register(Circle)
def _(barrier: Circle, parts: _Parts) -> None:
    _keep_out(parts, barrier, barrier.radius, True, False)


@_add_barrier.register(QuadraticKeepOut)
def _(barrier: QuadraticKeepOut, parts: _Parts) -> None:
    _keep_out(parts, barrier, barrier.bounding_radius, False, False)


@_add_barrier.register(KeepInEllipse)
def _(barrier: KeepInEllipse, parts: _Parts) -> None:
    parts.keep_in.append((barrier, float(np.min(barrier.semi_axes))))


@_add_barrier.register(ConvexPolygon)
def _(barrier: ConvexPolygon, parts: _Parts) -> None:
    _keep_out(parts, barrier, barrier.bounding_radius, False, True)


@_add_barrier.register(KeepInPolygon)
def _(barrier: KeepInPolygon, parts: _Parts) -> None:
    parts.keep_in_polygons.append(barrier)


@kernel
def _reach_tests(
    start: Array,
    heading: float,
    kappa: float,
    length: float,
    n: int,
    reach: float,
    centres: Array,
    radii: Array,
    arena_centres: Array,
    arena_E: Array,
    arena_minor: Array,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]:
    """The reach tests of the arc's ``n`` chunks (module docstring) at their middles ``m``:
    ``near (n, k)``, the disc ``(c, R_b)`` within ``reach`` of the chunk (``|m - c| <= R_b +
    reach``), ``hit (k,)`` any chunk near, and ``shallow (n, a)``, the chunk within ``reach``
    of an arena's boundary by the depth bound (``rho >= 1 - reach / a_minor``)."""
    k, a = centres.shape[0], arena_centres.shape[0]
    near = np.zeros((n, k), dtype=np.bool_)
    hit = np.zeros(k, dtype=np.bool_)
    shallow = np.zeros((n, a), dtype=np.bool_)
    for i in range(n):
        sigma = (i + 0.5) * (length / n)
        half = 0.5 * kappa * sigma
        chord = sigma * (math.sin(half) / half if half != 0.0 else 1.0)
        mx = start[0] + chord * math.cos(heading + half)
        my = start[1] + chord * math.sin(heading + half)
        for j in range(k):
            dx, dy = mx - centres[j, 0], my - centres[j, 1]
            bound = radii[j] + reach
            if dx * dx + dy * dy <= bound * bound:
                near[i, j] = True
                hit[j] = True
        for j in range(a):
            dx, dy = mx - arena_centres[j, 0], my - arena_centres[j, 1]
            E = arena_E[j]
            rho2 = E[0, 0] * dx * dx + (E[0, 1] + E[1, 0]) * dx * dy + E[1, 1] * dy * dy
            floor = max(1.0 - reach / arena_minor[j], 0.0)
            shallow[i, j] = rho2 >= floor * floor
    return near, hit, shallow


def _chunk_samples(chunks: Array, n_chunks: int, span: float, delta: float) -> Array:
    """Sample parameters at most ``delta`` apart over the chunks ``chunks`` of ``[0, span]``
    (cut into ``n_chunks`` equal ones), their ends included."""
    width = span / n_chunks
    n = max(1, math.ceil(width / delta))
    return ((chunks[:, None] + np.arange(n + 1) / n) * width).ravel()


class PathBarriers(FiledBarriers):
    """One episode's barriers as the path check reads them (module docstring).

    Args:
        static: the barriers that do not move (arena, static obstacles): ``Circle``, any
            other ``QuadraticKeepOut``, ``ConvexPolygon``, ``KeepInEllipse``,
            ``KeepInPolygon``.
        moving: the ``MovingBarrier`` obstacles.

    ``add`` files a barrier that appeared. Raises ``UnsupportedBarrierError`` for another kind.
    """

    def __init__(self, static: Sequence[Barrier], moving: Sequence[MovingBarrier]) -> None:
        self._parts = _Parts()
        self._moving = tuple(moving)
        # a disc holding the region each sweeps over all time (MovingBarrier.envelope)
        self._sweep = [
            (0.5 * (m.start + m.end), 0.5 * float(np.linalg.norm(m.end - m.start)) + r)
            for m, r in ((m, m.base.bounding_radius) for m in self._moving)
        ]
        self._moving_speed = np.array([m.max_speed for m in self._moving])
        self._file_all(static)

    def _file(self, barrier: Barrier) -> None:
        _add_barrier(barrier, self._parts)

    def _stack(self) -> None:
        """Stack the discs of the reach test: the static keep-out barriers', then the moving
        ones' (``_is_circle`` and ``_reach`` cover the static ones)."""
        parts = self._parts
        self._centres = np.array(parts.centres).reshape(-1, 2)
        self._reach = np.array(parts.reach)
        self._is_circle = np.array(parts.is_circle, dtype=bool)
        self._is_polygon = np.array(parts.is_polygon, dtype=bool)
        centres = [*parts.centres, *(c for c, _ in self._sweep)]
        self._disc_centres = np.array(centres, float).reshape(-1, 2)
        self._disc_radii = np.array([*parts.reach, *(r for _, r in self._sweep)], float)
        arenas = parts.keep_in
        self._arena_centres = np.array([a.center for a, _ in arenas], float).reshape(-1, 2)
        self._arena_E = np.array([a.E for a, _ in arenas], float).reshape(-1, 2, 2)
        self._arena_minor = np.array([m for _, m in arenas], float)

    def violated(self, arc: StepArc, t0: float, delta: float = RESOLUTION) -> bool:
        """Whether the path ``arc``, started at time ``t0`` (s), enters a barrier (exactly for
        static circles; surely when deeper than ``delta / 2``; see the module docstring)."""
        L = arc.length
        n = max(1, math.ceil(L / CHUNK))
        reach = 0.5 * L / n + _SLACK
        near, hit, shallow = _reach_tests(
            arc.start, arc.heading, arc.kappa, L, n, reach, self._disc_centres,
            self._disc_radii, self._arena_centres, self._arena_E, self._arena_minor,
        )  # fmt: skip
        if hit.any() and self._keep_out_hit(arc, t0, near, hit, delta):
            return True
        row = arc.row
        for arena in self._parts.keep_in_polygons:
            if arc_keep_in_clearance(row, arena.vertices, arena.normals, arena.offsets) < 0.0:
                return True
        for j, (arena, _) in enumerate(self._parts.keep_in):
            chunks = np.flatnonzero(shallow[:, j])
            if len(chunks):
                sigma = _chunk_samples(chunks, n, L, delta)
                if np.any(arena.h(arc.points(sigma)) < 0.0):
                    return True
        return False

    def _keep_out_hit(
        self,
        arc: StepArc,
        t0: float,
        near: NDArray[np.bool_],
        hit: NDArray[np.bool_],
        delta: float,
    ) -> bool:
        """Whether the path enters a keep-out barrier whose disc ``hit`` marks (``near``: chunk
        by disc within reach): static circles and polygons exactly, other static barriers at
        the samples of their chunks, moving ones by their relative motion."""
        k = len(self._reach)
        circles = hit[:k] & self._is_circle
        if circles.any() and np.any(arc.nearest_to(self._centres[circles]) < self._reach[circles]):
            return True
        for j in np.flatnonzero(hit[:k] & ~self._is_circle):
            b = self._parts.keep_out[j]
            if self._is_polygon[j]:
                if arc_polygon_clearance(arc.row, b.vertices, b.normals, b.offsets) < 0.0:
                    return True
                continue
            sigma = _chunk_samples(np.flatnonzero(near[:, j]), len(near), arc.length, delta)
            if np.any(b.h(arc.points(sigma)) < 0.0):
                return True
        return any(self._moving_hit(arc, t0, j, delta) for j in np.flatnonzero(hit[k:]))

    def _moving_hit(self, arc: StepArc, t0: float, k: int, delta: float) -> bool:
        """Whether the relative path of the car and moving barrier ``k`` (whose region swept
        over all time is within reach) enters its base: chunks in time, then samples."""
        mover, dt = self._moving[k], arc.dt
        speed = arc.max_speed + float(self._moving_speed[k])
        n = max(1, math.ceil(speed * dt / CHUNK))
        tau = (np.arange(n) + 0.5) * (dt / n)
        gap = np.linalg.norm(self._relative(arc, mover, t0, tau) - mover.start, axis=-1)
        chunks = np.flatnonzero(gap - mover.base.bounding_radius <= 0.5 * speed * dt / n + _SLACK)
        if not len(chunks):
            return False
        tau = _chunk_samples(chunks, n, dt, delta / speed)
        return bool(np.any(mover.base.h(self._relative(arc, mover, t0, tau)) < 0.0))

    @staticmethod
    def _relative(arc: StepArc, mover: MovingBarrier, t0: float, tau: Array) -> Array:
        """``r = p(t) - (c(t) - c(0))`` at times ``t0 + tau``."""
        shift = mover.center_at(t0 + tau[:, None]) - mover.start
        return arc.points(arc.arc_length(tau)) - shift

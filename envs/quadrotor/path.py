"""The quadrotor's continuous path over a step, and whether it enters a barrier (``info["cost"]``).

**The path.** ``Quadrotor.step`` holds the jerk ``j = psi(x_0, u)`` of the applied input and
flies the flat chain ``p' = v, v' = a, a' = Proj_{V(z)}(j)`` (``docs/design/quadrotor.md``
section 4). Two facts bound the path from the step's start ``z_0 = (p_0, v_0, a_0)``:

* ``V(z)`` is a box in the body frame that holds 0, so the projection is non-expansive from
  0: ``|a'| <= |j|`` always, and ``|p'(t)| <= V = |v_0| + |a_0| t + |j| t^2 / 2``.
* ``V(z)`` holds the ball ``|q| <= min(c w_max, tau_max)`` (``|b_i . q| <= |q|``) and on the chain
  ``c(t) = |a_0 + g e3 + t j|``, the distance from 0 of a segment. If ``|j|`` is at most the
  least such radius over the step, ``j`` lies in ``V(z(t))`` all along the cubic
  ``p_0 + v_0 t + a_0 t^2 / 2 + j t^3 / 6``, which therefore solves the projected chain: it
  *is* the path (the field is Lipschitz where ``c > 0``: the solution is unique), exactly.

Otherwise (the inner loop may clip) the step is cut into ``n`` pieces of ``h = dt / n`` with
``|j| h^3 / 6 <= TUBE``; the flat state at each piece's start is the plant's own,
``Quadrotor.step(x_0, u, t_k)`` (the same held jerk, flown to ``t_k``), and on the piece the
path stays within ``TUBE`` of the quadratic ``p_k + v_k s + a_k s^2 / 2`` (Taylor's remainder
with ``|a'| <= |j|``), up to the plant's integration error (at most 3e-8 m measured,
quadrotor.md section 4).

**The check** (``QuadrotorPathBarriers.violated``) samples each piece's polynomial at times
``tau`` apart with ``V_k tau <= SPACING`` (``V_k`` bounds the polynomial's speed on its piece),
so every point of a polynomial lies within ``SPACING / 2`` of a sample, and every point of the
path within ``SPACING / 2 + TUBE = DEPTH`` of one. The depth inside a barrier (the distance to
its safe side) is 1-Lipschitz in the point, so a path point deeper than ``DEPTH`` puts a sample
inside (``h < 0``). Moving barriers: the relative path ``r(t) = p(t) - (c(t) - c(0))`` against
the base, sampled with the speed bound ``V_k + max_speed``, as the car's
``fmpc_shield.envs.car.path`` does.

With ``DEPTH = 1 mm``: **every step whose path goes deeper than 1 mm into a barrier is flagged;
every flagged step has a point of its path inside one (exactly when the step is unclipped,
else within** ``TUBE`` **= 1 um of its path).**

**Cheap when nothing is near.** The whole path lies within ``V dt`` of ``p_0``; a barrier whose
region keeps farther than that (a keep-out region's bounding ball, a moving one's swept
capsule, the depth of ``p_0`` inside the keep-in box) is not sampled. Barriers are filed per
kind by one ``barrier_capability``, ``_add_barrier``: any ``QuadraticKeepOut`` on ``z[:d]``
(spheres and ellipsoids; a planar one is a vertical cylinder), ``Box`` (rotated) and
``ConvexPolygon`` (on ``z[:2]``: a vertical prism), all keep-outs held in their bounding balls
about their centres for the reach test, and ``KeepInBox``. The sampling argument needs of a
barrier only that ``h < 0`` exactly inside it (the depth, not ``h``, is what is 1-Lipschitz):
``Box.h`` and ``ConvexPolygon.h`` are the signed distances themselves (inside, minus the
distance to the nearest face), so a box is judged as a sphere is; a moving box or polygon by
its base and the relative path, as above.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import (
    Barrier,
    Box,
    ConvexPolygon,
    KeepInBox,
    MovingBarrier,
    QuadraticKeepOut,
)
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.envs.geometry import point_segment_distance
from fmpc_shield.envs.path import FiledBarriers
from fmpc_shield.models.quadrotor import Quadrotor

__all__ = ["DEPTH", "SPACING", "TUBE", "FlightPath", "Pieces", "QuadrotorPathBarriers"]

Array = NDArray[np.float64]

#: The depth (m) below which a path may enter a barrier unflagged.
DEPTH = 1e-3
#: The largest distance (m) from a clipped step's sampled polynomials to its path.
TUBE = 1e-6
#: Sample spacing (m) along each polynomial: ``SPACING / 2 + TUBE = DEPTH``.
SPACING = 2.0 * (DEPTH - TUBE)
#: Slack (m) on the out-of-reach test, far above its rounding (distances of at most km).
_SLACK = 1e-9


class Pieces(NamedTuple):
    """A step's path as polynomial pieces: piece ``k`` covers ``[start[k], start[k] +
    length[k]]`` (s, from the step's start) with ``q(s) = p[k] + v[k] s + a[k] s^2 / 2 +
    jerk[k] s^3 / 6``; the path lies within ``tube`` (m) of it, and ``speed[k]`` bounds the
    speed of both on the piece."""

    start: Array
    length: Array
    p: Array
    v: Array
    a: Array
    jerk: Array
    speed: Array
    tube: float


@dataclass(frozen=True, eq=False)
class FlightPath:
    """The path flown from state ``x`` with input ``u`` held for ``dt`` (module docstring).

    Attributes:
        model: the quadrotor.
        x: the state at the step's start, away from the model's singularities (every state
            of the flight envelope is).
        u: the applied input.
        dt: the step's duration (s).
        z0: the flat state at the step's start.
        jerk: the held jerk ``j = psi(x, u)``.
        speed: ``V``, a bound on the speed over the step.
        exact: the jerk never clips (the ball test): the path is one cubic.
        reach: every point of the path lies within this (m) of ``x[:3]``: ``V dt``.
    """

    model: Quadrotor
    x: Array
    u: Array
    dt: float
    z0: Array = field(init=False, repr=False)
    jerk: Array = field(init=False, repr=False)
    speed: float = field(init=False)
    exact: bool = field(init=False)
    reach: float = field(init=False)

    def __post_init__(self) -> None:
        m, dt = self.model, self.dt
        z0, j = m.to_flat(self.x), m.flat_input(self.x, self.u)
        jj = float(j @ j)
        w0 = z0[6:9] + np.array([0.0, 0.0, m.gravity])
        t = min(max(-float(w0 @ j) / jj, 0.0), dt) if jj > 0.0 else 0.0
        c_low = float(np.linalg.norm(w0 + t * j))
        j_norm = math.sqrt(jj)
        speed = np.linalg.norm(z0[3:6]) + np.linalg.norm(z0[6:9]) * dt + j_norm * dt * dt / 2.0
        exact = j_norm <= min(c_low * m.body_rate_max, m.thrust_rate_max)
        for name, value in (("z0", z0), ("jerk", j), ("speed", float(speed)),
                            ("exact", bool(exact)), ("reach", float(speed * dt))):  # fmt: skip
            object.__setattr__(self, name, value)

    @classmethod
    def of(cls, model: Quadrotor, x: Array, u: Array, dt: float) -> FlightPath:
        """The path flown from ``x`` with ``u`` for ``dt`` (trusted arguments)."""
        return cls(model, x, u, dt)

    @cached_property
    def pieces(self) -> Pieces:
        """The path's pieces: the cubic when ``exact``, else ``n`` quadratics with ``|j| h^3 / 6
        <= TUBE`` from the plant's states ``Quadrotor.step(x, u, t_k)``."""
        z0, j, dt = self.z0, self.jerk, self.dt
        j_norm = float(np.linalg.norm(j))
        if self.exact:
            return Pieces(np.zeros(1), np.array([dt]), z0[None, :3], z0[None, 3:6],
                          z0[None, 6:9], j[None], np.array([self.speed]), 0.0)  # fmt: skip
        n = max(1, math.ceil(dt / (6.0 * TUBE / j_norm) ** (1.0 / 3.0)))
        h = dt / n
        starts = h * np.arange(n)
        m, x, u = self.model, self.x, self.u
        z = np.stack([z0, *(m.to_flat(m.step(x, u, t)) for t in starts[1:])])
        speeds = (np.linalg.norm(z[:, 3:6], axis=1) + np.linalg.norm(z[:, 6:9], axis=1) * h
                  + j_norm * h * h / 2.0)  # fmt: skip
        return Pieces(starts, np.full(n, h), z[:, :3], z[:, 3:6], z[:, 6:9], np.zeros((n, 3)),
                      speeds, j_norm * h**3 / 6.0)  # fmt: skip

    def samples(self, extra_speed: float = 0.0) -> tuple[Array, Array]:
        """``(times (m,), positions (m, 3))`` of the pieces' polynomials, at most ``SPACING /
        (speed[k] + extra_speed)`` apart in time on piece ``k``, each piece's ends included."""
        pc = self.pieces
        counts = np.maximum(1, np.ceil((pc.speed + extra_speed) * pc.length / SPACING))
        counts = counts.astype(np.int64)
        piece = np.repeat(np.arange(len(counts)), counts + 1)
        first = np.repeat(np.cumsum(counts + 1) - counts - 1, counts + 1)
        s = ((np.arange(piece.size) - first) / counts[piece] * pc.length[piece])[:, None]
        points = pc.p[piece] + s * (
            pc.v[piece] + s * (0.5 * pc.a[piece] + s * pc.jerk[piece] / 6.0)
        )
        return pc.start[piece] + s[:, 0], points


@dataclass
class _Parts:
    """Static barriers by how the check treats them: keep-outs (quadrics, boxes, polygons;
    each with a ``center``, a ``bounding_radius`` about it and ``h < 0`` exactly inside),
    keep-in boxes."""

    keep_out: list[QuadraticKeepOut | Box | ConvexPolygon] = field(default_factory=list)
    keep_in: list[KeepInBox] = field(default_factory=list)


@barrier_capability("3-D path check")
def _add_barrier(barrier: Barrier, parts: _Parts) -> None:
    """File ``barrier`` under the part of the check that handles it."""


@_add_barrier.register(QuadraticKeepOut)
@_add_barrier.register(Box)
@_add_barrier.register(ConvexPolygon)
def _(barrier: QuadraticKeepOut | Box | ConvexPolygon, parts: _Parts) -> None:
    parts.keep_out.append(barrier)


@_add_barrier.register(KeepInBox)
def _(barrier: KeepInBox, parts: _Parts) -> None:
    parts.keep_in.append(barrier)


class QuadrotorPathBarriers(FiledBarriers):
    """One episode's barriers as the path check reads them (module docstring).

    Args:
        static: the barriers that do not move: the arena (``KeepInBox``), any
            ``QuadraticKeepOut`` (spheres, ellipsoids), ``Box`` and ``ConvexPolygon``.
        moving: the ``MovingBarrier`` obstacles (any base, any dimension).

    ``add`` files a barrier that appeared. Raises ``UnsupportedBarrierError`` for another kind.
    """

    def __init__(self, static: Sequence[Barrier], moving: Sequence[MovingBarrier]) -> None:
        self._parts = _Parts()
        self._moving = tuple(moving)
        # the capsule of its bounding ball it sweeps (MovingBarrier.envelope of a ball), for the
        # reach test: it holds a polygon's swept polygon too
        self._sweeps = [(m.start, m.end, m.base.bounding_radius) for m in self._moving]
        self._file_all(static)

    def _file(self, barrier: Barrier) -> None:
        _add_barrier(barrier, self._parts)

    def _stack(self) -> None:
        """The balls of the reach test, by the dimension ``d`` of the keep-out barriers:
        ``{d: (indices, centres (k, d), radii (k,))}``."""
        groups: dict[int, list[int]] = {}
        for i, b in enumerate(self._parts.keep_out):
            groups.setdefault(b.center.shape[0], []).append(i)
        out = self._parts.keep_out
        self._balls = {
            d: (
                np.array(idx),
                np.stack([out[i].center for i in idx]),
                np.array([out[i].bounding_radius for i in idx]),
            )
            for d, idx in groups.items()
        }

    def violated(self, path: FlightPath, t0: float) -> bool:
        """Whether ``path``, flown from time ``t0`` (s), enters a barrier (surely when deeper
        than ``DEPTH``; see the module docstring)."""
        p0, reach = path.x[:3], path.reach + _SLACK
        near: list[Barrier] = []
        for d, (idx, centres, radii) in self._balls.items():
            gap = np.linalg.norm(centres - p0[:d], axis=1) - radii
            near += [self._parts.keep_out[i] for i in idx[gap <= reach]]
        near += [b for b in self._parts.keep_in if float(b.h(p0)) <= reach]
        if near:
            _, points = path.samples()
            if any(np.any(b.h(points) < 0.0) for b in near):
                return True
        return any(
            self._moving_hit(path, t0, m)
            for m, (a, b, r) in zip(self._moving, self._sweeps, strict=True)
            if float(point_segment_distance(p0[: a.shape[0]], a, b)) - r <= reach
        )

    @staticmethod
    def _moving_hit(path: FlightPath, t0: float, mover: MovingBarrier) -> bool:
        """Whether the relative path of the quadrotor and ``mover`` enters its base."""
        d = mover.start.shape[0]
        times, points = path.samples(mover.max_speed)
        rel = points[:, :d] - (mover.center_at(t0 + times[:, None]) - mover.start)
        return bool(np.any(mover.base.h(rel) < 0.0))

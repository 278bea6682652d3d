"""Barriers seen in time: the region a moving barrier can occupy during an interval.

A certificate that checks a committed trajectory step by step needs, for each step's time
interval, only the part of a moving barrier's path it can reach then; only the part flown
forever (a backup circle, hover) must clear everything it can ever sweep, its ``envelope()``.
Both kinds here slide a keep-out (``moving.MOVABLE``) along a segment ``[start, end]`` of
centres, so what they occupy during ``[t0, t1]`` (seconds from now) is the shape swept over the
centres of a parameter range ``[f_lo, f_hi] (0 <= f <= 1)``: a sub-capsule of the envelope for
a circle, ellipse, sphere, ellipsoid or box (its bounding radius), the Minkowski sum of the
polygon with the sub-segment for a ``ConvexPolygon`` (``sweep``).

* ``KnownMotion``: a ``MovingBarrier`` whose law is known, seen from time ``now``
  (``MovingBarrier.since(now)``): the range of ``(1 - cos(omega t + phase)) / 2`` over the
  interval, exactly.
* ``SpeedBoundedBarrier``: a barrier known only by where it is now, the segment it stays on
  and a bound on its speed: the centres within ``max_speed * t1`` of the current one (the tube
  grown from now), intersected with the segment.

A moving barrier known by neither cannot be certified for the infinite tail: a certificate
refuses a bare ``MovingBarrier`` (``barrier_tuple``), and these two are the ways to state its
motion. ``segment_range`` is the compiled form the certificates' kernels call with the rows of
``TimedBarrier.row()``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield._validate import finite_array, positive_float, real_float
from fmpc_shield.barriers.base import Barrier, QuadraticKeepOut
from fmpc_shield.barriers.boxes import Box
from fmpc_shield.barriers.moving import MOVABLE, MovingBarrier
from fmpc_shield.barriers.polygons import ConvexPolygon
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = ["KnownMotion", "SpeedBoundedBarrier", "TimedBarrier", "segment_range"]

Array = NDArray[np.float64]

#: ``TimedBarrier.row()`` kinds (the kernels' switch).
SHUTTLE, SPEED_BOUND = 0.0, 1.0
#: Relative widening of a range (rounding of the cosine's argument).
_WIDEN = 1e-12


@kernel
def segment_range(kind: float, p1: float, p2: float, t0: float, t1: float) -> tuple[float, float]:
    """``(f_lo, f_hi)``: the centre parameters a row of ``TimedBarrier.row()`` can reach during
    ``[t0, t1]`` (s from now, ``0 <= t0 <= t1``, ``t1 = inf`` for ever).

    Shuttle (``p1 = omega``, ``p2`` the phase now): ``f = (1 - cos(omega t + p2)) / 2``, whose
    range over the interval is that of the cosine at the ends, or 0 / 1 where the argument
    passes a multiple of ``2 pi`` / an odd multiple of ``pi``. Speed bound (``p1 = f_now``,
    ``p2`` the largest rate of ``f``): ``f_now +- p2 t1``, clipped to ``[0, 1]``.
    """
    if not t1 < math.inf:
        return 0.0, 1.0
    if kind == SPEED_BOUND:
        reach = p2 * t1 + _WIDEN
        return max(0.0, p1 - reach), min(1.0, p1 + reach)
    g0, g1 = p1 * t0 + p2, p1 * t1 + p2
    if g1 - g0 >= 2.0 * math.pi:
        return 0.0, 1.0
    c0, c1 = math.cos(g0), math.cos(g1)
    c_hi, c_lo = max(c0, c1), min(c0, c1)
    two_pi = 2.0 * math.pi
    if math.floor(g1 / two_pi) > math.floor(g0 / two_pi) or g0 % two_pi == 0.0:
        c_hi = 1.0  # a multiple of 2 pi inside: f = 0
    if math.floor((g1 - math.pi) / two_pi) > math.floor((g0 - math.pi) / two_pi):
        c_lo = -1.0  # an odd multiple of pi inside: f = 1
    f_lo, f_hi = 0.5 * (1.0 - c_hi), 0.5 * (1.0 - c_lo)
    return max(0.0, f_lo - _WIDEN), min(1.0, f_hi + _WIDEN)


class TimedBarrier(ABC):
    """A keep-out barrier sliding along the segment ``[start, end]`` of centres (module doc).

    Attributes:
        current: the barrier where it is now (what a filter's safe set is built from).
        start, end: the segment its centre stays on (m).
    """

    current: QuadraticKeepOut | ConvexPolygon | Box
    start: Array
    end: Array

    @abstractmethod
    def row(self) -> tuple[float, float, float]:
        """``(kind, p1, p2)`` of ``segment_range``."""

    @property
    def radius(self) -> float:
        """The radius of the capsules it sweeps: the bounding radius of its shape."""
        return self.current.bounding_radius

    def occupancy(self, t0: float, t1: float) -> Barrier:
        """A keep-out region holding every position it can occupy during ``[t0, t1]`` (s from
        now; ``t1 = inf`` gives the ``envelope()``): its shape's ``sweep``, a capsule or a
        convex polygon."""
        t0 = real_float(t0, "t0")
        t1 = float(t1)
        if not 0.0 <= t0 <= t1:
            raise InvalidArgumentError(f"occupancy needs 0 <= t0 <= t1, got t0={t0}, t1={t1}")
        f_lo, f_hi = segment_range(*self.row(), t0, t1)
        return self._swept(f_lo, f_hi)

    def envelope(self) -> Barrier:
        """The region it can ever occupy."""
        return self._swept(0.0, 1.0)

    def _swept(self, f_lo: float, f_hi: float) -> Barrier:
        seg = self.end - self.start
        here = self.current.center
        return self.current.sweep(self.start + f_lo * seg - here, self.start + f_hi * seg - here)


@dataclass(frozen=True, eq=False)
class KnownMotion(TimedBarrier):
    """A ``MovingBarrier`` seen from time ``now`` (s): its law is known, so what it occupies
    during an interval is exact (``MovingBarrier.since``).

    Attributes:
        moving: the barrier and its law.
        now: the time (s) that the intervals count from.
    """

    moving: MovingBarrier
    now: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.moving, MovingBarrier):
            raise ArgumentTypeError(
                f"KnownMotion: moving must be a MovingBarrier, got {type(self.moving).__name__}"
            )
        object.__setattr__(self, "now", real_float(self.now, "KnownMotion: now"))

    @property
    def current(self) -> QuadraticKeepOut | ConvexPolygon | Box:  # type: ignore[override]
        return self.moving.at(self.now)

    @property
    def start(self) -> Array:  # type: ignore[override]
        return self.moving.start

    @property
    def end(self) -> Array:  # type: ignore[override]
        return self.moving.end

    def row(self) -> tuple[float, float, float]:
        omega = 2.0 * math.pi / self.moving.period
        phase = (omega * self.now + self.moving.phase) % (2.0 * math.pi)
        return SHUTTLE, omega, phase


@dataclass(frozen=True, eq=False)
class SpeedBoundedBarrier(TimedBarrier):
    """A keep-out barrier known by where it is now, the segment its centre stays on and a bound
    on its speed: during ``[t0, t1]`` it is within ``max_speed * t1`` of where it is now.

    Attributes:
        current: the barrier now; its centre must lie on ``[start, end]`` (to 1e-9 m).
        start, end: the segment of centres (m), the shape of ``current.center``.
        max_speed: bound (m/s) on the speed of its centre, ``> 0``.
    """

    current: QuadraticKeepOut | ConvexPolygon | Box
    start: Array
    end: Array
    max_speed: float

    def __post_init__(self) -> None:
        if not isinstance(self.current, MOVABLE):
            raise ArgumentTypeError(
                "SpeedBoundedBarrier: current must be a Circle, Ellipse, ConvexPolygon, Sphere, "
                f"Ellipsoid or Box, got {type(self.current).__name__}"
            )
        shape = self.current.center.shape
        start = finite_array(self.start, "SpeedBoundedBarrier: start", shape=shape)
        end = finite_array(self.end, "SpeedBoundedBarrier: end", shape=shape)
        object.__setattr__(self, "start", start)
        object.__setattr__(self, "end", end)
        speed = positive_float(self.max_speed, "SpeedBoundedBarrier: max_speed")
        object.__setattr__(self, "max_speed", speed)
        seg = end - start
        length2 = float(seg @ seg)
        f = 0.0 if length2 == 0.0 else float((self.current.center - start) @ seg) / length2
        off = self.current.center - (start + min(max(f, 0.0), 1.0) * seg)
        if float(np.sqrt(off @ off)) > 1e-9:
            raise InvalidArgumentError(
                "SpeedBoundedBarrier: the current centre "
                f"{self.current.center.tolist()} must lie on the segment [start, end] "
                f"= [{start.tolist()}, {end.tolist()}] its centre stays on"
            )

    def row(self) -> tuple[float, float, float]:
        seg = self.end - self.start
        length = float(np.sqrt(seg @ seg))
        if length == 0.0:
            return SPEED_BOUND, 0.0, 0.0
        f_now = float((self.current.center - self.start) @ seg) / (length * length)
        return SPEED_BOUND, min(max(f_now, 0.0), 1.0), self.max_speed / length

"""``MovingBarrier``: a keep-out barrier that shuttles along a segment; its ``envelope()`` is
the region it can ever occupy, which the backup certificate clears.

Its base is any keep-out that can be translated (``MOVABLE``): a circle, ellipse, sphere or
ellipsoid sweeps the capsule of its bounding circle (ball); a ``ConvexPolygon`` sweeps its
Minkowski sum with the segment, itself a convex polygon; a 3-D ``Box`` the capsule of its
bounding ball (each base's ``sweep``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._validate import finite_array, positive_float, real_float
from fmpc_shield.barriers.base import Barrier, QuadraticKeepOut
from fmpc_shield.barriers.boxes import Box
from fmpc_shield.barriers.polygons import ConvexPolygon
from fmpc_shield.errors import ArgumentTypeError

__all__ = ["MOVABLE", "MovingBarrier"]

Array = NDArray[np.float64]

#: The keep-out kinds a ``MovingBarrier`` (and a barrier in time) can move: each has a
#: ``center``, ``translated``, ``bounding_radius`` and ``sweep``.
MOVABLE: tuple[type[Barrier], ...] = (QuadraticKeepOut, ConvexPolygon, Box)


@dataclass(frozen=True, eq=False)
class MovingBarrier:
    """A keep-out barrier (planar or 3-D) that moves back and forth along a segment.

    The centre follows ``start + (end - start) * (1 - cos(2 pi t / period + phase)) / 2``: a
    smooth shuttle whose region over all time is ``envelope()``.

    Attributes:
        base: the barrier placed with its centre at ``start``.
        end: the far end of the centre's segment (m), the shape of ``base.center``.
        period: time (s) of one full back-and-forth cycle, ``> 0``.
        phase: phase offset (rad).
    """

    base: QuadraticKeepOut | ConvexPolygon | Box
    end: Array
    period: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.base, MOVABLE):
            raise ArgumentTypeError(
                "MovingBarrier: base must be a Circle, Ellipse, ConvexPolygon, Sphere, Ellipsoid "
                f"or Box, got {type(self.base).__name__}"
            )
        shape = self.base.center.shape
        object.__setattr__(self, "end", finite_array(self.end, "MovingBarrier: end", shape=shape))
        object.__setattr__(self, "period", positive_float(self.period, "MovingBarrier: period"))
        object.__setattr__(self, "phase", real_float(self.phase, "MovingBarrier: phase"))

    @property
    def start(self) -> Array:
        return self.base.center

    def center_at(self, t: float) -> Array:
        frac = 0.5 * (1.0 - np.cos(2.0 * np.pi * t / self.period + self.phase))
        return self.start + frac * (self.end - self.start)

    def at(self, t: float) -> QuadraticKeepOut | ConvexPolygon | Box:
        """The static barrier occupied at time ``t`` (s)."""
        return self.base.translated(self.center_at(t) - self.start)

    @property
    def max_speed(self) -> float:
        """Largest speed (m/s) of the centre."""
        return float(np.pi * np.linalg.norm(self.end - self.start) / self.period)

    def envelope(self) -> Barrier:
        """A keep-out region containing every position the barrier can occupy (its base's
        ``sweep`` along the segment: a capsule, or a convex polygon for a polygon)."""
        return self.base.sweep(np.zeros_like(self.start), self.end - self.start)

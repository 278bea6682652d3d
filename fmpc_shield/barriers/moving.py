"""``MovingBarrier``: a keep-out barrier that shuttles along a segment; its ``envelope()`` is
the region it can ever occupy, which the backup certificate clears.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._validate import finite_array, positive_float, real_float
from fmpc_shield.barriers.base import Capsule, QuadraticKeepOut
from fmpc_shield.errors import ArgumentTypeError

__all__ = ["MovingBarrier"]

Array = NDArray[np.float64]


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

    base: QuadraticKeepOut
    end: Array
    period: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.base, QuadraticKeepOut):
            raise ArgumentTypeError(
                "MovingBarrier: base must be a Circle or Ellipse (or any QuadraticKeepOut: a "
                f"Sphere, an Ellipsoid), got {type(self.base).__name__}"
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

    def at(self, t: float) -> QuadraticKeepOut:
        """The static barrier occupied at time ``t`` (s)."""
        return self.base.translated(self.center_at(t) - self.start)

    @property
    def max_speed(self) -> float:
        """Largest speed (m/s) of the centre."""
        return float(np.pi * np.linalg.norm(self.end - self.start) / self.period)

    def envelope(self) -> Capsule:
        """A keep-out capsule containing every position the barrier can occupy."""
        return Capsule(self.start, self.end, self.base.bounding_radius)

"""The safety-filter protocol: what the shield needs from a filter (FMPC-CBF, ECBF, ...).

``filter(x, u_nominal, barriers)`` validates its arguments (errors name ``x``, ``u_nominal``,
``barriers``; the barriers by ``fmpc_shield.barriers.checks.barrier_tuple``) and calls
``filter_unchecked``, which trusts them: float64 arrays of the
model's shapes and a tuple of ``Barrier``. ``reset()`` forgets per-episode state. Both
filtering calls return a ``FilterResult``. The shield calls only ``filter_unchecked`` and
``reset``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield.barriers import Barrier
from fmpc_shield.filters.result import FilterResult
from fmpc_shield.models.flat import FlatSystem

__all__ = ["SafetyFilter"]

Array = NDArray[np.float64]


@runtime_checkable
class SafetyFilter(Protocol):
    """A filter of nominal inputs for one flat plant.

    Attributes:
        model: the plant.
    """

    model: FlatSystem

    def filter(
        self, x: ArrayLike, u_nominal: ArrayLike, barriers: Iterable[Barrier]
    ) -> FilterResult:
        """Validate the arguments, then ``filter_unchecked``."""
        ...

    def filter_unchecked(
        self, x: Array, u_nominal: Array, barriers: tuple[Barrier, ...]
    ) -> FilterResult:
        """The input to apply at physical state ``x`` instead of ``u_nominal``."""
        ...

    def reset(self) -> None:
        """Forget per-episode state (start of an episode)."""
        ...

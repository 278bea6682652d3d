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
from time import perf_counter
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array
from fmpc_shield.barriers import Barrier
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.filters.result import FilterResult
from fmpc_shield.models.flat import FlatSystem

__all__ = ["CheckedEntry", "SafetyFilter"]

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


class CheckedEntry:
    """``filter`` and ``filter_unchecked`` of a filter whose step is ``_filter(x, u_nominal,
    barriers, start)`` (``start``: ``perf_counter()`` at the call, for ``total_ms``): the
    arguments validated once at the public entry, trusted by the unchecked one."""

    model: FlatSystem

    def filter(
        self, x: ArrayLike, u_nominal: ArrayLike, barriers: Iterable[Barrier]
    ) -> FilterResult:
        """Validate the arguments, then ``filter_unchecked``."""
        start = perf_counter()
        x = finite_array(x, "x", shape=(self.model.state_dim,))
        u_nominal = finite_array(u_nominal, "u_nominal", shape=(self.model.input_dim,))
        return self._filter(x, u_nominal, barrier_tuple(barriers), start)

    def filter_unchecked(
        self, x: Array, u_nominal: Array, barriers: tuple[Barrier, ...]
    ) -> FilterResult:
        """``filter`` with trusted arguments (float arrays of the model's shapes, a tuple)."""
        return self._filter(x, u_nominal, barriers, perf_counter())

    def _filter(
        self, x: Array, u_nominal: Array, barriers: tuple[Barrier, ...], start: float
    ) -> FilterResult:
        raise NotImplementedError

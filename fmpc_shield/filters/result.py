"""What a safety filter returns each step, and where an FMPC filter's step spent its time."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from time import perf_counter
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.qp.backends.boundary import FAULT_PREFIX

if TYPE_CHECKING:
    from fmpc_shield.safe_set.approximation import Polytope

__all__ = ["FilterResult", "FilterStatus", "Laps", "StepTiming", "qp_solved", "solver_fault"]


class FilterStatus(str, Enum):
    """Which input a filter applied.

    ``OPTIMAL``: the QP was solved and its first input applied. The others are backups, used
    when the QP could not be solved (infeasible, iteration limit, solver error, a backend's
    fault: ``FilterResult.solver_fault``):

    * ``BACKUP_PLAN_TAIL``: the next input of the last feasible plan (the last trajectory
      certified safe), mapped at the current state and clipped into the input box.
    * ``BACKUP_MANEUVER``: the tail ran out (or there was none): the model's backup maneuver
      (for the Ackermann car, the tightest turn toward its best backup circle).
    * ``UNSAFE_STATE``: the state already violates a barrier; the backup maneuver is applied.
    * ``INFEASIBLE_ZERO``: the ECBF baseline's paper behaviour, ``u = 0`` (outside the box on
      purpose, to show the failure).
    """

    OPTIMAL = "optimal"
    BACKUP_PLAN_TAIL = "backup_plan_tail"
    BACKUP_MANEUVER = "backup_maneuver"
    UNSAFE_STATE = "unsafe_state"
    INFEASIBLE_ZERO = "infeasible_zero"

    @property
    def is_backup(self) -> bool:
        return self is not FilterStatus.OPTIMAL


@dataclass(frozen=True)
class FilterResult:
    """One filter step.

    Attributes:
        u: applied physical input.
        v: applied flat input (``psi(x, u)``). A filter may give it as a callable of no
            arguments that computes it: it is called on the first read and its value kept (the
            FMPC filters do, so that psi is not evaluated on the hot path only for the record).
        u_nominal: the nominal physical input the filter was given.
        status: which input was applied (see ``FilterStatus``).
        solver_status: the QP solver's own outcome, ``"<outcome>"`` or ``"<outcome> (<solver>)"``
            when a fallback solver or a backend's own verdict answered: the outcome is
            ``"solved"``, ``"infeasible"``, ``"max_iter"``, ``"error: ..."``, ``"skipped"``
            when no QP was attempted, or ``"fault: <backend>: <what>"`` when the filters'
            boundary check rejected the backend's call (``solver_fault``).
        xi: the CBF slack ``xi`` at the optimum (nan when the QP was not solved).
        objective: the QP's optimal objective (nan when not solved).
        z_plan: predicted flat states ``z_0..z_N``, shape ``(N + 1, n)``, or None.
        v_plan: predicted flat inputs ``v_0..v_{N-1}``, shape ``(N, m)``, or None.
        polytope: the safe-set approximation used, or None.
        safe_set_ms: wall time of the safe-set approximation (ms).
        qp_ms: wall time of building and solving the QP (ms).
        total_ms: wall time of the whole filter call (ms).
    """

    u: NDArray[np.float64]
    v: NDArray[np.float64]
    u_nominal: NDArray[np.float64]
    status: FilterStatus
    solver_status: str
    xi: float = float("nan")
    objective: float = float("nan")
    z_plan: NDArray[np.float64] | None = None
    v_plan: NDArray[np.float64] | None = None
    polytope: Polytope | None = None
    safe_set_ms: float = 0.0
    qp_ms: float = 0.0
    total_ms: float = 0.0

    @property
    def feasible(self) -> bool:
        """True when the QP was solved and its input applied."""
        return self.status is FilterStatus.OPTIMAL

    @property
    def qp_solved(self) -> bool:
        """True when a QP was solved (its input may still have been overridden)."""
        return qp_solved(self.solver_status)

    @property
    def solver_fault(self) -> bool:
        """True when the backend faulted: it raised, or its "solved" answer was malformed or
        broke the QP's rows (``fmpc_shield.qp.backends.boundary``); the step was then handled
        as an unsolved QP."""
        return solver_fault(self.solver_status)


class _Deferred:
    """A dataclass field whose value may be given as a callable of no arguments, called on the
    first read and replaced by its value (a data descriptor set on the class after the
    dataclass is made, so that the field keeps its place, its annotation and no default)."""

    def __init__(self, name: str) -> None:
        self._key = f"_{name}"

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        value = obj.__dict__[self._key]
        if callable(value):
            value = obj.__dict__[self._key] = value()
        return value

    def __set__(self, obj: Any, value: NDArray[np.float64] | Callable[[], Any]) -> None:
        obj.__dict__[self._key] = value  # the dataclass's __init__ (it is frozen otherwise)


FilterResult.v = _Deferred("v")  # type: ignore[assignment]


def qp_solved(solver_status: str) -> bool:
    """Whether a ``FilterResult.solver_status`` says a QP was solved (by any solver)."""
    return solver_status.partition(" ")[0] == "solved"


def solver_fault(solver_status: str) -> bool:
    """Whether a ``FilterResult.solver_status`` records a backend's fault (``FAULT_PREFIX``)."""
    return solver_status.startswith(FAULT_PREFIX)


class Laps:
    """Wall time (ms) of consecutive stages: ``lap()`` since the last lap (or creation)."""

    def __init__(self) -> None:
        self._last = perf_counter()

    def lap(self) -> float:
        last, self._last = self._last, perf_counter()
        return 1e3 * (self._last - last)


@dataclass(frozen=True)
class StepTiming:
    """Where one FMPC filter call spent its time (ms, measured by the filter's step around
    each stage), and the QP's size.

    Attributes:
        safe_set_ms: the input set, the pruning distance and ``approximate_safe_set``.
        prune_ms: the exact row pruning (``RowPruner.prune``).
        build_ms: the step's QP data (the objective's linear terms, ``MPCProblem``).
        solve_ms: the backend: writing its QP form's numbers, solving, checking the answer.
        map_ms: mapping ``v_0`` back to ``u`` (``psi^-1``, clip).
        rows: CBF rows in the QP; rows_safe_set: rows of the safe-set polytope before the
            exact pruning.
        iterations: solver iterations (-1 when unknown, e.g. through qpsolvers).
        setup: True when a persistent solver was set up (not updated) this call.
        row_starts: the first step from which each CBF row can bind (``CBFRows.starts``; the
            reduced form drops the earlier steps, the row form imposes them all).
    """

    safe_set_ms: float = 0.0
    prune_ms: float = 0.0
    build_ms: float = 0.0
    solve_ms: float = 0.0
    map_ms: float = 0.0
    rows: int = 0
    rows_safe_set: int = 0
    iterations: int = -1
    setup: bool = False
    row_starts: tuple[int, ...] = ()

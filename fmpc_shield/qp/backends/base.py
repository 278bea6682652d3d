"""What every QP backend provides: ``QPBackend``, its answers ``QPOutcome``, ``StandardQP``.

A backend solves the FMPC filters' QPs (``solve_mpc``, one ``MPCProblem`` a step, in a form of
its own choosing) and small general QPs (``solve_qp``, the ECBF baseline's). It never raises
on a failed solve: an infeasible QP, an iteration limit, a solver error or an answer that is
not finite or violates its constraints is an outcome with a status, and no solution. The
filters hold every backend to that at their boundary (``fmpc_shield.qp.backends.boundary``).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield.errors import SolverError
from fmpc_shield.qp.problem import MPCPlan, MPCProblem

__all__ = [
    "FEASIBILITY_TOL",
    "QPBackend",
    "QPOutcome",
    "StandardQP",
    "check_answer",
    "finite_answer",
    "verdict",
]

Array = NDArray[np.float64]

#: A QP answer is accepted when no constraint is violated by more than this, relative to
#: ``1 + max |right-hand side|``.
FEASIBILITY_TOL = 1e-6


@dataclass(frozen=True)
class QPOutcome:
    """One solve.

    Attributes:
        status: ``"solved"``, ``"infeasible"``, ``"max_iter"`` or ``"error: ..."`` (and
            ``"fault: ..."`` from the boundary check, below).
        x: the solution in the solved form's variables (None unless solved).
        plan: the solution unpacked into the horizon (``solve_mpc`` only; None unless solved).
        objective: the QP's objective at ``x`` with its constant (nan unless solved).
        iterations: solver iterations (-1 when unknown).
        setup: True when a persistent solver was set up (not updated) for this solve.
        fault: what was wrong when the filters' boundary check rejected the backend's call
            (``fmpc_shield.qp.backends.boundary``: it raised, or its answer was malformed or
            broke the QP's rows; status ``"fault: ..."``), else None. A backend sets none.
    """

    status: str
    x: Array | None = None
    plan: MPCPlan | None = None
    objective: float = float("nan")
    iterations: int = -1
    setup: bool = False
    fault: SolverError | None = None

    @property
    def solved(self) -> bool:
        return self.x is not None


class CheckableQP(Protocol):
    """What ``check_answer`` reads from a QP (the QP forms and ``StandardQP``)."""

    @property
    def num_variables(self) -> int: ...

    def max_violation(self, x: ArrayLike) -> float: ...

    def scale(self) -> float: ...


def finite_answer(qp: CheckableQP, x: object) -> Array | None:
    """``x`` as a float array when it is finite and of ``qp``'s size, else None."""
    if x is None or np.shape(x) != (qp.num_variables,):  # type: ignore[arg-type]
        return None
    x = np.asarray(x, float)
    if math.isfinite(x.dot(x)):  # finite entries (an overflow to inf is rechecked)
        return x
    return x if np.isfinite(x).all() else None


def verdict(violation: float, scale: float) -> str:
    """``"solved"`` when ``violation <= FEASIBILITY_TOL * scale``, else the error status."""
    if violation > FEASIBILITY_TOL * scale:
        return f"error: solution violates its constraints by {violation:.3g}"
    return "solved"


def check_answer(qp: CheckableQP, x: object) -> tuple[Array | None, str]:
    """``(x, "solved")`` if ``x`` is finite, of ``qp``'s size and feasible to
    ``FEASIBILITY_TOL`` (``verdict``); else ``(None, "error: ...")``."""
    checked = finite_answer(qp, x)
    if checked is None:
        return None, "error: non-finite solution"
    status = verdict(qp.max_violation(checked), qp.scale())
    return (checked if status == "solved" else None), status


@dataclass(frozen=True, eq=False)
class StandardQP:
    """A small dense QP: ``min 1/2 x^T P x + q^T x  s.t.  G x <= h,  lb <= x <= ub``.

    Attributes:
        P: ``(d, d)`` symmetric positive semi-definite; q: ``(d,)``.
        G: ``(r, d)``, ``r >= 0``; h: ``(r,)``.
        lb, ub: ``(d,)`` finite bounds, ``lb <= ub``.
    """

    P: Array
    q: Array
    G: Array
    h: Array
    lb: Array
    ub: Array

    @property
    def num_variables(self) -> int:
        return int(self.q.size)

    def objective(self, x: ArrayLike) -> float:
        x = np.asarray(x, float)
        return float(0.5 * x @ self.P @ x + self.q @ x)

    def max_violation(self, x: ArrayLike) -> float:
        x = np.asarray(x, float)
        rows = float(np.max(self.G @ x - self.h, initial=0.0))
        bounds = float(np.max(np.maximum(self.lb - x, x - self.ub), initial=0.0))
        return max(rows, bounds)

    def scale(self) -> float:
        return 1.0 + max(
            float(np.max(np.abs(self.h), initial=0.0)),
            float(np.max(np.abs(self.lb))),
            float(np.max(np.abs(self.ub))),
        )


class QPBackend(ABC):
    """A QP solver the filters solve through (registered by name in ``fmpc_shield.qp.backends``).

    Pickling drops native solver state (set up again on the next solve).

    Attributes:
        name: the name it is registered under.
        row_start_levels: how the filters' row pruner rounds each CBF row's first binding step
            (``fmpc_shield.qp.pruning.RowPruner.start_levels``): None keeps the exact steps (the
            fewest rows, for a backend that builds its form anew each call); a number rounds
            them down to that many levels over the horizon, so that the tuples of starts, and
            a persistent solver's structures keyed on them, recur.
    """

    name: ClassVar[str]
    row_start_levels: ClassVar[int | None] = None

    @abstractmethod
    def solve_mpc(self, problem: MPCProblem) -> QPOutcome:
        """Solve one step's FMPC QP (in this backend's own form); never raises on a failed
        solve."""

    @abstractmethod
    def solve_qp(self, qp: StandardQP) -> QPOutcome:
        """Solve a small general QP; never raises on a failed solve."""

    def reset(self) -> None:  # noqa: B027 (a backend without native state has nothing to drop)
        """Drop native solver state: the same solves afterwards give bit-identical results."""

"""What a safety filter returns each step."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from fmpc_shield.safe_set import Polytope

__all__ = ["FilterResult", "FilterStatus"]


class FilterStatus(str, Enum):
    """Which input a filter applied.

    ``OPTIMAL``: the QP was solved and its first input applied. The others are backups, used
    when the QP could not be solved (infeasible, iteration limit, solver error):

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
        v: applied flat input (``psi(x, u)``).
        u_nominal: the nominal physical input the filter was given.
        status: which input was applied (see ``FilterStatus``).
        solver_status: the QP solver's own outcome (``"solved"``, ``"infeasible"``,
            ``"max_iter"``, ``"error: ..."``, or ``"skipped"`` when no QP was solved).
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

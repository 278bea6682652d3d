"""The ``"daqp"`` backend: DAQP (a dual active-set solver) on the condensed FMPC QP.

The FMPC QP is solved in the condensed form (``fmpc_shield.qp.condensed``: the states
eliminated, the inputs in the box coordinates of ``V(z_t)``), ``2N + 1`` variables all with
simple bounds, and one dense row per kept CBF constraint. Each call is a cold ``daqp.solve``
with DAQP's default settings: its automatic proximal regularisation handles the slack, which
has no quadratic cost. Why DAQP is the default: on FMPC-CBF's QPs it is several times faster
than persistent PIQP, and exact to the active set where PIQP's interior-point stop leaves
``v_0`` loose with the paper's weights (the measurements: ``docs/design/solvers.md``,
"Measured").

What each DAQP exit does (``DAQPCounts`` counts them):

* optimal (exit 1), answer finite and feasible (``check_answer``): status ``"solved"``.
* infeasible (exit -1): TRUSTED, status ``"infeasible (daqp)"``, no second solve. The
  filter then flies the last plan's tail and the backup maneuver, and the shield's
  certificate keeps every applied input safe whatever the filter did. A false verdict costs a
  step on the tail, never safety; confirming every verdict with PIQP would cost PIQP's
  slowest solves on exactly the hard steps, to rescue no false verdict measured
  (``docs/design/solvers.md``, "The infeasible verdict is trusted").
* any other exit (cycling, iteration limit, ...), an answer that fails ``check_answer``, or
  an exception: the QP goes to PIQP (``fmpc_shield.qp.backends.piqp``, persistent on the reduced
  form), and the status is PIQP's with ``" (piqp)"`` appended, e.g. ``"solved (piqp)"``.
* an input set with no parallelepiped form (no box coordinates): PIQP as well.

**A working set** (``working_set``, on by default). The CBF and state constraints go to DAQP
as a working set (``fmpc_shield.qp.lazy_rows``, exact): first those that the last plan, shifted
by a step, has binding or violated, then, solve by solve, those the answer violates, until it
violates none (at most ``ROUNDS`` times, then all of them). An infeasible verdict on the way is
the QP's. Why: DAQP's time follows its rows, and few of many rows bind. Measured on the car's
1,500 recorded env steps (``scripts/bench_steps.py``'s workload, 3 interleaved replays): mean
step 0.85 -> 0.73 ms, p95 1.46 -> 1.14 ms, every status the same and every input within 1e-11
of the full form's (80% bit for bit); on the paper loop mean 0.79 -> 0.73 ms, inputs within
3e-13 (``docs/design/solvers.md``, "The working set"). ``working_set=False`` gives every row
at once.

A status without a suffix is DAQP's. Determinism: DAQP keeps no state between calls and the
backend only the last plan's states and slack (plain data, for the working set's first guess),
so a copied (pickled) backend continues bit for bit; ``reset()`` forgets that plan and drops the
PIQP fallback's native solvers. ``solve_qp`` (small general QPs) follows the same rules with
dense PIQP.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import daqp
import numpy as np

from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.qp.backends.base import (
    QPBackend,
    QPOutcome,
    StandardQP,
    check_answer,
    finite_answer,
    verdict,
)
from fmpc_shield.qp.backends.piqp import PIQPBackend
from fmpc_shield.qp.condensed import CondensedMPCQP
from fmpc_shield.qp.lazy_rows import GUESS_TOL
from fmpc_shield.qp.problem import MPCProblem, MPCStructure

__all__ = ["DAQP_SETTINGS", "PIQP_SUFFIX", "ROUNDS", "DAQPBackend", "DAQPCounts"]

#: The DAQP settings a caller may override (keyword arguments of ``daqp.solve``).
DAQP_SETTINGS = frozenset(
    {
        "primal_tol",
        "dual_tol",
        "zero_tol",
        "pivot_tol",
        "progress_tol",
        "cycle_tol",
        "iter_limit",
        "fval_bound",
        "eps_prox",
        "eta_prox",
        "rel_subopt",
        "abs_subopt",
        "sing_tol",
        "refactor_tol",
        "time_limit",
    }
)
_INTEGER_SETTINGS = frozenset({"cycle_tol", "iter_limit"})
_OPTIMAL, _INFEASIBLE = 1, -1
#: Appended to the status of a QP PIQP answered (a fallback, or no box coordinates).
PIQP_SUFFIX = " (piqp)"
#: Solves with a growing working set before every constraint is given.
ROUNDS = 8


@dataclass(frozen=True)
class DAQPCounts:
    """Who answered the QPs of a ``DAQPBackend`` since it was made (``reset`` keeps them).

    Attributes:
        solved: DAQP's optimum, accepted.
        infeasible: DAQP's infeasibility verdicts, trusted (status ``"infeasible (daqp)"``).
        fallback: QPs handed to PIQP after another DAQP exit or a rejected answer.
        no_box: QPs handed to PIQP because ``V(z_t)`` has no parallelepiped form.
    """

    solved: int = 0
    infeasible: int = 0
    fallback: int = 0
    no_box: int = 0

    @property
    def total(self) -> int:
        return self.solved + self.infeasible + self.fallback + self.no_box


def _check_settings(settings: Mapping[str, Any]) -> dict[str, float | int]:
    out: dict[str, float | int] = {}
    for key, value in settings.items():
        if key not in DAQP_SETTINGS:
            raise InvalidArgumentError(
                f"unknown DAQP setting {key!r}; valid settings: {sorted(DAQP_SETTINGS)}"
            )
        integer = key in _INTEGER_SETTINGS
        kinds = (int, np.integer) if integer else (int, float, np.integer, np.floating)
        if isinstance(value, bool) or not isinstance(value, kinds) or not np.isfinite(value):
            what = "an integer" if integer else "a finite real number"
            raise ArgumentTypeError(f"DAQP setting {key!r} must be {what}, got {value!r}")
        out[key] = int(value) if integer else float(value)
    return out


def _with(outcome: QPOutcome, objective: float, iterations: int) -> QPOutcome:
    """``dataclasses.replace(outcome, objective=..., iterations=...)``, without its field
    inspection (a step's hot path)."""
    return QPOutcome(outcome.status, outcome.x, outcome.plan, objective, iterations,
                     outcome.setup, outcome.fault)  # fmt: skip


class DAQPBackend(QPBackend):
    """DAQP on the condensed FMPC QP, PIQP behind it (see the module docstring).

    Args:
        piqp: settings of the PIQP fallback (``PIQPBackend``; default its defaults).
        working_set: give DAQP its constraints as a working set (module docstring; default
            True), or every row at once (False).
        **settings: DAQP settings (``DAQP_SETTINGS``) over DAQP's defaults.

    Raises:
        ValueError / TypeError: an unknown setting or an invalid value.

    Attributes:
        settings: the DAQP settings given.
        piqp: the ``PIQPBackend`` behind DAQP.
    """

    name: ClassVar[str] = "daqp"

    def __init__(
        self,
        piqp: Mapping[str, Any] | None = None,
        working_set: bool = True,
        **settings: Any,
    ) -> None:
        if piqp is not None and not isinstance(piqp, Mapping):
            raise ArgumentTypeError(
                f"piqp must be a mapping of PIQP settings or None, got {piqp!r}"
            )
        if not isinstance(working_set, bool):
            raise ArgumentTypeError(f"working_set must be True or False, got {working_set!r}")
        self.working_set = working_set
        self.settings = _check_settings(settings)
        self.piqp = PIQPBackend(**dict(piqp or {}))
        self._counts = dataclasses.asdict(DAQPCounts())
        self._structure: MPCStructure | None = None
        self._qp: CondensedMPCQP | None = None
        self._last: tuple[np.ndarray, float] | None = None  # the last plan's states and slack

    @property
    def counts(self) -> DAQPCounts:
        """Who answered the QPs so far (``DAQPCounts``)."""
        return DAQPCounts(**self._counts)

    def reset(self) -> None:
        """Forget the last plan; drop the PIQP fallback's native solvers (DAQP keeps none)."""
        self._last = None
        self.piqp.reset()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(_structure=None, _qp=None)  # rebuilt on the next solve
        return state

    def _form(self, problem: MPCProblem) -> CondensedMPCQP:
        if problem.structure is not self._structure or self._qp is None:
            self._structure, self._qp = problem.structure, CondensedMPCQP(problem.structure)
        return self._qp

    def _settle(
        self, qp: CondensedMPCQP | StandardQP, *data: Any, value: bool = True
    ) -> QPOutcome | None:
        """DAQP's outcome when DAQP settles the QP (a checked optimum, or a verdict of
        infeasibility), else None (PIQP takes it). ``data``: ``daqp.solve``'s arrays; without
        ``value`` the objective is left NaN."""
        try:
            raw, _, flag, info = daqp.solve(*data, **self.settings)
        except Exception:  # a solver failure is a failed solve: PIQP takes it
            return None
        iterations = int(info["iterations"])
        if flag == _INFEASIBLE:
            return QPOutcome("infeasible (daqp)", iterations=iterations)
        if flag != _OPTIMAL:
            return None
        if isinstance(qp, CondensedMPCQP):  # the plan checks the rows on its states: once
            x = finite_answer(qp, raw)
            if x is None:
                return None
            plan, violation = qp.read(x)
            if verdict(violation, qp.scale()) != "solved":
                return None
        else:
            x, _ = check_answer(qp, raw)
            plan = None
            if x is None:
                return None
        return QPOutcome("solved", x, plan, qp.objective(x) if value else math.nan, iterations)

    def _counted(self, outcome: QPOutcome | None, fallback: Any) -> QPOutcome:
        """``outcome`` counted, or PIQP's answer (``fallback()``) when DAQP did not settle."""
        if outcome is None:
            return self._by_piqp(fallback(), "fallback")
        self._counts["solved" if outcome.solved else "infeasible"] += 1
        return outcome

    def _by_working_set(self, qp: CondensedMPCQP, problem: MPCProblem) -> QPOutcome | None:
        """Solve with a working set (module docstring); the iterations of every solve summed."""
        pending, last = qp.pending, self._last
        if pending is None:
            return None
        N, n = problem.structure.horizon, problem.structure.flat_dim
        if last is not None and last[0].shape == (N + 1, n):  # the last plan, a step on
            z = last[0]
            ahead = np.concatenate([problem.z0[None], z[2:], (problem.structure.Fd @ z[-1])[None]])
            qp.add_rows(*pending.scan(ahead, last[1], -GUESS_TOL)[:2])
        outcome = self._settle(qp, qp.H, qp.f, qp.A, qp.upper, qp.lower, value=False)
        total = 0 if outcome is None else outcome.iterations
        for attempt in range(ROUNDS + 1):
            if outcome is None or outcome.plan is None:
                break
            plan = outcome.plan
            masks = pending.scan(plan.z, plan.xi)[:2] if attempt < ROUNDS else (None, None)
            if not qp.add_rows(*masks):
                break
            outcome = self._settle(qp, qp.H, qp.f, qp.A, qp.upper, qp.lower, value=False)
            total += 0 if outcome is None else outcome.iterations
        if outcome is None or outcome.plan is None:
            self._last = None
            return None if outcome is None else _with(outcome, outcome.objective, total)
        self._last = (outcome.plan.z, outcome.plan.xi)
        value = qp.objective(outcome.x)  # type: ignore[arg-type]
        return _with(outcome, value, total)

    def _by_piqp(self, outcome: QPOutcome, counter: str) -> QPOutcome:
        self._counts[counter] += 1
        return dataclasses.replace(outcome, status=outcome.status + PIQP_SUFFIX)

    def solve_mpc(self, problem: MPCProblem) -> QPOutcome:
        if problem.inputs.box is None:
            return self._by_piqp(self.piqp.solve_mpc(problem), "no_box")
        qp = self._form(problem)
        qp.update(problem, self.working_set)
        if self.working_set:
            outcome = self._by_working_set(qp, problem)
        else:
            outcome = self._settle(qp, qp.H, qp.f, qp.A, qp.upper, qp.lower)
        return self._counted(outcome, lambda: self.piqp.solve_mpc(problem))

    def solve_qp(self, qp: StandardQP) -> QPOutcome:
        upper = np.concatenate([qp.ub, qp.h])
        lower = np.concatenate([qp.lb, np.full(qp.h.size, -np.inf)])
        outcome = self._settle(qp, qp.P, qp.q, qp.G, upper, lower)
        return self._counted(outcome, lambda: self.piqp.solve_qp(qp))

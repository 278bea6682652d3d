"""The ``"qpsolvers"`` backend: any ``qpsolvers`` solver on the row form of the FMPC QP.

The reference path: the QP as written in eq. 11 / eq. 12 (``fmpc_shield.qp.sparse``, every CBF
row at every step) handed to ``qpsolvers.solve_problem``, which builds a new solver every call.
Any installed solver works (``solver=...``); the keyword settings go to that solver.
"""

from __future__ import annotations

import warnings
from typing import Any, ClassVar

import qpsolvers
from qpsolvers import Problem, solve_problem

from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.qp.backends.base import QPBackend, QPOutcome, StandardQP, check_answer
from fmpc_shield.qp.problem import MPCProblem, MPCStructure
from fmpc_shield.qp.sparse import SparseMPCQP

__all__ = ["PD_REGULARIZATION", "PD_SOLVERS", "QPSolversBackend"]

#: Solvers that need a positive-definite Hessian (ECOS through qpsolvers factors ``P``), and the
#: regularisation they get on the diagonal entries with no cost (``SparseMPCQP``).
PD_SOLVERS = frozenset({"ecos"})
PD_REGULARIZATION = 1e-9
#: Row-form QP objects (one per count of CBF, input and state rows) kept, least recently used
#: dropped first.
MAX_SHAPES = 64


def _solver_outcome(solution: Any) -> str:
    """``"infeasible"`` / ``"max_iter"`` / ``"error: ..."`` for a solution that was not found."""
    extras = getattr(solution, "extras", None) or {}
    raw: object = "not found"
    if isinstance(extras, dict):
        if "info" in extras and hasattr(extras["info"], "status"):
            raw = extras["info"].status  # piqp, osqp
        elif "status" in extras:
            raw = extras["status"]  # clarabel
        elif "infostring" in extras:
            raw = extras["infostring"]  # ecos
    text = getattr(raw, "name", None) or str(raw)
    low = text.lower()
    if "infeas" in low:
        return "infeasible"
    if "iter" in low:
        return "max_iter"
    return f"error: {text}"


class QPSolversBackend(QPBackend):
    """A ``qpsolvers`` solver on the row form (see the module docstring).

    Args:
        solver: a name in ``qpsolvers.available_solvers`` (default ``"piqp"``). ECOS gets a
            ``1e-9`` diagonal on the variables with no cost (it needs a positive-definite
            Hessian); OSQP at its default tolerance returns answers that can fail the
            feasibility check (``FEASIBILITY_TOL``) and then count as failed QPs: tighten its
            ``eps_abs`` / ``eps_rel``.
        **settings: keyword settings passed to that solver.
    """

    name: ClassVar[str] = "qpsolvers"

    def __init__(self, solver: str = "piqp", **settings: Any) -> None:
        if not isinstance(solver, str) or solver not in qpsolvers.available_solvers:
            raise InvalidArgumentError(
                f"solver must be one of the installed qpsolvers solvers "
                f"{sorted(qpsolvers.available_solvers)}, got {solver!r}"
            )
        self.solver = solver
        self.settings = dict(settings)
        self._regularization = PD_REGULARIZATION if solver in PD_SOLVERS else 0.0
        self._structure: MPCStructure | None = None
        self._forms: dict[tuple[int, int, int], SparseMPCQP] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(_structure=None, _forms={})
        return state

    def _form(self, problem: MPCProblem) -> SparseMPCQP:
        """The row-form QP of ``problem``'s size (built on first use)."""
        if problem.structure is not self._structure:  # another filter's QP: start afresh
            self._structure, self._forms = problem.structure, {}
        state = 0 if problem.state is None else problem.state.h.size
        key = (problem.rows.num_rows, problem.inputs.num_rows, state)
        qp = self._forms.pop(key, None)
        if qp is None:
            if len(self._forms) >= MAX_SHAPES:
                self._forms.pop(next(iter(self._forms)))
            qp = SparseMPCQP(problem.structure, *key[:2], self._regularization, state)
        self._forms[key] = qp  # (re)inserted last: the most recently used
        return qp

    def _solve(self, problem: Problem) -> tuple[Any, str]:
        """``(raw x or None, status)`` from ``qpsolvers.solve_problem``."""
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                solution = solve_problem(problem, solver=self.solver, **self.settings)
        except Exception as exc:  # any solver failure is a failed QP, never a crash
            return None, f"error: {type(exc).__name__}: {exc}"
        if not solution.found:
            return None, _solver_outcome(solution)
        return solution.x, "solved"

    def solve_mpc(self, problem: MPCProblem) -> QPOutcome:
        qp = self._form(problem)
        qp.update(problem)
        raw, status = self._solve(Problem(qp.P, qp.q, qp.G, qp.h, qp.A, qp.b))
        if raw is None:
            return QPOutcome(status)
        x, status = check_answer(qp, raw)
        if x is None:
            return QPOutcome(status)
        return QPOutcome(status, x, qp.unpack(x), qp.objective(x))

    def solve_qp(self, qp: StandardQP) -> QPOutcome:
        rows = qp.G.shape[0] > 0
        G, h = (qp.G, qp.h) if rows else (None, None)
        raw, status = self._solve(Problem(qp.P, qp.q, G, h, lb=qp.lb, ub=qp.ub))
        if raw is None:
            return QPOutcome(status)
        x, status = check_answer(qp, raw)
        if x is None:
            return QPOutcome(status)
        return QPOutcome(status, x, objective=qp.objective(x))

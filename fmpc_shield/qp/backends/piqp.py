"""The ``"piqp"`` backend: persistent PIQP on the reduced QP form, dense PIQP for small QPs.

The FMPC QP is solved in the reduced form (``fmpc_shield.qp.reduced``: the inputs eliminated
through the integrator chain). Each layout of that form (input rows, the CBF rows' first
steps) has its own QP object and ``piqp.SparseSolver``, set up on first use and afterwards
given the new numbers with ``update()``, which skips the symbolic analysis and, with
``preconditioner_reuse_on_update``, the Ruiz equilibration. Traps it guards against
(``docs/design/stack-notes.md``):

* ``update()`` needs the same dimensions and nonzero counts as the set-up; a mismatch only
  prints "nonzeros missmatch" and then gives a wrong answer. The forms never change their
  patterns; the counts are checked anyway and the solver set up again if one moved.
* ``update()`` with ``+-inf`` where the set-up had a finite bound breaks the solve. Every
  finite bound of a layout stays finite (one-sided and two-sided input rows are different
  layouts).

Determinism: a solve depends on the data the solver was set up with (the reused
preconditioner was computed then) and on the data of the solve, not on the solves between
(checked bit for bit). ``reset()`` drops the native solvers and their set-up data, so the same
QPs after a reset give bit-identical results. Native solvers cannot be pickled: a copy (pickle,
deepcopy) keeps the QP objects and each solver's set-up data instead, and its first solve of a
layout sets the solver up again from that data and updates it with the new numbers, so a copy
continues bit for bit as the original does.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import piqp

from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.qp.backends.base import QPBackend, QPOutcome, StandardQP, check_answer
from fmpc_shield.qp.problem import MPCProblem, MPCStructure
from fmpc_shield.qp.pruning import START_LEVELS
from fmpc_shield.qp.reduced import ReducedLayout, ReducedMPCQP

__all__ = ["DEFAULT_PIQP_SETTINGS", "PIQPBackend"]

#: Settings of the persistent solver unless overridden: a condensed KKT solver and tolerances
#: just tight enough for the filter, with a worst-case iteration cap (measured:
#: ``docs/design/stack-notes.md``).
DEFAULT_PIQP_SETTINGS: Mapping[str, Any] = {
    "kkt_solver": "sparse_ldlt_cond",
    "eps_abs": 1e-6,
    "eps_duality_gap_abs": 1e-7,
    "eps_duality_gap_rel": 1e-8,
    "max_iter": 50,
    "preconditioner_reuse_on_update": True,
}
#: Settings of the dense solver of ``solve_qp`` unless overridden (PIQP's tolerances).
DENSE_PIQP_SETTINGS: Mapping[str, Any] = {"max_iter": 100}
#: QP objects (with their solvers) kept per backend, least recently used dropped first.
MAX_LAYOUTS = 64

_STATUS = {
    "PIQP_SOLVED": "solved",
    "PIQP_MAX_ITER_REACHED": "max_iter",
    "PIQP_PRIMAL_INFEASIBLE": "infeasible",
    "PIQP_DUAL_INFEASIBLE": "infeasible",
}


def _check_settings(settings: Mapping[str, Any]) -> dict[str, Any]:
    """PIQP settings by attribute name, checked on a probe solver (``kkt_solver`` as its name)."""
    probe = piqp.SparseSolver().settings
    out: dict[str, Any] = {}
    for key, value in settings.items():
        if not isinstance(key, str) or key.startswith("_") or not hasattr(probe, key):
            valid = sorted(k for k in dir(probe) if not k.startswith("_"))
            raise InvalidArgumentError(f"unknown PIQP setting {key!r}; valid settings: {valid}")
        if key == "kkt_solver":  # kept as its name (plain data: the settings must pickle)
            value = getattr(value, "name", value)
            if not isinstance(value, str) or not isinstance(
                getattr(piqp.KKTSolver, value, None), piqp.KKTSolver
            ):
                names = sorted(k for k in dir(piqp.KKTSolver) if not k.startswith("_"))
                raise InvalidArgumentError(f"kkt_solver must be one of {names}, got {value!r}")
            out[key] = value
            continue
        try:
            setattr(probe, key, value)
        except (TypeError, ValueError) as exc:
            raise ArgumentTypeError(
                f"PIQP setting {key!r}: invalid value {value!r} ({exc})"
            ) from None
        out[key] = value
    return out


def _apply_settings(solver: Any, settings: Mapping[str, Any]) -> None:
    for key, value in settings.items():
        if key == "kkt_solver":
            value = getattr(piqp.KKTSolver, value)
        setattr(solver.settings, key, value)


def _status(status: Any) -> str:
    name = getattr(status, "name", str(status))
    return _STATUS.get(name, f"error: {name}")


class _Persistent:
    """A ``piqp.SparseSolver`` bound to one reduced QP object: set up once, then updated.

    Keeps the data it was set up with (``P`` and ``A`` are never written; the rest copied), so
    that a copy without the native solver can set it up again in exactly the same state.
    """

    def __init__(self, settings: Mapping[str, Any]) -> None:
        self.settings = settings
        self.native: Any = None
        self._nnz: tuple[int, int, int] = (-1, -1, -1)
        self._setup_data: tuple[Any, ...] | None = None

    def reset(self) -> None:
        self.native = None
        self._nnz = (-1, -1, -1)
        self._setup_data = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["native"] = None  # rebuilt from _setup_data on the next solve
        return state

    def _set_up(self, data: tuple[Any, ...]) -> Any:
        solver = piqp.SparseSolver()
        _apply_settings(solver, self.settings)
        solver.setup(*data)
        return solver

    def solve(self, qp: ReducedMPCQP) -> tuple[np.ndarray | None, str, int, bool]:
        """``(x or None, status, iterations, set up)``; exceptions from PIQP propagate."""
        nnz = (qp.P.nnz, qp.A.nnz, qp.G.nnz)
        setup = self._setup_data is None or nnz != self._nnz
        try:
            if setup:
                data = (qp.P, qp.q, qp.A, qp.b, qp.G, qp.h_l, qp.h_u, qp.x_l, qp.x_u)
                kept = tuple(d if d is qp.P or d is qp.A else d.copy() for d in data)
                solver = self._set_up(data)
                self.native, self._nnz, self._setup_data = solver, nnz, kept
            else:
                if self.native is None:  # a copy: the solver as the original set it up
                    self.native = self._set_up(self._setup_data)
                solver = self.native
                solver.update(  # P and A are never written after construction
                    c=qp.q, b=qp.b, G=qp.G, h_l=qp.h_l, h_u=qp.h_u, x_l=qp.x_l, x_u=qp.x_u
                )
            status = solver.solve()
        except BaseException:
            self.reset()  # never reuse a solver left half-updated
            raise
        iterations = int(solver.result.info.iter)
        outcome = _status(status)
        if outcome != "solved":
            return None, outcome, iterations, setup
        return np.array(solver.result.x, dtype=float), outcome, iterations, setup


class PIQPBackend(QPBackend):
    """PIQP: persistent on the reduced FMPC QP, dense on small QPs (see the module docstring).

    Args:
        **settings: PIQP settings (attribute names of ``piqp.SparseSolver().settings``), over
            ``DEFAULT_PIQP_SETTINGS`` for the FMPC QP and over ``DENSE_PIQP_SETTINGS`` for
            ``solve_qp`` (``kkt_solver`` names a sparse KKT solver: the FMPC QP only).

    Raises:
        ValueError / TypeError: an unknown setting or an invalid value.
    """

    name: ClassVar[str] = "piqp"
    #: Its persistent solvers are keyed on the tuple of row starts: few levels, few set-ups.
    row_start_levels: ClassVar[int | None] = START_LEVELS

    def __init__(self, **settings: Any) -> None:
        user = _check_settings(settings)
        self.settings: dict[str, Any] = {**_check_settings(DEFAULT_PIQP_SETTINGS), **user}
        self.dense_settings: dict[str, Any] = {
            **DENSE_PIQP_SETTINGS,
            **{k: v for k, v in user.items() if k != "kkt_solver"},
        }
        self._clear()

    def _clear(self) -> None:
        self._structure: MPCStructure | None = None
        self._bases: dict[int, ReducedMPCQP] = {}
        self._layouts: dict[ReducedLayout, tuple[ReducedMPCQP, _Persistent]] = {}

    def reset(self) -> None:
        """Drop the native solvers and their set-up data (the QP objects are kept: every
        number is rewritten)."""
        for _, native in self._layouts.values():
            native.reset()

    def _form(self, problem: MPCProblem) -> tuple[ReducedMPCQP, _Persistent]:
        """The QP object and solver of ``problem``'s layout (built on first use)."""
        if problem.structure is not self._structure:  # another filter's QP: start afresh
            self._clear()
            self._structure = problem.structure
        layout = ReducedMPCQP.layout(problem)
        entry = self._layouts.pop(layout, None)
        if entry is None:
            if len(self._layouts) >= MAX_LAYOUTS:
                self._layouts.pop(next(iter(self._layouts)))
            p = layout[1]
            base = self._bases.get(p)
            if base is None:  # the constant parts (P, A) are built once per input-row count
                base = self._bases[p] = ReducedMPCQP(problem.structure, p)
            entry = (base.with_rows(layout[2], layout[3]), _Persistent(self.settings))
        self._layouts[layout] = entry  # (re)inserted last: the most recently used
        return entry

    def solve_mpc(self, problem: MPCProblem) -> QPOutcome:
        qp, native = self._form(problem)
        qp.update(problem)
        try:
            x, status, iterations, setup = native.solve(qp)
        except Exception as exc:  # any solver failure is a failed QP, never a crash
            return QPOutcome(f"error: {type(exc).__name__}: {exc}", setup=True)
        if x is None:
            return QPOutcome(status, iterations=iterations, setup=setup)
        x, status = check_answer(qp, x)
        if x is None:
            return QPOutcome(status, iterations=iterations, setup=setup)
        return QPOutcome(status, x, qp.unpack(x), qp.objective(x), iterations, setup)

    def solve_qp(self, qp: StandardQP) -> QPOutcome:
        try:
            solver = piqp.DenseSolver()
            solver.settings.verbose = False
            _apply_settings(solver, self.dense_settings)
            P = np.asfortranarray(qp.P)
            if qp.G.shape[0] > 0:
                lower = np.full(qp.G.shape[0], -np.inf)
                G = np.asfortranarray(qp.G)
                solver.setup(P, qp.q, None, None, G, lower, qp.h, qp.lb, qp.ub)
            else:
                solver.setup(P, qp.q, None, None, None, None, None, qp.lb, qp.ub)
            status = _status(solver.solve())
        except Exception as exc:  # any solver failure is a failed QP, never a crash
            return QPOutcome(f"error: {type(exc).__name__}: {exc}")
        iterations = int(solver.result.info.iter)
        if status != "solved":
            return QPOutcome(status, iterations=iterations)
        x, status = check_answer(qp, np.array(solver.result.x, dtype=float))
        if x is None:
            return QPOutcome(status, iterations=iterations)
        return QPOutcome(status, x, objective=qp.objective(x), iterations=iterations)

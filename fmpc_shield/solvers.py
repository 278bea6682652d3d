"""Persistent QP backend: a PIQP solver set up once per QP structure and updated in place.

The filters' QPs (``fmpc_shield.qp``) keep a fixed sparsity pattern and change only their
numbers from step to step. ``PersistentPIQP`` sets a ``piqp.SparseSolver`` up on the first
solve of a QP object and afterwards passes the new numbers with ``update()``, which skips the
symbolic analysis (ordering, elimination tree) and, with ``preconditioner_reuse_on_update``,
the Ruiz equilibration. Traps it guards against (``docs/design/stack-notes.md``):

* ``update()`` needs the same dimensions and nonzero counts as the set-up; a mismatch only
  prints "nonzeros missmatch" and then gives a wrong answer. The QP builders never change
  their patterns; ``solve`` checks the counts anyway and sets the solver up again if one moved.
* ``update()`` with ``+-inf`` where the set-up had a finite bound breaks the solve. The QP
  builders keep every finite bound finite (padded rows get a finite bound).

Determinism: the result of ``solve`` depends on the data passed since the last set-up (the
reused preconditioner was computed then). ``reset()`` drops the native solver, so the same
sequence of QPs after a reset gives bit-identical results. The native solver cannot be
pickled: pickling drops it and the next ``solve`` sets it up again.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import piqp
import scipy.sparse as sp
from numpy.typing import NDArray

__all__ = ["DEFAULT_PIQP_SETTINGS", "PersistentPIQP", "QPSolution", "SolvableQP"]

Array = NDArray[np.float64]

#: Settings of the persistent solver unless overridden. Measured at the paper's size on the
#: states of a closed-loop run: ``sparse_ldlt_cond`` (PIQP's condensed sparse KKT solver) is
#: about 10% faster than the default ``sparse_ldlt``; ``eps_abs = 1e-6`` (PIQP's default is
#: 1e-8) and a duality-gap tolerance of 1e-7 absolute / 1e-8 relative (the default is 1e-8 /
#: 1e-9; the objective is of order ``eps xi_max = 1e4``) save about one of 11-12 iterations and
#: typically keep the optimum within 1e-9 relative and ``xi`` within 1e-6 of a tight solve; on
#: rare states with bounds active the iterate stops just inside them, up to about 5e-8 of the
#: objective's term scale and 1e-5 in ``xi`` away (seen in random scenes; ``tests/test_fast_path``
#: bounds it at 1e-7 and 1e-4). A gap tolerance of 1e-7 relative saved one more iteration but
#: moved ``xi`` by 1e-5 typically. The
#: preconditioner of the set-up is reused on every update; ``max_iter = 50`` caps the worst
#: case.
DEFAULT_PIQP_SETTINGS: Mapping[str, Any] = {
    "kkt_solver": "sparse_ldlt_cond",
    "eps_abs": 1e-6,
    "eps_duality_gap_abs": 1e-7,
    "eps_duality_gap_rel": 1e-8,
    "max_iter": 50,
    "preconditioner_reuse_on_update": True,
}

_STATUS = {
    "PIQP_SOLVED": "solved",
    "PIQP_MAX_ITER_REACHED": "max_iter",
    "PIQP_PRIMAL_INFEASIBLE": "infeasible",
    "PIQP_DUAL_INFEASIBLE": "infeasible",
}


class SolvableQP(Protocol):
    """What ``PersistentPIQP`` reads from a QP builder (``SparseMPCQP``, ``ReducedMPCQP``).

    ``h_l`` (lower row bounds) and ``x_l`` / ``x_u`` are optional (absent on ``SparseMPCQP``);
    so is ``static_matrices``, the names among ``"P"``, ``"A"`` whose numbers never change
    after construction (``update()`` then leaves them out).
    """

    P: sp.csc_matrix
    q: Array
    A: sp.csc_matrix
    b: Array
    G: sp.csc_matrix
    h: Array
    num_variables: int


@dataclass(frozen=True)
class QPSolution:
    """One solve.

    Attributes:
        x: the primal solution (None when the solver found none).
        status: ``"solved"``, ``"max_iter"``, ``"infeasible"`` or ``"error: <PIQP status>"``.
        iterations: interior-point iterations.
        setup: True when this solve set the native solver up (False: ``update()``).
    """

    x: Array | None
    status: str
    iterations: int
    setup: bool


def _check_settings(settings: Mapping[str, Any] | None) -> dict[str, Any]:
    if settings is None:
        return {}
    if not isinstance(settings, Mapping):
        raise TypeError(f"settings must be a mapping or None, got {type(settings).__name__}")
    probe = piqp.SparseSolver().settings
    out: dict[str, Any] = {}
    for key, value in settings.items():
        if not isinstance(key, str) or key.startswith("_") or not hasattr(probe, key):
            valid = sorted(k for k in dir(probe) if not k.startswith("_"))
            raise ValueError(f"settings: unknown PIQP setting {key!r}; valid settings: {valid}")
        if key == "kkt_solver":  # kept as its name (plain data: the settings must pickle)
            value = getattr(value, "name", value)
            if not isinstance(value, str) or not isinstance(
                getattr(piqp.KKTSolver, value, None), piqp.KKTSolver
            ):
                names = sorted(k for k in dir(piqp.KKTSolver) if not k.startswith("_"))
                raise ValueError(f"settings['kkt_solver'] must be one of {names}, got {value!r}")
            out[key] = value
            continue
        try:
            setattr(probe, key, value)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"settings[{key!r}]: invalid value {value!r} ({exc})") from None
        out[key] = value
    return out


def _apply_settings(solver: Any, settings: Mapping[str, Any]) -> None:
    for key, value in settings.items():
        if key == "kkt_solver":
            value = getattr(piqp.KKTSolver, value)
        setattr(solver.settings, key, value)


class PersistentPIQP:
    """A ``piqp.SparseSolver`` bound to one fixed-pattern QP object, updated in place.

    Args:
        settings: PIQP settings (attribute names of ``piqp.SparseSolver().settings``), applied
            over ``DEFAULT_PIQP_SETTINGS``. Unknown names raise ``ValueError``.

    ``solve(qp)`` sets the solver up the first time it sees ``qp`` (or a different QP object,
    or after ``reset()``), and calls ``update()`` with all of ``qp``'s current numbers
    otherwise.
    """

    def __init__(self, settings: Mapping[str, Any] | None = None) -> None:
        self.settings: dict[str, Any] = {
            **_check_settings(DEFAULT_PIQP_SETTINGS),
            **_check_settings(settings),
        }
        self._solver: Any = None
        self._qp: SolvableQP | None = None
        self._nnz: tuple[int, int, int] = (-1, -1, -1)

    @property
    def is_setup(self) -> bool:
        """True while a native solver is held (the next ``solve`` of the same QP updates it)."""
        return self._solver is not None

    def reset(self) -> None:
        """Drop the native solver: the next ``solve`` sets one up from scratch."""
        self._solver = None
        self._qp = None
        self._nnz = (-1, -1, -1)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_solver"] = None
        state["_qp"] = None
        state["_nnz"] = (-1, -1, -1)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def solve(self, qp: SolvableQP) -> QPSolution:
        """Solve ``qp`` with its current numbers (exceptions from PIQP propagate)."""
        nnz = (qp.P.nnz, qp.A.nnz, qp.G.nnz)
        h_l = getattr(qp, "h_l", None)
        x_l = getattr(qp, "x_l", None)
        x_u = getattr(qp, "x_u", None)
        setup = self._solver is None or self._qp is not qp or nnz != self._nnz
        try:
            if setup:
                solver = piqp.SparseSolver()
                _apply_settings(solver, self.settings)
                solver.setup(qp.P, qp.q, qp.A, qp.b, qp.G, h_l, qp.h, x_l, x_u)
                self._solver, self._qp, self._nnz = solver, qp, nnz
            else:
                solver = self._solver
                static = getattr(qp, "static_matrices", ())  # never written after construction
                solver.update(
                    P=None if "P" in static else qp.P,
                    c=qp.q,
                    A=None if "A" in static else qp.A,
                    b=qp.b,
                    G=qp.G,
                    h_l=h_l,
                    h_u=qp.h,
                    x_l=x_l,
                    x_u=x_u,
                )
            status = solver.solve()
        except BaseException:
            self.reset()  # never reuse a solver left half-updated
            raise
        name = getattr(status, "name", str(status))
        outcome = _STATUS.get(name, f"error: {name}")
        iterations = int(solver.result.info.iter)
        if outcome != "solved":
            return QPSolution(None, outcome, iterations, setup)
        return QPSolution(np.array(solver.result.x, dtype=float), outcome, iterations, setup)

"""The filters' one check of every backend's answer: ``solve_mpc_checked``, ``solve_qp_checked``.

A backend (``QPBackend``) promises never to raise and to return a solution only when it is
finite and feasible; the built-in ones check their own answers (``base.check_answer``). A
user's backend may break that promise, and a built-in one may have a bug. The filters
therefore call every backend, built-in or not, through these two functions, right where its
answer enters the filter:

* the call is made inside ``try``: an exception the backend raises is a fault (a backend is
  foreign code; this is the one place its exceptions are caught);
* the answer must be a ``QPOutcome`` with a ``str`` status;
* a "solved" answer must be well formed: ``solve_mpc``'s plan ``v (N, m)``, ``z (N + 1, n)``
  and a scalar ``xi``, ``solve_qp``'s ``x (d,)``, every entry finite;
* it must satisfy every row of the QP it answers, to ``BOUNDARY_TOL``: for ``solve_mpc`` the
  initial state ``z_0 = z_t`` and the dynamics ``z_{k+1} = F_d z_k + G_d v_k`` (each entry),
  the slack bounds ``0 <= xi <= xi_max``, the CBF rows ``h_i(z_{k+1}) - (1 - alpha) h_i(z_k)
  >= xi`` from step ``starts[i]`` on, the input-set rows ``H v_k <= g`` and the state rows
  ``G z_{k+1} <= h`` (these two divided by their rows' norms); for ``solve_qp`` its rows and
  bounds (``StandardQP.max_violation``). One pass over the rows the problem already holds:
  a compiled kernel (``_excess``, about 6 us a step on the car, 11 us on the quadrotor) for
  ``solve_mpc``, two matrix-vector products for ``solve_qp``.

A fault is a normal event, not an exception: the answer becomes an unsolved ``QPOutcome``
whose ``fault`` is a ``SolverError`` naming the backend and what was wrong, and whose status
is ``"fault: <message>"`` (``FAULT_PREFIX``). The filter then does what it does with an
infeasible QP (the FMPC filters: the plan's tail, then the backup; ECBF: its zero input), and
``FilterResult.solver_fault`` flags the step. A backend's own fallback (DAQP's PIQP) acts
inside the backend, before this check. A good answer is returned as it is (the same object).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.errors import SolverError
from fmpc_shield.qp.backends.base import QPBackend, QPOutcome, StandardQP
from fmpc_shield.qp.problem import MPCPlan, MPCProblem

__all__ = [
    "BOUNDARY_TOL",
    "FAULT_PREFIX",
    "backend_label",
    "plan_excess",
    "plan_fault",
    "solve_mpc_checked",
    "solve_qp_checked",
]

Array = NDArray[np.float64]

#: The largest excess of a row (absolute, in the row's own units: metres for the unit CBF
#: rows, the state's units for the dynamics, the flat input's for the input rows after
#: division by their norms) that a "solved" answer may have. Why 1 mm: far above what a
#: correct solver leaves (the built-in backends hold their answers to ``FEASIBILITY_TOL = 1e-6``
#: relative to their bounds, and leave below 1e-6 on the package's scenes:
#: ``docs/design/solvers.md``, "The boundary check"), far below any error that matters (the
#: margins are 0.2 m; the planted faults break rows by metres).
BOUNDARY_TOL = 1e-3
#: The start of the ``solver_status`` of a faulted solve: ``"fault: <backend>: <what>"``.
FAULT_PREFIX = "fault: "


def backend_label(backend: object) -> str:
    """The backend as a message names it: its class, and its registered name if it has one."""
    cls = type(backend).__name__
    name = getattr(backend, "name", None)
    return f"{cls} {name!r}" if isinstance(name, str) and name else cls


def _fault(backend: object, what: str, outcome: QPOutcome | None = None) -> QPOutcome:
    error = SolverError(f"{backend_label(backend)}: {what}")
    iterations = -1 if outcome is None else outcome.iterations
    setup = False if outcome is None else outcome.setup
    return QPOutcome(f"{FAULT_PREFIX}{error}", iterations=iterations, setup=setup, fault=error)


def _outcome_fault(outcome: object, call: str) -> str | None:
    """What is wrong with ``outcome`` as a ``QPOutcome`` (None: nothing)."""
    if not isinstance(outcome, QPOutcome):
        return f"{call} returned a {type(outcome).__name__}, not a QPOutcome"
    if not isinstance(outcome.status, str):
        return f"{call} returned a status of type {type(outcome.status).__name__}, not str"
    return None


def _numbers(value: object, name: str) -> tuple[Array | None, str | None]:
    try:
        return np.asarray(value, dtype=float), None
    except (TypeError, ValueError) as exc:
        return None, f"{name} is not an array of numbers ({type(exc).__name__}: {exc})"


#: What ``_excess`` found largest, by its code: the group of rows (and how a message names it).
_GROUPS = (
    "",  # 0: a non-finite entry (reported by _plan_arrays' names)
    "the initial state z_0 = z_t",
    "the dynamics z_{{k+1}} = F_d z_k + G_d v_k (row {row} at step {step})",
    "the slack bounds 0 <= xi <= xi_max",
    "its CBF row {row} at step {step}",
    "its input-set row {row} at step {step}",
    "its state row {row} at step {step}",
)


@kernel
def _excess(
    v: Array, z: Array, xi: float, z0: Array, Fd: Array, Gd: Array, xi_max: float,
    alpha: float, A: Array, b: Array, starts: NDArray[np.int64], H: Array, g: Array,
    G: Array, h: Array,
) -> tuple[float, int, int, int]:  # fmt: skip
    """The largest excess at the plan ``(v, z, xi)`` over the rows of the module docstring
    (positive: broken), as ``(excess, group, row, step)`` (``_GROUPS``); ``(inf, 0, which,
    0)`` when an entry of ``v`` (0), ``z`` (1) or ``xi`` (2) is not finite."""
    N, n, m = v.shape[0], z.shape[1], v.shape[1]
    for k in range(N):
        for c in range(m):
            if not math.isfinite(v[k, c]):
                return math.inf, 0, 0, 0
    for k in range(N + 1):
        for c in range(n):
            if not math.isfinite(z[k, c]):
                return math.inf, 0, 1, 0
    if not math.isfinite(xi):
        return math.inf, 0, 2, 0
    worst, group, row, step = -math.inf, 1, 0, 0
    for a in range(n):
        e = abs(z[0, a] - z0[a])
        if e > worst:
            worst, group, row, step = e, 1, a, 0
    for k in range(N):
        for a in range(n):
            acc = z[k + 1, a]
            for c in range(n):
                acc -= Fd[a, c] * z[k, c]
            for c in range(m):
                acc -= Gd[a, c] * v[k, c]
            if abs(acc) > worst:
                worst, group, row, step = abs(acc), 2, a, k
    e = max(-xi, xi - xi_max)
    if e > worst:
        worst, group, row, step = e, 3, 0, 0
    for i in range(A.shape[0]):
        h_prev = b[i]
        for a in range(n):
            h_prev -= A[i, a] * z[starts[i], a]
        for k in range(starts[i], N):
            h_next = b[i]
            for a in range(n):
                h_next -= A[i, a] * z[k + 1, a]
            e = xi - (h_next - (1.0 - alpha) * h_prev)
            if e > worst:
                worst, group, row, step = e, 4, i, k
            h_prev = h_next
    for j in range(H.shape[0]):
        norm = 0.0
        for c in range(m):
            norm += H[j, c] * H[j, c]
        norm = math.sqrt(norm) if norm > 0.0 else 1.0
        for k in range(N):
            e = -g[j]
            for c in range(m):
                e += H[j, c] * v[k, c]
            if e / norm > worst:
                worst, group, row, step = e / norm, 5, j, k
    for j in range(G.shape[0]):
        norm = 0.0
        for a in range(n):
            norm += G[j, a] * G[j, a]
        norm = math.sqrt(norm) if norm > 0.0 else 1.0
        for k in range(N):
            e = -h[j]
            for a in range(n):
                e += G[j, a] * z[k + 1, a]
            if e / norm > worst:
                worst, group, row, step = e / norm, 6, j, k
    return worst, group, row, step


def _plan_arrays(problem: MPCProblem, plan: MPCPlan) -> tuple[Array, Array, float] | str:
    """The plan's ``(v, z, xi)`` as float arrays of the problem's shapes, or what is wrong with
    them (finiteness is ``_excess``'s)."""
    s = problem.structure
    N, n, m = s.horizon, s.flat_dim, s.input_dim
    arrays = []
    for name, shape in (("v", (N, m)), ("z", (N + 1, n)), ("xi", ())):
        array, wrong = _numbers(getattr(plan, name, None), f"its plan's {name}")
        if array is None:
            return wrong  # type: ignore[return-value]
        if array.shape != shape:
            return f"its plan's {name} has shape {array.shape}, not {shape}"
        arrays.append(array)
    return arrays[0], arrays[1], float(arrays[2])


def plan_excess(problem: MPCProblem, v: Array, z: Array, xi: float) -> tuple[float, str]:
    """The largest excess of the problem's rows at the plan ``(v, z, xi)`` (of its shapes;
    positive: broken; ``inf`` when an entry is not finite) and the rows it is on."""
    s, rows, inputs, state = problem.structure, problem.rows, problem.inputs, problem.state
    n = s.flat_dim
    G, h = (np.zeros((0, n)), np.zeros(0)) if state is None else (state.G, state.h)
    starts = rows.start_steps
    worst, group, row, step = _excess(
        v, z, xi, problem.z0, s.Fd, s.Gd, s.xi_max, s.alpha, rows.A, rows.b, starts,
        inputs.H, inputs.g, G, h,
    )  # fmt: skip
    if group == 0:
        return worst, f"its plan's {('v', 'z', 'xi')[row]} is not finite (NaN or infinity)"
    return worst, _GROUPS[group].format(row=row, step=step)


def plan_fault(problem: MPCProblem, plan: MPCPlan) -> str | None:
    """What is wrong with ``plan`` as an answer to ``problem`` (module docstring), or None."""
    arrays = _plan_arrays(problem, plan)
    if isinstance(arrays, str):
        return arrays
    worst, what = plan_excess(problem, *arrays)
    if worst <= BOUNDARY_TOL:
        return None
    if worst == math.inf and what.endswith("(NaN or infinity)"):
        return what
    return f"its plan breaks {what} by {worst:.3g} (tolerance {BOUNDARY_TOL:g})"


def solve_mpc_checked(backend: QPBackend, problem: MPCProblem) -> QPOutcome:
    """``backend.solve_mpc(problem)``, checked (module docstring): its outcome when it is
    sound, else an unsolved outcome with status ``"fault: ..."``."""
    try:
        outcome = backend.solve_mpc(problem)
    except Exception as exc:  # a backend is foreign code: its exception is a fault, here only
        return _fault(backend, f"solve_mpc raised {type(exc).__name__}: {exc}")
    wrong = _outcome_fault(outcome, "solve_mpc")
    if wrong is not None:
        return _fault(backend, wrong)
    if outcome.plan is None:
        if outcome.x is None:
            return outcome  # not solved: the backend's own status
        return _fault(backend, "solve_mpc returned a solution without a plan", outcome)
    wrong = plan_fault(problem, outcome.plan)
    return outcome if wrong is None else _fault(backend, wrong, outcome)


def solve_qp_checked(backend: QPBackend, qp: StandardQP) -> QPOutcome:
    """``backend.solve_qp(qp)``, checked (module docstring): its outcome when it is sound, else
    an unsolved outcome with status ``"fault: ..."``."""
    try:
        outcome = backend.solve_qp(qp)
    except Exception as exc:  # a backend is foreign code: its exception is a fault, here only
        return _fault(backend, f"solve_qp raised {type(exc).__name__}: {exc}")
    wrong = _outcome_fault(outcome, "solve_qp")
    if wrong is not None:
        return _fault(backend, wrong)
    if outcome.x is None:
        return outcome
    x, wrong = _numbers(outcome.x, "its solution")
    if x is not None:
        if x.shape != (qp.num_variables,):
            wrong = f"its solution has shape {x.shape}, not ({qp.num_variables},)"
        elif not np.isfinite(x).all():
            wrong = "its solution is not finite (NaN or infinity)"
        else:
            worst = qp.max_violation(x)
            if not worst <= BOUNDARY_TOL:
                wrong = f"its solution breaks its rows by {worst:.3g} (tolerance {BOUNDARY_TOL:g})"
    return outcome if wrong is None else _fault(backend, wrong, outcome)

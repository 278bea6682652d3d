"""FMPC-CBF safety filter (paper eq. 11) and FMPC-CLF-CBF controller (eq. 12).

Both solve, each step, a convex sparse QP over the exact discrete flat dynamics (eq. 6) with
the discrete-time CBF condition on every row of the local safe-set polytope
(``fmpc_shield.safe_set.approximate_safe_set``, Section III) and the input polytope ``V(z_t)``
(eq. 16, corrected in math.md section 3) frozen at the current state. The QP is assembled once
per row count by ``fmpc_shield.qp.SparseMPCQP`` (fixed sparsity pattern) and solved through
``qpsolvers``.

When the QP cannot be solved (infeasible, iteration limit, solver error, a non-finite or
constraint-violating answer) nothing is raised and the raw nominal is never applied: the
filter falls back, in order, to the shifted tail of the last feasible plan
(``FilterStatus.BACKUP_PLAN_TAIL``) and, once that has run out, to the model's backup maneuver
(``FilterStatus.BACKUP_MANEUVER``; for the Ackermann car the backup circles of
``fmpc_shield.backup.BackupCircles``). A state that already violates a barrier gets the
backup maneuver with ``FilterStatus.UNSAFE_STATE``.
"""

from __future__ import annotations

import time
import warnings
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations
from math import factorial
from typing import TYPE_CHECKING, Any

import numpy as np
import qpsolvers
from numpy.typing import ArrayLike, NDArray
from qpsolvers import solve_problem

from fmpc_shield._validate import (
    finite_array,
    nonnegative_float,
    positive_float,
    positive_int,
    real_float,
)
from fmpc_shield.barriers import Barrier
from fmpc_shield.flat import Ackermann, FlatSystem
from fmpc_shield.lqr import dlqr
from fmpc_shield.qp import MPCPlan, SparseMPCQP
from fmpc_shield.result import FilterResult, FilterStatus
from fmpc_shield.safe_set import Polytope, approximate_safe_set

if TYPE_CHECKING:
    from fmpc_shield.backup import BackupPolicy

__all__ = ["FMPCCBF", "FMPCCLFCBF", "MPCParams", "prune_distance"]

Array = NDArray[np.float64]

#: A QP answer is accepted when no constraint is violated by more than this, relative to
#: ``1 + max |right-hand side|``; the applied input is then clipped into the box only for
#: excesses of that size.
FEASIBILITY_TOL = 1e-6
#: Solvers that need a positive-definite Hessian (ECOS through qpsolvers factors ``P``), and the
#: regularisation they get on the diagonal entries with no cost (see ``SparseMPCQP``).
PD_SOLVERS = frozenset({"ecos"})
PD_REGULARIZATION = 1e-9
#: Most QP structures (one per CBF row count) a filter keeps.
_MAX_CACHED_QPS = 64


@dataclass(frozen=True)
class MPCParams:
    """Parameters of eq. 11 / eq. 12 (paper values as defaults, Section V).

    Attributes:
        dt: sample time (s), ``> 0``.
        horizon: ``N``, an integer ``>= 1``.
        alpha: CBF rate, ``0 < alpha <= 1``.
        eps: slack reward ``epsilon``, ``>= 0``.
        eta: weight of the nominal input, ``> 0`` (eq. 11 only).
        xi_max: slack bound ``xi_bar``, ``>= 0``.
        beta: stretch of the safe-set ellipsoid along the motion (Section III), ``> 0``.
    """

    dt: float = 0.05
    horizon: int = 50
    alpha: float = 0.8
    eps: float = 2000.0
    eta: float = 1e-4
    xi_max: float = 5.0
    beta: float = 3.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "dt", positive_float(self.dt, "dt"))
        object.__setattr__(self, "horizon", positive_int(self.horizon, "horizon"))
        alpha = real_float(self.alpha, "alpha")
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha must satisfy 0 < alpha <= 1, got {alpha}")
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "eps", nonnegative_float(self.eps, "eps"))
        object.__setattr__(self, "eta", positive_float(self.eta, "eta"))
        object.__setattr__(self, "xi_max", nonnegative_float(self.xi_max, "xi_max"))
        object.__setattr__(self, "beta", positive_float(self.beta, "beta"))


def _polytope_vertices(H: Array, g: Array, combos: NDArray[np.intp]) -> Array:
    """Vertices of ``{v : H v <= g}``: solutions of every ``m``-row subsystem that are feasible."""
    m = H.shape[1]
    Hs, gs = H[combos], g[combos]  # (C, m, m), (C, m)
    det = np.linalg.det(Hs)
    scale = np.prod(np.linalg.norm(Hs, axis=2), axis=1)
    ok = np.abs(det) > 1e-12 * np.maximum(scale, 1e-300)
    if not np.any(ok):
        return np.zeros((0, m))
    pts = np.linalg.solve(Hs[ok], gs[ok][..., None])[..., 0]
    slack = 1e-9 * (1.0 + np.abs(g).max())
    return pts[np.all(pts @ H.T <= g + slack, axis=1)]


def _chain_displacement(norms: Array, v_max: float, tau: float) -> Array:
    """Bound on how far each block ``y^(j)`` of an integrator chain moves in time ``tau``.

    With ``|y^(l)| <= norms[l]`` at the start and ``|y^(q)| <= v_max`` throughout (Taylor with
    the integral remainder): ``sum_{l>j} norms[l] tau^(l-j)/(l-j)! + v_max tau^(q-j)/(q-j)!``.
    """
    q = norms.size
    return np.array(
        [
            sum(norms[l] * tau ** (l - j) / factorial(l - j) for l in range(j + 1, q))
            + v_max * tau ** (q - j) / factorial(q - j)
            for j in range(q)
        ]
    )


def prune_distance(
    z: ArrayLike,
    H: ArrayLike,
    g: ArrayLike,
    *,
    output_dim: int,
    order: int,
    params: MPCParams,
) -> float | None:
    """Distance beyond which a unit CBF row cannot bind in eq. 11 / eq. 12 (``None``: unknown).

    Every predicted input lies in the bounded polytope ``V(z_t) = {H v <= g}`` (the image of
    the input box), so ``|v_k| <= v_max``, its largest vertex norm. For the integrator chain
    (blocks ``y^(j)`` of ``z``) this bounds, by ``_chain_displacement``, how far the predicted
    state can be from ``z_t`` at step ``k`` (``|z_k - z_t| <= d_k``) and how far it can move in
    one step (``|z_{k+1} - z_k| <= delta_k``), both increasing in ``k``. A unit row
    (``|a_i| = 1``) with ``D = h_i(z_t)`` then satisfies, for every ``k = 0..N-1``,

        h_i(z_{k+1}) - (1 - alpha) h_i(z_k) = alpha h_i(z_k) + (h_i(z_{k+1}) - h_i(z_k))
                                           >= alpha (D - d_k) - delta_k,

    which is ``>= xi_max >= xi`` whenever ``D >= d_{N-1} + (delta_{N-1} + xi_max) / alpha``
    (the returned distance): such a row is implied by the other constraints and removing it
    leaves the QP, and its optimum, unchanged.
    """
    z = np.asarray(z, float)
    H = np.asarray(H, float)
    g = np.asarray(g, float)
    m, q = output_dim, order
    if H.shape[0] < m:
        return None
    combos = np.array(list(combinations(range(H.shape[0]), m)), dtype=np.intp)
    vertices = _polytope_vertices(H, g, combos)
    if vertices.shape[0] == 0:
        return None
    v_max = float(np.max(np.linalg.norm(vertices, axis=1)))
    dt, t_last = params.dt, (params.horizon - 1) * params.dt
    norms = np.linalg.norm(z.reshape(q, m), axis=1)
    d_last = _chain_displacement(norms, v_max, t_last)
    # Block norms at t_last are at most their start values plus the displacement bound.
    step = _chain_displacement(norms + d_last, v_max, dt)
    d, delta = float(np.linalg.norm(d_last)), float(np.linalg.norm(step))
    return d + (delta + params.xi_max) / params.alpha


def _check_barriers(barriers: Sequence[Barrier]) -> tuple[Barrier, ...]:
    if isinstance(barriers, (str, bytes)) or not isinstance(barriers, Sequence):
        raise TypeError(f"barriers must be a sequence of Barrier, got {type(barriers).__name__}")
    for i, b in enumerate(barriers):
        if not isinstance(b, Barrier):
            raise TypeError(f"barriers[{i}] must be a Barrier, got {type(b).__name__}")
    return tuple(barriers)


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


class _FMPCBase(ABC):
    """Shared machinery of the two filters: parameters, QP cache, solve, plan-tail backup."""

    def __init__(
        self,
        model: FlatSystem,
        dt: float = 0.05,
        horizon: int = 50,
        alpha: float = 0.8,
        eps: float = 2000.0,
        eta: float = 1e-4,
        xi_max: float = 5.0,
        beta: float = 3.0,
        solver: str = "piqp",
        solver_options: dict[str, Any] | None = None,
        backup: BackupPolicy | None = None,
    ) -> None:
        if not isinstance(model, FlatSystem):
            raise TypeError(f"model must be a FlatSystem, got {type(model).__name__}")
        self.model = model
        self.params = MPCParams(dt, horizon, alpha, eps, eta, xi_max, beta)
        if not isinstance(solver, str) or solver not in qpsolvers.available_solvers:
            raise ValueError(
                f"solver must be one of the installed qpsolvers solvers "
                f"{sorted(qpsolvers.available_solvers)}, got {solver!r}"
            )
        self.solver = solver
        if solver_options is not None and not isinstance(solver_options, dict):
            raise TypeError(
                f"solver_options must be a dict or None, got {type(solver_options).__name__}"
            )
        self.solver_options: dict[str, Any] = dict(solver_options or {})
        if backup is None:
            if not isinstance(model, Ackermann):
                raise ValueError(
                    f"backup is required for a {type(model).__name__} model (only Ackermann has "
                    "a default backup maneuver, BackupCircles)"
                )
            from fmpc_shield.backup import BackupCircles

            backup = BackupCircles(model)
        for method in ("best_option", "command"):  # the members the filter uses
            if not callable(getattr(backup, method, None)):
                raise TypeError(f"backup must have a callable {method}(), got {backup!r}")
        self.backup = backup
        self.Fd, self.Gd = model.discretization(self.params.dt)
        self._qps: dict[tuple[int, int], SparseMPCQP] = {}
        self._plan: Array | None = None
        self._since_plan = 0

    # ---------------------------------------------------------------- to specialise
    @abstractmethod
    def _hessians(self) -> tuple[Array, Array]:
        """``(v_hessian (N, m, m), z_hessian (N, n, n))`` of the cost."""

    @abstractmethod
    def _linear_cost(self, z: Array, vbar: Array | None) -> tuple[Array, Array, float]:
        """``(v_linear (N, m), z_linear (N, n), constant)`` at ``z_t = z``; ``xi`` gets ``-eps``."""

    # ---------------------------------------------------------------- public
    def reset(self) -> None:
        """Forget the stored plan (call at the start of an episode)."""
        self._plan = None
        self._since_plan = 0

    # ---------------------------------------------------------------- internals
    def _qp(self, n_rows: int, n_input_rows: int) -> SparseMPCQP:
        key = (n_rows, n_input_rows)
        qp = self._qps.get(key)
        if qp is None:
            if len(self._qps) >= _MAX_CACHED_QPS:
                self._qps.pop(next(iter(self._qps)))
            Vh, Zh = self._hessians()
            qp = SparseMPCQP(
                self.Fd,
                self.Gd,
                self.params.horizon,
                n_rows,
                n_input_rows,
                self.params.alpha,
                Vh,
                Zh,
                regularization=PD_REGULARIZATION if self.solver in PD_SOLVERS else 0.0,
            )
            self._qps[key] = qp
        return qp

    def _solve(self, qp: SparseMPCQP) -> tuple[Array | None, str]:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                solution = solve_problem(qp.problem(), solver=self.solver, **self.solver_options)
        except Exception as exc:  # any solver failure is a failed QP, never a crash
            return None, f"error: {type(exc).__name__}: {exc}"
        if not solution.found:
            return None, _solver_outcome(solution)
        x = solution.x
        if x is None or np.shape(x) != (qp.num_variables,) or not np.all(np.isfinite(x)):
            return None, "error: non-finite solution"
        violation = qp.max_violation(x)
        if violation > FEASIBILITY_TOL * qp.scale():
            return None, f"error: solution violates its constraints by {violation:.3g}"
        return np.asarray(x, float), "solved"

    def _backup_input(self, x: Array, barriers: tuple[Barrier, ...], u_hint: Array | None) -> Array:
        option = self.backup.best_option(x, barriers)
        u = finite_array(self.backup.command(x, option, u_hint=u_hint), "backup command")
        return self.model.clip_input(u)

    def _step(
        self,
        x: Array,
        z: Array,
        vbar: Array | None,
        u_nominal: Array,
        barriers: Sequence[Barrier],
        start: float,
    ) -> FilterResult:
        model, N = self.model, self.params.horizon
        barriers = _check_barriers(barriers)
        u_hint = model.clip_input(u_nominal) if np.all(np.isfinite(u_nominal)) else None
        if self._plan is not None:
            self._since_plan += 1
        H, g = model.input_polytope(z)

        def result(
            u: Array, status: FilterStatus, solver_status: str, **extra: Any
        ) -> FilterResult:
            return FilterResult(
                u=u,
                v=model.flat_input(x, u),
                u_nominal=u_nominal,
                status=status,
                solver_status=solver_status,
                total_ms=1e3 * (time.perf_counter() - start),
                **extra,
            )

        values = np.array([float(b.h(z)) for b in barriers])
        if np.any(values < 0.0):
            return result(
                self._backup_input(x, barriers, u_hint), FilterStatus.UNSAFE_STATE, "skipped"
            )

        t0 = time.perf_counter()
        polytope: Polytope | None = None
        try:
            if barriers:
                reach = prune_distance(
                    z, H, g, output_dim=model.output_dim, order=model.order, params=self.params
                )
                polytope = approximate_safe_set(
                    z, barriers, self.params.beta, reach=reach, output_dim=model.output_dim
                )
            else:  # nothing to avoid: no CBF rows
                n = model.flat_dim
                polytope = Polytope(np.zeros((0, n)), np.zeros(0), np.zeros(0, dtype=np.int64))
        except ValueError as exc:
            safe_set_ms = 1e3 * (time.perf_counter() - t0)
            x_opt, solver_status, qp_ms = None, f"error: safe set: {exc}", 0.0
        else:
            safe_set_ms = 1e3 * (time.perf_counter() - t0)
            t1 = time.perf_counter()
            qp = self._qp(polytope.num_rows, H.shape[0])
            v_lin, z_lin, constant = self._linear_cost(z, vbar)
            qp.set_linear_cost(v_lin, z_lin, -self.params.eps, constant)
            qp.update(z, polytope.A, polytope.b, H, g, self.params.xi_max)
            x_opt, solver_status = self._solve(qp)
            qp_ms = 1e3 * (time.perf_counter() - t1)
        timing = {"safe_set_ms": safe_set_ms, "qp_ms": qp_ms, "polytope": polytope}

        if x_opt is not None:
            plan: MPCPlan = qp.unpack(x_opt)
            self._plan, self._since_plan = plan.v.copy(), 0
            u = model.clip_input(model.physical_input(z, plan.v[0]))
            return result(
                u,
                FilterStatus.OPTIMAL,
                solver_status,
                xi=plan.xi,
                objective=qp.objective(x_opt),
                z_plan=plan.z,
                v_plan=plan.v,
                **timing,
            )
        if self._plan is not None and self._since_plan < N:
            u = model.clip_input(model.physical_input(z, self._plan[self._since_plan]))
            return result(u, FilterStatus.BACKUP_PLAN_TAIL, solver_status, **timing)
        return result(
            self._backup_input(x, barriers, u_hint),
            FilterStatus.BACKUP_MANEUVER,
            solver_status,
            **timing,
        )


class FMPCCBF(_FMPCBase):
    """FMPC-CBF safety filter (paper eq. 11, math.md section 6).

    Each call, at the flat state ``z_t = phi^-1(x_t)`` with nominal flat input
    ``vbar = psi(x_t, u_nominal)``, builds the safe-set polytope ``{z : A z <= b}`` (unit rows,
    ``h_i(z) = b_i - a_i^T z``, Section III) and solves the sparse QP

        minimise over v_0..v_{N-1}, z_1..z_N, xi
            1/2 eta ||v_0 - vbar||^2 + 1/2 sum_{k=1}^{N-1} ||v_k||^2 - eps xi
        subject to
            z_0 = z_t,   0 <= xi <= xi_max,
            z_{k+1} = F_d z_k + G_d v_k                          k = 0..N-1   (eq. 6)
            h_i(z_{k+1}) - (1 - alpha) h_i(z_k) >= xi             every row i, k = 0..N-1
            H(z_t) v_k <= g(z_t)                                  k = 0..N-1   (eq. 16)

    (the CBF row is ``Delta h_i >= -alpha h_i + xi`` rearranged; the input polytope is built at
    ``z_t`` by ``model.input_polytope`` and frozen over the horizon, exact at ``k = 0``). The
    applied input is ``u = psi^-1(z_t, v_0*)``, clipped into the box only by the solver's
    tolerance. Rows farther than ``prune_distance`` from ``z_t`` are dropped before solving
    (they cannot bind, so the optimum is unchanged).

    If the QP is not solved (see the module docstring) the ``j``-th call since the last solved
    QP applies that plan's ``v_j`` mapped at the current state and clipped
    (``BACKUP_PLAN_TAIL``, for ``j = 1..N-1``); after that, or with no plan, the backup maneuver
    ``backup.command(x, backup.best_option(x, barriers), u_hint=clip(u_nominal))``
    (``BACKUP_MANEUVER``). A state with some ``h_j(z_t) < 0`` gets the backup maneuver with
    ``UNSAFE_STATE``. ``FilterResult.solver_status`` records the solver's outcome.

    Args:
        model: the flat plant.
        dt, horizon, alpha, eps, eta, xi_max, beta: see ``MPCParams`` (paper defaults).
        solver: a ``qpsolvers`` solver name (in ``qpsolvers.available_solvers``). PIQP is the
            default (interior point, sparse). ECOS gets a ``1e-9`` diagonal on the variables
            with no cost (it needs a positive-definite Hessian); OSQP at its default tolerance
            returns answers that can fail the feasibility check (``FEASIBILITY_TOL``) and then
            count as failed QPs: tighten its ``eps_abs`` / ``eps_rel`` through
            ``solver_options``.
        solver_options: keyword settings passed to that solver.
        backup: the backup policy (``BackupPolicy``); default ``BackupCircles(model)`` for an
            ``Ackermann`` model, required for any other model.
    """

    def _hessians(self) -> tuple[Array, Array]:
        N, m, n = self.params.horizon, self.model.output_dim, self.model.flat_dim
        Vh = np.broadcast_to(np.eye(m), (N, m, m)).copy()
        Vh[0] *= self.params.eta
        return Vh, np.zeros((N, n, n))

    def _linear_cost(self, z: Array, vbar: Array | None) -> tuple[Array, Array, float]:
        N, m, n, eta = (
            self.params.horizon,
            self.model.output_dim,
            self.model.flat_dim,
            self.params.eta,
        )
        v_lin = np.zeros((N, m))
        if vbar is None:
            return v_lin, np.zeros((N, n)), 0.0
        v_lin[0] = -eta * vbar
        return v_lin, np.zeros((N, n)), 0.5 * eta * float(vbar @ vbar)

    def filter(
        self, x: ArrayLike, u_nominal: ArrayLike, barriers: Sequence[Barrier]
    ) -> FilterResult:
        """Filter the physical nominal input ``u_nominal`` at physical state ``x``."""
        start = time.perf_counter()
        model = self.model
        x = finite_array(x, "x", shape=(model.state_dim,))
        u_nominal = finite_array(u_nominal, "u_nominal", shape=(model.input_dim,))
        z = model.to_flat(x)
        vbar = model.flat_input(x, u_nominal)
        return self._step(x, z, vbar, u_nominal, barriers, start)

    def filter_flat(
        self, z: ArrayLike, v_nominal: ArrayLike, barriers: Sequence[Barrier]
    ) -> FilterResult:
        """Filter a flat nominal input ``v_nominal`` (as the paper's LQR gives it) at ``z``.

        ``FilterResult.u_nominal`` is ``psi^-1(z, v_nominal)`` (possibly outside the box).
        """
        start = time.perf_counter()
        model = self.model
        z = finite_array(z, "z", shape=(model.flat_dim,))
        v_nominal = finite_array(v_nominal, "v_nominal", shape=(model.output_dim,))
        x = model.from_flat(z)
        u_nominal = model.physical_input(z, v_nominal)
        return self._step(x, z, v_nominal, u_nominal, barriers, start)


class FMPCCLFCBF(_FMPCBase):
    """FMPC-CLF-CBF controller (paper eq. 12, math.md section 7).

    Regulates to the flat goal ``zbar`` with ``zt = z - zbar``, solving each step

        minimise over v_0..v_{N-1}, z_1..z_N, xi
            1/2 sum_{k=0}^{N-1} (zt_k^T Q_c zt_k + v_k^T R_c v_k) + zt_N^T P_c zt_N - eps xi
        subject to the constraints of eq. 11 (see ``FMPCCBF``),

    with ``P_c`` the DARE solution for ``(F_d, G_d, Q_c, R_c)`` (``fmpc_shield.lqr.dlqr``). The
    terminal term is kept as printed in eq. 12, WITHOUT the 1/2 of the stage terms (so it
    weighs ``2 P_c`` against the stage costs' scale). ``eta`` is unused. Safe-set, backups
    and statuses are as for ``FMPCCBF``; there is no nominal input, so
    ``FilterResult.u_nominal`` is NaN and the backup maneuver gets no ``u_hint``.

    Args:
        model, dt, horizon, alpha, eps, eta, xi_max, beta, solver, solver_options, backup:
            as for ``FMPCCBF``.
        goal: flat goal state ``zbar``, shape ``(n,)`` (paper ``[80, 0, 0, 0]``).
        Q_c: stage state weight, symmetric PSD ``(n, n)``; default the paper's
            ``1e-5 diag(2, 2, 1, 1)`` (``2`` on the outputs, ``1`` on their derivatives).
        R_c: stage input weight, symmetric positive definite ``(m, m)``; default ``0.003 I``.
    """

    def __init__(
        self,
        model: FlatSystem,
        goal: ArrayLike,
        dt: float = 0.05,
        horizon: int = 50,
        alpha: float = 0.8,
        eps: float = 2000.0,
        eta: float = 1e-4,
        xi_max: float = 5.0,
        beta: float = 3.0,
        solver: str = "piqp",
        solver_options: dict[str, Any] | None = None,
        backup: BackupPolicy | None = None,
        Q_c: ArrayLike | None = None,
        R_c: ArrayLike | None = None,
    ) -> None:
        super().__init__(
            model, dt, horizon, alpha, eps, eta, xi_max, beta, solver, solver_options, backup
        )
        n, m = model.flat_dim, model.output_dim
        self.goal = finite_array(goal, "goal", shape=(n,))
        if Q_c is None:
            Q_c = 1e-5 * np.diag([2.0] * m + [1.0] * (n - m))
        if R_c is None:
            R_c = 0.003 * np.eye(m)
        self.Q_c = finite_array(Q_c, "Q_c", shape=(n, n))
        self.R_c = finite_array(R_c, "R_c", shape=(m, m))
        _, self.P_c = dlqr(self.Fd, self.Gd, self.Q_c, self.R_c)
        self.P_c = 0.5 * (self.P_c + self.P_c.T)

    def _hessians(self) -> tuple[Array, Array]:
        N, m, n = self.params.horizon, self.model.output_dim, self.model.flat_dim
        Vh = np.broadcast_to(self.R_c, (N, m, m)).copy()
        Zh = np.broadcast_to(self.Q_c, (N, n, n)).copy()
        Zh[-1] = 2.0 * self.P_c  # zt_N^T P_c zt_N = 1/2 zt_N^T (2 P_c) zt_N
        return Vh, Zh

    def _linear_cost(self, z: Array, vbar: Array | None) -> tuple[Array, Array, float]:
        N, m = self.params.horizon, self.model.output_dim
        zb, Q, P = self.goal, self.Q_c, self.P_c
        z_lin = np.broadcast_to(-(Q @ zb), (N, zb.size)).copy()
        z_lin[-1] = -2.0 * (P @ zb)
        zt0 = z - zb
        constant = 0.5 * zt0 @ Q @ zt0 + 0.5 * (N - 1) * zb @ Q @ zb + zb @ P @ zb
        return np.zeros((N, m)), z_lin, float(constant)

    def control(self, x: ArrayLike, barriers: Sequence[Barrier]) -> FilterResult:
        """Solve eq. 12 at physical state ``x`` and return the input to apply."""
        start = time.perf_counter()
        model = self.model
        x = finite_array(x, "x", shape=(model.state_dim,))
        z = model.to_flat(x)
        u_nominal = np.full(model.input_dim, np.nan)
        return self._step(x, z, None, u_nominal, barriers, start)

"""FMPC-CBF safety filter (paper eq. 11) and FMPC-CLF-CBF controller (eq. 12).

Both solve, each step, a convex QP over the exact discrete flat dynamics (eq. 6) with the
discrete-time CBF condition on every row of the local safe-set polytope (Section III) and the
input polytope ``V(z_t)`` (eq. 16, corrected in math.md section 3) frozen at the current
state, and the model's limits on its flat state on every predicted state. A step is a pipeline
of stages, each an object of its own module:

    InputSet.at(model, z_t)                 fmpc_shield.qp.input_set    V(z_t), eq. 16
    model.state_constraints(z_t)            fmpc_shield.models.flat         G z_k <= h (or None)
    approximate_safe_set(z_t, ..., reach)   fmpc_shield.safe_set.approximation     Section III
    RowPruner.prune                         fmpc_shield.qp.pruning      rows that can bind
    objective.linear -> MPCProblem          fmpc_shield.qp.objective, fmpc_shield.qp.problem
    solve_mpc_checked(backend, problem)     fmpc_shield.qp.backends     its form; checked
    u = psi^-1(z_t, v_0*)  or  Fallback     fmpc_shield.filters.fallback

An unsolved QP (infeasible, iteration limit, solver error, a fault the boundary check found)
is a normal event: nothing is raised and the raw nominal is never applied.
Determinism: ``reset()`` forgets the stored plan and resets the backend, so the same calls
after a reset give bit-identical results; pickling drops native solvers (set up again).
"""

from __future__ import annotations

from collections.abc import Iterable
from functools import partial
from time import perf_counter
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import all_finite, finite_array
from fmpc_shield.barriers import Barrier
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.certificates.backup import default_backup
from fmpc_shield.errors import ArgumentTypeError, NoSafeSetError
from fmpc_shield.filters.fallback import Fallback, violates
from fmpc_shield.filters.protocol import CheckedEntry
from fmpc_shield.filters.result import FilterResult, FilterStatus, Laps, StepTiming
from fmpc_shield.models.flat import FlatSystem, StateConstraints
from fmpc_shield.qp.backends import QPBackend, QPOutcome, backend_from, solve_mpc_checked
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.objective import CLFObjective, TrackingObjective
from fmpc_shield.qp.params import FILTER_WEIGHTS, MPCParams
from fmpc_shield.qp.problem import MPCProblem, MPCStructure
from fmpc_shield.qp.pruning import RowPruner
from fmpc_shield.safe_set.approximation import (
    Polytope,
    approximate_safe_set_unchecked,
    check_flat_dims,
)

if TYPE_CHECKING:
    from fmpc_shield.certificates.backup import BackupPolicy

__all__ = ["FILTER_WEIGHTS", "FMPCCBF", "FMPCCLFCBF", "MPCParams", "StepTiming"]

Array = NDArray[np.float64]
Constraints = StateConstraints | None


def _flat_model(model: object) -> FlatSystem:
    if not isinstance(model, FlatSystem):
        raise ArgumentTypeError(f"model must be a FlatSystem, got {type(model).__name__}")
    return model


class _FMPCBase(CheckedEntry):
    """The stages both filters share, composed (see the module docstring)."""

    def __init__(
        self,
        model: FlatSystem,
        params: MPCParams,
        objective: TrackingObjective | CLFObjective,
        solver: str | QPBackend,
        solver_options: dict[str, Any] | None,
        backup: BackupPolicy | None,
        prune: bool,
    ) -> None:
        if not isinstance(prune, bool):
            raise ArgumentTypeError(f"prune must be a bool, got {prune!r}")
        self.model, self.params, self.objective, self.prune = model, params, objective, prune
        self.backend = backend_from(solver, solver_options)
        N, dt = params.horizon, params.dt
        Fd, Gd = model.discretization(dt)
        hessians = objective.hessians()
        self.structure = MPCStructure(Fd, Gd, N, params.alpha, params.xi_max, *hessians)
        levels = self.backend.row_start_levels
        self.pruner = RowPruner(
            Fd, Gd, params.alpha, N, params.xi_max, dt, enabled=prune, start_levels=levels
        )
        if backup is None:
            backup = default_backup(model, dt=dt)
        self.fallback = Fallback(model, backup, N)
        n = model.flat_dim
        self._no_rows = Polytope(np.zeros((0, n)), np.zeros(0), np.zeros(0, dtype=np.int64))
        #: Where the last call spent its time (see ``StepTiming``).
        self.last_timing = StepTiming()

    def reset(self) -> None:
        """Forget the stored plan and drop the native solvers (start of an episode)."""
        self.fallback.reset()
        self.backend.reset()

    def _filter(
        self, x: Array, u_nominal: Array, barriers: tuple[Barrier, ...], start: float
    ) -> FilterResult:
        z = self.model.to_flat(x)
        return self._step(x, z, self.model.flat_input(x, u_nominal), u_nominal, barriers, start)

    def _step(
        self,
        x: Array,
        z: Array,
        vbar: Array | None,
        u_nominal: Array,
        barriers: tuple[Barrier, ...],
        start: float,
    ) -> FilterResult:
        model, fallback = self.model, self.fallback
        check_flat_dims(barriers, z.size, "z", model.output_dim)  # a wrong scene is an error
        fallback.tick()
        if violates(z, barriers):
            self.last_timing = StepTiming()
            u = fallback.maneuver(x, barriers, self._hint(u_nominal))
            skipped = QPOutcome("skipped")
            return self._result(x, u, u_nominal, FilterStatus.UNSAFE_STATE, skipped, start)
        clock = Laps()
        inputs, state = InputSet.at(model, z), model.state_constraints(z)
        try:
            polytope = self._safe_set(z, barriers, inputs, state)
        except NoSafeSetError as exc:  # no safe set at this state: a failed step, not a crash
            self.last_timing = StepTiming(safe_set_ms=clock.lap())
            u, status = fallback.apply(x, z, barriers, self._hint(u_nominal))
            failed, ms = QPOutcome(f"error: safe set: {exc}"), self.last_timing.safe_set_ms
            return self._result(x, u, u_nominal, status, failed, start, safe_set_ms=ms)
        safe_set_ms = clock.lap()
        rows = self.pruner.prune(z, polytope.A, polytope.b, inputs, state and state.speed)
        prune_ms = clock.lap()
        problem = MPCProblem(self.structure, z, rows, inputs, self.objective.linear(z, vbar), state)
        build_ms = clock.lap()
        outcome = solve_mpc_checked(self.backend, problem)
        solve_ms = clock.lap()
        u, status = self._input(x, z, outcome, barriers, u_nominal)
        self.last_timing = StepTiming(
            safe_set_ms, prune_ms, build_ms, solve_ms, clock.lap(), rows.num_rows,
            polytope.num_rows, outcome.iterations, outcome.setup, rows.starts,
        )  # fmt: skip
        qp_ms = build_ms + solve_ms
        return self._result(x, u, u_nominal, status, outcome, start, polytope, safe_set_ms, qp_ms)

    def _safe_set(
        self, z: Array, barriers: tuple[Barrier, ...], inputs: InputSet, state: Constraints
    ) -> Polytope:
        """The safe-set polytope at ``z``, without the rows beyond the pruning distances (the
        position rows' from the state rows' speed bound, when they have one), moved inward by
        the clearance."""
        if not barriers:  # nothing to avoid: no CBF rows
            return self._no_rows
        m, speed, c = self.model.output_dim, state and state.speed, self.params.clearance
        near = None if speed is None else self.pruner.position_reach(z, inputs, speed)
        reach = self.pruner.reach(z, inputs)
        # a row tightened by c binds c sooner: keep the rows within the reach plus c; _step
        # found no barrier violated at z (violates) before it asked for the safe set
        polytope = approximate_safe_set_unchecked(
            z, barriers, self.params.beta, reach=None if reach is None else reach + c,
            output_dim=m, position_reach=None if near is None else near + c,
            keep_in_checked=True,
        )  # fmt: skip
        return polytope.tightened(c) if c else polytope

    def _hint(self, u_nominal: Array) -> Array | None:
        """The backup maneuver's hint: the nominal clipped into the box (None without one)."""
        return self.model.clip_input(u_nominal) if all_finite(u_nominal) else None

    def _input(
        self, x: Array, z: Array, outcome: QPOutcome, barriers: tuple[Barrier, ...], u_nom: Array
    ) -> tuple[Array, FilterStatus]:
        """``u = psi^-1(z_t, v_0*)`` of a solved QP (its plan kept for the tail), else the
        fallback's input."""
        if outcome.plan is None:
            return self.fallback.apply(x, z, barriers, self._hint(u_nom))
        self.fallback.store(outcome.plan.v)
        u = self.model.clip_input(self.model.physical_input(z, outcome.plan.v[0]))
        return u, FilterStatus.OPTIMAL

    def _result(
        self,
        x: Array,
        u: Array,
        u_nominal: Array,
        status: FilterStatus,
        outcome: QPOutcome,
        start: float,
        polytope: Polytope | None = None,
        safe_set_ms: float = 0.0,
        qp_ms: float = 0.0,
    ) -> FilterResult:
        plan = outcome.plan
        return FilterResult(
            u=u,
            v=partial(self.model.flat_input, x.copy(), u),  # psi(x, u) when first read
            u_nominal=u_nominal,
            status=status,
            solver_status=outcome.status,
            xi=float("nan") if plan is None else plan.xi,
            objective=outcome.objective,
            z_plan=None if plan is None else plan.z,
            v_plan=None if plan is None else plan.v,
            polytope=polytope,
            safe_set_ms=safe_set_ms,
            qp_ms=qp_ms,
            total_ms=1e3 * (perf_counter() - start),
        )


class FMPCCBF(_FMPCBase):
    """FMPC-CBF safety filter (paper eq. 11, math.md section 6).

    Each call, at the flat state ``z_t = phi^-1(x_t)`` with nominal flat input
    ``vbar = psi(x_t, u_nominal)``, builds the safe-set polytope ``{z : A z <= b}`` (unit rows,
    ``h_i(z) = b_i - c - a_i^T z`` with the clearance ``c``, 0 in the paper; Section III) and
    solves the QP

        minimise over v_0..v_{N-1}, z_1..z_N, xi
            1/2 eta ||v_0 - vbar||^2 + 1/2 sum_{k=1}^{N-1} ||v_k||^2 - eps xi
        subject to
            z_0 = z_t,   0 <= xi <= xi_max,
            z_{k+1} = F_d z_k + G_d v_k                          k = 0..N-1   (eq. 6)
            h_i(z_{k+1}) - (1 - alpha) h_i(z_k) >= xi             every row i, k = 0..N-1
            H(z_t) v_k <= g(z_t)                                  k = 0..N-1   (eq. 16)
            G z_k <= h          (model.state_constraints(z_t))    k = 1..N

    (the CBF row is ``Delta h_i >= -alpha h_i + xi`` rearranged; the input polytope is built at
    ``z_t`` by ``model.input_polytope`` and frozen over the horizon, exact at ``k = 0``). The
    applied input is ``u = psi^-1(z_t, v_0*)``, clipped into the box only by the solver's
    tolerance. With ``prune=True`` rows and steps that cannot bind are dropped before solving
    (``fmpc_shield.qp.pruning``): the optimum is unchanged.

    If the QP is not solved the ``j``-th call since the last solved QP applies that plan's
    ``v_j`` mapped at the current state and clipped (``BACKUP_PLAN_TAIL``, ``j = 1..N-1``),
    then the backup maneuver (``BACKUP_MANEUVER``, ``fmpc_shield.filters.fallback``); a state
    with some ``h_j(z_t) < 0`` gets the backup maneuver with ``UNSAFE_STATE``.
    ``FilterResult.solver_status`` records the solver's outcome (with the default backend,
    ``"infeasible (daqp)"`` is DAQP's trusted verdict and a ``" (piqp)"`` suffix marks a QP its
    PIQP fallback answered; ``backend.counts`` counts them; ``"fault: ..."``: ``solver_fault``).

    Args:
        model: the flat plant.
        dt: sample time (s); it and the next six as in ``MPCParams`` (paper defaults).
        horizon: ``N``.
        alpha: the CBF rate.
        eps: the slack reward.
        eta: the weight of the nominal input.
        xi_max: the slack bound.
        beta: the safe-set stretch along the motion.
        solver: a backend name of ``fmpc_shield.qp.backends`` or a ``QPBackend``: ``"daqp"``
            (default: DAQP cold on the condensed form, the states eliminated and the inputs in
            the box coordinates of ``V(z_t)``, PIQP behind it; ``fmpc_shield.qp.backends.daqp``),
            ``"piqp"`` (persistent PIQP on the reduced form, the inputs eliminated through
            the dynamics) or ``"qpsolvers"`` (the reference: the row form through
            ``qpsolvers.solve_problem``, a new solver every call).
        solver_options: the backend's settings: DAQP settings for ``"daqp"`` (over DAQP's
            defaults; ``piqp``: the fallback's PIQP settings); PIQP settings for ``"piqp"``
            (over ``fmpc_shield.qp.backends.piqp.DEFAULT_PIQP_SETTINGS``); for
            ``"qpsolvers"``, ``solver`` (a ``qpsolvers`` solver name, default ``"piqp"``)
            and that solver's settings, e.g. ``{"solver": "clarabel"}``.
        backup: the backup policy (``BackupPolicy``); default
            ``fmpc_shield.certificates.backup.default_backup(model, dt=dt)``.
        prune: drop the rows and steps that cannot bind before solving (default True; False
            solves with every row of the safe-set polytope, as the paper does).
        clearance: distance (m) the CBF rows keep from the barriers, ``h_i(z) - clearance``
            in place of ``h_i(z)`` (``MPCParams``; default 0, the paper's filter).

    Attributes:
        last_timing: a ``StepTiming`` of the last call.
    """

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
        solver: str | QPBackend = "daqp",
        solver_options: dict[str, Any] | None = None,
        backup: BackupPolicy | None = None,
        *,
        prune: bool = True,
        clearance: float = 0.0,
    ) -> None:
        model = _flat_model(model)
        p = MPCParams(dt, horizon, alpha, eps, eta, xi_max, beta, clearance)
        objective = TrackingObjective(p.eta, p.eps, p.horizon, model.output_dim, model.flat_dim)
        super().__init__(model, p, objective, solver, solver_options, backup, prune)

    def filter_flat(
        self, z: ArrayLike, v_nominal: ArrayLike, barriers: Iterable[Barrier]
    ) -> FilterResult:
        """Filter a flat nominal input ``v_nominal`` (as the paper's LQR gives it) at ``z``.

        ``FilterResult.u_nominal`` is ``psi^-1(z, v_nominal)`` (possibly outside the box).
        """
        start = perf_counter()
        model = self.model
        z = finite_array(z, "z", shape=(model.flat_dim,))
        v_nominal = finite_array(v_nominal, "v_nominal", shape=(model.output_dim,))
        barriers = barrier_tuple(barriers)
        x = model.from_flat(z)
        u_nominal = model.physical_input(z, v_nominal)
        return self._step(x, z, v_nominal, u_nominal, barriers, start)


class FMPCCLFCBF(_FMPCBase):
    """FMPC-CLF-CBF controller (paper eq. 12, math.md section 7).

    Regulates to the flat goal ``zbar`` with ``zt = z - zbar``, solving each step

        minimise over v_0..v_{N-1}, z_1..z_N, xi
            1/2 sum_{k=0}^{N-1} (zt_k^T Q_c zt_k + v_k^T R_c v_k) + zt_N^T P_c zt_N - eps xi
        subject to the constraints of eq. 11 (see ``FMPCCBF``),

    with ``P_c`` the DARE solution for ``(F_d, G_d, Q_c, R_c)`` (``fmpc_shield.qp.objective.
    CLFObjective``; the terminal term as printed, without the 1/2). ``eta`` is unused. Safe set,
    pruning, backends, fallbacks and statuses are as for ``FMPCCBF``. ``control(x, barriers)``
    has no nominal input (``FilterResult.u_nominal`` is NaN, the backup maneuver gets no
    ``u_hint``); ``filter(x, u_nominal, barriers)`` solves the same QP and only records
    ``u_nominal`` and hands it, clipped, to the backup maneuver as its hint.

    The arguments ``model``, ``dt``, ``horizon``, ``alpha``, ``eps``, ``eta``, ``xi_max``,
    ``beta``, ``solver``, ``solver_options``, ``backup``, ``prune`` and ``clearance`` are as for
    ``FMPCCBF``.

    Args:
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
        solver: str | QPBackend = "daqp",
        solver_options: dict[str, Any] | None = None,
        backup: BackupPolicy | None = None,
        Q_c: ArrayLike | None = None,
        R_c: ArrayLike | None = None,
        *,
        prune: bool = True,
        clearance: float = 0.0,
    ) -> None:
        model = _flat_model(model)
        p = MPCParams(dt, horizon, alpha, eps, eta, xi_max, beta, clearance)
        n, m = model.flat_dim, model.output_dim
        if Q_c is None:
            Q_c = 1e-5 * np.diag([2.0] * m + [1.0] * (n - m))
        if R_c is None:
            R_c = 0.003 * np.eye(m)
        Fd, Gd = model.discretization(p.dt)
        objective = CLFObjective(goal, Q_c, R_c, p.eps, p.horizon, Fd, Gd)
        super().__init__(model, p, objective, solver, solver_options, backup, prune)
        self.goal = objective.goal

    def control(self, x: ArrayLike, barriers: Iterable[Barrier]) -> FilterResult:
        """Solve eq. 12 at physical state ``x`` and return the input to apply."""
        start = perf_counter()
        model = self.model
        x = finite_array(x, "x", shape=(model.state_dim,))
        barriers = barrier_tuple(barriers)
        z = model.to_flat(x)
        u_nominal = np.full(model.input_dim, np.nan)
        return self._step(x, z, None, u_nominal, barriers, start)

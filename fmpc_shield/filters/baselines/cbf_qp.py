"""A one-step CBF-QP on the control-affine car, with a second-order (HOCBF) barrier.

The car of eq. 13 (``fmpc_shield.models.ackermann``) takes ``u = (s_c, kappa_c)``, a speed and a
curvature command. Written in the acceleration and the turn rate,

    w = (a, omega) = (s', theta') = (a_s s + b_s s_c, s kappa_c),

it is the control-affine dynamic unicycle on ``x = (px, py, theta, s)``:

    x' = f(x) + g(x) w,   f = (s cos theta, s sin theta, 0, 0),
                          g = [[0, 0], [0, 0], [0, 1], [1, 0]]

and the map is affine and invertible at every ``s > 0``: ``s_c = (a - a_s s) / b_s``,
``kappa_c = omega / s``; the input box becomes the box
``a in a_s s + b_s [s_min, s_max]``, ``omega in s [kappa_min, kappa_max]``.

A position barrier ``h(p)`` has relative degree 2 in ``w``. With ``e = (cos theta, sin theta)``
and ``e_perp = (-sin theta, cos theta)``:

    h'  = s grad h . e
    h'' = s^2 e^T Hess h e + (grad h . e) a + s (grad h . e_perp) omega = d(x) + l(x) . w

The HOCBF with linear class-K functions ``alpha_1(h) = p1 h``, ``alpha_2(psi) = p2 psi``
(``psi_1 = h' + p1 h``, ``psi_1' + p2 psi_1 >= 0``) is the exponential CBF
``h'' + k1 h' + k0 h >= 0`` with ``k1 = p1 + p2``, ``k0 = p1 p2``; the defaults ``p1 = 0.8``,
``p2 = 0.9`` are the ECBF baseline's ``K_alpha = [0.72, 1.70]`` (``fmpc_shield.filters.ecbf``).
Each step solves, at the state ``x`` and for the nominal ``u_nom`` (``w_nom`` its image),

    minimise_w   ||D (w - w_nom)||^2
    subject to   -l_j(x) . w <= d_j(x) + k1 h_j'(x) + k0 h_j(x)        for every barrier j
                 a_s s + b_s s_min <= a <= a_s s + b_s s_max,   s kappa_min <= omega <= s kappa_max

with ``D = diag(1 / (b_s (s_max - s_min)), 1 / (s (kappa_max - kappa_min)))``, so that
``D (w - w_nom) = (u - u_nom) / (u_max - u_min)``: the intervention in the physical
input, scaled by the box. Rows are scaled to unit ``|l_j|``; a row with ``l_j = 0`` (the
position at a barrier's stationary point) is a constant test. The relaxed form
(``relaxed=True``) adds a slack ``delta_j >= 0`` to each row (``-l_j . w - delta_j <= ...``) and
``rho sum_j delta_j^2`` to the objective, so it is always feasible; ``FilterResult.xi`` is then
the largest slack.

Hard rows that cannot all hold (an infeasible QP), a solver's error, or an answer that is not
finite or breaks the rows are a counted failure: the nominal input, clipped into the box, is
applied with ``FilterStatus.BACKUP_MANEUVER`` (a baseline has no backup maneuver of its own:
its fallback is the nominal) and the solver's outcome in ``solver_status``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import qpsolvers
from numpy.typing import NDArray

from fmpc_shield._validate import nonnegative_float, positive_float
from fmpc_shield.barriers import Barrier
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.filters.baselines.planar import planar_specs
from fmpc_shield.filters.protocol import CheckedEntry
from fmpc_shield.filters.result import FilterResult, FilterStatus
from fmpc_shield.models.ackermann import Ackermann

__all__ = ["CBFQP", "CBFQPParams", "HOCBFRows"]

Array = NDArray[np.float64]

#: A row whose ``|l|`` is below this does not depend on ``w``: a constant test.
_DEGENERATE_GAIN = 1e-12
#: Relative tolerance on a solver's answer against the rows and the box.
_ROW_TOL = 1e-6


@dataclass(frozen=True)
class CBFQPParams:
    """The CBF-QP's settings.

    Attributes:
        p1, p2: the HOCBF's class-K rates (1/s), ``> 0``: ``k1 = p1 + p2``, ``k0 = p1 p2``.
        relaxed: add a slack to every row (always feasible), penalised by ``slack_penalty``.
        slack_penalty: ``rho``, ``> 0``.
        margin: grow keep-outs and shrink keep-ins by this (m), ``>= 0``
            (``fmpc_shield.filters.baselines.planar``).
        solver: a ``qpsolvers`` solver name, installed (``qpsolvers.available_solvers``).
    """

    p1: float = 0.8
    p2: float = 0.9
    relaxed: bool = False
    slack_penalty: float = 1e4
    margin: float = 0.0
    solver: str = "daqp"

    def __post_init__(self) -> None:
        object.__setattr__(self, "p1", positive_float(self.p1, "p1"))
        object.__setattr__(self, "p2", positive_float(self.p2, "p2"))
        if not isinstance(self.relaxed, bool):
            raise ArgumentTypeError(f"relaxed must be a bool, got {self.relaxed!r}")
        object.__setattr__(
            self, "slack_penalty", positive_float(self.slack_penalty, "slack_penalty")
        )
        object.__setattr__(self, "margin", nonnegative_float(self.margin, "margin"))
        if self.solver not in qpsolvers.available_solvers:
            raise InvalidArgumentError(
                f"solver must be an installed qpsolvers solver, one of "
                f"{sorted(qpsolvers.available_solvers)}, got {self.solver!r}"
            )

    @property
    def k0(self) -> float:
        return self.p1 * self.p2

    @property
    def k1(self) -> float:
        return self.p1 + self.p2


@dataclass(frozen=True)
class HOCBFRows:
    """The HOCBF rows at one state, ``J`` barriers: ``h_j'' = drift_j + gain_j . w``.

    Attributes:
        h, h_dot: ``h_j`` and ``h_j'``, shape ``(J,)``.
        drift: ``s^2 e^T Hess h_j e``, shape ``(J,)``.
        gain: ``l_j = (grad h_j . e, s grad h_j . e_perp)``, shape ``(J, 2)``.
        rhs: ``d_j + k1 h_j' + k0 h_j``: the row is ``-l_j . w <= rhs_j``, shape ``(J,)``.
    """

    h: Array
    h_dot: Array
    drift: Array
    gain: Array
    rhs: Array


class CBFQP(CheckedEntry):
    """One-step CBF-QP safety filter on the control-affine car (module docstring: the QP).

    Args:
        model: the Ackermann car.
        p1, p2, relaxed, slack_penalty, margin, solver: ``CBFQPParams``.
        solver_options: keyword arguments for ``qpsolvers.solve_problem``.
    """

    def __init__(
        self,
        model: Ackermann,
        p1: float = 0.8,
        p2: float = 0.9,
        relaxed: bool = False,
        slack_penalty: float = 1e4,
        margin: float = 0.0,
        solver: str = "daqp",
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(model, Ackermann):
            raise ArgumentTypeError(
                f"CBFQP: model must be an Ackermann, got {type(model).__name__}"
            )
        if solver_options is not None and not isinstance(solver_options, dict):
            raise ArgumentTypeError(
                f"solver_options must be a dict or None, got {type(solver_options).__name__}"
            )
        self.model = model
        self.params = CBFQPParams(p1, p2, relaxed, slack_penalty, margin, solver)
        self.solver_options = dict(solver_options or {})

    def reset(self) -> None:
        """No per-episode state."""

    # -- the affine form ---------------------------------------------------------------------

    def to_affine(self, x: Array, u: Array) -> Array:
        """``w = (a_s s + b_s s_c, s kappa_c)``, shape ``(2,)``."""
        m, s = self.model, float(x[3])
        return np.array([m.a_s * s + m.b_s * float(u[0]), s * float(u[1])])

    def from_affine(self, x: Array, w: Array) -> Array:
        """``u = ((a - a_s s) / b_s, omega / s)``, the inverse of ``to_affine`` at ``x``."""
        m, s = self.model, float(x[3])
        return np.array([(float(w[0]) - m.a_s * s) / m.b_s, float(w[1]) / s])

    def affine_box(self, x: Array) -> tuple[Array, Array]:
        """The input box's image at ``x``: ``(w_min, w_max)``."""
        m = self.model
        return self.to_affine(x, m.input_lower), self.to_affine(x, m.input_upper)

    def rows(self, x: Array, barriers: tuple[Barrier, ...]) -> HOCBFRows:
        """The HOCBF rows of every barrier at ``x`` (see ``HOCBFRows``).

        Raises:
            UnsupportedBarrierError: a kind the baselines do not take (``planar``).
        """
        specs = planar_specs(barriers, self.params.margin)
        J = len(specs)
        p, theta, s = x[:2], float(x[2]), float(x[3])
        e = np.array([math.cos(theta), math.sin(theta)])
        e_perp = np.array([-e[1], e[0]])
        h, h_dot, drift, gain = np.empty(J), np.empty(J), np.empty(J), np.empty((J, 2))
        for j, spec in enumerate(specs):
            g, H = spec.grad_hess(p)
            h[j] = spec.h(p)
            h_dot[j] = s * float(g @ e)
            drift[j] = s * s * float(e @ H @ e)
            gain[j] = (float(g @ e), s * float(g @ e_perp))
        rhs = drift + self.params.k1 * h_dot + self.params.k0 * h
        return HOCBFRows(h, h_dot, drift, gain, rhs)

    # -- the filter --------------------------------------------------------------------------

    def _filter(
        self, x: Array, u_nominal: Array, barriers: tuple[Barrier, ...], start: float
    ) -> FilterResult:
        rows = self.rows(x, barriers)
        qp_start = time.perf_counter()
        w, status, slack, objective = self._solve(x, u_nominal, rows)
        model = self.model
        if w is None:
            u, flag = model.clip_input(u_nominal), FilterStatus.BACKUP_MANEUVER
        else:  # the box holds up to the solver's tolerance: clip the residue
            u, flag = model.clip_input(self.from_affine(x, w)), FilterStatus.OPTIMAL
        qp_ms = 1e3 * (time.perf_counter() - qp_start)
        return FilterResult(
            u=u,
            v=lambda: model.flat_input(x, u),
            u_nominal=u_nominal,
            status=flag,
            solver_status=status,
            xi=slack,
            objective=objective,
            qp_ms=qp_ms,
            total_ms=1e3 * (time.perf_counter() - start),
        )

    def qp(self, x: Array, u_nominal: Array, rows: HOCBFRows) -> qpsolvers.Problem | None:
        """The QP in qpsolvers' form over ``w`` (then the slacks, when relaxed); None when a
        degenerate hard row fails (the QP is infeasible)."""
        m, prm = self.model, self.params
        s = float(x[3])
        (s_lo, s_hi), (k_lo, k_hi) = m.speed_range, m.curvature_range
        weight = np.array([1.0 / (m.b_s * (s_hi - s_lo)), 1.0 / (s * (k_hi - k_lo))]) ** 2
        w_nom = self.to_affine(x, u_nominal)
        lo, hi = self.affine_box(x)
        G, rhs = -rows.gain, rows.rhs.copy()
        norms = np.linalg.norm(G, axis=1)
        live = norms > _DEGENERATE_GAIN
        G[live] /= norms[live, None]
        rhs[live] /= norms[live]
        if not prm.relaxed:
            if np.any(rhs[~live] < 0.0):
                return None
            G, rhs = G[live], rhs[live]
            P, q = np.diag(2.0 * weight), -2.0 * weight * w_nom
            if len(rhs) == 0:  # the box alone: qpsolvers takes no empty rows
                return qpsolvers.Problem(P, q, lb=lo, ub=hi)
            return qpsolvers.Problem(P, q, G, rhs, lb=lo, ub=hi)
        J = len(rhs)
        P = np.diag(np.concatenate([2.0 * weight, np.full(J, 2.0 * prm.slack_penalty)]))
        q = np.concatenate([-2.0 * weight * w_nom, np.zeros(J)])
        lb = np.concatenate([lo, np.zeros(J)])
        ub = np.concatenate([hi, np.full(J, np.inf)])
        if J == 0:
            return qpsolvers.Problem(P, q, lb=lb, ub=ub)
        return qpsolvers.Problem(P, q, np.hstack([G, -np.eye(J)]), rhs, lb=lb, ub=ub)

    def _solve(
        self, x: Array, u_nominal: Array, rows: HOCBFRows
    ) -> tuple[Array | None, str, float, float]:
        """``(w or None, solver status, largest slack, objective)``."""
        nan = float("nan")
        problem = self.qp(x, u_nominal, rows)
        if problem is None:
            return None, "infeasible", nan, nan
        try:
            sol = qpsolvers.solve_problem(problem, solver=self.params.solver, **self.solver_options)
        except Exception as exc:  # a solver's own failure is a counted failure, not a crash
            return None, f"error: {type(exc).__name__}: {exc}", nan, nan
        if not sol.found or sol.x is None:
            return None, "infeasible", nan, nan
        y = np.asarray(sol.x, float)
        if y.shape != problem.q.shape or not np.all(np.isfinite(y)):
            return None, "error: a malformed answer", nan, nan
        if problem.G is not None and np.any(
            problem.G @ y - problem.h > _ROW_TOL * (1.0 + np.abs(problem.h))
        ):
            return None, "error: the answer breaks the CBF rows", nan, nan
        lb, ub = problem.lb, problem.ub
        if np.any(y < lb - _ROW_TOL * (1.0 + np.abs(lb))) or np.any(
            y > ub + _ROW_TOL * (1.0 + np.abs(np.where(np.isfinite(ub), ub, 0.0)))
        ):
            return None, "error: the answer leaves the input box", nan, nan
        w, delta = y[:2], y[2:]
        d = (self.from_affine(x, w) - u_nominal) / (self.model.input_upper - self.model.input_lower)
        objective = float(d @ d + self.params.slack_penalty * (delta @ delta))
        slack = float(np.max(delta, initial=0.0)) if self.params.relaxed else nan
        return w, "solved", slack, objective

"""A nonlinear MPC-CBF safety filter in CasADi + IPOPT on the car's own nonlinear model.

The approach of the paper's reference [6] and of safe-control-gym's model predictive safety
filter, written for the comparison: the car of eq. 13 (``fmpc_shield.models.ackermann``),
``x = (px, py, theta, s)``, ``u = (s_c, kappa_c)``, predicted with its exact step
``x_{k+1} = F(x_k, u_k)`` (``Ackermann.step``: the input held for ``dt``; the speed relaxes to
``s_ss = -(b_s / a_s) s_c`` over the arc length ``L = s_ss dt + (s_k - s_ss) expm1(a_s dt) /
a_s``, the heading turns by ``kappa L`` and the position moves along the chord
``L sinc(kappa L / 2) (cos, sin)(theta_k + kappa L / 2)``; ``sinc`` as its Taylor series to
machine precision over the box, so that the NLP has no branch). Each step solves

    minimise_{x_0..x_N, u_0..u_{N-1}}
        ||W (u_0 - u_nom)||^2 + sigma sum_{k=0}^{N-2} ||W (u_{k+1} - u_k)||^2
    subject to
        x_0 = x,   x_{k+1} = F(x_k, u_k),   u_min <= u_k <= u_max          k = 0..N-1
        h_j(x_{k+1}) >= (1 - gamma) h_j(x_k)                 every barrier j, k = 0..N-1

with ``W = diag(1 / (u_max - u_min))`` (the intervention scaled by the input box), ``sigma``
the smoothness weight, and the discrete-time CBF condition of eq. 11 with the FMPC-CBF filter's
rate (``gamma = MPCParams.alpha = 0.8``) on each barrier's own ``h`` (``planar``: circles,
ellipses, planar capsules, keep-in ellipses; a margin grows the keep-outs and shrinks the
keep-ins, 0 by default as the FMPC-CBF filter's clearance for the car). Each ``h_j`` enters
divided by ``|scale|`` (a capsule's by ``r^2``): the condition is unchanged by a positive factor,
and IPOPT sees constraints of one size.

The NLP is built once per count of quadratic and capsule barriers (their numbers are
parameters) and warm-started from the previous solution shifted by one step (its inputs
``u_1..u_{N-1}, u_{N-1}``, the states rolled out from ``x`` with them, and IPOPT's multipliers
shifted alike: ``WARM_START``); a cold start holds the clipped nominal. IPOPT runs silent
(``print_level 0``, ``print_time`` off) with at most ``max_iter`` iterations
(``fmpc_shield.filters.baselines.nlp`` builds the NLP). A solve that does not succeed, or
whose answer breaks the dynamics or the CBF rows beyond tolerance, is a normal event: the
filter applies the next input of the last solved plan (``FilterStatus.BACKUP_PLAN_TAIL``,
``fallback="plan_tail"``) while it lasts, else the nominal input clipped into the box
(``FilterStatus.BACKUP_MANEUVER``: a baseline has no backup maneuver of its own), with IPOPT's
outcome in ``solver_status``. A solved step returns the plan in flat coordinates (``z_plan``,
``v_plan``), so a gatekeeper certifies it.

casadi is imported by the constructor (the ``baselines`` extra; ``import_casadi`` names the
extra when it is missing), so importing this module needs no casadi.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._validate import nonnegative_float, positive_float, positive_int
from fmpc_shield.barriers import Barrier
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.filters.baselines.nlp import CarNLP, build_nlp, import_casadi
from fmpc_shield.filters.baselines.planar import CapsuleSpec, QuadraticSpec, planar_specs
from fmpc_shield.filters.protocol import CheckedEntry
from fmpc_shield.filters.result import FilterResult, FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.qp.params import MPCParams

__all__ = ["FALLBACKS", "NMPCCBF", "WARM_START", "NMPCParams", "NMPCSolve", "import_casadi"]

Array = NDArray[np.float64]

#: What a failed solve applies: the last plan's next input (then the nominal), or the nominal.
FALLBACKS = ("plan_tail", "nominal")
#: IPOPT's outcomes, as ``FilterResult.solver_status`` words them.
_OUTCOMES = {
    "Solve_Succeeded": "solved",
    "Solved_To_Acceptable_Level": "solved",
    "Infeasible_Problem_Detected": "infeasible",
    "Maximum_Iterations_Exceeded": "max_iter",
}
#: IPOPT's options for a start from the shifted primal and dual solution (a cold start gets
#: the same: it begins from the nominal held, close to optimal where no barrier binds).
WARM_START = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
    "warm_start_slack_bound_push": 1e-6,
    "mu_init": 1e-5,
}


@dataclass(frozen=True)
class NMPCParams:
    """The NMPC-CBF's settings (the NLP of the module docstring).

    Attributes:
        dt: the control period (s), ``> 0``: the prediction's step.
        horizon: ``N >= 1``.
        gamma: the discrete CBF rate, ``0 < gamma <= 1``.
        margin: grow keep-outs and shrink keep-ins by this (m), ``>= 0``.
        smoothness: ``sigma >= 0``, the weight of the input changes along the plan.
        max_iter: IPOPT's iteration cap, ``>= 1``.
        tol: IPOPT's convergence tolerance, ``> 0``.
        fallback: one of ``FALLBACKS``.
    """

    dt: float
    horizon: int = 50
    gamma: float = MPCParams.alpha
    margin: float = 0.0
    smoothness: float = 1e-2
    max_iter: int = 100
    tol: float = 1e-6
    fallback: str = "plan_tail"

    def __post_init__(self) -> None:
        object.__setattr__(self, "dt", positive_float(self.dt, "dt"))
        object.__setattr__(self, "horizon", positive_int(self.horizon, "horizon"))
        gamma = positive_float(self.gamma, "gamma")
        if gamma > 1.0:
            raise InvalidArgumentError(f"gamma must satisfy 0 < gamma <= 1, got {gamma}")
        object.__setattr__(self, "gamma", gamma)
        object.__setattr__(self, "margin", nonnegative_float(self.margin, "margin"))
        object.__setattr__(self, "smoothness", nonnegative_float(self.smoothness, "smoothness"))
        object.__setattr__(self, "max_iter", positive_int(self.max_iter, "max_iter"))
        object.__setattr__(self, "tol", positive_float(self.tol, "tol"))
        if self.fallback not in FALLBACKS:
            raise InvalidArgumentError(
                f"fallback must be one of {FALLBACKS}, got {self.fallback!r}"
            )


@dataclass(frozen=True)
class NMPCSolve:
    """What the last call's solve did.

    Attributes:
        return_status: IPOPT's own word (``"Solve_Succeeded"``, ...), or why the plan was refused.
        iterations: IPOPT's iterations.
        solve_ms: wall time of the NLP solve (ms), the warm start's rollout included.
        built: True when the call built a new NLP (a new count of barriers).
    """

    return_status: str
    iterations: int
    solve_ms: float
    built: bool


class NMPCCBF(CheckedEntry):
    """Nonlinear MPC-CBF safety filter for the Ackermann car (module docstring: the NLP).

    Args:
        model: the Ackermann car.
        dt, horizon, gamma, margin, smoothness, max_iter, tol, fallback: ``NMPCParams``.
        ipopt_options: more IPOPT options (``{"max_wall_time": 0.2}``); they may not switch
            printing back on.

    Raises:
        ImportError: casadi is not installed (the message names the ``baselines`` extra).
    """

    def __init__(
        self,
        model: Ackermann,
        dt: float,
        horizon: int = 50,
        gamma: float = MPCParams.alpha,
        margin: float = 0.0,
        smoothness: float = 1e-2,
        max_iter: int = 100,
        tol: float = 1e-6,
        fallback: str = "plan_tail",
        ipopt_options: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(model, Ackermann):
            raise ArgumentTypeError(
                f"NMPCCBF: model must be an Ackermann, got {type(model).__name__}"
            )
        self.params = NMPCParams(dt, horizon, gamma, margin, smoothness, max_iter, tol, fallback)
        if ipopt_options is not None and not isinstance(ipopt_options, dict):
            raise ArgumentTypeError(
                f"ipopt_options must be a dict or None, got {type(ipopt_options).__name__}"
            )
        extra = dict(ipopt_options or {})
        loud = [k for k in extra if k in ("print_level", "sb", "print_user_options")]
        if loud:
            raise InvalidArgumentError(
                f"ipopt_options must not set {loud}: the filter runs IPOPT silent"
            )
        self._ca = import_casadi()
        self.model = model
        self._ipopt = {
            "print_level": 0,
            "sb": "yes",
            "max_iter": self.params.max_iter,
            "tol": self.params.tol,
            **WARM_START,
            **extra,
        }
        self._lo, self._hi = model.input_lower, model.input_upper
        self._nlps: dict[tuple[int, int], CarNLP] = {}
        self._plan: tuple[Array, Array] | None = None
        self._age = 0
        #: The last solve's multipliers, with its NLP's key (barrier counts).
        self._lam: tuple[tuple[int, int], Array, Array] | None = None
        #: What the last call's solve did (None before the first call).
        self.last_solve: NMPCSolve | None = None

    def __getstate__(self) -> dict[str, Any]:
        """A copy or a pickle keeps the settings, the plan and the multipliers, not the built
        NLPs (CasADi's objects): they are built again on first use, and the copy goes on as
        the original does (``FMPCShield`` records a deep copy of its arguments, and worker
        processes receive pickles)."""
        state = self.__dict__.copy()
        state.update(_ca=None, _nlps={})
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._ca = import_casadi()

    def reset(self) -> None:
        """Forget the stored plan (the warm start and the tail); the built NLPs are kept."""
        self._plan, self._age, self.last_solve, self._lam = None, 0, None, None

    @property
    def last_plan(self) -> tuple[Array, Array] | None:
        """The last solved plan ``(x_0..x_N (N + 1, 4), u_0..u_{N-1} (N, 2))``, or None."""
        return self._plan

    # -- the filter --------------------------------------------------------------------------

    def _filter(
        self, x: Array, u_nominal: Array, barriers: tuple[Barrier, ...], start: float
    ) -> FilterResult:
        specs = planar_specs(barriers, self.params.margin)
        quads = [s for s in specs if isinstance(s, QuadraticSpec)]
        caps = [s for s in specs if isinstance(s, CapsuleSpec)]
        model, N = self.model, self.params.horizon
        u_nom = model.clip_input(u_nominal)
        solve_start = time.perf_counter()
        built = (len(quads), len(caps)) not in self._nlps
        nlp = self._nlp(len(quads), len(caps))
        w0 = self._warm_start(x, u_nom)
        lbx = np.concatenate([np.full(4 * (N + 1), -np.inf), np.tile(self._lo, N)])
        ubx = np.concatenate([np.full(4 * (N + 1), np.inf), np.tile(self._hi, N)])
        lbx[:4] = ubx[:4] = x
        lbg = np.zeros(nlp.n_dyn + nlp.n_cbf)
        ubg = np.concatenate([np.zeros(nlp.n_dyn), np.full(nlp.n_cbf, np.inf)])
        p = CarNLP.parameters(u_nom, quads, caps)
        duals = self._duals(nlp)
        sol = nlp.solver(x0=w0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=p, **duals)
        stats = nlp.solver.stats()
        raw = str(stats.get("return_status", "unknown"))
        outcome = _OUTCOMES.get(raw, f"error: {raw}")
        w = np.asarray(sol["x"], float).ravel()
        g = np.asarray(sol["g"], float).ravel()
        if outcome == "solved" and not nlp.holds(w, g):
            outcome, raw = "error: the plan breaks its rows", "plan refused"
        solve_ms = 1e3 * (time.perf_counter() - solve_start)
        self.last_solve = NMPCSolve(raw, int(stats.get("iter_count", -1)), solve_ms, built)
        if outcome == "solved":
            X = w[: 4 * (N + 1)].reshape(N + 1, 4)
            U = np.clip(w[4 * (N + 1) :].reshape(N, 2), self._lo, self._hi)
            self._plan, self._age = (X, U), 0
            key = (nlp.n_quad, nlp.n_cap)
            self._lam = (key, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
            u, status = U[0].copy(), FilterStatus.OPTIMAL
            z_plan, v_plan = model.to_flat(X), model.flat_input(X[:-1], U)
            objective = float(np.asarray(sol["f"], float).ravel()[0])
        else:
            u, status = self._fallback(u_nom)
            z_plan = v_plan = None
            objective = float("nan")
        return FilterResult(
            u=u,
            v=lambda: model.flat_input(x, u),
            u_nominal=u_nominal,
            status=status,
            solver_status=outcome,
            objective=objective,
            z_plan=z_plan,
            v_plan=v_plan,
            qp_ms=solve_ms,
            total_ms=1e3 * (time.perf_counter() - start),
        )

    def _fallback(self, u_nom: Array) -> tuple[Array, FilterStatus]:
        """The input of a failed solve (``fallback``), and its status."""
        plan, j = self._plan, self._age + 1
        if self.params.fallback == "plan_tail" and plan is not None and j < self.params.horizon:
            self._age = j
            return plan[1][j].copy(), FilterStatus.BACKUP_PLAN_TAIL
        self._plan, self._age, self._lam = None, 0, None
        return u_nom, FilterStatus.BACKUP_MANEUVER

    def _duals(self, nlp: CarNLP) -> dict[str, Array]:
        """The last solve's multipliers shifted by one step (its NLP's), or none."""
        if self._lam is None or self._lam[0] != (nlp.n_quad, nlp.n_cap) or self._age != 0:
            return {}
        return nlp.shifted_duals(self._lam[1], self._lam[2])

    def _warm_start(self, x: Array, u_nom: Array) -> Array:
        """The shifted plan's inputs (or the nominal held), the states rolled out from ``x``."""
        N = self.params.horizon
        if self._plan is None:
            U = np.tile(u_nom, (N, 1))
        else:
            tail = self._plan[1][self._age + 1 :]
            U = np.vstack([tail, np.tile(self._plan[1][-1], (N - len(tail), 1))])
        X = np.empty((N + 1, 4))
        X[0] = x
        for k in range(N):
            X[k + 1] = self.model.step(X[k], U[k], self.params.dt)
        return np.concatenate([X.ravel(), U.ravel()])

    # -- the NLP -----------------------------------------------------------------------------

    def _nlp(self, n_quad: int, n_cap: int) -> CarNLP:
        key = (n_quad, n_cap)
        if key not in self._nlps:
            prm = self.params
            self._nlps[key] = build_nlp(
                self._ca, self.model, prm.dt, prm.horizon, prm.gamma, prm.smoothness, key,
                self._ipopt,
            )  # fmt: skip
        return self._nlps[key]

"""The NMPC-CBF's NLP in CasADi: the car's exact step, the barriers' ``h``, the layout.

``build_nlp`` writes the NLP of ``fmpc_shield.filters.baselines.nmpc_cbf`` (its docstring
states it) for a count of quadratic and capsule barriers, whose numbers are parameters;
``CarNLP`` holds the IPOPT solver and the layout of its variables ``w = (vec X, vec U)``
(``X`` the ``4 x (N + 1)`` states, ``U`` the ``2 x N`` inputs, column by column), its
constraints ``g = (dynamics 4 N, CBF rows J N)`` (the rows step by step, the barriers in
order within a step) and its parameters ``p = (u_nom, quadratics, capsules)``.

casadi is passed in (``import_casadi``), never imported at module level.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.filters.baselines.planar import CapsuleSpec, QuadraticSpec
from fmpc_shield.models.ackermann import Ackermann

__all__ = ["PLAN_TOL", "CarNLP", "build_nlp", "import_casadi", "sinc_terms", "step_expression"]

Array = NDArray[np.float64]

#: Tolerance (relative to ``1 + |value|``) on a solved plan's dynamics and CBF rows.
PLAN_TOL = 1e-5
#: Parameters of one quadratic (``c``, ``E`` row-major, the sign of its scale) and one capsule
#: (``start``, ``end - start``, ``1 / |end - start|^2``, ``r^2``).
_QUAD, _CAP = 7, 6


def import_casadi() -> Any:
    """The ``casadi`` module, or an ``ImportError`` that names the extra that installs it."""
    try:
        import casadi
    except ImportError as exc:
        raise ImportError(
            "NMPCCBF needs casadi, which the 'baselines' extra installs: "
            'pip install "fmpc-shield[baselines]"'
        ) from exc
    return casadi


class CarNLP:
    """One built NLP: the solver and the layout of its variables, constraints, parameters."""

    def __init__(self, solver: Any, n_quad: int, n_cap: int, horizon: int) -> None:
        self.solver = solver
        self.n_quad, self.n_cap, self.horizon = n_quad, n_cap, horizon
        self.n_dyn = 4 * horizon
        self.n_cbf = (n_quad + n_cap) * horizon

    @staticmethod
    def parameters(
        u_nom: Array, quads: list[QuadraticSpec], caps: list[CapsuleSpec]
    ) -> NDArray[np.float64]:
        """``p``: the nominal input, then each quadratic's and each capsule's numbers."""
        rows = [u_nom]
        for q in quads:
            rows.append(np.concatenate([q.center, q.E.ravel(), [math.copysign(1.0, q.scale)]]))
        for c in caps:
            seg = c.end - c.start
            length2 = float(seg @ seg)
            inverse = 0.0 if length2 == 0.0 else 1.0 / length2
            rows.append(np.concatenate([c.start, seg, [inverse, c.radius**2]]))
        return np.concatenate(rows)

    def holds(self, w: Array, g: Array) -> bool:
        """The solved ``w`` meets its dynamics and CBF rows (``g``) to ``PLAN_TOL``."""
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(g))):
            return False
        x = w[: 4 * (self.horizon + 1)]
        dyn = np.max(np.abs(g[: self.n_dyn]), initial=0.0) <= PLAN_TOL * (1.0 + np.abs(x).max())
        return bool(dyn and np.min(g[self.n_dyn :], initial=0.0) >= -PLAN_TOL)

    def shifted_duals(self, lam_x: Array, lam_g: Array) -> dict[str, Array]:
        """A solve's multipliers shifted by one step (the last step's repeated), as IPOPT's
        warm start of the next solve (``lam_x0``, ``lam_g0``)."""
        J, nx = self.n_quad + self.n_cap, 4 * (self.horizon + 1)
        x_part, u_part = lam_x[:nx], lam_x[nx:]
        dyn, cbf = lam_g[: self.n_dyn], lam_g[self.n_dyn :]
        lam_x0 = np.concatenate([x_part[4:], x_part[-4:], u_part[2:], u_part[-2:]])
        lam_g0 = np.concatenate([dyn[4:], dyn[-4:], cbf[J:], cbf[len(cbf) - J :]])
        return {"lam_x0": lam_x0, "lam_g0": lam_g0}


def sinc_terms(model: Ackermann, dt: float) -> int:
    """Terms of ``sinc``'s Taylor series that reach machine precision over the input box."""
    y = 0.5 * max(abs(k) for k in model.curvature_range) * model.max_step_arc(dt)
    terms, term = 1, 1.0  # term n is y^(2n) / (2n + 1)!
    while term >= 1e-17 and terms < 60:
        term *= y * y / ((2 * terms) * (2 * terms + 1))
        terms += 1
    return terms


def step_expression(ca: Any, model: Ackermann, dt: float, terms: int, x: Any, u: Any) -> Any:
    """``Ackermann.step(x, u, dt)`` as a CasADi expression, ``sinc`` as ``terms`` terms of its
    Taylor series (``sinc_terms``): no branch at ``kappa = 0``."""
    s0, s_c, kappa = x[3], u[0], u[1]
    s_ss = (-model.b_s / model.a_s) * s_c
    L = s_ss * dt + (s0 - s_ss) * (math.expm1(model.a_s * dt) / model.a_s)
    turn = kappa * L
    mid = x[2] + 0.5 * turn
    y2 = (0.5 * turn) ** 2
    sinc, term = 0.0, 1.0
    for n in range(terms):  # sum_n (-1)^n y^(2n) / (2n + 1)!
        sinc = sinc + term
        term = term * (-y2) / ((2 * n + 2) * (2 * n + 3))
    chord = L * sinc
    return ca.vertcat(
        x[0] + chord * ca.cos(mid),
        x[1] + chord * ca.sin(mid),
        x[2] + turn,
        s_ss + (s0 - s_ss) * math.exp(model.a_s * dt),
    )


def _quad_h(q: Any) -> Any:
    """``p -> sign ((p - c)^T E (p - c) - 1)``: a quadratic's ``h / |scale|``."""

    def h(p: Any) -> Any:
        d0, d1 = p[0] - q[0], p[1] - q[1]
        form = q[2] * d0 * d0 + (q[3] + q[4]) * d0 * d1 + q[5] * d1 * d1
        return q[6] * (form - 1.0)

    return h


def _cap_h(ca: Any, q: Any) -> Any:
    """``p -> dist(p, segment)^2 / r^2 - 1``: a capsule's ``h / r^2``."""

    def h(p: Any) -> Any:
        r0, r1 = p[0] - q[0], p[1] - q[1]
        t = ca.fmin(ca.fmax((r0 * q[2] + r1 * q[3]) * q[4], 0.0), 1.0)
        d0, d1 = r0 - t * q[2], r1 - t * q[3]
        return (d0 * d0 + d1 * d1) / q[5] - 1.0

    return h


def build_nlp(
    ca: Any,
    model: Ackermann,
    dt: float,
    horizon: int,
    gamma: float,
    smoothness: float,
    counts: tuple[int, int],
    ipopt: dict[str, Any],
) -> CarNLP:
    """The NLP for ``counts = (quadratics, capsules)`` and its IPOPT solver (silent)."""
    n_quad, n_cap = counts
    N = horizon
    X = ca.SX.sym("X", 4, N + 1)
    U = ca.SX.sym("U", 2, N)
    P = ca.SX.sym("P", 2 + _QUAD * n_quad + _CAP * n_cap)
    scale = 1.0 / (model.input_upper - model.input_lower)
    f = ca.sumsqr((U[:, 0] - P[0:2]) * scale)
    if N > 1 and smoothness > 0.0:
        dU = (U[:, 1:] - U[:, :-1]) * ca.repmat(ca.DM(scale), 1, N - 1)
        f = f + smoothness * ca.sumsqr(dU)
    terms = sinc_terms(model, dt)
    dyn = [X[:, k + 1] - step_expression(ca, model, dt, terms, X[:, k], U[:, k]) for k in range(N)]
    hs = [_quad_h(P[2 + _QUAD * j : 2 + _QUAD * (j + 1)]) for j in range(n_quad)]
    base = 2 + _QUAD * n_quad
    hs += [_cap_h(ca, P[base + _CAP * j : base + _CAP * (j + 1)]) for j in range(n_cap)]
    cbf = [h(X[:2, k + 1]) - (1.0 - gamma) * h(X[:2, k]) for k in range(N) for h in hs]
    w = ca.vertcat(ca.vec(X), ca.vec(U))
    g = ca.vertcat(*dyn, *cbf)
    opts = {"ipopt": dict(ipopt), "print_time": False, "error_on_fail": False}
    solver = ca.nlpsol("nmpc_cbf", "ipopt", {"x": w, "f": f, "g": g, "p": P}, opts)
    return CarNLP(solver, n_quad, n_cap, N)

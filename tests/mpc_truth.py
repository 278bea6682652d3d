"""Shared pieces of the tests of the FMPC filters and their stages (``test_mpc*.py``,
``test_input_set.py``, ``test_row_pruner.py``, ``test_qp_forms.py``, ``test_backends.py``,
``test_fallback.py``).

Independent truth: ``dense_qp`` is eq. 11 / eq. 12 written again from the paper (another
variable order, ``z_0`` a variable, the flat dynamics and the input polytope written out from
math.md sections 2-3, see ``oracles``) and solved by Clarabel; ``check_plan`` and
``check_eq11`` check every constraint of eq. 11 on a plan directly. The rest builds problems
(``structure``, ``problem``, ``random_rows``, ``polytopes``) or stands in for parts of a filter
(``FakeBackup``, ``fix_polytope``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from oracles import car_states, chain, flat_state, input_rows, psi, psi_inv
from qpsolvers import Problem, solve_problem

import fmpc_shield.filters.fmpc as mpc
from fmpc_shield.barriers import Circle, KeepInEllipse
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.flat import FlatSystem
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.objective import TrackingObjective
from fmpc_shield.qp.problem import MPCProblem, MPCStructure
from fmpc_shield.qp.pruning import CBFRows
from fmpc_shield.qp.reduced import ReducedMPCQP
from fmpc_shield.qp.sparse import SparseMPCQP
from fmpc_shield.safe_set.approximation import Polytope

MODEL = Ackermann()
DT = 0.05
ARENA = KeepInEllipse((40.0, 0.0), (60.0, 45.0))
#: A barrier far away: passes the unsafe-state check; the tests that use it replace the safe set.
FAR = [Circle((1.0e4, 1.0e4), 1.0)]
HYP = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: The reference backend with Clarabel (``FMPCCBF(MODEL, **CLARABEL)``).
CLARABEL = {"solver": "qpsolvers", "solver_options": {"solver": "clarabel"}}
#: Tight PIQP settings (the reference answers of the QP-form tests).
TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-11, "eps_duality_gap_abs": 1e-10, "max_iter": 200}


# ------------------------------------------------------------------ eq. 11 written out again
def dense_qp(
    z_t: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    N: int,
    *,
    alpha: float = 0.8,
    eps: float = 2000.0,
    xi_max: float = 5.0,
    eta: float = 1e-4,
    vbar: np.ndarray | None = None,
    clf: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> dict:
    """Eq. 11 (or eq. 12 with ``clf = (zbar, Q_c, R_c, P_c)``) as a dense QP, solved by Clarabel.

    Variables ``w = [xi, z_0, ..., z_N, v_0, ..., v_{N-1}]``.
    """
    n, m = 4, 2
    nz = n * (N + 1)
    nw = 1 + nz + m * N

    def iz(k):
        return 1 + n * k + np.arange(n)

    def iv(k):
        return 1 + nz + m * k + np.arange(m)

    Fd, Gd = chain(DT)
    P, q, c = np.zeros((nw, nw)), np.zeros(nw), 0.0
    if clf is None:
        P[np.ix_(iv(0), iv(0))] += eta * np.eye(m)
        q[iv(0)] -= eta * vbar
        c += 0.5 * eta * vbar @ vbar
        for k in range(1, N):
            P[np.ix_(iv(k), iv(k))] += np.eye(m)
    else:
        zbar, Qc, Rc, Pc = clf
        for k in range(N):
            P[np.ix_(iz(k), iz(k))] += Qc
            q[iz(k)] -= Qc @ zbar
            c += 0.5 * zbar @ Qc @ zbar
            P[np.ix_(iv(k), iv(k))] += Rc
        P[np.ix_(iz(N), iz(N))] += 2.0 * Pc  # zt_N^T P_c zt_N, no 1/2 (as printed)
        q[iz(N)] -= 2.0 * Pc @ zbar
        c += zbar @ Pc @ zbar
    q[0] = -eps
    Aeq, beq = [], []
    for j in range(n):
        row = np.zeros(nw)
        row[iz(0)[j]] = 1.0
        Aeq.append(row)
        beq.append(z_t[j])
    for k in range(N):
        for j in range(n):
            row = np.zeros(nw)
            row[iz(k + 1)[j]] = 1.0
            row[iz(k)] -= Fd[j]
            row[iv(k)] -= Gd[j]
            Aeq.append(row)
            beq.append(0.0)
    Gi, hi = [], []
    Gv, gv = input_rows(z_t)
    for k in range(N):
        for i in range(A.shape[0]):  # -(h(z_{k+1}) - (1 - alpha) h(z_k)) + xi <= 0
            row = np.zeros(nw)
            row[iz(k + 1)] += A[i]
            row[iz(k)] -= (1.0 - alpha) * A[i]
            row[0] = 1.0
            Gi.append(row)
            hi.append(alpha * b[i])
        for r in range(4):
            row = np.zeros(nw)
            row[iv(k)] = Gv[r]
            Gi.append(row)
            hi.append(gv[r])
    for sign, bound in ((-1.0, 0.0), (1.0, xi_max)):
        row = np.zeros(nw)
        row[0] = sign
        Gi.append(row)
        hi.append(bound)
    prob = Problem(P, q, np.array(Gi), np.array(hi), np.array(Aeq), np.array(beq))
    sol = solve_problem(prob, solver="clarabel")
    out = {"found": bool(sol.found)}
    if sol.found:
        w = sol.x
        out.update(objective=0.5 * w @ P @ w + q @ w + c, xi=w[0])
    return out


def check_plan(res, z_t: np.ndarray, A: np.ndarray, b: np.ndarray, *, alpha=0.8, xi_max=5.0):
    """Every constraint of eq. 11 on the returned plan, and the applied input."""
    Fd, Gd = chain(DT)
    zp, vp = res.z_plan, res.v_plan
    N = vp.shape[0]
    assert zp.shape == (N + 1, 4)
    np.testing.assert_allclose(zp[0], z_t, atol=1e-12)
    np.testing.assert_allclose(zp[1:], zp[:-1] @ Fd.T + vp @ Gd.T, atol=1e-6)
    Gv, gv = input_rows(z_t)
    tol = 1e-6 * (1.0 + np.abs(gv).max())
    assert np.all(vp @ Gv.T <= gv + tol)
    h = b - zp @ A.T
    assert np.all(h[1:] - (1.0 - alpha) * h[:-1] >= res.xi - 1e-6 * (1 + np.abs(h).max(initial=0)))
    assert -1e-7 <= res.xi <= xi_max + 1e-7
    np.testing.assert_allclose(res.u, psi_inv(z_t, vp[0]), atol=1e-6)
    assert np.all(res.u >= MODEL.input_lower) and np.all(res.u <= MODEL.input_upper)
    x = np.array([z_t[0], z_t[1], np.arctan2(z_t[3], z_t[2]), np.hypot(z_t[2], z_t[3])])
    np.testing.assert_allclose(res.v, psi(x, res.u), atol=1e-9)


@st.composite
def polytopes(draw, z_t_strategy=car_states):
    x = draw(z_t_strategy)
    z = flat_state(x)
    r = draw(st.integers(0, 7))
    rows, offs = [], []
    for _ in range(r):
        if draw(st.booleans()):
            phi = draw(st.floats(-np.pi, np.pi))
            a = np.array([np.cos(phi), np.sin(phi), 0.0, 0.0])
        else:
            a = np.array(draw(st.tuples(*[st.floats(-1, 1)] * 4)))
            if np.linalg.norm(a) < 0.1:
                a = np.array([1.0, 0.0, 0.0, 0.0])
            a = a / np.linalg.norm(a)
        rows.append(a)
        offs.append(a @ z + draw(st.floats(0.5, 250.0)))
    A = np.array(rows).reshape(r, 4)
    return x, A, np.array(offs)


# ------------------------------------------------------------------ problems
def tracking(N: int, eta: float = 1e-4, eps: float = 2000.0) -> TrackingObjective:
    return TrackingObjective(eta, eps, N, 2, 4)


def structure(N: int, objective=None, alpha: float = 0.8, xi_max: float = 5.0) -> MPCStructure:
    Fd, Gd = chain(DT)
    objective = tracking(N) if objective is None else objective
    return MPCStructure(Fd, Gd, N, alpha, xi_max, *objective.hessians())


def problem(
    s: MPCStructure,
    z: np.ndarray,
    rows: CBFRows,
    vbar: np.ndarray,
    inputs: InputSet | None = None,
    objective=None,
) -> MPCProblem:
    objective = tracking(s.horizon) if objective is None else objective
    inputs = InputSet.at(MODEL, z) if inputs is None else inputs
    return MPCProblem(s, z, rows, inputs, objective.linear(z, vbar))


def random_rows(rng: np.random.Generator, z: np.ndarray, r: int, far: float = 25.0):
    A = rng.normal(size=(r, 4))
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    return A, A @ z + rng.uniform(0.5, far, r)


def as_problem(qp: ReducedMPCQP | SparseMPCQP) -> Problem:
    """A form's QP for qpsolvers (two-sided rows stacked as one-sided ones)."""
    if isinstance(qp, SparseMPCQP):
        return Problem(qp.P, qp.q, qp.G, qp.h, qp.A, qp.b)
    low = np.isfinite(qp.h_l)
    G = sp.vstack([qp.G, -qp.G[low]], format="csc")
    h = np.concatenate([qp.h_u, -qp.h_l[low]])
    return Problem(qp.P, qp.q, G, h, qp.A, qp.b, qp.x_l, qp.x_u)


def check_eq11(plan, z, A, b, H, g, alpha=0.8, xi_max=5.0) -> None:
    """Every constraint of eq. 11 on a plan (all rows at all steps)."""
    Fd, Gd = chain(DT)
    np.testing.assert_allclose(plan.z[0], z, atol=1e-12)
    np.testing.assert_allclose(plan.z[1:], plan.z[:-1] @ Fd.T + plan.v @ Gd.T, atol=1e-6)
    assert np.all(plan.v @ H.T <= g + 1e-6 * (1 + np.abs(g)))
    h = b - plan.z @ A.T
    assert np.all(h[1:] - (1 - alpha) * h[:-1] >= plan.xi - 1e-6 * (1 + np.abs(h).max(initial=0)))
    assert -1e-7 <= plan.xi <= xi_max + 1e-7


# ------------------------------------------------------------------ stand-ins
class FakeBackup:
    """A backup policy that records its calls and returns a recognisable command."""

    def __init__(self, model: FlatSystem = MODEL) -> None:
        self.model = model
        self.calls: list[tuple] = []

    def best_option(self, x, barriers):
        self.calls.append(("best_option", np.array(x), tuple(barriers)))
        return 1

    def command(self, x, option, u_hint=None):
        self.calls.append(("command", option, None if u_hint is None else np.array(u_hint)))
        return np.array([self.model.input_lower[0], self.model.input_lower[1]])


def fix_polytope(monkeypatch, A: np.ndarray, b: np.ndarray) -> dict:
    """Make the filter use the polytope ``(A, b)``, pruned the way ``reach`` says."""
    seen: dict = {}

    def fake(z, barriers, beta=3.0, *, reach=None, output_dim=2, position_reach=None,
             keep_in_checked=False):  # fmt: skip
        seen["reach"] = reach
        keep = np.ones(A.shape[0], bool) if reach is None else (b - A @ np.asarray(z)) <= reach
        return Polytope(A[keep], b[keep], np.zeros(int(keep.sum()), dtype=np.int64))

    monkeypatch.setattr(mpc, "approximate_safe_set_unchecked", fake)
    return seen

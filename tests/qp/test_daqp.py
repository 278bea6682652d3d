"""The default backend: DAQP on the condensed QP (``fmpc_shield.qp.backends.daqp``), PIQP behind it.

Independent truth used here:
* quadprog, an exact active-set solver, on the condensed QP with ``REG xi^2 / 2`` added
  (quadprog needs a positive-definite Hessian), its multipliers giving a certified lower bound
  on the optimal value (the dual function, less ``REG xi_max^2 / 2``): DAQP's objective gap,
  the KKT residual of DAQP's answer (multipliers fitted by non-negative least squares on the
  constraints active there), and ``v_0`` within ``sqrt(2 gap / eta)`` (the objective is
  strongly convex in ``v_0`` with modulus ``eta``, the smallest eigenvalue of its block);
* PIQP at tight tolerances on the reduced form (another form, another method) for the
  infeasibility verdicts; the false-verdict rate is reported, and held only to a loose bound;
* the same closed loop continued by a pickled copy (bit for bit).

The condensed form itself is tested in ``test_condensed.py``. No timing is asserted.
"""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest
import quadprog
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from oracles import flat_state
from scipy.optimize import nnls

from fmpc_shield.barriers import Circle, Ellipse, KeepInEllipse
from fmpc_shield.filters.ecbf import ECBF
from fmpc_shield.filters.fmpc import FILTER_WEIGHTS, FMPCCBF, FMPCCLFCBF
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.qp.backends import (
    QPBackend,
    QPOutcome,
    StandardQP,
    available_backends,
    make_backend,
)
from fmpc_shield.qp.backends.daqp import PIQP_SUFFIX, DAQPBackend, DAQPCounts
from fmpc_shield.qp.backends.piqp import PIQPBackend
from fmpc_shield.qp.condensed import CondensedMPCQP
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.problem import MPCProblem
from fmpc_shield.scenarios import paper_scenario
from fmpc_shield.shield import Shield

MODEL = Ackermann()
DT = 0.05
GOAL = np.array([80.0, 0.0, 0.0, 0.0])
HYP = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: quadprog's Hessian on ``xi``.
REG = 1e-10
EPS = float(np.finfo(float).eps)
TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-11, "eps_duality_gap_abs": 1e-10,
         "eps_duality_gap_rel": 1e-12, "max_iter": 200}  # fmt: skip


class Recorder(QPBackend):
    """A backend that hands each QP to ``inner`` and keeps the problems and outcomes."""

    def __init__(self, inner: QPBackend) -> None:
        self.inner = inner
        self.seen: list[tuple[MPCProblem, object]] = []

    def solve_mpc(self, problem):
        outcome = self.inner.solve_mpc(problem)
        self.seen.append((problem, outcome))
        return outcome

    def solve_qp(self, qp):
        return self.inner.solve_qp(qp)


def scene_from(rng: np.random.Generator, near: float = 4.0):
    """A state, an arena around it and keep-out circles / ellipses that leave it safe, some of
    them ahead within ``near`` to 35 m (close ones at speed make QPs with no plan)."""
    x = np.array([*rng.uniform(-30, 30, 2), rng.uniform(-np.pi, np.pi), rng.uniform(3, 12)])
    axes = np.array([rng.uniform(40, 80), rng.uniform(30, 60)])
    angle = rng.uniform(-1, 1)
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    barriers = [KeepInEllipse(x[:2] - R @ (rng.uniform(-0.5, 0.5, 2) * axes), axes, angle)]
    heading = np.array([np.cos(x[2]), np.sin(x[2])])
    for _ in range(int(rng.integers(0, 9))):
        if rng.uniform() < 0.5:
            ahead, side = rng.uniform(near, 35), rng.uniform(-12, 12)
            c = x[:2] + ahead * heading + side * np.array([-heading[1], heading[0]])
        else:
            c = x[:2] + rng.uniform(-40, 40, 2)
        if rng.uniform() < 0.5:
            bar = Circle(c, rng.uniform(1, 8))
        else:
            bar = Ellipse(c, rng.uniform(1, 8, 2), angle)
        if float(bar.h(flat_state(x))) > 0.2:
            barriers.append(bar)
    return x, barriers, np.array([rng.uniform(0, 15), rng.uniform(-0.3, 0.3)])


def exact(qp: CondensedMPCQP):
    """quadprog on the condensed QP with ``REG`` on ``xi``: ``(x, lower)`` with ``lower`` a
    certified lower bound on the optimal value, or None when quadprog reports the constraints
    inconsistent.

    For quadprog's multipliers ``mu >= 0`` of ``C x >= d`` the dual function
    ``g(mu) = min_x f_reg(x) - mu^T (C x - d)`` bounds ``min f_reg`` from below, and
    ``f <= f_reg <= f + REG xi_max^2 / 2``, so ``f* >= g(mu) - REG xi_max^2 / 2``.
    """
    nv = qp.num_variables
    H = qp.H.copy()
    H[-1, -1] += REG
    eye = np.eye(nv)
    C = np.vstack([-eye, -qp.A, eye])  # C x >= d: -x >= -upper, -A x >= -upper, x >= lower
    d = np.concatenate([-qp.upper, qp.lower[:nv]])
    try:
        out = quadprog.solve_qp(H, -qp.f, C.T, d, 0)
    except ValueError:
        return None
    x, mu = out[0], out[4]
    r = C.T @ mu - qp.f  # the Lagrangian's minimiser solves H x = r
    constant = qp.objective(np.zeros(nv))
    g = -0.5 * r @ np.linalg.solve(H, r) + mu @ d + constant
    return x, g - 0.5 * REG * qp.xi_max**2, float(np.abs(mu).sum())


def terms(qp: CondensedMPCQP, x: np.ndarray) -> float:
    """The magnitudes summed in ``qp.objective(x)``: ``1/2 |x|^T |H| |x| + |f|^T |x| + |c|``."""
    ax = np.abs(x)
    constant = abs(qp.objective(np.zeros(qp.num_variables)))
    return float(0.5 * ax @ np.abs(qp.H) @ ax + np.abs(qp.f) @ ax + constant)


def kkt_residual(qp: CondensedMPCQP, x: np.ndarray, tol: float = 1e-6) -> float:
    """Stationarity residual ``|H x + f + J^T mu|`` at ``x``, ``mu >= 0`` fitted by NNLS on the
    constraints within ``tol`` (DAQP's primal tolerance) of their bound (gradients ``J``),
    relative to ``1 + |f|``."""
    nv = qp.num_variables
    eye = np.eye(nv)
    up = x >= qp.upper[:nv] - tol
    down = x <= qp.lower[:nv] + tol
    rows = qp.A @ x >= qp.upper[nv:] - tol
    J = np.vstack([eye[up], -eye[down], qp.A[rows]])
    g = qp.H @ x + qp.f
    if J.shape[0] == 0:
        return float(np.linalg.norm(g)) / (1.0 + np.abs(qp.f).max())
    _, residual = nnls(J.T, -g, maxiter=50 * nv)
    return float(residual) / (1.0 + np.abs(qp.f).max())


def run_filter(kind: str, weights: str, horizon: int, x, barriers, u_nom):
    """One filter call with DAQP behind a recorder: ``(problem, outcome)``."""
    rec = Recorder(DAQPBackend())
    if kind == "clf":
        FMPCCLFCBF(MODEL, goal=GOAL, horizon=horizon, solver=rec).control(x, barriers)
    else:
        FMPCCBF(MODEL, horizon=horizon, solver=rec, **FILTER_WEIGHTS[weights]).filter(
            x, u_nom, barriers
        )
    return rec.seen[0] if rec.seen else (None, None)


# ------------------------------------------------------------------------------ accuracy
@HYP
@given(
    seed=st.integers(0, 2**31 - 1),
    case=st.sampled_from([("cbf", "paper"), ("cbf", "minimal"), ("clf", "paper")]),
    horizon=st.sampled_from([10, 50, 50]),
)
def test_daqp_is_exact_against_quadprog_on_random_scenes(seed, case, horizon):
    """Objective gap, KKT residual and ``|v_0 - v_0*| <= sqrt(2 gap / eta)``."""
    x, barriers, u_nom = scene_from(np.random.default_rng(seed))
    problem, out = run_filter(*case, horizon, x, barriers, u_nom)
    if problem is None:  # an unsafe state: no QP
        return
    qp = CondensedMPCQP(problem.structure)
    qp.update(problem)
    ref = exact(qp)
    event(f"daqp: {out.status}; quadprog: {'found' if ref is not None else 'none'}")
    if not out.solved:
        assert out.status == "infeasible (daqp)", out.status
        return
    assert out.status == "solved"
    xd = out.x
    if ref is None:  # quadprog can call a barely feasible QP inconsistent: a second opinion
        tight = PIQPBackend(**TIGHT).solve_mpc(problem)
        assert tight.solved and out.objective == pytest.approx(tight.objective, rel=1e-7)
        return
    xq, lower, mu_l1 = ref
    f_d, f_q = qp.objective(xd), qp.objective(xq)
    scale = 1.0 + abs(f_q) + abs(qp.f[-1] * xq[-1])  # the terms' size
    # float rounding of the values: each objective is a sum whose terms can be far larger than
    # it (0.5 x^T H x and f^T x of 3e5 cancelling to -46), so its rounding is bounded by
    # nv eps times the sum of its terms' magnitudes (Higham's gamma_n), at both answers
    noise = 1e-12 * scale + qp.num_variables * EPS * (terms(qp, xd) + terms(qp, xq))
    assert out.objective == f_d
    assert f_q - lower <= 1e-8 * scale  # the reference is exact (a certified optimum)
    # DAQP's answer: no better than the optimum beyond what its violation buys (DAQP's primal
    # tolerance, priced by the multipliers), no worse than 1e-7 of the terms (its proximal
    # iteration leaves the cost-free slack within about 1e-7, priced at eps).
    price = mu_l1 * qp.max_violation(xd)
    assert f_d >= lower - price - noise
    assert f_d - lower <= 1e-7 * scale
    assert kkt_residual(qp, xd) <= 1e-7
    # Strong convexity in v_0 (modulus eta): the Lagrangian at quadprog's multipliers is within
    # the duality gap of its minimum, so |v_0 - v_0(mu)| <= sqrt(2 gap / eta) for both answers.
    eta = float(np.linalg.eigvalsh(problem.structure.v_hessian[0]).min())
    reg = 0.5 * REG * xd[-1] ** 2
    gap_d = max(f_d + reg + price - lower, 0.0) + noise
    gap_q = max(f_q + 0.5 * REG * xq[-1] ** 2 - lower, 0.0) + noise
    bound = np.sqrt(2 * gap_d / eta) + np.sqrt(2 * gap_q / eta)
    v0_d, v0_q = out.plan.v[0], qp.unpack(xq).v[0]
    assert np.linalg.norm(v0_d - v0_q) <= bound
    event(f"|v0 - v0_q| bound: 1e{int(np.floor(np.log10(bound)))}")


def test_daqp_on_the_paper_closed_loop_matches_quadprog():
    """The paper's scene, 60 closed-loop steps: every QP solved by DAQP, to quadprog's optimum."""
    sc = paper_scenario()
    rec = Recorder(DAQPBackend())
    f = FMPCCBF(MODEL, solver=rec)
    x = sc.x0.copy()
    for k in range(60):
        res = f.filter(x, np.array([8.0, 0.05 * np.cos(0.2 * k)]), sc.barriers)
        assert res.status is FilterStatus.OPTIMAL and res.solver_status == "solved"
        x = MODEL.step(x, res.u, DT)
    assert rec.inner.counts == DAQPCounts(solved=60)
    qp = CondensedMPCQP(f.structure)
    for problem, out in rec.seen[::6]:
        qp.update(problem)
        xq, _, _ = exact(qp)
        scale = 1.0 + abs(qp.objective(xq)) + abs(qp.f[-1] * xq[-1])
        assert abs(out.objective - qp.objective(xq)) <= 1e-9 * scale
        assert np.max(np.abs(out.plan.v[0] - qp.unpack(xq).v[0])) <= 1e-2  # bound: 5e-3 + 5e-3


# ------------------------------------------------------------------------------ verdicts
def test_infeasibility_verdicts_against_a_second_solver(record_property):
    """150 random scenes (obstacles from 2 m ahead): DAQP's verdicts against tight PIQP on the
    reduced form. A DAQP answer is checked feasible, so it is never a false "solved"; false
    "infeasible" verdicts are counted (the shield's certificate covers them) and reported."""
    rng = np.random.default_rng(1234)
    counts = {"qps": 0, "infeasible": 0, "false_infeasible": 0}
    for _ in range(150):
        x, barriers, u_nom = scene_from(rng, near=2.0)
        problem, out = run_filter("cbf", "minimal", 50, x, barriers, u_nom)
        if problem is None:
            continue
        ref = PIQPBackend(**TIGHT).solve_mpc(problem)
        counts["qps"] += 1
        counts["infeasible"] += not ref.solved
        if out.solved:
            assert ref.solved  # a checked-feasible answer: the second solver must find one
        else:
            assert out.status == "infeasible (daqp)"
            counts["false_infeasible"] += ref.solved
    rate = counts["false_infeasible"] / max(1, counts["qps"] - counts["infeasible"])
    record_property("daqp_false_infeasible_rate", rate)
    print(f"DAQP verdicts on random scenes: {counts}, false-infeasible rate {rate:.2%}")
    assert counts["infeasible"] >= 8  # the sample has QPs with no plan
    assert rate <= 0.02


def test_a_qp_with_no_plan_is_daqps_verdict_and_the_filter_falls_back():
    """At 12 m/s, 3 m from a circle dead ahead, ``xi_max = 0``: no plan keeps ``h > 0``."""
    x = np.array([0.0, 0.0, 0.0, 12.0])
    f = FMPCCBF(MODEL, horizon=10, xi_max=0.0)
    res = f.filter(x, np.array([6.0, 0.0]), [Circle((8.0, 0.0), 5.0)])
    assert res.solver_status == "infeasible (daqp)"
    assert res.status is FilterStatus.BACKUP_MANEUVER
    assert f.backend.counts == DAQPCounts(infeasible=1)


# ------------------------------------------------------------------------------ fallback
def paper_problem(horizon: int = 20, inputs: InputSet | None = None) -> MPCProblem:
    sc = paper_scenario()
    rec = Recorder(PIQPBackend())
    FMPCCBF(MODEL, horizon=horizon, solver=rec).filter(sc.x0, np.array([8.0, 0.0]), sc.barriers)
    problem = rec.seen[0][0]
    if inputs is None:
        return problem
    return MPCProblem(problem.structure, problem.z0, problem.rows, inputs, problem.cost)


def test_other_exits_go_to_piqp_and_are_counted():
    problem = paper_problem()
    backend = DAQPBackend(iter_limit=1)  # DAQP stops at its iteration limit (exit -4)
    out = backend.solve_mpc(problem)
    plain = PIQPBackend().solve_mpc(problem)
    assert out.status == "solved" + PIQP_SUFFIX == "solved (piqp)"
    np.testing.assert_array_equal(out.x, plain.x)  # PIQP's own answer
    assert out.objective == plain.objective
    assert backend.counts == DAQPCounts(fallback=1)
    failing = DAQPBackend(iter_limit=1, piqp={"max_iter": 1})
    assert failing.solve_mpc(problem).status == "max_iter (piqp)"


def test_an_input_set_without_box_coordinates_goes_to_piqp():
    """A hexagon of flat inputs (six rows, no parallelepiped form)."""
    base = paper_problem()
    ang = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    hexagon = InputSet.from_polytope(np.column_stack([np.cos(ang), np.sin(ang)]), np.full(6, 8.0))
    assert hexagon.box is None
    problem = MPCProblem(base.structure, base.z0, base.rows, hexagon, base.cost)
    backend = DAQPBackend()
    out = backend.solve_mpc(problem)
    assert out.status == "solved (piqp)" and backend.counts == DAQPCounts(no_box=1)
    assert np.all(out.plan.v @ hexagon.H.T <= hexagon.g + 1e-6)
    assert out.objective == PIQPBackend().solve_mpc(problem).objective


def test_solve_qp_projects_onto_a_polygon_and_reports_infeasible():
    ubar = np.array([2.0, 2.0])
    G, h = np.array([[1.0, 1.0]]) / np.sqrt(2), np.array([1.0 / np.sqrt(2)])
    qp = StandardQP(2 * np.eye(2), -2 * ubar, G, h, -np.ones(2), np.ones(2))
    backend = DAQPBackend()
    out = backend.solve_qp(qp)
    assert out.status == "solved"
    np.testing.assert_allclose(out.x, [0.5, 0.5], atol=1e-9)
    empty = StandardQP(2 * np.eye(2), -2 * ubar, G, np.array([-5.0]), -np.ones(2), np.ones(2))
    assert backend.solve_qp(empty).status == "infeasible (daqp)"
    assert backend.counts == DAQPCounts(solved=1, infeasible=1)


def test_settings_are_validated():
    with pytest.raises(ValueError, match="no_such_setting"):
        DAQPBackend(no_such_setting=1)
    with pytest.raises(TypeError, match="iter_limit"):
        DAQPBackend(iter_limit=2.5)
    with pytest.raises(TypeError, match="primal_tol"):
        DAQPBackend(primal_tol=float("nan"))
    with pytest.raises(TypeError, match="piqp"):
        DAQPBackend(piqp=[("max_iter", 3)])
    with pytest.raises(ValueError, match="PIQP setting"):
        DAQPBackend(piqp={"no_such_setting": 1})
    assert DAQPBackend(primal_tol=1e-7).settings == {"primal_tol": 1e-7}
    with pytest.raises(ValueError, match="solver_options"):
        FMPCCBF(MODEL, solver_options={"no_such_setting": 1})


# ------------------------------------------------------------------------------ defaults
def test_daqp_is_the_fmpc_filters_default_and_registered():
    assert "daqp" in available_backends()
    assert isinstance(make_backend("daqp"), DAQPBackend)
    assert isinstance(FMPCCBF(MODEL).backend, DAQPBackend)
    assert isinstance(FMPCCLFCBF(MODEL, goal=GOAL).backend, DAQPBackend)
    assert isinstance(Shield(MODEL, DT).filter.backend, DAQPBackend)
    assert isinstance(ECBF(MODEL).backend, PIQPBackend)  # the baseline keeps PIQP
    assert isinstance(FMPCCBF(MODEL, solver="piqp").backend, PIQPBackend)


# ------------------------------------------------------------------------------ determinism
def _loop(filt, x, steps: int, start: int = 0) -> list:
    sc = paper_scenario()
    out = []
    for k in range(start, start + steps):
        if isinstance(filt, FMPCCLFCBF):
            res = filt.control(x, sc.barriers)
        else:
            res = filt.filter(x, np.array([8.0, 0.05 * np.cos(0.2 * k)]), sc.barriers)
        out.append((res.u, res.objective, res.xi, res.v_plan, res.status, res.solver_status))
        x = MODEL.step(x, res.u, DT)
    return out


def _assert_identical(a: list, b: list) -> None:
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        for va, vb in zip(ra, rb, strict=True):
            if isinstance(va, np.ndarray):
                np.testing.assert_array_equal(va, vb)
            else:
                assert va == vb or (va != va and vb != vb)  # bit for bit (nan equals nan)


@pytest.mark.parametrize("kind", ["cbf", "clf"])
def test_a_pickled_filter_continues_bit_identically(kind):
    """DAQP starts cold every call: a copy made mid-run (stored plan included) continues as
    the original does, bit for bit; so does a reset filter against a fresh one."""
    sc = paper_scenario()
    filt = FMPCCBF(MODEL) if kind == "cbf" else FMPCCLFCBF(MODEL, goal=GOAL)
    assert all(step[5] == "solved" for step in _loop(filt, sc.x0.copy(), 5))  # a plan stored
    x = np.array([4.0, 0.4, 0.05, 6.5])
    clone = pickle.loads(pickle.dumps(filt))
    _assert_identical(_loop(filt, x, 15, 5), _loop(clone, x, 15, 5))
    assert clone.backend.counts == filt.backend.counts
    filt.reset()
    fresh = FMPCCBF(MODEL) if kind == "cbf" else FMPCCLFCBF(MODEL, goal=GOAL)
    _assert_identical(_loop(filt, sc.x0.copy(), 10), _loop(fresh, sc.x0.copy(), 10))


def test_the_hot_paths_copy_of_an_outcome_is_dataclasses_replace():
    """``daqp._with`` writes every field of ``QPOutcome`` itself (``dataclasses.replace``'s field
    inspection is a tenth of the backend's Python): the same outcome as ``replace``, and a field
    added to ``QPOutcome`` fails here until ``_with`` copies it."""
    from fmpc_shield.qp.backends import daqp as backend
    from fmpc_shield.qp.problem import MPCPlan

    plan = MPCPlan(v=np.ones((3, 2)), z=np.zeros((4, 4)), xi=0.5)
    o = QPOutcome("solved", np.arange(7.0), plan, 1.5, 9, True, None)
    assert [f.name for f in dataclasses.fields(QPOutcome)] == [
        "status", "x", "plan", "objective", "iterations", "setup", "fault",
    ]  # fmt: skip
    got, want = backend._with(o, -2.0, 17), dataclasses.replace(o, objective=-2.0, iterations=17)
    for f in dataclasses.fields(QPOutcome):  # the same values (the same arrays, by identity)
        a, b = getattr(got, f.name), getattr(want, f.name)
        assert a is b or a == b, f.name

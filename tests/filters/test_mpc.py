"""Tests of the FMPC-CBF (eq. 11) and FMPC-CLF-CBF (eq. 12) QPs and their row-form QP.

Independent truth used here:
* a DENSE re-formulation of eq. 11 / eq. 12 written from the paper (``mpc_truth.dense_qp``:
  different variable order, ``z_0`` a variable, the flat dynamics and the input polytope
  written out analytically from math.md sections 2-3) solved by a second solver (Clarabel):
  objectives and slacks must match;
* every constraint of eq. 11 checked directly on the returned plan (``mpc_truth.check_plan``);
* KKT conditions of the row-form QP from the solver's duals;
* the flat maps (math.md eq. 15) written out in ``oracles``, not taken from the model;
* sampling of extreme input sequences for the pruning distance.

The comparisons with the dense re-formulation run with both native backends: the default
(``"daqp"``, DAQP on the condensed form) and persistent PIQP on the reduced form (``"piqp"``).
The tests that need a given polytope replace the filter's safe-set function
(``fix_polytope``). Parameters and bad input: ``test_mpc_params.py``; failed solves, backups
and the closed loop: ``test_mpc_backups.py``.
"""

import numpy as np
import pytest
import scipy.linalg
from hypothesis import event, given
from hypothesis import strategies as st
from mpc_truth import (
    ARENA,
    DT,
    FAR,
    HYP,
    MODEL,
    FakeBackup,
    check_plan,
    dense_qp,
    fix_polytope,
    polytopes,
)
from oracles import car_states as states
from oracles import chain, flat_state, psi
from qpsolvers import Problem, solve_problem

from fmpc_shield.barriers import Circle, KeepInEllipse
from fmpc_shield.filters.fmpc import FMPCCBF, FMPCCLFCBF, MPCParams
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.objective import TrackingObjective
from fmpc_shield.qp.problem import MPCProblem, MPCStructure
from fmpc_shield.qp.pruning import CBFRows
from fmpc_shield.qp.reach import prune_distance
from fmpc_shield.qp.sparse import SparseMPCQP

A_S, B_S = -1.2, 1.2
S_MIN, S_MAX, K_MIN, K_MAX = 3.0, 12.0, -0.1, 0.1


# ------------------------------------------------------------------------------ the QP
@pytest.mark.parametrize("solver", ["daqp", "piqp"])
@HYP
@given(data=polytopes(), vbar=st.tuples(st.floats(-10, 10), st.floats(-10, 10)).map(np.array))
def test_eq11_plan_is_feasible_and_optimal_against_a_second_solver(solver, data, vbar):
    x, A, b = data
    z = flat_state(x)
    N = 10
    with pytest.MonkeyPatch.context() as mp:
        seen = fix_polytope(mp, A, b)
        f = FMPCCBF(MODEL, horizon=N, solver=solver, backup=FakeBackup())
        res = f.filter_flat(z, vbar, FAR)
    ref = dense_qp(z, A, b, N, vbar=vbar)  # all rows, none pruned
    assert seen["reach"] is not None
    event("feasible" if ref["found"] else "infeasible")
    event(f"rows pruned: {A.shape[0] - res.polytope.num_rows > 0}")
    assert res.feasible == ref["found"], res.solver_status
    if not ref["found"]:
        assert res.status is FilterStatus.BACKUP_MANEUVER
        return
    assert res.solver_status == "solved"
    check_plan(res, z, A, b)
    assert res.objective == pytest.approx(ref["objective"], rel=1e-6, abs=1e-6)
    # xi's only cost is -eps xi (a small eps): the objective pins it to objective error / eps,
    # and PIQP's interior-point stop leaves it looser than DAQP's active set (hypothesis found
    # a QP with PIQP's xi 1.3e-5 off the reference's at an objective within 1e-6)
    assert res.xi == pytest.approx(ref["xi"], abs=1e-5 if solver == "daqp" else 5e-5)


@pytest.mark.parametrize("solver", ["daqp", "piqp"])
@HYP
@given(data=polytopes(), u_nom=st.tuples(st.floats(0, 20), st.floats(-0.5, 0.5)).map(np.array))
def test_physical_nominal_maps_through_psi(solver, data, u_nom):
    x, A, b = data
    z = flat_state(x)
    with pytest.MonkeyPatch.context() as mp:
        fix_polytope(mp, A, b)
        f = FMPCCBF(MODEL, horizon=8, solver=solver, backup=FakeBackup())
        res = f.filter(x, u_nom, FAR)
    ref = dense_qp(z, A, b, 8, vbar=psi(x, u_nom))
    assert res.feasible == ref["found"]
    np.testing.assert_array_equal(res.u_nominal, u_nom)
    assert np.all(res.u >= MODEL.input_lower) and np.all(res.u <= MODEL.input_upper)
    if res.feasible:
        check_plan(res, z, A, b)
        assert res.objective == pytest.approx(ref["objective"], rel=1e-6, abs=1e-6)


def test_minimal_intervention_weights_keep_a_nominal_nothing_threatens():
    """Driving straight along y = 0 at 6 m/s past a circle of radius 2 at (10, 7) keeps 5 m of
    clearance (so a filter has nothing to avoid), in an arena whose wall is 60 m away. A filter
    whose nominal term dominates (eta = 1e4, eps = 10) must pass the nominal input through;
    the paper's weights (eta = 1e-4, eps = 2000) trade it for slack (math.md 6): they brake to
    the slowest speed and turn away as hard as allowed."""
    x = np.array([0.0, 0.0, 0.0, 6.0])
    scene = [KeepInEllipse([0.0, 0.0], (60.0, 60.0)), Circle([10.0, 7.0], 2.0)]
    u_nom = np.array([6.0, 0.0])
    minimal = FMPCCBF(MODEL, eta=1e4, eps=10.0).filter(x, u_nom, scene)
    paper = FMPCCBF(MODEL).filter(x, u_nom, scene)
    assert minimal.status is FilterStatus.OPTIMAL and paper.status is FilterStatus.OPTIMAL
    span = MODEL.input_upper - MODEL.input_lower
    assert np.all(np.abs(minimal.u - u_nom) <= 1e-3 * span)
    np.testing.assert_allclose(paper.u, [MODEL.input_lower[0], MODEL.input_lower[1]], atol=1e-3)


def test_paper_size_qp_matches_second_solver_and_other_solvers(monkeypatch):
    """N = 50 with a keep-in-like ring of rows plus obstacle rows; daqp, piqp, clarabel, ecos
    agree."""
    x = np.array([5.0, -3.0, 0.3, 7.0])
    z = flat_state(x)
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(24), np.zeros(24)])
    ring_b = ring[:, :2] @ np.array([40.0, 0.0]) + 40.0
    obst = np.array([[-1.0, 0.0, 0.0, 0.0], [-0.8, -0.6, 0.0, 0.0]])
    obst_b = obst @ z + np.array([12.0, 18.0])
    A, b = np.vstack([ring, obst]), np.concatenate([ring_b, obst_b])
    fix_polytope(monkeypatch, A, b)
    vbar = np.array([1.0, -0.5])
    ref = dense_qp(z, A, b, 50, vbar=vbar)
    assert ref["found"]
    for solver in ("daqp", "piqp", "clarabel", "ecos"):
        native = solver in ("daqp", "piqp")
        kwargs = {"solver": solver if native else "qpsolvers"}
        kwargs["solver_options"] = None if native else {"solver": solver}
        res = FMPCCBF(MODEL, backup=FakeBackup(), **kwargs).filter_flat(z, vbar, FAR)
        assert res.feasible, (solver, res.solver_status)
        check_plan(res, z, A, b)
        assert res.objective == pytest.approx(ref["objective"], rel=1e-6), solver
        assert res.xi == pytest.approx(ref["xi"], abs=1e-5), solver
        assert res.qp_ms > 0 and res.total_ms >= res.qp_ms + res.safe_set_ms


def row_form(z: np.ndarray, A: np.ndarray, b: np.ndarray, N: int, vbar: np.ndarray):
    """Eq. 11's row-form QP at ``z`` with every row of ``A z <= b`` at every step."""
    Fd, Gd = chain(DT)
    objective = TrackingObjective(1e-4, 2000.0, N, 2, 4)
    structure = MPCStructure(Fd, Gd, N, 0.8, 5.0, *objective.hessians())
    rows = CBFRows.every_step(A, b)
    problem = MPCProblem(structure, z, rows, InputSet.at(MODEL, z), objective.linear(z, vbar))
    qp = SparseMPCQP(structure, A.shape[0], 4)
    qp.update(problem)
    return qp


@HYP
@given(data=polytopes(), vbar=st.tuples(st.floats(-10, 10), st.floats(-10, 10)).map(np.array))
def test_row_form_qp_kkt_conditions(data, vbar):
    x, A, b = data
    z = flat_state(x)
    N = 10
    qp = row_form(z, A, b, N, vbar)
    sol = solve_problem(Problem(qp.P, qp.q, qp.G, qp.h, qp.A, qp.b), solver="piqp")
    if not sol.found:
        assert not dense_qp(z, A, b, N, vbar=vbar)["found"]
        return
    P, q, G, h, Ae, be = (qp.P.toarray(), qp.q, qp.G.toarray(), qp.h, qp.A.toarray(), qp.b)
    xs, y, lam = sol.x, sol.y, sol.z
    scale = 1.0 + np.abs(q).max()
    np.testing.assert_allclose(P @ xs + q + Ae.T @ y + G.T @ lam, 0.0, atol=1e-6 * scale)
    slack = h - G @ xs
    assert slack.min() >= -1e-6 * (1 + np.abs(h).max())
    assert lam.min() >= -1e-6 * scale
    assert np.max(np.abs(lam * np.minimum(slack, 1e3))) <= 1e-5 * scale
    np.testing.assert_allclose(Ae @ xs, be, atol=1e-7 * (1 + np.abs(be).max()))
    assert qp.objective(xs) == pytest.approx(dense_qp(z, A, b, N, vbar=vbar)["objective"], rel=1e-6)


@HYP
@given(x=states, seed=st.integers(0, 2**31 - 1), horizon=st.sampled_from([1, 5, 30, 50]))
def test_prune_distance_rows_beyond_it_never_bind(x, seed, horizon):
    """A unit row at the pruning distance satisfies every CBF row with xi = xi_max along sampled
    extreme input sequences, so it cannot bind; and the distance is not uselessly loose."""
    z = flat_state(x)
    p = MPCParams(horizon=horizon)
    H, g = MODEL.input_polytope(z)
    prune = prune_distance(z, H, g, output_dim=2, order=2, params=p)
    s = x[3]
    w_hat = z[2:4] / s
    w_perp = np.array([-w_hat[1], w_hat[0]])
    along = np.array([S_MIN * B_S + A_S * s, S_MAX * B_S + A_S * s])
    lateral = np.array([K_MIN, K_MAX]) * s**2
    rng = np.random.default_rng(seed)
    Fd, Gd = chain(DT)
    needed = 0.0  # the smallest row distance that never binds, over the samples
    constant = [(np.full(horizon, i), np.full(horizon, j)) for i in (0, 1) for j in (0, 1)]
    switching = [tuple(rng.integers(0, 2, size=(2, horizon))) for _ in range(16)]
    for ia, il in constant + switching:  # constant extremes give the farthest excursions
        v = along[ia, None] * w_hat + lateral[il, None] * w_perp
        zk = [z]
        for k in range(horizon):
            zk.append(Fd @ zk[-1] + Gd @ v[k])
        e = np.array(zk) - z  # (N + 1, 4) excursions
        dirs = rng.normal(size=(10, 4))
        dirs = np.vstack([dirs, e[1:]])
        dirs = dirs[np.linalg.norm(dirs, axis=1) > 1e-12]
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        # Row h = D - a.(z - z_t): binds unless D >= a.e_k + (a.(e_{k+1} - e_k) + xi_max)/alpha.
        ae = e @ dirs.T  # (N + 1, n_dirs)
        need = ae[:-1] + (ae[1:] - ae[:-1] + p.xi_max) / p.alpha
        needed = max(needed, float(need.max()))
        h = prune - ae
        assert np.all(h[1:] - (1 - p.alpha) * h[:-1] >= p.xi_max - 1e-9)
    assert needed <= prune
    assert prune <= 2.0 * needed


# ------------------------------------------------------------------------------ CLF-CBF
def _arena_rows(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    A = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(16), np.zeros(16)])
    return A, A[:, :2] @ np.array([40.0, 0.0]) + 40.0


@pytest.mark.parametrize("solver", ["daqp", "piqp"])
def test_clf_cbf_qp_matches_second_solver(monkeypatch, solver):
    x = np.array([10.0, 5.0, -0.4, 6.0])
    z = flat_state(x)
    A, b = _arena_rows(z)
    fix_polytope(monkeypatch, A, b)
    goal = np.array([80.0, 0.0, 0.0, 0.0])
    N = 20
    g = FMPCCLFCBF(MODEL, goal=goal, horizon=N, solver=solver, backup=FakeBackup())
    res = g.control(x, FAR)
    assert res.feasible
    check_plan(res, z, A, b)
    assert np.all(np.isnan(res.u_nominal))
    Qc, Rc = 1e-5 * np.diag([2.0, 2.0, 1.0, 1.0]), 0.003 * np.eye(2)
    Fd, Gd = chain(DT)
    Pc = scipy.linalg.solve_discrete_are(Fd, Gd, Qc, Rc)
    ref = dense_qp(z, A, b, N, clf=(goal, Qc, Rc, Pc))
    assert res.objective == pytest.approx(ref["objective"], rel=1e-6)
    # xi's only cost is -eps xi (a small eps): the objective pins it to objective error / eps,
    # and PIQP's interior-point stop leaves it looser than DAQP's active set (hypothesis found
    # a QP with PIQP's xi 1.3e-5 off the reference's at an objective within 1e-6)
    assert res.xi == pytest.approx(ref["xi"], abs=1e-5 if solver == "daqp" else 5e-5)


def test_clf_cbf_regulates_to_the_goal_in_the_empty_arena():
    m = MODEL
    g = FMPCCLFCBF(m, goal=[80.0, 0.0, 0.0, 0.0], horizon=30)
    x = np.array([40.0, 0.0, 0.0, 6.0])
    best = np.inf
    for _ in range(180):
        res = g.control(x, [ARENA])
        assert res.status is FilterStatus.OPTIMAL, res.solver_status
        assert np.all(res.u >= m.input_lower) and np.all(res.u <= m.input_upper)
        x = m.step(x, res.u, DT)
        assert ARENA.h(m.to_flat(x)) >= 0.0
        best = min(best, float(np.hypot(x[0] - 80.0, x[1])))
    assert best < 0.1

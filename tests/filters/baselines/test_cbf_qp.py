"""The one-step CBF-QP on the control-affine car (``fmpc_shield.filters.baselines.cbf_qp``).

Truth independent of the module: the car's own dynamics (``Ackermann.dynamics``) for the
affine form; the ECBF baseline's ``h''`` (built through the flat input map ``psi``,
``fmpc_shield.filters.ecbf``) for the HOCBF rows; for the QP, its KKT conditions, a second
and a third solver (quadprog, Clarabel) on the same problem, and a linear program
(``scipy.optimize.linprog``) that confirms an infeasible one.
"""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers
from scipy.optimize import linprog

from fmpc_shield.barriers import Capsule, Circle, Ellipse, KeepInEllipse, KeepOut
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError, UnsupportedBarrierError
from fmpc_shield.filters.baselines import CBFQP, make_baseline
from fmpc_shield.filters.ecbf import ECBF
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.shield import Shield

MODEL = Ackermann()
SCENE = (
    KeepInEllipse((40.0, 0.0), (60.0, 45.0)),
    Circle(np.array([20.0, 1.0]), 5.0),
    Ellipse(np.array([30.0, -12.0]), np.array([6.0, 2.0]), 0.4),
    Capsule(np.array([45.0, 10.0]), np.array([55.0, 14.0]), 2.0),
)
#: Heading at the circle, fast: the HOCBF rows bind.
X_BINDING = np.array([8.0, 0.5, 0.05, 11.0])


def _random_state(rng: np.random.Generator) -> np.ndarray:
    return np.array([*rng.uniform([-10.0, -25.0], [80.0, 25.0]), rng.uniform(-3, 3),
                     rng.uniform(3.0, 12.0)])  # fmt: skip


def test_the_affine_form_is_the_cars_dynamics() -> None:
    f = CBFQP(MODEL)
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = _random_state(rng)
        u = rng.uniform(MODEL.input_lower, MODEL.input_upper)
        a, omega = f.to_affine(x, u)
        th, s = x[2], x[3]
        xdot = np.array([s * np.cos(th), s * np.sin(th), omega, a])  # f(x) + g(x) w
        np.testing.assert_allclose(xdot, MODEL.dynamics(x, u), rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(f.from_affine(x, f.to_affine(x, u)), u, rtol=1e-13)
        lo, hi = f.affine_box(x)
        w = f.to_affine(x, u)
        assert np.all(lo <= w + 1e-12) and np.all(w <= hi + 1e-12)


def test_the_rows_are_the_ecbf_second_derivative() -> None:
    f, ecbf = CBFQP(MODEL), ECBF(MODEL, k0=0.72, k1=1.70)
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = _random_state(rng)
        u = rng.uniform(MODEL.input_lower, MODEL.input_upper)
        rows, terms = f.rows(x, SCENE), ecbf.terms(x, SCENE)
        np.testing.assert_allclose(rows.h, terms.h, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(rows.h_dot, terms.h_dot, rtol=1e-10, atol=1e-8)
        h2 = rows.drift + rows.gain @ f.to_affine(x, u)
        np.testing.assert_allclose(h2, terms.drift + terms.gain @ u, rtol=1e-9, atol=1e-7)
    assert (f.params.k0, f.params.k1) == pytest.approx((0.72, 1.70))


def _kkt_holds(problem: qpsolvers.Problem, y: np.ndarray, tol: float = 1e-6) -> bool:
    """Stationarity with nonnegative multipliers on the active rows and bounds."""
    rows = [problem.G, np.eye(len(y)), -np.eye(len(y))]
    rhs = [problem.h, problem.ub, -problem.lb]
    A, b = np.vstack(rows), np.concatenate(rhs)
    active = b - A @ y <= tol * (1.0 + np.abs(b))
    grad = problem.P @ y + problem.q
    if not active.any():
        return bool(np.linalg.norm(grad) <= tol)
    mu, *_ = np.linalg.lstsq(A[active].T, -grad, rcond=None)
    return bool(np.all(mu >= -tol) and np.linalg.norm(A[active].T @ mu + grad) <= tol)


@pytest.mark.parametrize("relaxed", [False, True])
def test_the_answer_meets_its_rows_kkt_and_other_solvers(relaxed: bool) -> None:
    f = CBFQP(MODEL, relaxed=relaxed)
    u_nom = np.array([12.0, 0.0])  # straight at the circle at full speed
    res = f.filter(X_BINDING, u_nom, SCENE)
    assert res.status is FilterStatus.OPTIMAL and res.solver_status == "solved"
    assert not np.allclose(res.u, u_nom)  # it intervened
    problem = f.qp(X_BINDING, u_nom, f.rows(X_BINDING, SCENE))
    y = qpsolvers.solve_problem(problem, solver="daqp").x  # with the slacks, when relaxed
    np.testing.assert_allclose(f.to_affine(X_BINDING, res.u), y[:2], rtol=1e-12)
    if relaxed:  # a quadratic penalty leaves a small slack on a binding row: lambda / 2 rho
        assert res.xi == pytest.approx(float(np.max(y[2:])), abs=1e-12) and res.xi < 1e-3
    assert np.all(problem.G @ y <= problem.h + 1e-7)
    assert _kkt_holds(problem, y)
    for other in ("quadprog", "clarabel"):
        if other in qpsolvers.available_solvers:
            ref = qpsolvers.solve_problem(problem, solver=other)
            assert ref.found
            np.testing.assert_allclose(y, ref.x, atol=1e-6, rtol=1e-6)
    # ... and the physical input meets the ECBF condition built through psi
    terms = ECBF(MODEL).terms(X_BINDING, SCENE)
    margin = terms.gain @ res.u + terms.drift + 1.70 * terms.h_dot + 0.72 * terms.h
    assert np.all(margin >= -1e-6 * (1.0 + np.abs(terms.drift)))


def test_a_safe_nominal_passes_unchanged() -> None:
    x = np.array([0.0, -20.0, 0.0, 6.0])  # far from every keep-out, inside the arena
    u_nom = np.array([6.0, 0.01])
    res = CBFQP(MODEL).filter(x, u_nom, SCENE)
    assert res.status is FilterStatus.OPTIMAL
    np.testing.assert_allclose(res.u, u_nom, atol=1e-9)
    assert res.objective == pytest.approx(0.0, abs=1e-12)


def test_an_infeasible_qp_is_a_counted_failure_with_the_clipped_nominal() -> None:
    x = np.array([97.0, 0.0, 0.0, 12.0])  # 3 m from the arena's wall, heading out of it
    u_nom = np.array([20.0, 0.5])  # outside the box
    f = CBFQP(MODEL)
    rows = f.rows(x, SCENE)
    lo, hi = f.affine_box(x)
    lp = linprog(np.zeros(2), A_ub=-rows.gain, b_ub=rows.rhs, bounds=list(zip(lo, hi)))
    assert lp.status == 2  # infeasible, by an independent solver
    res = f.filter(x, u_nom, SCENE)
    assert res.status is FilterStatus.BACKUP_MANEUVER and res.status.is_backup
    assert res.solver_status == "infeasible"
    np.testing.assert_array_equal(res.u, MODEL.clip_input(u_nom))
    relaxed = CBFQP(MODEL, relaxed=True).filter(x, u_nom, SCENE)
    assert relaxed.status is FilterStatus.OPTIMAL and relaxed.xi > 0.0
    assert np.all(MODEL.input_lower - 1e-9 <= relaxed.u) and np.all(relaxed.u <= MODEL.input_upper)


@pytest.mark.parametrize("certify", [False, True])
def test_the_shield_takes_it(certify: bool) -> None:
    shield = Shield(MODEL, 0.05, filter=make_baseline("cbf_qp", MODEL, 0.05), certify=certify)
    x = np.array([8.0, 0.5, 0.05, 9.0])
    for _ in range(20):
        step = shield.step(x, np.array([12.0, 0.0]), SCENE)
        assert np.all(MODEL.input_lower <= step.u) and np.all(step.u <= MODEL.input_upper)
        assert (step.gate is not None) == certify
        x = MODEL.step(x, step.u, 0.05)
    assert shield.filter_name == "CBFQP"


def test_arguments_are_checked() -> None:
    bad = KeepOut(lambda z: 1.0, lambda z: np.zeros(4), lambda z: np.zeros((4, 4)))
    with pytest.raises(UnsupportedBarrierError, match="KeepOut"):
        CBFQP(MODEL).filter(X_BINDING, np.array([6.0, 0.0]), [bad])
    with pytest.raises(InvalidArgumentError, match="p1 must be > 0"):
        CBFQP(MODEL, p1=0.0)
    with pytest.raises(InvalidArgumentError, match="solver must be an installed qpsolvers"):
        CBFQP(MODEL, solver="no_such_solver")
    with pytest.raises(ArgumentTypeError, match="model must be an Ackermann"):
        CBFQP(object())  # type: ignore[arg-type]
    with pytest.raises(InvalidArgumentError, match="x must have shape"):
        CBFQP(MODEL).filter(np.zeros(3), np.zeros(2), SCENE)
    with pytest.raises(InvalidArgumentError, match="name must be one of"):
        make_baseline("mpc", MODEL, 0.05)

"""The FMPC-CBF filter when the QP fails, the state is unsafe, or no barrier is near, and in
closed loop.

Independent truth used here:
* failed solves from a backend that fails on request (``SwitchableBackend``): the plan's tail
  mapped through the flat maps written out in ``oracles`` (math.md eq. 15), then the backup's
  own command;
* a truly infeasible QP confirmed by the dense re-formulation of eq. 11 solved by Clarabel
  (``mpc_truth.dense_qp``) and by the Clarabel backend;
* the plant flown by its own exact step with the barriers' own ``h`` along the closed loop.
"""

import numpy as np
import pytest
from mpc_truth import (
    ARENA,
    CLARABEL,
    DT,
    MODEL,
    FakeBackup,
    dense_qp,
)
from oracles import flat_state, psi_inv

from fmpc_shield.barriers import Circle
from fmpc_shield.filters.fmpc import FMPCCBF, FMPCCLFCBF
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.lqr import LQRController
from fmpc_shield.qp.backends import QPBackend, QPOutcome
from fmpc_shield.qp.backends.piqp import PIQPBackend


# ------------------------------------------------------------------------------ backups
class SwitchableBackend(QPBackend):
    """The PIQP backend (any backend would do), or on request a failed solve with the given
    status."""

    def __init__(self) -> None:
        self.inner = PIQPBackend()
        self.failure: str | None = None

    def solve_mpc(self, problem):
        if self.failure is not None:
            return QPOutcome(self.failure)
        return self.inner.solve_mpc(problem)

    def solve_qp(self, qp):
        return self.inner.solve_qp(qp)

    def reset(self):
        self.inner.reset()


@pytest.mark.parametrize(
    "failure", ["error: RuntimeError: solver crashed", "error: non-finite solution", "infeasible"]
)
def test_plan_tail_then_backup_maneuver(failure):
    N = 8
    x = np.array([0.0, 0.0, 0.2, 6.0])
    backup, backend = FakeBackup(), SwitchableBackend()
    f = FMPCCBF(MODEL, horizon=N, solver=backend, backup=backup)
    u_nom = np.array([20.0, 0.5])  # outside the box
    first = f.filter(x, u_nom, [ARENA])
    assert first.status is FilterStatus.OPTIMAL
    plan = first.v_plan.copy()
    x = MODEL.step(x, first.u, DT)
    backend.failure = failure
    for j in range(1, N):
        res = f.filter(x, u_nom, [ARENA])
        assert res.status is FilterStatus.BACKUP_PLAN_TAIL
        assert res.solver_status == failure
        expect = np.clip(psi_inv(flat_state(x), plan[j]), MODEL.input_lower, MODEL.input_upper)
        np.testing.assert_allclose(res.u, expect, atol=1e-12)
        assert np.all(res.u >= MODEL.input_lower) and np.all(res.u <= MODEL.input_upper)
        assert not np.allclose(res.u, u_nom)
        assert np.isnan(res.xi) and res.z_plan is None
        x = MODEL.step(x, res.u, DT)
    assert not backup.calls
    for _ in range(3):
        res = f.filter(x, u_nom, [ARENA])
        assert res.status is FilterStatus.BACKUP_MANEUVER
        np.testing.assert_array_equal(res.u, MODEL.input_lower)
        x = MODEL.step(x, res.u, DT)
    # The backup saw the clipped nominal as its hint.
    hint = next(c for c in backup.calls if c[0] == "command")[2]
    np.testing.assert_array_equal(hint, MODEL.clip_input(u_nom))
    # Solver back: optimal again; reset() forgets the plan.
    backend.failure = None
    assert f.filter(x, u_nom, [ARENA]).status is FilterStatus.OPTIMAL
    f.reset()
    backend.failure = failure
    assert f.filter(x, u_nom, [ARENA]).status is FilterStatus.BACKUP_MANEUVER


@pytest.mark.parametrize(
    ("solver", "verdict"), [("piqp", "infeasible"), ("daqp", "infeasible (daqp)")]
)
def test_truly_infeasible_qp_reports_infeasible(solver, verdict):
    """At 12 m/s, 3 m from a circle dead ahead: braking (at most 10.8 m/s^2) needs 6.7 m and
    turning does not move the contact row, so no plan keeps h > 0 with xi >= 0."""
    x = np.array([0.0, 0.0, 0.0, 12.0])
    z = flat_state(x)
    f = FMPCCBF(MODEL, horizon=10, xi_max=0.0, solver=solver, backup=FakeBackup())
    res = f.filter(x, np.array([6.0, 0.0]), [Circle((8.0, 0.0), 5.0)])
    assert res.status is FilterStatus.BACKUP_MANEUVER
    assert res.solver_status == verdict
    assert res.polytope is not None and res.polytope.num_rows == 1
    poly = res.polytope
    assert not dense_qp(z, poly.A, poly.b, 10, xi_max=0.0, vbar=np.zeros(2))["found"]
    reference = FMPCCBF(MODEL, horizon=10, xi_max=0.0, backup=FakeBackup(), **CLARABEL)
    assert reference.filter(x, np.array([6.0, 0.0]), [Circle((8.0, 0.0), 5.0)]).status is (
        FilterStatus.BACKUP_MANEUVER
    )


@pytest.mark.parametrize(
    ("solver", "options", "status"),
    [
        ("piqp", {"max_iter": 1}, "max_iter"),
        ("daqp", {"iter_limit": 1, "piqp": {"max_iter": 1}}, "max_iter (piqp)"),
    ],
)
def test_solver_options_reach_the_solver(solver, options, status):
    x = np.array([0.0, 0.0, 0.2, 6.0])
    f = FMPCCBF(MODEL, horizon=10, solver=solver, solver_options=options, backup=FakeBackup())
    res = f.filter(x, np.array([6.0, 0.0]), [ARENA])
    assert res.solver_status == status
    assert res.status is FilterStatus.BACKUP_MANEUVER


@pytest.mark.parametrize(
    "x",
    [
        np.array([30.0, 1.0, 0.0, 5.0]),  # inside the circle
        np.array([110.0, 0.0, 0.0, 5.0]),  # outside the keep-in arena
    ],
)
def test_unsafe_state_gets_the_backup_maneuver(x):
    backup = FakeBackup()
    f = FMPCCBF(MODEL, horizon=10, backup=backup)
    barriers = [ARENA, Circle((30.0, 0.0), 5.0)]
    res = f.filter(x, np.array([30.0, 0.0]), barriers)
    assert res.status is FilterStatus.UNSAFE_STATE
    assert res.solver_status == "skipped"
    np.testing.assert_array_equal(res.u, MODEL.input_lower)
    assert backup.calls[0][0] == "best_option" and backup.calls[0][2] == tuple(barriers)
    g = FMPCCLFCBF(MODEL, goal=[80.0, 0.0, 0.0, 0.0], horizon=10, backup=backup)
    assert g.control(x, barriers).status is FilterStatus.UNSAFE_STATE


# ------------------------------------------------------------------------------ closed loop
def test_closed_loop_paper_arena_stays_safe():
    m = MODEL
    barriers = [ARENA] + [Circle((30.0, y), 5.0) for y in (-14.0, -6.5, 1.0, 9.0, 16.5)]
    Fd, Gd = m.discretization(DT)
    lqr = LQRController(
        Fd, Gd, np.array([80.0, 0.0, 0.0, 0.0]), np.diag([2.0, 2, 1, 1]), 3 * np.eye(2)
    )
    f = FMPCCBF(m)
    x = np.array([0.0, 0.0, 0.0, 6.0])
    statuses = []
    for _ in range(100):
        z = m.to_flat(x)
        res = f.filter_flat(z, lqr(z), barriers)
        statuses.append(res.status)
        assert np.all(res.u >= m.input_lower) and np.all(res.u <= m.input_upper)
        np.testing.assert_allclose(res.u_nominal, psi_inv(z, lqr(z)), atol=1e-9)
        x = m.step(x, res.u, DT)
        zn = m.to_flat(x)
        assert min(float(bar.h(zn)) for bar in barriers) >= 0.0
    assert statuses.count(FilterStatus.OPTIMAL) >= 95


def test_no_barriers_means_no_cbf_rows():
    x = np.array([0.0, 0.0, 0.0, 6.0])
    vbar = np.array([0.5, 0.2])
    res = FMPCCBF(MODEL, horizon=10, backup=FakeBackup()).filter_flat(flat_state(x), vbar, [])
    assert res.status is FilterStatus.OPTIMAL and res.polytope.num_rows == 0
    ref = dense_qp(flat_state(x), np.zeros((0, 4)), np.zeros(0), 10, vbar=vbar)
    assert res.xi == pytest.approx(5.0) and res.objective == pytest.approx(
        ref["objective"], rel=1e-6
    )

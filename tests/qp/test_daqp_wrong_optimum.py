"""DAQP's check of its own "optimal" answer (``fmpc_shield.qp.backends.daqp``, ``_settle``).

DAQP's exit "optimal" is not taken on trust: the answer is unpacked into a plan and checked
against the QP's rows (``CondensedMPCQP.plan_violation``, ``verdict``) before it is accepted;
a rejected answer goes to PIQP. Here ``daqp.solve`` itself is replaced by one that returns a
wrong optimum with the exit "optimal": inside the simple bounds (the input box and the slack's
bounds, so no bound check sees it), finite, of the right size, but breaking a CBF row by
metres. The backend must reject it and answer with PIQP's plan. Without the row check the
wrong plan would be applied as "solved".

Independent truth used here: the wrong answer's excess over the dense rows it was handed
(``A x - upper``, computed here), and the PIQP backend solving the same problem on its own.
"""

from __future__ import annotations

import itertools

import daqp
import numpy as np
import pytest

from fmpc_shield.barriers import Circle, KeepInEllipse
from fmpc_shield.filters.fmpc import FMPCCBF
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.qp.backends import QPBackend
from fmpc_shield.qp.backends.daqp import DAQPBackend, DAQPCounts
from fmpc_shield.qp.backends.piqp import PIQPBackend

MODEL = Ackermann()
#: The planted answer breaks one of the rows DAQP was given by at least this (m).
WRONG_BY = 3.0


class Capture(QPBackend):
    def __init__(self) -> None:
        self.inner, self.problems = PIQPBackend(), []

    def solve_mpc(self, problem):
        self.problems.append(problem)
        return self.inner.solve_mpc(problem)

    def solve_qp(self, qp):
        return self.inner.solve_qp(qp)


@pytest.fixture(scope="module")
def problem():
    """At 10 m/s toward a circle 12 m ahead (a plan brakes or turns; one at full speed hits)."""
    capture = Capture()
    barriers = [KeepInEllipse((0.0, 0.0), (60.0, 45.0)), Circle((16.0, 0.0), 4.0)]
    f = FMPCCBF(MODEL, solver=capture)
    assert f.filter(np.array([0.0, 0.0, 0.0, 10.0]), np.array([0.0, 0.0]), barriers).feasible
    return capture.problems[0]


def wrong_daqp(real):
    """``daqp.solve`` answering the worst box corner held over the horizon (the slack kept),
    with exit 1 ("optimal"), when it breaks a given row by ``WRONG_BY``; ``planted`` lists
    the excesses planted."""
    planted: list[float] = []

    def solve(H, f, A, upper, lower, **settings):
        x, fval, flag, info = real(H, f, A, upper, lower, **settings)
        nv = H.shape[0]
        if flag != 1 or A.shape[0] == 0:
            return x, fval, flag, info
        m = 2
        best = None
        for corner in itertools.product(*((lower[j], upper[j]) for j in range(m))):
            w = np.append(np.tile(corner, (nv - 1) // m), x[-1])
            excess = float(np.max(A @ w - upper[nv:]))
            if best is None or excess > best[0]:
                best = (excess, w)
        if best[0] < WRONG_BY:
            return x, fval, flag, info
        w = best[1]
        assert np.all(w >= lower[:nv]) and np.all(w <= upper[:nv])  # no bound is broken
        planted.append(best[0])
        return w, fval, 1, info

    return solve, planted


@pytest.mark.parametrize("working_set", [False, True])
def test_a_wrong_optimal_exit_is_rejected_and_piqp_answers(monkeypatch, problem, working_set):
    solve, planted = wrong_daqp(daqp.solve)
    monkeypatch.setattr(daqp, "solve", solve)
    backend = DAQPBackend(working_set=working_set)
    out = backend.solve_mpc(problem)
    assert planted and min(planted) >= WRONG_BY
    assert out.status == "solved (piqp)"
    assert backend.counts == DAQPCounts(fallback=1)
    reference = PIQPBackend().solve_mpc(problem)
    np.testing.assert_array_equal(out.plan.v, reference.plan.v)
    # and PIQP's plan keeps the CBF rows the planted one broke
    rows, alpha = problem.rows, problem.structure.alpha
    h = rows.b - out.plan.z @ rows.A.T
    assert np.all(h[1:] - (1.0 - alpha) * h[:-1] >= out.plan.xi - 1e-6)


def test_without_the_plant_daqp_answers_itself(problem):
    backend = DAQPBackend()
    out = backend.solve_mpc(problem)
    assert out.status == "solved" and backend.counts == DAQPCounts(solved=1)

"""The filters' boundary check of every backend (``fmpc_shield.qp.backends.boundary``).

Backend doubles wrap a real backend and plant one fault every few calls: they raise, return a
plan with a NaN, a plan of the wrong shape, or a wrong "optimum" that breaks a CBF row by at
least 3 m. Each planted fault must be caught at the filter's boundary and handled as an
infeasible QP (the plan's tail, then the backup; ECBF: its zero input), counted, and flagged in
``info["shield"]``, with no exception out of ``env.step`` and the applied input certified.

Independent truth used here:
* where the faults are: each double records the calls it planted one in;
* the wrong optimum's excess: the plan flown by the exact flat chain (``oracles.simulate``) and
  its CBF rows evaluated in plain loops, not by the code under test;
* "handled as an infeasible QP": the same calls with a double that answers ``"infeasible"`` at
  the same calls give bit-identical inputs and statuses;
* safety: the env's own cost, and the backup's certificate at the plant's actual state after
  each step.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from oracles import simulate
from plants import CAR

from fmpc_shield import FMPCShield
from fmpc_shield.agents.counters import SafetyCounters
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.errors import SolverError
from fmpc_shield.filters.ecbf import ECBF
from fmpc_shield.filters.fmpc import FMPCCBF
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.flat import StateConstraints
from fmpc_shield.qp.backends import QPBackend, QPOutcome, solve_mpc_checked, solve_qp_checked
from fmpc_shield.qp.backends.boundary import BOUNDARY_TOL, FAULT_PREFIX
from fmpc_shield.qp.backends.daqp import DAQPBackend
from fmpc_shield.qp.backends.piqp import PIQPBackend
from fmpc_shield.qp.problem import MPCPlan, MPCProblem

#: A planted wrong optimum breaks a CBF row by at least this (m).
WRONG_BY = 3.0


# ----------------------------------------------------------------------------- the truth
def cbf_excess(problem: MPCProblem, z: np.ndarray, xi: float) -> float:
    """The largest ``xi - (h_i(z_{k+1}) - (1 - alpha) h_i(z_k))`` over the imposed pairs, in
    plain loops."""
    alpha, worst = problem.structure.alpha, -np.inf
    rows = problem.rows
    for a, b, start in zip(rows.A.tolist(), rows.b.tolist(), rows.starts, strict=True):
        for k in range(start, z.shape[0] - 1):
            h0 = b - sum(ai * zi for ai, zi in zip(a, z[k].tolist(), strict=True))
            h1 = b - sum(ai * zi for ai, zi in zip(a, z[k + 1].tolist(), strict=True))
            worst = max(worst, xi - (h1 - (1.0 - alpha) * h0))
    return worst


# ----------------------------------------------------------------------------- the doubles
def raises(problem, outcome):
    raise RuntimeError("solver exploded")


def nan_plan(problem, outcome):
    v = outcome.plan.v.copy()
    v[0, 0] = np.nan
    return dataclasses.replace(outcome, plan=dataclasses.replace(outcome.plan, v=v))


def transposed_plan(problem, outcome):
    v = np.ascontiguousarray(outcome.plan.v.T)
    return dataclasses.replace(outcome, plan=dataclasses.replace(outcome.plan, v=v))


def wrong_optimum(problem, outcome):
    """A vertex of ``V(z_t)`` held over the horizon (inside the input set, the slack kept),
    flown by the exact chain: planted when it breaks a CBF row by ``WRONG_BY`` or more."""
    if problem.rows.num_rows == 0:
        return None
    xi, N = outcome.plan.xi, problem.structure.horizon
    best = None
    for vertex in problem.inputs.vertices:
        v = np.tile(vertex, (N, 1))
        z = simulate(problem.z0, v)
        excess = cbf_excess(problem, z, xi)
        if excess >= WRONG_BY and (best is None or excess > best[0]):
            best = (excess, MPCPlan(v, z, xi))
    return None if best is None else dataclasses.replace(outcome, plan=best[1])


FAULTS = {
    "raises": raises,
    "nan": nan_plan,
    "wrong_shape": transposed_plan,
    "wrong_optimum": wrong_optimum,
}
WHAT = {
    "raises": "solve_mpc raised RuntimeError: solver exploded",
    "nan": "its plan's v is not finite",
    "wrong_shape": "its plan's v has shape (2, 50), not (50, 2)",
    "wrong_optimum": "its plan breaks its CBF row",
}


class Faulty(QPBackend):
    """A real backend whose solved answers get ``fault`` every ``every``-th call (from the
    first); ``planted[j]``: whether call ``j`` got one."""

    def __init__(self, fault, every: int = 3, inner: QPBackend | None = None) -> None:
        self.inner = DAQPBackend() if inner is None else inner
        self.fault, self.every = fault, every
        self.planted: list[bool] = []

    def solve_mpc(self, problem):
        outcome = self.inner.solve_mpc(problem)
        return self._plant(len(self.planted) % self.every == 0 and outcome.plan is not None,
                           problem, outcome)  # fmt: skip

    def _plant(self, due: bool, problem, outcome):
        self.planted.append(due)  # (before the fault: it may raise)
        faulty = self.fault(problem, outcome) if due else None
        self.planted[-1] = faulty is not None
        return outcome if faulty is None else faulty

    def solve_qp(self, qp):
        return self.inner.solve_qp(qp)

    def reset(self):
        self.inner.reset()


class InfeasibleAt(QPBackend):
    """The same real backend, answering ``"infeasible"`` at the calls a ``Faulty`` planted."""

    def __init__(self, planted: list[bool]) -> None:
        self.inner, self.planted, self.calls = DAQPBackend(), planted, 0

    def solve_mpc(self, problem):
        outcome = self.inner.solve_mpc(problem)
        self.calls += 1
        return QPOutcome("infeasible") if self.planted[self.calls - 1] else outcome

    def solve_qp(self, qp):
        return self.inner.solve_qp(qp)


# ----------------------------------------------------------------------------- FMPC-CBF
def _loop(backend, steps=40):
    """The car's charge at a row of circles (``plants.CAR``), flown by the filter's input."""
    barriers, x, u_nom = CAR.charge
    f = FMPCCBF(CAR.model, solver=backend)
    out = []
    for _ in range(steps):
        res = f.filter(x, u_nom, barriers)
        out.append(res)
        x = CAR.model.step(x, res.u, CAR.dt)
    return out


@pytest.mark.parametrize("kind", FAULTS)
def test_a_fault_is_handled_exactly_as_an_infeasible_qp(kind):
    faulty = Faulty(FAULTS[kind])
    results = _loop(faulty)
    assert sum(faulty.planted) >= 3, "the scene must give the double something to plant"
    twin = _loop(InfeasibleAt(faulty.planted))
    for planted, res, ref in zip(faulty.planted, results, twin, strict=True):
        np.testing.assert_array_equal(res.u, ref.u)
        assert res.status is ref.status
        assert res.solver_fault is planted
        if planted:
            assert res.status in (FilterStatus.BACKUP_PLAN_TAIL, FilterStatus.BACKUP_MANEUVER)
            assert res.solver_status.startswith(f"{FAULT_PREFIX}Faulty: {WHAT[kind]}")
            assert not res.qp_solved and res.z_plan is None and np.isnan(res.xi)
        else:
            assert res.solver_status == ref.solver_status
    # a fault after a solved call flies that plan's tail, as an infeasible QP would
    after_solved = [
        j for j in range(1, len(results)) if faulty.planted[j] and results[j - 1].feasible
    ]
    assert after_solved
    assert all(results[j].status is FilterStatus.BACKUP_PLAN_TAIL for j in after_solved)


def test_the_wrong_optimum_breaks_a_cbf_row_by_metres():
    """The planted plan is the QP's size, finite and inside the input set: only its CBF rows
    are wrong (by ``WRONG_BY`` or more, by the plain-loop truth)."""
    seen = []

    def record(problem, outcome):
        planted = wrong_optimum(problem, outcome)
        if planted is not None:
            plan = planted.plan
            seen.append(cbf_excess(problem, plan.z, plan.xi))
            assert np.all(plan.v @ problem.inputs.H.T <= problem.inputs.g + 1e-9)
        return planted

    _loop(Faulty(record))
    assert seen and min(seen) >= WRONG_BY


@pytest.mark.parametrize("kind", FAULTS)
def test_faults_through_the_shield_on_the_car_env(kind):
    """Counted, flagged in ``info["shield"]``, no exception, every step certified and safe."""
    faulty = Faulty(FAULTS[kind], every=2)
    env = FMPCShield(AckermannBarrierEnv(), filter_options={"solver": faulty})
    _, info = env.reset(seed=3)
    assert info["shield"]["solver_fault"] is False
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(3)
    counters, planted_steps = SafetyCounters(), 0
    for _ in range(120):
        calls = len(faulty.planted)
        _, _, terminated, truncated, info = env.step(rng.uniform(low, high))
        planted = len(faulty.planted) > calls and faulty.planted[-1]
        planted_steps += planted
        counters = counters.record(info)
        shield, fr = info["shield"], env.last_result.filter_result
        assert shield["solver_fault"] is planted
        assert fr.solver_fault is planted
        if planted:
            assert shield["infeasible"] and fr.status.is_backup
            assert fr.solver_status.startswith(f"{FAULT_PREFIX}Faulty: ")
        plant = env.unwrapped
        assert info["cost"] == 0.0
        assert shield["certified"]
        assert env.shield.backup.certify(plant.state, plant.certification_barriers).any()
        if terminated or truncated:
            break
    assert planted_steps >= 5
    assert counters.solver_faults == planted_steps <= counters.infeasible
    summary = counters.summary()
    assert summary["solver_fault_step_rate"] == planted_steps / counters.steps


# ----------------------------------------------------------------------------- ECBF
def _qp_raises(qp, outcome):
    raise ValueError("bad pivot")


def _qp_nan(qp, outcome):
    return dataclasses.replace(outcome, x=np.full(2, np.nan))


def _qp_shape(qp, outcome):
    return dataclasses.replace(outcome, x=np.append(outcome.x, 0.0))


def _qp_wrong(qp, outcome):
    """The answer moved along a row's unit normal until it breaks that row by 3 (the CBF row
    nearest to binding when there is one, else the upper bound of the first input)."""
    x = outcome.x
    if qp.G.shape[0]:
        i = int(np.argmax(qp.G @ x - qp.h))
        x = x + (3.0 - (qp.G[i] @ x - qp.h[i])) * qp.G[i]
    else:
        x = x + np.array([3.0 + qp.ub[0] - x[0], 0.0])
    return dataclasses.replace(outcome, x=x)


QP_FAULTS = {"raises": _qp_raises, "nan": _qp_nan, "wrong_shape": _qp_shape, "wrong": _qp_wrong}


class FaultyQP(Faulty):
    def __init__(self, fault, every: int = 2) -> None:
        super().__init__(fault, every, PIQPBackend())

    def solve_qp(self, qp):
        outcome = self.inner.solve_qp(qp)
        return self._plant(len(self.planted) % self.every == 0 and outcome.x is not None, qp,
                           outcome)  # fmt: skip


@pytest.mark.parametrize("kind", QP_FAULTS)
def test_ecbf_faults_are_its_infeasible_step(kind):
    barriers, x, u_nom = CAR.charge
    faulty = FaultyQP(QP_FAULTS[kind])
    f = ECBF(CAR.model, solver=faulty)
    for _ in range(6):
        res = f.filter(x, u_nom, barriers)
        assert res.solver_fault is faulty.planted[-1]
        if res.solver_fault:
            assert res.status is FilterStatus.INFEASIBLE_ZERO
            np.testing.assert_array_equal(res.u, [0.0, 0.0])
            assert res.solver_status.startswith(f"{FAULT_PREFIX}FaultyQP: ")
        x = CAR.model.step(x, CAR.model.clip_input(res.u), CAR.dt)
    assert sum(faulty.planted) == 3


@pytest.mark.parametrize("kind", QP_FAULTS)
def test_ecbf_faults_through_the_shield(kind):
    faulty = FaultyQP(QP_FAULTS[kind])
    env = FMPCShield(AckermannBarrierEnv(), filter="ecbf", filter_options={"solver": faulty})
    env.reset(seed=5)
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(5)
    counters = SafetyCounters()
    for _ in range(40):
        calls = len(faulty.planted)
        _, _, terminated, truncated, info = env.step(rng.uniform(low, high))
        counters = counters.record(info)
        planted = len(faulty.planted) > calls and faulty.planted[-1]
        assert info["shield"]["solver_fault"] is planted
        plant = env.unwrapped
        assert info["cost"] == 0.0
        assert env.shield.backup.certify(plant.state, plant.certification_barriers).any()
        if terminated or truncated:
            break
    assert counters.solver_faults == sum(faulty.planted) >= 5


# ----------------------------------------------------------------------------- the check
class Recorder(QPBackend):
    """``inner``'s answers, the last problem and outcome kept."""

    name = "recorder"

    def __init__(self, answer=None) -> None:
        self.inner, self.answer = DAQPBackend(), answer
        self.problem = self.outcome = None

    def solve_mpc(self, problem):
        self.problem = problem
        self.outcome = self.inner.solve_mpc(problem)
        return self.outcome if self.answer is None else self.answer(problem, self.outcome)

    def solve_qp(self, qp):
        return self.inner.solve_qp(qp)


@pytest.fixture(scope="module")
def solved() -> tuple[MPCProblem, QPOutcome]:
    """A problem of the car's charge and DAQP's optimum."""
    barriers, x, u_nom = CAR.charge
    rec = Recorder()
    f = FMPCCBF(CAR.model, solver=rec)
    assert f.filter(x, u_nom, barriers).feasible and rec.problem.rows.num_rows
    return rec.problem, rec.outcome


def _answer(outcome):
    return lambda problem, _: outcome


def test_a_good_answer_passes_as_the_same_object(solved):
    problem, outcome = solved
    assert solve_mpc_checked(Recorder(_answer(outcome)), problem) is outcome
    unsolved = QPOutcome("max_iter", iterations=50)
    assert solve_mpc_checked(Recorder(_answer(unsolved)), problem) is unsolved


def _plan(outcome, **change):
    return dataclasses.replace(outcome, plan=dataclasses.replace(outcome.plan, **change))


def _malformed(outcome, problem):
    p = outcome.plan
    z_shifted = p.z.copy()
    z_shifted[10, 0] += 2 * BOUNDARY_TOL  # off the dynamics
    z0_moved = p.z.copy()
    z0_moved[0, 1] += 2 * BOUNDARY_TOL
    z_inf = p.z.copy()
    z_inf[3, 1] = np.inf
    return {
        "returned None": (None, "solve_mpc returned a NoneType, not a QPOutcome"),
        "status not a str": (
            dataclasses.replace(outcome, status=1),
            "solve_mpc returned a status of type int, not str",
        ),
        "x without a plan": (
            dataclasses.replace(outcome, plan=None),
            "solve_mpc returned a solution without a plan",
        ),
        "v of strings": (_plan(outcome, v=[["a", "b"]]), "its plan's v is not an array of numbers"),
        "z short": (_plan(outcome, z=p.z[:-1]), "its plan's z has shape (50, 4), not (51, 4)"),
        "xi an array": (_plan(outcome, xi=np.array([p.xi])), "its plan's xi has shape (1,)"),
        "z infinite": (_plan(outcome, z=z_inf), "its plan's z is not finite"),
        "initial state": (_plan(outcome, z=z0_moved), "breaks the initial state z_0 = z_t by"),
        "dynamics": (_plan(outcome, z=z_shifted), "breaks the dynamics z_{k+1} = F_d z_k"),
        "slack": (_plan(outcome, xi=-2 * BOUNDARY_TOL), "breaks the slack bounds 0 <= xi"),
        "slack max": (_plan(outcome, xi=problem.structure.xi_max + 1.0), "breaks"),
        "input rows": (_plan(outcome, v=p.v * 100.0), "breaks"),
    }


def test_each_malformed_answer_is_a_fault_that_names_the_backend_and_the_error(solved):
    problem, outcome = solved
    for case, (answer, what) in _malformed(outcome, problem).items():
        checked = solve_mpc_checked(Recorder(_answer(answer)), problem)
        assert checked.status.startswith(f"{FAULT_PREFIX}Recorder 'recorder': "), case
        assert what in checked.status, (case, checked.status)
        assert checked.plan is None and checked.x is None, case
        assert isinstance(checked.fault, SolverError), case
        assert checked.status == f"{FAULT_PREFIX}{checked.fault}", case


def test_the_input_rows_and_the_state_rows_are_checked(solved):
    """Inputs scaled far outside ``V(z_t)`` but flown consistently (only the input rows
    broken), and a state row that the optimum's states break."""
    problem, outcome = solved
    v = outcome.plan.v * 100.0
    plan = MPCPlan(v, simulate(problem.z0, v), outcome.plan.xi)
    no_rows = dataclasses.replace(problem.rows, A=problem.rows.A[:0], b=problem.rows.b[:0],
                                  starts=())  # fmt: skip
    bare = MPCProblem(problem.structure, problem.z0, no_rows, problem.inputs, problem.cost)
    checked = solve_mpc_checked(Recorder(_answer(_plan(outcome, v=v, z=plan.z))), bare)
    assert "its plan breaks its input-set row " in checked.status
    speed = float(np.abs(outcome.plan.z[1:, 2]).max())
    for cap, faulted in ((speed + 0.5 * BOUNDARY_TOL, False), (speed - 2 * BOUNDARY_TOL, True)):
        state = StateConstraints(np.array([[0.0, 0.0, 2.0, 0.0], [0.0, 0.0, -2.0, 0.0]]),
                                 np.array([2 * cap, 2 * cap]))  # fmt: skip
        limited = dataclasses.replace(problem, state=state)
        checked = solve_mpc_checked(Recorder(_answer(outcome)), limited)
        assert (checked.status.startswith(FAULT_PREFIX)) is faulted
        assert ("its plan breaks its state row " in checked.status) is faulted


def test_the_tolerance_is_absolute_and_stated(solved):
    """The slack bound ``xi >= 0`` alone moves with ``xi`` lowered (the CBF rows loosen)."""
    problem, outcome = solved
    for xi, faulted in ((-0.5 * BOUNDARY_TOL, False), (-1.5 * BOUNDARY_TOL, True)):
        checked = solve_mpc_checked(Recorder(_answer(_plan(outcome, xi=xi))), problem)
        assert checked.status.startswith(FAULT_PREFIX) is faulted, checked.status
    assert BOUNDARY_TOL == 1e-3


def test_solve_qp_checked_names_a_backend_without_a_registered_name():
    from fmpc_shield.qp.backends import StandardQP

    qp = StandardQP(2 * np.eye(2), np.zeros(2), np.zeros((0, 2)), np.zeros(0), -np.ones(2),
                    np.ones(2))  # fmt: skip
    backend = FaultyQP(_qp_raises, every=1)
    out = solve_qp_checked(backend, qp)
    assert out.status == f"{FAULT_PREFIX}FaultyQP: solve_qp raised ValueError: bad pivot"
    good = PIQPBackend()
    np.testing.assert_array_equal(solve_qp_checked(good, qp).x, good.solve_qp(qp).x)
    outside = FaultyQP(lambda qp, o: dataclasses.replace(o, x=np.array([1.0 + 2e-3, 0.0])), 1)
    assert "breaks its rows by 0.002" in solve_qp_checked(outside, qp).status

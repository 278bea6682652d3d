"""Closed-loop simulator: exact integration, goal timing, barrier bookkeeping, step counts."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from fmpc_shield.barriers import Circle, KeepInEllipse, MovingBarrier
from fmpc_shield.filters.result import FilterResult, FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.scenarios import paper_scenario
from fmpc_shield.simulate import Rollout, barrier_values, simulate

MODEL = Ackermann()


@settings(max_examples=15, deadline=None)
@given(
    st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-np.pi, np.pi), st.floats(3, 12)),
    st.tuples(st.floats(3, 12), st.floats(-0.1, 0.1)),
    st.sampled_from([0.05, 0.5, 2.5]),
)
def test_rollout_is_exact_for_constant_input_at_any_dt(xs, us, dt):
    """The car's step is exact (math.md section 1): the rollout meets a tight ODE solve at
    every sample, for small and large control periods alike (RK4 was off by ~1e-3 m at 0.5 s
    and unstable past 2.32 s)."""
    x0, u = np.array(xs), np.array(us)
    steps = round(3.0 / dt)
    roll = simulate(MODEL, x0, lambda t, x: u, (), steps=steps, dt=dt)
    truth = solve_ivp(
        lambda t, x: MODEL.dynamics(x, u),
        (0.0, steps * dt),
        x0,
        t_eval=roll.t,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
    )
    np.testing.assert_allclose(roll.x, truth.y.T, atol=1e-8)
    np.testing.assert_allclose(roll.t, dt * np.arange(steps + 1))
    np.testing.assert_array_equal(roll.u, np.tile(u, (steps, 1)))


def test_rollout_steps_the_model():
    """Each sample is ``model.step`` of the last under the applied input, bit for bit."""
    rng = np.random.default_rng(0)
    inputs = np.column_stack([rng.uniform(3, 12, 40), rng.uniform(-0.1, 0.1, 40)])
    x0 = np.array([1.0, 2.0, 0.3, 4.0])
    roll = simulate(MODEL, x0, lambda t, x: inputs[round(t / 0.1)], (), steps=40, dt=0.1)
    for k in range(40):
        assert MODEL.step(roll.x[k], roll.u[k], 0.1).tobytes() == roll.x[k + 1].tobytes()


def test_goal_timing_on_a_straight_line():
    # s_c = s = 6 keeps the speed (s' = a_s s + b_s s_c = 0): px = 6 t exactly.
    x0 = np.array([0.0, 0.0, 0.0, 6.0])
    u = np.array([6.0, 0.0])
    roll = simulate(MODEL, x0, lambda t, x: u, (), steps=100, dt=0.05, goal=(30.0, 0.0))
    np.testing.assert_allclose(roll.x[:, 0], 6.0 * roll.t, atol=1e-9)
    # First sample with 30 - 6 t <= 2, i.e. t >= 4.666..: t = 4.70.
    assert roll.reached_goal
    assert roll.time_to_goal_s == pytest.approx(4.70)
    # A flat goal [gx, gy, 0, 0] is read as its position; a tighter radius arrives later.
    late = simulate(
        MODEL, x0, lambda t, x: u, (), steps=100, goal=np.array([30.0, 0, 0, 0]), goal_radius=0.1
    )
    assert late.time_to_goal_s == pytest.approx(5.00)  # 30 - 6 t <= 0.1: t >= 4.983
    never = simulate(MODEL, x0, lambda t, x: u, (), steps=100, goal=(30.0, 5.0))
    assert not never.reached_goal and never.time_to_goal_s is None
    nogoal = simulate(MODEL, x0, lambda t, x: u, (), steps=10)
    assert not nogoal.reached_goal and nogoal.goal is None


def test_barrier_values_and_margins():
    sc = paper_scenario()
    u = np.array([6.0, 0.0])
    roll = simulate(MODEL, sc.x0, lambda t, x: u, sc.barriers, steps=80)
    p = roll.x[:, :2]
    d_arena = (p - 40.0 * np.array([1.0, 0.0])) / np.array([60.0, 45.0])
    truth = [1.0 - np.sum(d_arena**2, axis=1)]
    for c in sc.obstacles:
        truth.append(np.sum((p - c.center) ** 2, axis=1) - 25.0)
    truth = np.stack(truth, axis=1)
    np.testing.assert_allclose(roll.h, truth, atol=1e-9)
    assert roll.min_barrier == pytest.approx(truth.min())
    # Straight at the wall at 6 m/s for 4 s: reaches x = 24, short of the wall's face.
    assert roll.x[-1, 0] == pytest.approx(24.0)
    assert roll.min_barrier > 0.0
    assert roll.input_violation_max == 0.0
    # A plain-array controller has no status and no QP.
    assert roll.status == (None,) * 80
    assert roll.infeasible_steps == 0 and roll.fallback_steps == 0
    assert np.all(np.isnan(roll.xi))


def test_moving_barrier_is_evaluated_where_it_is():
    mover = MovingBarrier(Circle(np.array([10.0, 0.0]), 1.0), end=np.array([10.0, 10.0]), period=4)
    roll = simulate(MODEL, np.array([0, 0, 0, 6.0]), lambda t, x: np.array([6.0, 0]), (mover,), 40)
    centers = np.stack([mover.center_at(t) for t in roll.t])
    truth = np.sum((roll.x[:, :2] - centers) ** 2, axis=1) - 1.0
    np.testing.assert_allclose(roll.h[:, 0], truth, atol=1e-9)
    np.testing.assert_allclose(
        barrier_values(MODEL, roll.t, roll.x, (mover,))[:, 0], truth, atol=1e-9
    )


def _result(u, status, solver_status, xi=1.0):
    u = np.asarray(u, float)
    return FilterResult(
        u=u,
        v=np.zeros(2),
        u_nominal=u,
        status=status,
        solver_status=solver_status,
        xi=xi,
        safe_set_ms=1.0,
        qp_ms=2.0,
    )


def test_counts_statuses_and_input_violation():
    # Step k: OPTIMAL, a backup after a failed QP, a backup with a solved QP (a gatekeeper
    # override), the ECBF zero input; repeated.
    cycle = [
        _result([6.0, 0.0], FilterStatus.OPTIMAL, "solved"),
        _result([6.0, 0.1], FilterStatus.BACKUP_PLAN_TAIL, "infeasible", np.nan),
        _result([6.0, -0.1], FilterStatus.BACKUP_MANEUVER, "solved"),
        _result([0.0, 0.0], FilterStatus.INFEASIBLE_ZERO, "max_iter", np.nan),
    ]
    calls = []

    def ctrl(t, x):
        calls.append(t)
        return cycle[(len(calls) - 1) % 4]

    roll = simulate(MODEL, np.array([0, 0, 0, 6.0]), ctrl, (), steps=8, keep_results=True)
    assert calls == pytest.approx(list(0.05 * np.arange(8)))
    assert roll.infeasible_steps == 4
    assert roll.fallback_steps == 6
    assert roll.input_violation_max == pytest.approx(3.0)  # s_c = 0 below s_min = 3
    assert roll.status[:4] == (
        FilterStatus.OPTIMAL,
        FilterStatus.BACKUP_PLAN_TAIL,
        FilterStatus.BACKUP_MANEUVER,
        FilterStatus.INFEASIBLE_ZERO,
    )
    np.testing.assert_array_equal(roll.qp_ms, 2.0)
    np.testing.assert_array_equal(roll.safe_set_ms, 1.0)
    assert roll.results is not None and roll.results[0] is cycle[0]
    summary = roll.summary()
    assert summary["timing_ms"]["qp"] == {"median": 2.0, "p95": 2.0}
    assert set(summary["timing_ms"]) == {"safe_set", "qp", "step"}
    assert summary["infeasible_steps"] == 4 and summary["fallback_steps"] == 6
    assert summary["steps"] == 8
    assert isinstance(roll, Rollout)
    assert simulate(MODEL, np.array([0, 0, 0, 6.0]), ctrl, (), steps=2).results is None


def test_validation():
    x0 = np.array([0, 0, 0, 6.0])
    ok = lambda t, x: np.array([6.0, 0.0])  # noqa: E731
    with pytest.raises(ValueError, match="x0"):
        simulate(MODEL, np.zeros(3), ok, ())
    with pytest.raises(ValueError, match="steps"):
        simulate(MODEL, x0, ok, (), steps=0)
    with pytest.raises(TypeError, match="steps"):
        simulate(MODEL, x0, ok, (), steps=2.5)
    with pytest.raises(ValueError, match="dt"):
        simulate(MODEL, x0, ok, (), dt=-0.1)
    with pytest.raises(ValueError, match="goal_radius"):
        simulate(MODEL, x0, ok, (), goal=(1, 1), goal_radius=-1)
    with pytest.raises(ValueError, match="goal"):
        simulate(MODEL, x0, ok, (), goal=(1,))
    with pytest.raises(TypeError, match="controller"):
        simulate(MODEL, x0, "nope", ())
    with pytest.raises(TypeError, match="model"):
        simulate(object(), x0, ok, ())
    with pytest.raises(TypeError, match=r"barriers\[1\] must be a Barrier"):
        simulate(MODEL, x0, ok, (KeepInEllipse((0, 0), (5, 5)), 3))
    # The one barrier-list check of the package (fmpc_shield.barriers.checks.barrier_tuple).
    for bad in (Circle((1.0, 1.0), 1.0), "arena", {KeepInEllipse((0, 0), (5, 5))}):
        with pytest.raises(TypeError, match="barriers must be a sequence of Barrier"):
            simulate(MODEL, x0, ok, bad)
    with pytest.raises(TypeError, match="x0 must be an array of real numbers"):
        simulate(MODEL, x0 + 0j, ok, ())
    with pytest.raises(ValueError, match="controller output"):
        simulate(MODEL, x0, lambda t, x: np.array([np.nan, 0.0]), (), steps=3)
    with pytest.raises(ValueError, match="controller output"):
        simulate(MODEL, x0, lambda t, x: np.zeros(3), (), steps=3)

"""ECBF baseline: constraints, optimality, fallback and the exact second derivative of h.

Truth used here is independent of ``fmpc_shield.filters.ecbf``: the barrier derivatives are written
out analytically for circles and ellipses, the QP optimum is found by enumerating the
candidate points of a 2-D projection onto a polygon, infeasibility is confirmed by a linear
program, and ``h''`` is compared with a finite-difference second derivative of ``h`` along an
RK4 trajectory.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
)
from fmpc_shield.filters.ecbf import ECBF
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.flat import rk4_step

MODEL = Ackermann()
K0, K1 = 0.72, 1.70
#: The ECBF's QP through qpsolvers' Clarabel (``ECBF(MODEL, **CLARABEL)``).
CLARABEL = {"solver": "qpsolvers", "solver_options": {"solver": "clarabel"}}
ARENA = KeepInEllipse(center=(40.0, 0.0), semi_axes=(60.0, 45.0))
OBSTACLES = (Circle(np.array([30.0, 5.0]), 5.0), Circle(np.array([30.0, -6.0]), 4.0))


def analytic_rows(x: np.ndarray, barriers) -> tuple[np.ndarray, np.ndarray]:
    """ECBF rows ``a_j u >= -b_j`` written out by hand for circles and keep-in ellipses.

    ``h'' + k1 h' + k0 h = a_j . u + b_j``; pddot uses the model's own ``psi`` (``flat_input``),
    separated into its ``u``-free part and its columns (``psi`` is affine in ``u``).
    """
    p = x[:2]
    pdot = x[3] * np.array([np.cos(x[2]), np.sin(x[2])])
    c = MODEL.flat_input(x, np.zeros(2))
    D = np.stack([MODEL.flat_input(x, e) - c for e in np.eye(2)], axis=1)
    rows, offsets = [], []
    for b in barriers:
        if isinstance(b, Circle):
            d = p - b.center
            h = d @ d - b.radius**2
            hd = 2.0 * d @ pdot
            drift = 2.0 * pdot @ pdot + 2.0 * d @ c
            gain = 2.0 * d @ D
        elif isinstance(b, KeepInEllipse):
            E = b.E
            d = p - b.center
            h = 1.0 - d @ E @ d
            hd = -2.0 * d @ E @ pdot
            drift = -2.0 * pdot @ E @ pdot - 2.0 * d @ E @ c
            gain = -2.0 * d @ E @ D
        else:
            raise AssertionError(type(b))
        rows.append(gain)
        offsets.append(drift + K1 * hd + K0 * h)
    return np.array(rows), np.array(offsets)


def projection_truth(ubar, rows, offsets, lo, hi):
    """Closest point to ``ubar`` of ``{u : rows u + offsets >= 0, lo <= u <= hi}`` (2-D).

    The optimum of a 2-D projection lies at ``ubar``, on one edge line, or at a vertex: try all
    candidates, keep the feasible ones, return the nearest (None if the polygon is empty).
    """
    A = np.vstack([-rows, np.eye(2), -np.eye(2)])  # A u <= b
    b = np.concatenate([offsets, hi, -lo])
    norm = np.linalg.norm(A, axis=1)
    A, b = A / norm[:, None], b / norm
    cands = [ubar]
    for a, bi in zip(A, b):
        cands.append(ubar - (a @ ubar - bi) * a)
    for i, j in itertools.combinations(range(len(b)), 2):
        M = np.array([A[i], A[j]])
        if abs(np.linalg.det(M)) > 1e-12:
            cands.append(np.linalg.solve(M, [b[i], b[j]]))
    feas = [c for c in cands if np.all(A @ c <= b + 1e-9)]
    if not feas:
        return None
    return min(feas, key=lambda c: float(np.sum((c - ubar) ** 2)))


states = st.tuples(
    st.floats(0.0, 25.0),
    st.floats(-20.0, 20.0),
    st.floats(-np.pi, np.pi),
    st.floats(3.0, 12.0),
)
inputs = st.tuples(st.floats(0.0, 15.0), st.floats(-0.3, 0.3))


@settings(max_examples=40, deadline=None)
@given(states, inputs)
def test_solution_satisfies_constraints_and_is_the_projection(xs, us):
    x = np.array(xs)
    ubar = np.array(us)
    barriers = (ARENA, *OBSTACLES)
    res = ECBF(MODEL, K0, K1).filter(x, ubar, barriers)
    rows, offsets = analytic_rows(x, barriers)
    truth = projection_truth(ubar, rows, offsets, MODEL.input_lower, MODEL.input_upper)
    if truth is None:
        assert res.status is FilterStatus.INFEASIBLE_ZERO
        np.testing.assert_array_equal(res.u, [0.0, 0.0])
        return
    if res.status is FilterStatus.INFEASIBLE_ZERO:
        # Only acceptable on a degenerate (near-empty) polygon: check it is a sliver.
        slack = np.min(rows @ truth + offsets)
        assert slack < 1e-6 * (1.0 + np.abs(offsets).max())
        return
    u = res.u
    assert np.all(u >= MODEL.input_lower) and np.all(u <= MODEL.input_upper)
    scale = 1.0 + np.linalg.norm(rows, axis=1)
    assert np.all(rows @ u + offsets >= -1e-6 * scale)
    np.testing.assert_allclose(u, truth, atol=1e-7)
    np.testing.assert_allclose(res.v, MODEL.flat_input(x, u), atol=1e-12)
    assert res.objective == pytest.approx(float(np.sum((u - ubar) ** 2)), abs=1e-6)


@settings(max_examples=25, deadline=None)
@given(states, inputs)
def test_matches_clarabel(xs, us):
    x, ubar = np.array(xs), np.array(us)
    barriers = (ARENA, *OBSTACLES)
    a = ECBF(MODEL, K0, K1, solver="piqp").filter(x, ubar, barriers)
    b = ECBF(MODEL, K0, K1, **CLARABEL).filter(x, ubar, barriers)
    if "max_iter" in (a.solver_status, b.solver_status):
        # No claim either way: Clarabel can cycle on a degenerate corner (it does at
        # x = (4, 0, 0.5, 6), ubar = (1, 0), where PIQP finds the optimum u = (3, 0)).
        event("a solver hit its iteration limit")
        return
    if a.feasible and b.feasible:
        # The objective is strictly convex: the optimum is unique.
        np.testing.assert_allclose(a.u, b.u, atol=1e-5)
        assert a.objective == pytest.approx(b.objective, abs=1e-5)
    else:
        # Both must agree on infeasibility unless the polygon is a sliver.
        rows, offsets = analytic_rows(x, barriers)
        truth = projection_truth(ubar, rows, offsets, MODEL.input_lower, MODEL.input_upper)
        if truth is not None:
            assert np.min(rows @ truth + offsets) < 1e-5 * (1.0 + np.abs(offsets).max())


def test_nominal_passes_when_safe():
    x = np.array([0.0, 0.0, 0.0, 6.0])
    barriers = (ARENA, Circle(np.array([40.0, 20.0]), 5.0))
    ubar = np.array([7.0, 0.02])
    rows, offsets = analytic_rows(x, barriers)
    assert np.all(rows @ ubar + offsets > 0.1)  # every constraint strictly inactive
    res = ECBF(MODEL).filter(x, ubar, barriers)
    assert res.status is FilterStatus.OPTIMAL
    assert res.solver_status == "solved"
    np.testing.assert_allclose(res.u, ubar, atol=1e-7)
    assert res.objective == pytest.approx(0.0, abs=1e-10)


def test_nominal_outside_box_is_projected_onto_box():
    x = np.array([0.0, 0.0, 0.0, 6.0])
    res = ECBF(MODEL).filter(x, np.array([20.0, -0.5]), (ARENA,))
    np.testing.assert_allclose(res.u, [12.0, -0.1], atol=1e-7)


def test_infeasible_gives_zero_input():
    # Heading straight at a circle 5 m ahead of its edge at 6 m/s: even full braking with
    # s_c = s_min cannot satisfy h'' + k1 h' + k0 h >= 0.
    x = np.array([10.0, 0.0, 0.0, 6.0])
    barriers = (Circle(np.array([20.0, 0.0]), 5.0),)
    rows, offsets = analytic_rows(x, barriers)
    lp = linprog(
        np.zeros(2),
        A_ub=-rows,
        b_ub=offsets,
        bounds=list(zip(MODEL.input_lower, MODEL.input_upper)),
        method="highs",
    )
    assert lp.status == 2  # independently infeasible
    for kwargs in ({}, CLARABEL):
        res = ECBF(MODEL, **kwargs).filter(x, np.array([6.0, 0.0]), barriers)
        assert res.status is FilterStatus.INFEASIBLE_ZERO
        assert res.solver_status == "infeasible"
        assert not res.feasible
        np.testing.assert_array_equal(res.u, [0.0, 0.0])
        np.testing.assert_allclose(res.v, MODEL.flat_input(x, np.zeros(2)))
        assert np.isnan(res.objective)


def test_degenerate_row_fails_without_solver():
    # At the circle's centre the gain is zero and the row is the constant
    # h'' + k1 h' + k0 h = 2 s^2 - k0 r^2: infeasible at s = 1 (2 - 18), feasible at s = 5.
    circle = (Circle(np.array([20.0, 0.0]), 5.0),)
    res = ECBF(MODEL).filter(np.array([20.0, 0.0, 0.3, 1.0]), np.array([6.0, 0.0]), circle)
    assert res.status is FilterStatus.INFEASIBLE_ZERO
    assert res.solver_status == "infeasible"
    res = ECBF(MODEL).filter(np.array([20.0, 0.0, 0.3, 5.0]), np.array([6.0, 0.0]), circle)
    assert res.status is FilterStatus.OPTIMAL
    np.testing.assert_allclose(res.u, [6.0, 0.0], atol=1e-9)


def test_filter_flat_maps_nominal_through_psi_inv():
    x = np.array([5.0, 2.0, 0.4, 7.0])
    z = MODEL.to_flat(x)
    vbar = np.array([0.3, -0.8])
    f = ECBF(MODEL)
    res = f.filter_flat(z, vbar, (ARENA, *OBSTACLES))
    ubar = MODEL.physical_input(z, vbar)
    np.testing.assert_allclose(res.u_nominal, ubar, atol=1e-12)
    ref = f.filter(x, ubar, (ARENA, *OBSTACLES))
    np.testing.assert_allclose(res.u, ref.u, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(states, inputs)
def test_input_map_is_psi(xs, us):
    x, u = np.array(xs), np.array(us)
    c, D = ECBF(MODEL).input_map(x)
    np.testing.assert_allclose(c + D @ u, MODEL.flat_input(x, u), atol=1e-9)


def _crosses_a_kink(capsule: Capsule, points: np.ndarray) -> bool:
    """The closest segment parameter of ``points`` passes 0 or 1 (where h is not C^2)."""
    seg = capsule.end - capsule.start
    t = (points - capsule.start) @ seg / (seg @ seg)
    return bool(np.any(np.diff(np.sign(t)) != 0) or np.any(np.diff(np.sign(t - 1.0)) != 0))


def _rk4(x, u, dt, n):
    for _ in range(n):
        x = rk4_step(MODEL.dynamics, x, u, dt)
    return x


@settings(max_examples=25, deadline=None)
@given(states, inputs)
def test_h_ddot_matches_finite_difference_along_trajectory(xs, us):
    x0, u = np.array(xs), np.clip(np.array(us), MODEL.input_lower, MODEL.input_upper)
    barriers = (
        ARENA,
        *OBSTACLES,
        Ellipse(np.array([35.0, 10.0]), np.array([6.0, 3.0]), 0.7),
        Capsule(np.array([10.0, 30.0]), np.array([20.0, 35.0]), 2.0),
    )
    terms = ECBF(MODEL).terms(x0, barriers)
    delta = 2e-3
    # States at -delta, 0, +delta along the trajectory with u held (RK4 with a fine step).
    xm = _rk4(x0, u, -delta / 4, 4)
    xp = _rk4(x0, u, delta / 4, 4)
    z = MODEL.to_flat(np.stack([xm, x0, xp]))
    for j, b in enumerate(barriers):
        if isinstance(b, Capsule) and _crosses_a_kink(b, z[:, :2]):
            continue  # h is only C^1 where the closest point moves onto an end cap
        hm, h0, hp = b.h(z)
        scale = 1.0 + abs(h0)
        assert terms.h[j] == pytest.approx(h0, rel=1e-12, abs=1e-12)
        assert terms.h_dot[j] == pytest.approx((hp - hm) / (2 * delta), abs=1e-4 * scale)
        fd2 = (hp - 2 * h0 + hm) / delta**2
        h_ddot = terms.drift[j] + terms.gain[j] @ u  # exact: psi is affine in u
        assert h_ddot == pytest.approx(fd2, abs=2e-3 * scale)


def test_poles_and_validation():
    f = ECBF(MODEL)
    # The paper's K_alpha puts the poles of s^2 + k1 s + k0 at -0.9 and -0.8 (real, stable).
    np.testing.assert_allclose(sorted(np.roots([1.0, f.k1, f.k0])), [-0.9, -0.8], atol=1e-6)
    with pytest.raises(ValueError, match="real poles"):
        ECBF(MODEL, k0=1.70, k1=0.72)
    with pytest.raises(ValueError, match="k0"):
        ECBF(MODEL, k0=0.0)
    with pytest.raises(ValueError, match="k1"):
        ECBF(MODEL, k1=-1.0)
    with pytest.raises(TypeError, match="k0"):
        ECBF(MODEL, k0="a")
    with pytest.raises(ValueError, match="solver"):
        ECBF(MODEL, solver="nope")
    with pytest.raises(TypeError, match="model"):
        ECBF(object())
    x = np.array([0.0, 0.0, 0.0, 6.0])
    with pytest.raises(ValueError, match="u_nominal"):
        f.filter(x, np.array([np.nan, 0.0]), (ARENA,))
    with pytest.raises(ValueError, match="x"):
        f.filter(np.zeros(3), np.zeros(2), (ARENA,))
    with pytest.raises(TypeError, match="barriers"):
        f.filter(x, np.zeros(2), (ARENA, "circle"))
    with pytest.raises(TypeError, match="barriers"):
        f.filter(x, np.zeros(2), ARENA)
    full = KeepInEllipsoid(np.diag([1e-3, 1e-3, 1e-2, 1e-2]), np.zeros(4))
    with pytest.raises(ValueError, match="relative degree 2"):
        f.filter(x, np.zeros(2), (full,))


def test_no_barriers_is_box_projection():
    res = ECBF(MODEL).filter(np.array([0.0, 0.0, 0.0, 6.0]), np.array([1.0, 0.05]), ())
    np.testing.assert_allclose(res.u, [3.0, 0.05], atol=1e-7)

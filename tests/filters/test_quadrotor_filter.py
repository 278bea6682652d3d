"""The FMPC-CBF filter for the quadrotor: state rows, the 3-D safe set, the reach, the QP forms.

Independent truth used here:
* sampling: flat states that satisfy the state rows have thrust, tilt and speed within the
  physical limits (inner approximations, ``oracles.thrust_and_tilt``), and the polytope's
  vertices reach the limits;
* the contact KKT conditions of eq. 9 recomputed, rows checked against sampled points of each
  barrier (separation) and of the polytope (no unsafe point inside);
* a second solver on another QP form: PIQP at tight tolerances on the reduced form, every row
  imposed at once, against DAQP on the condensed form with its working set; every constraint of
  eq. 11 and every state row checked on the plans, the dynamics simulated step by step;
* the QP with every row (no pruning) against the pruned one (the speed reach);
* the car's inputs on the paper's loop against a recording made before the state rows existed.

The plant flown in closed loop behind the shield: ``test_quadrotor_closed_loop.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from oracles import thrust_and_tilt
from plants import QUAD_ARENA as ARENA
from plants import quad_flat_state as random_flat_state
from plants import quad_scene as random_scene

from fmpc_shield.barriers import Capsule, Circle, KeepInBox, KeepInEllipsoid, Sphere
from fmpc_shield.certificates.hover_braking import accel_limit
from fmpc_shield.filters.fmpc import FMPCCBF
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.lqr import LQRController
from fmpc_shield.models.quadrotor import Quadrotor
from fmpc_shield.models.quadrotor_limits import TILT_SIDES, FlightLimits, accel_box, thrust_polytope
from fmpc_shield.qp.backends import QPBackend
from fmpc_shield.qp.backends.daqp import DAQPBackend
from fmpc_shield.qp.backends.piqp import PIQPBackend
from fmpc_shield.qp.backends.qpsolvers import QPSolversBackend
from fmpc_shield.qp.condensed import CondensedMPCQP
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.problem import MPCProblem
from fmpc_shield.safe_set.approximation import approximate_safe_set, contact_points, stretch_matrix
from fmpc_shield.scenarios import paper_scenario

MODEL = Quadrotor()
DT = 0.05
G = MODEL.gravity
C_MIN, C_MAX = MODEL.thrust_range
HYP = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-11, "eps_duality_gap_abs": 1e-10,
         "eps_duality_gap_rel": 1e-12, "max_iter": 200}  # fmt: skip
FIXTURE = Path(__file__).resolve().parents[1] / "data" / "car_paper_loop.json"


class Recorder(QPBackend):
    """Hands each QP to ``inner`` and keeps the problems."""

    def __init__(self, inner: QPBackend) -> None:
        self.inner, self.problems = inner, []

    def solve_mpc(self, problem):
        self.problems.append(problem)
        return self.inner.solve_mpc(problem)

    def solve_qp(self, qp):
        return self.inner.solve_qp(qp)


def recorded_problems(seed: int, steps: int = 6, weights: str = "minimal") -> list[MPCProblem]:
    """The QPs of a short closed loop of the quadrotor's filter in a random scene."""
    rng = np.random.default_rng(seed)
    scene = random_scene(rng)
    eta, eps = (1e4, 10.0) if weights == "minimal" else (1e-4, 2000.0)
    recorder = Recorder(DAQPBackend())
    filt = FMPCCBF(MODEL, DT, eta=eta, eps=eps, solver=recorder)
    x = MODEL.from_flat(random_flat_state(rng, scene))
    for _ in range(steps):
        u_nom = rng.uniform(MODEL.input_lower, MODEL.input_upper)
        res = filt.filter(x, u_nom, scene)
        x = MODEL.step(x, res.u, DT)
    return recorder.problems


def plan_violation(problem: MPCProblem, v: np.ndarray, xi: float) -> float:
    """The largest violation of eq. 11's constraints and the state rows by the inputs ``v``:
    the states simulated step by step, every CBF row at every step (those before a row's start
    are implied, so they must hold too)."""
    s = problem.structure
    z = [problem.z0]
    for vk in v:
        z.append(s.Fd @ z[-1] + s.Gd @ vk)
    z = np.array(z)
    h = problem.rows.b - z @ problem.rows.A.T
    cbf = xi - (h[1:] - (1.0 - s.alpha) * h[:-1])
    inputs = v @ problem.inputs.H.T - problem.inputs.g
    state = z[1:] @ problem.state.G.T - problem.state.h
    xi_box = max(-xi, xi - s.xi_max)
    return float(max(cbf.max(initial=0.0), inputs.max(), state.max(), xi_box))


# ------------------------------------------------------------------------------ state rows
@given(st.integers(0, 2**32 - 1))
@HYP
def test_states_within_the_rows_are_within_the_thrust_tilt_and_speed_limits(seed):
    rng = np.random.default_rng(seed)
    z_t = np.concatenate([np.zeros(3), rng.uniform(-4, 4, 3), rng.uniform(-4.0, 4.0, 3)])
    S = MODEL.state_constraints(z_t)
    np.testing.assert_allclose(np.linalg.norm(S.G, axis=1), 1.0, atol=1e-12)
    pts = np.column_stack([rng.uniform(-5, 5, (40000, 3)), rng.uniform(-9, 9, (40000, 3)),
                           rng.uniform(-6, 6, (40000, 3))])  # fmt: skip
    inside = np.all(pts @ S.G.T <= S.h, axis=1)
    assert inside.sum() > 100
    c, tilt = thrust_and_tilt(pts[inside, 6:])
    assert np.all(c <= C_MAX + 1e-9) and np.all(c >= C_MIN - 1e-9)
    assert np.all(tilt <= MODEL.tilt_max + 1e-9)
    assert np.all(np.abs(pts[inside, 3:6]) <= MODEL.speed_max + 1e-12)
    assert np.all(np.linalg.norm(pts[inside, 3:6], axis=1) <= S.speed + 1e-12)
    # the lower bound is exact at z_t: its margin is the thrust's
    c_t, _ = thrust_and_tilt(z_t[6:])
    assert abs((S.h[-1] - S.G[-1] @ z_t) - (c_t - C_MIN)) < 1e-12


def test_the_thrust_polytope_reaches_the_limits_and_holds_the_certificates_box():
    z = MODEL.to_flat(MODEL.hover([0.0, 0.0, 0.0]))
    S = MODEL.state_constraints(z)  # with the certificate's acceleration box
    bare = FlightLimits.of(G, MODEL.thrust_range, MODEL.tilt_max, MODEL.speed_max, box=False)
    lower = S.G[-1:], S.h[-1:]
    polytope = np.vstack([bare.G[:-1], lower[0]]), np.concatenate([bare.h[:-1], lower[1]])

    def rows_hold(a: np.ndarray, rows: tuple[np.ndarray, np.ndarray] = polytope) -> bool:
        pts = np.zeros((len(a), 9))
        pts[:, 6:] = a
        return bool(np.all(pts @ rows[0].T <= rows[1] + 1e-9))

    phi = 2 * np.pi * np.arange(TILT_SIDES) / TILT_SIDES
    t = MODEL.tilt_max
    ring = C_MAX * np.column_stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi),
                                    np.full(TILT_SIDES, np.cos(t))])  # fmt: skip
    vertices = np.vstack([ring, [[0.0, 0.0, C_MAX]]]) - [0.0, 0.0, G]
    assert rows_hold(vertices)  # thrust c_max at the tilt limit, and straight up
    c, tilt = thrust_and_tilt(vertices)
    np.testing.assert_allclose(c, C_MAX)
    np.testing.assert_allclose(tilt[:-1], t)
    A = accel_limit(MODEL)
    corners = A * np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T
    assert rows_hold(corners)  # the certificate's box (its lower corners touch the cone)
    assert not rows_hold(1.02 * corners)
    assert accel_box(G, MODEL.thrust_range, MODEL.tilt_max) == A
    # the model's rows are the polytope and the box: each corner holds, beyond none does
    model_rows = S.G, S.h
    assert rows_hold(corners, model_rows) and not rows_hold(vertices, model_rows)
    for sign in (1.0, -1.0):
        for i in range(3):
            assert not rows_hold([sign * 1.001 * A * np.eye(3)[i]], model_rows)
    normals, scale = thrust_polytope(t)
    assert normals.shape == (2 * TILT_SIDES, 3) and not normals.flags.writeable
    assert np.all(scale[:TILT_SIDES] == 0.0) and np.all(scale[TILT_SIDES:] > 0.9)


def test_the_car_and_the_point_mass_have_no_state_rows():
    assert Ackermann().state_constraints(np.zeros(4)) is None
    recorder = Recorder(DAQPBackend())
    sc = paper_scenario()
    FMPCCBF(sc.model, solver=recorder).filter(sc.x0, np.array([8.0, 0.0]), sc.barriers)
    problem = recorder.problems[0]
    assert problem.state is None
    qp = CondensedMPCQP(problem.structure)
    qp.update(problem)
    assert qp.pending is None  # no rows beyond the CBF rows
    assert qp.num_rows == sum(problem.structure.horizon - k for k in problem.rows.starts)


def test_the_cars_inputs_on_the_paper_loop_are_those_recorded_before_the_state_rows():
    """FMPC-CBF with DAQP and with PIQP, 120 steps of the paper's loop, against a recording
    made with the code before ``state_constraints`` existed: DAQP to ``1e-9`` (bit for bit on
    the machine that recorded it; numpy's kernels may round otherwise on another CPU), PIQP to
    ``1e-3`` (its compiled kernels are picked per CPU at import, and its interior-point stop at
    ``1e-6`` carries a rounding difference along the loop: 2e-4 was seen between two CPUs)."""
    recorded = json.loads(FIXTURE.read_text())
    sc = paper_scenario()
    model, dt = sc.model, sc.dt
    Fd, Gd = model.discretization(dt)
    nominal = LQRController(Fd, Gd, sc.z_goal, Q=np.diag([2.0, 2.0, 1.0, 1.0]), R=3 * np.eye(2))
    for name, tol in (("daqp", 1e-9), ("piqp", 1e-3)):
        filt, x = FMPCCBF(model, dt=dt, solver=name), sc.x0.copy()
        for k, u_rec in enumerate(recorded[name]):
            z = model.to_flat(x)
            u = filt.filter_flat(z, nominal(z), sc.barriers).u
            expected = [float.fromhex(h) for h in u_rec]
            np.testing.assert_allclose(u, expected, rtol=0, atol=tol, err_msg=f"{name} {k}")
            x = model.step(x, u, dt)


# ------------------------------------------------------------------------------ the QP
@pytest.mark.parametrize("seed", range(6))
def test_the_quadrotor_qp_with_daqp_matches_piqp_on_the_reduced_form(seed):
    """DAQP on the condensed form (its working set, and every row at once) against tight PIQP
    on the reduced form; the row form (Clarabel through qpsolvers) on the first QPs."""
    problems = recorded_problems(seed, weights="minimal" if seed % 2 else "paper")
    daqp, full, piqp = DAQPBackend(), DAQPBackend(working_set=False), PIQPBackend(**TIGHT)
    rows = QPSolversBackend("clarabel", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    state_rows_bound = 0
    for i, problem in enumerate(problems):
        a, b, c = daqp.solve_mpc(problem), full.solve_mpc(problem), piqp.solve_mpc(problem)
        outcomes = [a, b, c] + ([rows.solve_mpc(problem)] if i < 2 else [])
        assert len({out.solved for out in outcomes}) == 1, [out.status for out in outcomes]
        if not a.solved:
            continue
        scale = 1.0 + abs(c.objective)
        for out in outcomes:
            assert abs(out.objective - c.objective) <= 1e-6 * scale
            assert plan_violation(problem, out.plan.v, out.plan.xi) <= 1e-5
            np.testing.assert_allclose(out.plan.z[1:], simulated(problem, out.plan.v), atol=1e-9)
        state_rows_bound += int(daqp._qp.pending.state_set.any())
    assert daqp.counts.fallback == 0 and daqp.counts.solved > 0
    if seed % 2:  # the minimal weights fly the nominal into the speed and thrust rows
        assert state_rows_bound > 0


def simulated(problem: MPCProblem, v: np.ndarray) -> np.ndarray:
    s, z = problem.structure, [problem.z0]
    for vk in v:
        z.append(s.Fd @ z[-1] + s.Gd @ vk)
    return np.array(z[1:])


def test_the_working_set_gives_the_rows_of_the_full_form():
    """``update(lazy=True)`` then ``add_rows()`` writes the same constraints as ``update``."""
    problem = recorded_problems(3, steps=2)[-1]
    full, lazy = CondensedMPCQP(problem.structure), CondensedMPCQP(problem.structure)
    full.update(problem)
    lazy.update(problem, lazy=True)
    assert lazy.num_rows == 0 and lazy.add_rows() == full.num_rows
    key = lambda qp: np.lexsort(np.column_stack([qp.A, qp.upper[qp.num_variables :]]).T)  # noqa
    np.testing.assert_allclose(lazy.A[key(lazy)], full.A[key(full)], atol=1e-12)
    nv = full.num_variables
    np.testing.assert_allclose(lazy.upper[nv:][key(lazy)], full.upper[nv:][key(full)], atol=1e-11)
    np.testing.assert_array_equal(lazy.H, full.H)
    assert lazy.add_rows() == 0


def test_the_working_set_is_exact_for_the_car_too():
    """The default working set on the paper's loop: the optimum of every row at once (and of a
    second solver, tight PIQP on the reduced form)."""
    sc = paper_scenario()
    recorder = Recorder(DAQPBackend())
    filt, x = FMPCCBF(sc.model, solver=recorder), sc.x0.copy()
    for k in range(30):
        u_nom = np.array([8.0, 0.05 * np.cos(0.2 * k)])
        x = sc.model.step(x, filt.filter(x, u_nom, sc.barriers).u, DT)
    lazy, full, piqp = DAQPBackend(), DAQPBackend(working_set=False), PIQPBackend(**TIGHT)
    for problem in recorder.problems:
        a, b, c = lazy.solve_mpc(problem), full.solve_mpc(problem), piqp.solve_mpc(problem)
        assert a.solved == b.solved == c.solved
        if a.solved:
            assert abs(a.objective - b.objective) <= 1e-7 * (1.0 + abs(b.objective))
            assert abs(a.objective - c.objective) <= 1e-6 * (1.0 + abs(c.objective))


def test_the_quadrotors_hessian_is_diagonal_and_its_box_orthonormal():
    z = MODEL.to_flat(MODEL.hover([5.0, 5.0, 5.0]))
    z[6:] = [2.0, -1.0, 1.5]
    box = InputSet.at(MODEL, z).box
    assert box.orthonormal and np.array_equal(box.T, box.M.T)
    assert not InputSet.at(Ackermann(), np.array([0.0, 0.0, 3.0, 4.0])).box.orthonormal
    problem = recorded_problems(1, steps=1)[0]
    qp = CondensedMPCQP(problem.structure)
    qp.update(problem)
    assert np.count_nonzero(qp.H - np.diag(np.diag(qp.H))) == 0  # DAQP's diagonal path


@pytest.mark.parametrize("seed", range(4))
def test_the_speed_reach_and_starts_leave_the_optimum_unchanged(seed):
    rng = np.random.default_rng(100 + seed)
    far = (Sphere([70.0, 70.0, 6.0], 3.0), Sphere([75.0, 20.0, 5.0], 2.0))  # beyond the reach
    scene = (KeepInBox([0.0, 0.0, 0.0], [80.0, 80.0, 12.0]), *random_scene(rng, 6)[1:], *far)
    pruned, every = FMPCCBF(MODEL, DT, eta=1e4, eps=10.0), FMPCCBF(MODEL, DT, eta=1e4, eps=10.0,
                                                                     prune=False)  # fmt: skip
    dropped = 0
    for _ in range(4):
        x = MODEL.from_flat(random_flat_state(rng, scene, speed=4.0))
        u_nom = rng.uniform(MODEL.input_lower, MODEL.input_upper)
        a, b = pruned.filter(x, u_nom, scene), every.filter(x, u_nom, scene)
        assert (a.status == FilterStatus.OPTIMAL) == (b.status == FilterStatus.OPTIMAL)
        if a.status == FilterStatus.OPTIMAL:
            assert abs(a.objective - b.objective) <= 1e-6 * (1.0 + abs(b.objective))
        dropped += b.polytope.num_rows - a.polytope.num_rows
        kept = sum(50 - k for k in pruned.last_timing.row_starts)
        assert kept < 50 * b.polytope.num_rows  # rows and steps pruned
        z = MODEL.to_flat(x)
        inputs = InputSet.at(MODEL, z)
        near = pruned.pruner.position_reach(z, inputs, MODEL.state_constraints(z).speed)
        assert near < pruned.pruner.reach(z, inputs) / 5  # the jerk alone reaches far
        if b.z_plan is not None:  # a plan of the QP moves less than the reach
            assert np.linalg.norm(b.z_plan[:, :3] - z[:3], axis=1).max() < near
    assert dropped > 0


# ------------------------------------------------------------------------------ safe set
@given(st.integers(0, 2**32 - 1))
@HYP
def test_the_3d_safe_set_is_made_of_kkt_contacts_that_separate(seed):
    rng = np.random.default_rng(seed)
    scene = [*random_scene(rng, 3)]
    c = rng.uniform([5, 5, 3], [25, 25, 9])
    scene.append(Capsule(c, c + rng.uniform(-3, 3, 3), rng.uniform(0.4, 1.2)))
    z = random_flat_state(rng, scene)
    P = approximate_safe_set(z, scene, beta=3.0, output_dim=3)
    assert not P.fallback.any() and np.all(P.A[:, 3:] == 0.0)  # rows on the position alone
    Q = stretch_matrix(z, 3.0, 3)
    v_hat = z[3:6] / np.linalg.norm(z[3:6])
    np.testing.assert_allclose(Q[:3, :3] @ v_hat, v_hat / 9.0, atol=1e-12)
    np.testing.assert_array_equal(Q[3:, 3:], np.eye(6))  # nothing from the acceleration block
    for j, bar in enumerate(scene[1:], start=1):
        (z_star,), (lam,) = contact_points(z, Q, [bar])
        assert abs(float(bar.h(z_star))) < 1e-7 and lam > 0.0
        stationary = 2.0 * Q @ (z_star - z) + lam * bar.grad(z_star)
        assert np.linalg.norm(stationary) <= 1e-7 * (1.0 + np.linalg.norm(2.0 * Q @ (z_star - z)))
        row = P.A[P.source == j][0], P.b[P.source == j][0]
        assert row[0] @ z < row[1]  # the state is on the safe side, the barrier on the other
        offsets = np.column_stack([rng.normal(0.0, 2.0, (3000, 3)), np.zeros((3000, 6))])
        samples = z_star[None] + offsets
        samples = samples[bar.h(samples) < 0.0]
        assert len(samples) and np.all(samples @ row[0] > row[1] - 1e-9)
    np.testing.assert_array_equal(P.A[P.source == 0], ARENA.facets(9)[0])  # the box's faces
    pts = np.column_stack([rng.uniform(-1, 31, (20000, 3)), np.broadcast_to(z[3:], (20000, 6))])
    pts = pts[np.all(pts @ P.A.T <= P.b, axis=1)]
    assert len(pts) and all(np.all(bar.h(pts) >= -1e-9) for bar in scene)


def test_no_stretch_at_hover_and_the_cars_stretch_unchanged():
    z = np.concatenate([[3.0, 4.0, 5.0], np.zeros(3), [2.0, -3.0, 1.0]])
    np.testing.assert_array_equal(stretch_matrix(z, 3.0, 3), np.eye(9))
    zc = np.array([1.0, 2.0, 3.0, -4.0])
    zhat = np.array([3.0, -4.0, 0.0, 0.0]) / 5.0
    expected = np.eye(4) + (1 / 9 - 1) * np.outer(zhat, zhat)
    np.testing.assert_allclose(stretch_matrix(zc, 3.0, 2), expected, atol=1e-15)


def test_a_keep_in_ellipsoid_of_rank_3_gets_a_hull_of_its_own_size():
    W = np.zeros((9, 9))
    W[:3, :3] = np.diag([1 / 15.0**2, 1 / 15.0**2, 1 / 6.0**2])
    arena = KeepInEllipsoid(W, np.concatenate([[15.0, 15.0, 6.0], np.zeros(6)]))
    z = np.concatenate([[15.0, 15.0, 6.0], np.zeros(6)])
    assert approximate_safe_set(z, [arena], output_dim=3).num_rows == 78
    assert approximate_safe_set(z, [arena], output_dim=3, hull_points=7).num_rows == 432
    sc = paper_scenario()
    z4 = sc.model.to_flat(sc.x0)
    assert approximate_safe_set(z4, [sc.arena]).num_rows == 24  # the car's, unchanged


def test_a_barrier_beyond_the_models_position_is_refused():
    car = FMPCCBF(Ackermann())
    sphere = Sphere([10.0, 0.0, 0.0], 1.0)
    with pytest.raises(ValueError, match="position dimension must not exceed"):
        car.filter(np.array([0.0, 0.0, 0.0, 5.0]), np.zeros(2), [sphere])
    with pytest.raises(ValueError, match="output dimension"):
        approximate_safe_set(np.array([0.0, 0.0, 5.0, 0.0]), [sphere], output_dim=2)
    pillar = Circle([10.0, 10.0], 1.0)  # a planar barrier in 3-D: a vertical cylinder
    x = MODEL.hover([5.0, 5.0, 5.0])
    res = FMPCCBF(MODEL, DT).filter(x, np.zeros(3), [ARENA, pillar])
    assert res.status == FilterStatus.OPTIMAL

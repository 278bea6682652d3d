"""The condensed QP form (``fmpc_shield.qp.condensed``) alone.

Independent truth used here:
* no solver: at random plans in box coordinates, the flat dynamics simulated step by step,
  the input polytope's own rows, the CBF condition evaluated on the simulated states and the
  eq. 11 / eq. 12 costs written out from the objectives' blocks;
* the reduced form (``fmpc_shield.qp.reduced``, through the PIQP backend) against Clarabel on
  the condensed form, both tight: the same optimum (or both no plan), and every constraint of
  eq. 11 checked on both plans.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from oracles import chain, simulate
from qpsolvers import Problem, solve_problem

from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.qp.backends.piqp import PIQPBackend
from fmpc_shield.qp.condensed import CondensedMPCQP
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.objective import CLFObjective, TrackingObjective
from fmpc_shield.qp.problem import MPCProblem, MPCStructure
from fmpc_shield.qp.pruning import CBFRows, RowPruner

MODEL = Ackermann()
DT = 0.05
ALPHA, XI_MAX = 0.8, 5.0
HYP = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
PIQP_TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-11, "eps_duality_gap_abs": 1e-10,
              "eps_duality_gap_rel": 1e-12, "max_iter": 200}  # fmt: skip
CLARABEL_TIGHT = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}

states = st.tuples(
    st.floats(-20, 20), st.floats(-20, 20), st.floats(-np.pi, np.pi), st.floats(3.0, 12.0)
).map(np.array)


def objective(kind: str, N: int):
    Fd, Gd = chain(DT)
    if kind == "paper":
        return TrackingObjective(1e-4, 2000.0, N, 2, 4)
    if kind == "minimal":
        return TrackingObjective(1e4, 10.0, N, 2, 4)
    Q, R = 1e-5 * np.diag([2.0, 2.0, 1.0, 1.0]), 0.003 * np.eye(2)
    return CLFObjective(np.array([80.0, 0.0, 0.0, 0.0]), Q, R, 2000.0, N, Fd, Gd)


def make_problem(kind: str, N: int, z: np.ndarray, rows: CBFRows, vbar: np.ndarray):
    obj = objective(kind, N)
    structure = MPCStructure(*chain(DT), N, ALPHA, XI_MAX, *obj.hessians())
    return MPCProblem(structure, z, rows, InputSet.at(MODEL, z), obj.linear(z, vbar)), obj


def random_rows(rng: np.random.Generator, z: np.ndarray, r: int, N: int, far: float = 25.0):
    A = rng.normal(size=(r, 4))
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    b = A @ z + rng.uniform(0.5, far, r)
    return CBFRows(A, b, tuple(sorted(int(k) for k in rng.integers(0, N, r))))


def cost(obj, z0: np.ndarray, vbar: np.ndarray, v: np.ndarray, zs: np.ndarray, xi: float):
    """``1/2 sum v^T V v + z^T Z z + linear terms + constant`` from the objective's blocks."""
    Vh, Zh = obj.hessians()
    lin = obj.linear(z0, vbar)
    quad = 0.5 * np.einsum("ki,kij,kj->", v, Vh, v) + 0.5 * np.einsum("ki,kij,kj->", zs, Zh, zs)
    return quad + np.sum(lin.v * v) + np.sum(lin.z * zs) + lin.xi * xi + lin.constant


# ------------------------------------------------------------------------------ no solver
@HYP
@given(
    x=states,
    seed=st.integers(0, 2**31 - 1),
    N=st.sampled_from([1, 7, 30, 50]),
    kind=st.sampled_from(["paper", "minimal", "clf"]),
)
def test_condensed_qp_is_eq11_and_eq12_at_random_plans(x, seed, N, kind):
    """Bounds, CBF rows and objective of the condensed QP, evaluated at random box-coordinate
    plans, are those of the plan simulated through the flat dynamics."""
    rng = np.random.default_rng(seed)
    z = MODEL.to_flat(x)
    rows = random_rows(rng, z, int(rng.integers(0, 6)), N)
    vbar = rng.normal(size=2) * 5
    problem, obj = make_problem(kind, N, z, rows, vbar)
    qp = CondensedMPCQP(problem.structure)
    qp.update(problem)
    nv, box = qp.num_variables, problem.inputs.box
    assert nv == 2 * N + 1 and qp.A.shape == (qp.num_rows, nv)
    assert qp.num_rows == sum(N - s for s in rows.starts)
    lo, hi = qp.lower[: nv - 1], qp.upper[: nv - 1]
    assert (qp.lower[nv - 1], qp.upper[nv - 1]) == (0.0, XI_MAX)
    assert np.all(qp.lower[nv:] == -np.inf)
    for _ in range(3):
        w = lo + rng.uniform(size=nv - 1) * (hi - lo)
        xi = float(rng.uniform(0, XI_MAX))
        xv = np.append(w, xi)
        plan = qp.unpack(xv)
        # Inside the bounds is inside V(z_t); the box coordinates are M v up to a scale.
        H, g = problem.inputs.H, problem.inputs.g
        assert np.all(plan.v @ H.T <= g + 1e-9 * (1 + np.abs(g)))
        Mv = plan.v @ box.M.T
        scale = Mv / w.reshape(N, 2)
        assert np.allclose(scale, scale[0], rtol=1e-9) and np.all(scale > 0)
        zs = simulate(z, plan.v)
        np.testing.assert_allclose(plan.z, zs, rtol=1e-12, atol=1e-9)
        assert plan.xi == xi
        # CBF rows: A x - rhs = xi - (h(z_{k+1}) - (1 - alpha) h(z_k)), row by row, step by step.
        h = rows.b[None, :] - zs @ rows.A.T  # (N + 1, r)
        c = (h[1:] - (1 - ALPHA) * h[:-1]).T  # (r, N)
        kept = [(i, k) for i, s in enumerate(rows.starts) for k in range(s, N)]
        expect = np.array([xi - c[i, k] for i, k in kept]).reshape(-1)
        got = qp.A @ xv - qp.upper[nv:]
        np.testing.assert_allclose(got, expect, atol=1e-8 * (1 + np.abs(rows.b).max(initial=0)))
        hand = cost(obj, z, vbar, plan.v, zs[1:], xi)
        assert qp.objective(xv) == pytest.approx(hand, rel=1e-9, abs=1e-9)
        assert qp.max_violation(xv) == pytest.approx(max(0.0, float(np.max(got, initial=0))))
    # Outside a bound is outside V(z_t).
    w = 0.5 * (lo + hi)
    w[int(rng.integers(0, nv - 1))] = hi.max() * 3 + 1.0
    v_out = qp.unpack(np.append(w, 0.0)).v
    assert np.any(v_out @ problem.inputs.H.T > problem.inputs.g)
    assert qp.max_violation(np.append(w, 0.0)) > 0


@HYP
@given(x=states, seed=st.integers(0, 2**31 - 1), kind=st.sampled_from(["paper", "minimal"]))
def test_fmpc_cbfs_hessian_on_the_car_is_diagonal_and_its_cost(x, seed, kind):
    """The car's box has orthogonal rows, so FMPC-CBF's ``T^T V_k T`` is diagonal: written with
    exact zeros off the diagonal (DAQP's diagonal path), and still the eq. 11 cost of the plan
    to rounding (the zeros stand for rounding, not for a change of the cost)."""
    rng = np.random.default_rng(seed)
    z = MODEL.to_flat(x)
    problem, obj = make_problem(kind, 50, z, random_rows(rng, z, 3, 50), rng.normal(size=2))
    assert problem.inputs.box.orthogonal
    qp = CondensedMPCQP(problem.structure)
    qp.update(problem)
    assert np.count_nonzero(qp.H - np.diag(np.diag(qp.H))) == 0
    Vh, _ = obj.hessians()
    for _ in range(3):
        xv = np.append(rng.uniform(qp.lower[:100], qp.upper[:100]), 0.0)
        v = qp.unpack(xv).v
        exact = 0.5 * np.einsum("ki,kij,kj->", v, Vh, v)
        assert 0.5 * xv @ qp.H @ xv == pytest.approx(exact, rel=1e-13)


@HYP
@given(x=states, seed=st.integers(0, 2**31 - 1))
def test_read_is_unpack_and_max_violation_bit_for_bit(x, seed):
    """With pending rows (the working set), ``read`` (one kernel call) gives ``unpack``'s plan
    and ``max_violation``'s excess, bit for bit, and keeps the scan that ``scan`` returns."""
    rng = np.random.default_rng(seed)
    z = MODEL.to_flat(x)
    problem, _ = make_problem("minimal", 30, z, random_rows(rng, z, 4, 30), rng.normal(size=2))
    qp = CondensedMPCQP(problem.structure)
    qp.update(problem, lazy=True)
    qp.add_rows(np.arange(30 * 4).reshape(30, 4) % 3 == 0, None)  # a third of the pairs in
    for _ in range(3):
        xv = np.append(rng.uniform(qp.lower[:60], qp.upper[:60]) * 1.5, rng.uniform(-1, 6))
        plan, excess = qp.read(xv)
        kept = qp.pending.scan(plan.z, plan.xi)  # the same plan: read's scan, kept
        ref = qp.unpack(xv)
        assert plan.v.tobytes() == ref.v.tobytes() and plan.z.tobytes() == ref.z.tobytes()
        assert plan.xi == ref.xi
        assert excess == qp.plan_violation(xv, ref)  # a fresh scan of ref's (another) z
        fresh = qp.pending.scan(ref.z, ref.xi)
        assert all(np.array_equal(a, b) for a, b in zip(kept, fresh, strict=True))


@HYP
@given(x=states, seed=st.integers(0, 2**31 - 1))
def test_the_working_sets_buffers_keep_no_stale_row(x, seed):
    """One QP reused over several steps (its working set's buffers grown once past their first
    size, then written again every step), each step's rows added in rounds: the rows and bounds
    a fresh QP gets from the same rounds, bit for bit, and, once every pair is in, the full
    form's rows (``update`` without the working set; compared sorted), its bounds to rounding."""
    rng = np.random.default_rng(seed)
    z0 = MODEL.to_flat(x)
    reused = None
    for step in range(3):
        z = z0 + rng.normal(scale=0.5, size=4) * step
        problem, _ = make_problem("minimal", 30, z, random_rows(rng, z, 6, 30), rng.normal(size=2))
        reused = reused or CondensedMPCQP(problem.structure)
        fresh, full = CondensedMPCQP(problem.structure), CondensedMPCQP(problem.structure)
        full.update(problem)
        rounds = [rng.random((30, 6)) < 0.3 for _ in range(2)] + [None]  # then every pair
        for qp in (reused, fresh):
            qp.update(problem, lazy=True)
            for marked in rounds:
                qp.add_rows(marked, None)
        for name in ("A", "upper", "lower"):
            assert getattr(reused, name).tobytes() == getattr(fresh, name).tobytes()
        assert reused.scale() == fresh.scale() and reused.num_rows == full.num_rows
        nv = full.num_variables
        key = lambda qp: np.lexsort(np.column_stack([qp.A, qp.upper[nv:]]).T)  # noqa: E731
        assert reused.A[key(reused)].tobytes() == full.A[key(full)].tobytes()
        # the pairs' bounds come from PendingRows' own sums: within rounding of the full form's
        np.testing.assert_allclose(reused.upper[nv:][key(reused)], full.upper[nv:][key(full)],
                                   rtol=0, atol=1e-11)  # fmt: skip
        assert reused.upper[:nv].tobytes() == full.upper[:nv].tobytes()
        assert reused.lower.tobytes() == full.lower.tobytes()  # -inf below every row


# ------------------------------------------------------------------------------ vs reduced
def condensed_problem(qp: CondensedMPCQP) -> Problem:
    nv = qp.num_variables
    return Problem(qp.H, qp.f, qp.A, qp.upper[nv:], lb=qp.lower[:nv], ub=qp.upper[:nv])


def check_eq11(plan, z, rows: CBFRows, inputs: InputSet) -> None:
    Fd, Gd = chain(DT)
    np.testing.assert_allclose(plan.z[0], z, atol=1e-12)
    np.testing.assert_allclose(plan.z[1:], plan.z[:-1] @ Fd.T + plan.v @ Gd.T, atol=1e-6)
    assert np.all(plan.v @ inputs.H.T <= inputs.g + 1e-6 * (1 + np.abs(inputs.g)))
    h = rows.b - plan.z @ rows.A.T
    tol = 1e-6 * (1 + np.abs(h).max(initial=0))
    assert np.all(h[1:] - (1 - ALPHA) * h[:-1] >= plan.xi - tol)
    assert -1e-7 <= plan.xi <= XI_MAX + 1e-7


def scene(seed: int) -> tuple[np.ndarray, CBFRows]:
    """A state and five random rows (seed 5: at 11 m/s, 3 m short of a wall: no plan)."""
    rng = np.random.default_rng(seed)
    z = MODEL.to_flat(np.array([1.0, -2.0, rng.uniform(-3, 3), rng.uniform(3, 11)]))
    rows = random_rows(rng, z, 5, 30, far=6.0 + 4 * seed)
    if seed == 5:
        z = np.array([0.0, 0.0, 11.0, 0.0])
        rows = CBFRows(np.vstack([rows.A, [1.0, 0.0, 0.0, 0.0]]), np.append(rows.b, 3.0), ())
    return z, CBFRows.every_step(rows.A, rows.b)


@pytest.mark.parametrize("kind", ["paper", "minimal", "clf"])
@pytest.mark.parametrize("seed", range(6))
def test_condensed_and_reduced_forms_have_the_same_optimum(kind, seed):
    """Pruned rows (the pruner's starts) and every row at every step: Clarabel on the
    condensed form and PIQP on the reduced one, both at tight tolerances, find the same
    objective and slack (or both no plan), and both plans meet eq. 11 with every row."""
    N = 30
    z, every = scene(seed)
    inputs = InputSet.at(MODEL, z)
    pruned = RowPruner(*chain(DT), ALPHA, N, XI_MAX, DT).prune(z, every.A, every.b, inputs)
    vbar = np.random.default_rng(seed).normal(size=2) * 5
    for rows in (every, pruned):
        problem, _ = make_problem(kind, N, z, rows, vbar)
        cond = CondensedMPCQP(problem.structure)
        cond.update(problem)
        sc = solve_problem(condensed_problem(cond), solver="clarabel", **CLARABEL_TIGHT)
        reduced = PIQPBackend(**PIQP_TIGHT).solve_mpc(problem)
        assert sc.found == reduced.solved == (seed != 5), reduced.status
        if not sc.found:
            assert reduced.status == "infeasible"
            continue
        plan = cond.unpack(sc.x)
        scale = abs(reduced.objective) + abs(problem.cost.xi * reduced.plan.xi)  # the terms
        assert abs(cond.objective(sc.x) - reduced.objective) <= 1e-6 + 1e-7 * scale
        assert plan.xi == pytest.approx(reduced.plan.xi, abs=1e-5)
        for p in (plan, reduced.plan):
            check_eq11(p, z, every, inputs)


# ------------------------------------------------------------------------------ edge cases
def test_no_rows_and_an_input_set_without_box_coordinates():
    N = 5
    z = MODEL.to_flat(np.array([0.0, 0.0, 0.3, 6.0]))
    problem, _ = make_problem("paper", N, z, CBFRows.every_step(np.zeros((0, 4)), np.zeros(0)),
                              np.array([1.0, 0.0]))  # fmt: skip
    qp = CondensedMPCQP(problem.structure)
    qp.update(problem)
    assert qp.A.shape == (0, 2 * N + 1) and qp.upper.size == 2 * N + 1
    sol = solve_problem(condensed_problem(qp), solver="clarabel")
    assert sol.found and sol.x[-1] == pytest.approx(XI_MAX, abs=1e-6)  # nothing caps the slack
    tri = InputSet.from_polytope(np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]), np.ones(3))
    no_box = MPCProblem(problem.structure, z, problem.rows, tri, problem.cost)
    with pytest.raises(ValueError, match="parallelepiped"):
        qp.update(no_box)

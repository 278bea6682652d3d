"""The objectives of eq. 11 / eq. 12 and the two QP forms (reduced and sparse) built from them.

Independent truth: the eq. 11 / eq. 12 costs written out by hand on random plans (the
objectives); Clarabel on a problem written from each QP form's matrices, the two forms
against each other, and every constraint of eq. 11 checked on the plan
(``mpc_truth.check_eq11``).
"""

import numpy as np
import pytest
import scipy.linalg
from mpc_truth import (
    DT,
    MODEL,
    TIGHT,
    as_problem,
    check_eq11,
    problem,
    random_rows,
    structure,
    tracking,
)
from oracles import chain, flat_state
from qpsolvers import solve_problem

from fmpc_shield.qp.backends.piqp import PIQPBackend
from fmpc_shield.qp.backends.qpsolvers import QPSolversBackend
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.objective import CLFObjective, TrackingObjective
from fmpc_shield.qp.problem import MPCStructure
from fmpc_shield.qp.pruning import CBFRows, RowPruner
from fmpc_shield.qp.reduced import ReducedMPCQP
from fmpc_shield.qp.sparse import SparseMPCQP


# ------------------------------------------------------------------------------ objectives
def test_objectives_are_eq11_and_eq12_written_out():
    rng = np.random.default_rng(3)
    N = 6
    Fd, Gd = chain(DT)
    z, vbar = rng.normal(size=4), rng.normal(size=2)
    v, zs = rng.normal(size=(N, 2)), rng.normal(size=(N, 4))  # v_0..v_{N-1}, z_1..z_N

    def value(objective, z0):
        Vh, Zh = objective.hessians()
        lin = objective.linear(z0, vbar)
        quad = 0.5 * np.einsum("ki,kij,kj->", v, Vh, v) + 0.5 * np.einsum("ki,kij,kj->", zs, Zh, zs)
        return quad + np.sum(lin.v * v) + np.sum(lin.z * zs) + lin.constant, lin.xi

    eta, eps = 1e-2, 7.0
    got, xi = value(TrackingObjective(eta, eps, N, 2, 4), z)
    by_hand = 0.5 * eta * np.sum((v[0] - vbar) ** 2) + 0.5 * np.sum(v[1:] ** 2)
    assert got == pytest.approx(by_hand, rel=1e-12) and xi == -eps
    goal = np.array([80.0, 0.0, 0.0, 0.0])
    Q, R = np.diag([2.0, 1.0, 0.5, 0.5]), 0.3 * np.eye(2)
    clf = CLFObjective(goal, Q, R, eps, N, Fd, Gd)
    P = scipy.linalg.solve_discrete_are(Fd, Gd, Q, R)
    zt = np.vstack([z, zs]) - goal  # zt_0..zt_N
    by_hand = 0.5 * sum(zt[k] @ Q @ zt[k] + v[k] @ R @ v[k] for k in range(N)) + zt[N] @ P @ zt[N]
    got, xi = value(clf, z)
    assert got == pytest.approx(by_hand, rel=1e-9) and xi == -eps
    with pytest.raises(ValueError, match="Q_c"):
        CLFObjective(goal, np.eye(3), R, eps, N, Fd, Gd)


def test_structure_validates_its_arguments():
    Fd, Gd = chain(DT)
    Vh, Zh = tracking(3).hessians()
    with pytest.raises(ValueError, match="alpha"):
        MPCStructure(Fd, Gd, 3, 0.0, 5.0, Vh, Zh)
    with pytest.raises(ValueError, match="v_hessian"):
        MPCStructure(Fd, Gd, 3, 0.8, 5.0, -Vh, Zh)
    with pytest.raises(ValueError, match="z_hessian"):
        MPCStructure(Fd, Gd, 3, 0.8, 5.0, Vh, np.zeros((3, 4, 3)))
    with pytest.raises(ValueError, match="xi_max"):
        MPCStructure(Fd, Gd, 3, 0.8, -1.0, Vh, Zh)
    with pytest.raises(ValueError, match="Gd"):
        MPCStructure(Fd, Gd[:3], 3, 0.8, 5.0, Vh, Zh)


# ------------------------------------------------------------------------------ QP forms
@pytest.mark.parametrize("seed", range(6))
def test_the_two_qp_forms_give_the_same_optimum(seed):
    """Row form and reduced form (two-sided box rows, one-sided rows, dropped leading steps):
    the same optimum by Clarabel on each, and from both backends; the plan meets eq. 11."""
    rng = np.random.default_rng(seed)
    N = 30
    s = structure(N)
    z = np.array([1.0, -2.0, *(rng.uniform(3, 9) * np.array([np.cos(seed), np.sin(seed)]))])
    A, b = random_rows(rng, z, 4)
    inputs = InputSet.at(MODEL, z)
    vbar = rng.normal(size=2) * 5
    every = problem(s, z, CBFRows.every_step(A, b), vbar)
    rows_form = SparseMPCQP(s, 4, 4)
    rows_form.update(every)
    ref = solve_problem(as_problem(rows_form), solver="clarabel")
    pruned = RowPruner(*chain(DT), 0.8, N, 5.0, DT).prune(z, A, b, inputs)
    one_sided = InputSet(inputs.H, inputs.g, None, inputs.vertices)
    variants = {
        "box": (every, 2),
        "rows": (problem(s, z, CBFRows.every_step(A, b), vbar, one_sided), 4),
        "starts": (problem(s, z, pruned, vbar), 2),
    }
    for name, (prob, p) in variants.items():
        qp = ReducedMPCQP(s, p, prob.rows.starts)
        assert ReducedMPCQP.layout(prob) == (name != "rows", p, prob.rows.starts, 0)
        qp.update(prob)
        assert np.all(np.isfinite(qp.h_u))
        sol = solve_problem(as_problem(qp), solver="clarabel")
        assert sol.found == ref.found, name
        fast = PIQPBackend(**TIGHT).solve_mpc(prob)
        if not ref.found:  # infeasible: so is every reformulation
            assert fast.status == "infeasible", name
            continue
        ref_obj, ref_xi = rows_form.objective(ref.x), ref.x[-1]
        assert qp.objective(sol.x) == pytest.approx(ref_obj, rel=1e-7), name
        assert sol.x[-1] == pytest.approx(ref_xi, abs=1e-6), name
        assert qp.max_violation(sol.x) <= 1e-6 * qp.scale()
        check_eq11(qp.unpack(sol.x), z, A, b, inputs.H, inputs.g)
        assert fast.status == "solved" and fast.objective == pytest.approx(ref_obj, rel=1e-7)
        check_eq11(fast.plan, z, A, b, inputs.H, inputs.g)
    reference = QPSolversBackend("clarabel").solve_mpc(every)
    assert reference.solved == ref.found
    if ref.found:
        assert reference.objective == pytest.approx(rows_form.objective(ref.x), rel=1e-7)
        check_eq11(reference.plan, z, A, b, inputs.H, inputs.g)
    # Dropping the leading steps that cannot bind leaves fewer constraints (or as many).
    short = ReducedMPCQP(s, 2, pruned.starts)
    assert short.num_rows <= ReducedMPCQP(s, 2, (0,) * pruned.num_rows).num_rows


def test_qp_forms_keep_their_pattern_across_updates():
    rng = np.random.default_rng(0)
    N = 6
    s = structure(N)
    forms = (SparseMPCQP(s, 3, 4), ReducedMPCQP(s, 2, (0, 0, 3)))
    patterns = [[(M.indices.copy(), M.indptr.copy()) for M in (f.P, f.A, f.G)] for f in forms]
    assert forms[0].G.nnz == N * 3 * 4 + (N - 1) * 3 * 4 + N * 3 + N * 4 * 2 + 2
    for _ in range(3):
        z = flat_state(np.array([*rng.normal(size=2), rng.uniform(-3, 3), rng.uniform(3, 12)]))
        A, b = random_rows(rng, z, 3)
        A[0, 2:] = 0.0  # an explicit zero stays in the pattern
        A[0] /= np.linalg.norm(A[0])
        for form, pattern in zip(forms, patterns, strict=True):
            form.update(problem(s, z, CBFRows(A, b, (0, 0, 3)), rng.normal(size=2)))
            for (ind, ptr), M in zip(pattern, (form.P, form.A, form.G), strict=True):
                np.testing.assert_array_equal(M.indices, ind)
                np.testing.assert_array_equal(M.indptr, ptr)


def test_reduced_form_needs_an_integrator_chain_and_nonzero_input_rows():
    Fd, Gd = chain(DT)
    bad = np.vstack([Gd[:2], np.zeros((2, 2))])
    Vh, Zh = tracking(3).hessians()
    with pytest.raises(ValueError, match="invertible"):
        ReducedMPCQP(MPCStructure(Fd, bad, 3, 0.8, 5.0, Vh, Zh), 2)
    s = structure(3)
    z = np.array([0.0, 0.0, 5.0, 0.0])
    H = np.array([[1.0, 0.0], [0.0, 0.0]])
    flat = InputSet(H, np.ones(2), None, np.zeros((0, 2)))
    qp = ReducedMPCQP(s, 2)
    with pytest.raises(ValueError, match="input set"):
        qp.update(problem(s, z, CBFRows.every_step(np.zeros((0, 4)), np.zeros(0)), z[:2], flat))

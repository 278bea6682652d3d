"""The QP backends of the FMPC filters and their registry.

Independent truth: Clarabel on a problem written from the QP form's matrices, the backends'
answers checked against feasibility by hand; a registry entry whose package does not exist,
and a fresh interpreter for the imports.
"""

import subprocess
import sys

import numpy as np
import pytest
from mpc_truth import (
    problem,
    random_rows,
    structure,
)
from oracles import flat_state

from fmpc_shield.qp.backends import (
    BackendEntry,
    BackendRegistry,
    QPBackend,
    StandardQP,
    available_backends,
    backend_from,
    make_backend,
)
from fmpc_shield.qp.backends.base import FEASIBILITY_TOL, check_answer
from fmpc_shield.qp.backends.piqp import PIQPBackend
from fmpc_shield.qp.backends.qpsolvers import QPSolversBackend
from fmpc_shield.qp.pruning import CBFRows


# ------------------------------------------------------------------------------ backends
def test_check_answer_accepts_only_finite_feasible_answers():
    qp = StandardQP(np.eye(2), np.zeros(2), np.array([[1.0, 1.0]]), np.array([1.0]), -np.ones(2),
                    np.ones(2))  # fmt: skip
    x, status = check_answer(qp, np.array([0.5, 0.5]))
    assert status == "solved" and np.array_equal(x, [0.5, 0.5])
    assert check_answer(qp, np.array([np.nan, 0.0])) == (None, "error: non-finite solution")
    assert check_answer(qp, np.zeros(3))[1] == "error: non-finite solution"
    assert check_answer(qp, None)[1] == "error: non-finite solution"
    x, status = check_answer(qp, np.array([0.5, 0.5 + 3 * FEASIBILITY_TOL]))
    assert x is None and status.startswith("error: solution violates")


@pytest.mark.parametrize("name", ["piqp", "clarabel"])
def test_solve_qp_projects_onto_a_polygon(name):
    """min |u - ubar|^2 over a box cut by one line: the projection, written out."""
    ubar = np.array([2.0, 2.0])
    G, h = np.array([[1.0, 1.0]]) / np.sqrt(2), np.array([1.0 / np.sqrt(2)])
    qp = StandardQP(2 * np.eye(2), -2 * ubar, G, h, -np.ones(2), np.ones(2))
    backend = PIQPBackend() if name == "piqp" else QPSolversBackend(name)
    out = backend.solve_qp(qp)
    assert out.status == "solved"
    np.testing.assert_allclose(out.x, [0.5, 0.5], atol=1e-6)
    assert out.objective == pytest.approx(qp.objective([0.5, 0.5]), abs=1e-6)
    box_only = StandardQP(2 * np.eye(2), -2 * ubar, np.zeros((0, 2)), np.zeros(0), -np.ones(2),
                          np.ones(2))  # fmt: skip
    np.testing.assert_allclose(backend.solve_qp(box_only).x, [1.0, 1.0], atol=1e-6)
    empty = StandardQP(2 * np.eye(2), -2 * ubar, G, np.array([-5.0]), -np.ones(2), np.ones(2))
    out = backend.solve_qp(empty)
    assert out.status == "infeasible" and not out.solved and out.plan is None


def test_backend_failures_are_outcomes_not_exceptions():
    qp = StandardQP(2 * np.eye(2), np.zeros(2), np.zeros((0, 2)), np.zeros(0), -np.ones(2),
                    np.ones(2))  # fmt: skip
    crash = QPSolversBackend("piqp", max_iter="many").solve_qp(qp)  # the solver raises
    assert crash.status.startswith("error: TypeError") and not crash.solved
    N = 10
    s = structure(N)
    z = flat_state(np.array([0.0, 0.0, 0.2, 6.0]))
    A, b = random_rows(np.random.default_rng(1), z, 8, far=3.0)
    prob = problem(s, z, CBFRows.every_step(A, b), np.array([5.0, 0.0]))
    out = PIQPBackend(max_iter=1).solve_mpc(prob)
    assert out.status == "max_iter" and out.plan is None and np.isnan(out.objective)
    wall = CBFRows.every_step(np.array([[-1.0, 0.0, 0.0, 0.0]]), np.array([-10.0]))  # 10 m out
    stuck = problem(structure(N, xi_max=0.0), z, wall, np.zeros(2))
    for backend in (PIQPBackend(), QPSolversBackend("clarabel")):
        assert backend.solve_mpc(stuck).status == "infeasible"


def test_piqp_backend_sets_up_once_per_layout_and_resets():
    N = 10
    s = structure(N)
    rng = np.random.default_rng(2)
    backend = PIQPBackend()
    z = flat_state(np.array([0.0, 0.0, 0.1, 6.0]))
    A, b = random_rows(rng, z, 2)
    first = backend.solve_mpc(problem(s, z, CBFRows(A, b, (0, 0)), np.zeros(2)))
    assert first.setup and first.status == "solved"
    z2 = z + np.array([0.3, 0.05, 0.2, -0.2])
    again = problem(s, z2, CBFRows(A, b, (0, 0)), np.ones(2))
    second = backend.solve_mpc(again)
    assert not second.setup  # the same layout, new numbers: update()
    fresh = PIQPBackend().solve_mpc(again)
    assert fresh.setup and second.objective == pytest.approx(fresh.objective, rel=1e-9)
    assert backend.solve_mpc(problem(s, z2, CBFRows(A, b, (0, 5)), np.ones(2))).setup
    backend.reset()
    repeat = backend.solve_mpc(again)
    assert repeat.setup and repeat.objective == fresh.objective  # bit for bit after a reset
    np.testing.assert_array_equal(repeat.x, fresh.x)


def test_piqp_backend_settings_are_validated():
    with pytest.raises(ValueError, match="no_such_setting"):
        PIQPBackend(no_such_setting=1)
    with pytest.raises(TypeError, match="max_iter"):
        PIQPBackend(max_iter="many")
    with pytest.raises(ValueError, match="kkt_solver"):
        PIQPBackend(kkt_solver="cholesky_please")
    assert PIQPBackend(kkt_solver="sparse_ldlt").settings["kkt_solver"] == "sparse_ldlt"
    with pytest.raises(ValueError, match="qpsolvers solvers"):
        QPSolversBackend("no-such-solver")


# ------------------------------------------------------------------------------ registry
def test_registry_makes_the_installed_backends():
    assert set(available_backends()) >= {"daqp", "piqp", "qpsolvers"}
    assert isinstance(make_backend("piqp"), PIQPBackend)
    reference = make_backend("qpsolvers", solver="clarabel")
    assert isinstance(reference, QPSolversBackend) and reference.solver == "clarabel"
    with pytest.raises(ValueError, match="backend name"):
        make_backend("gpu")


def test_a_missing_optional_backend_fails_only_when_asked_for():
    registry = BackendRegistry(
        {
            "piqp": BackendEntry("fmpc_shield.qp.backends.piqp:PIQPBackend", "piqp", "piqp"),
            "ghost": BackendEntry(
                "fmpc_shield.qp.backends.ghost:Ghost", "no_such_pkg_h1", "ghost-qp"
            ),
        }
    )
    assert registry.names == ("piqp", "ghost")
    assert registry.available() == ("piqp",)
    assert isinstance(registry.make("piqp"), PIQPBackend)
    with pytest.raises(ImportError, match="pip install ghost-qp"):
        registry.make("ghost")
    with pytest.raises(ImportError, match="ghost-qp"):
        backend_from("ghost", None, registry)


def test_backend_from_reads_the_filter_arguments():
    mine = PIQPBackend()
    assert backend_from(mine, None) is mine
    with pytest.raises(TypeError, match="solver_options"):
        backend_from(mine, {"max_iter": 3})
    with pytest.raises(TypeError, match="solver_options"):
        backend_from("piqp", [("max_iter", 3)])
    with pytest.raises(ValueError, match="solver_options"):
        backend_from("piqp", {"no_such_setting": 1})
    with pytest.raises(ValueError, match="solver_options"):
        backend_from("qpsolvers", {"solver": "no-such-solver"})
    with pytest.raises(ValueError, match="solver"):
        backend_from(None, None)  # type: ignore[arg-type]
    assert isinstance(backend_from("qpsolvers", {"solver": "clarabel"}), QPBackend)


def test_importing_the_package_imports_no_optional_solver():
    code = (
        "import sys, fmpc_shield, fmpc_shield.qp.backends, fmpc_shield.filters.ecbf\n"
        "import fmpc_shield.filters.fmpc\n"
        "test_only = ('qpsolvers', 'clarabel', 'ecos', 'osqp', 'quadprog')\n"
        "print(sorted(m for m in test_only if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"

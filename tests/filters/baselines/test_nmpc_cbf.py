"""The nonlinear MPC-CBF in CasADi + IPOPT (``fmpc_shield.filters.baselines.nmpc_cbf``).

Truth independent of the NLP: the car's own exact step (``Ackermann.step``) integrating the
plan's inputs, and each barrier's own ``h`` (``fmpc_shield.barriers``) on the states it
reaches; the discrete CBF condition checked on those. The fallback is driven by a solver that
reports a failure; the missing-casadi path by hiding the module.
"""

from __future__ import annotations

import copy
import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from fmpc_shield.barriers import Capsule, Circle, Ellipse, KeepInEllipse, KeepOut
from fmpc_shield.errors import InvalidArgumentError, UnsupportedBarrierError
from fmpc_shield.filters.baselines import NMPCCBF, make_baseline
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.shield import Shield

casadi = pytest.importorskip("casadi", reason="the baselines extra installs casadi")

from fmpc_shield.filters.baselines.nlp import sinc_terms, step_expression  # noqa: E402

MODEL, DT = Ackermann(), 0.05
SCENE = (
    KeepInEllipse((40.0, 0.0), (60.0, 45.0)),
    Circle(np.array([20.0, 1.0]), 5.0),
    Ellipse(np.array([26.0, -9.0]), np.array([6.0, 2.0]), 0.4),
    Capsule(np.array([24.0, 7.0]), np.array([30.0, 12.0]), 2.0),
)
X0 = np.array([6.0, 0.5, 0.05, 10.0])  # heading at the circle: the rows bind


def _cbf_holds(x: np.ndarray, U: np.ndarray, gamma: float) -> tuple[np.ndarray, float]:
    """The states of ``U`` flown from ``x`` by ``Ackermann.step``, and the worst margin of
    ``h_j(x_{k+1}) - (1 - gamma) h_j(x_k)`` relative to ``|h_j(x_k)| + 1``."""
    X = [x]
    for u in U:
        X.append(MODEL.step(X[-1], u, DT))
    X = np.array(X)
    worst = np.inf
    for b in SCENE:
        h = np.array([float(b.h(MODEL.to_flat(xk))) for xk in X])
        worst = min(worst, float(np.min((h[1:] - (1.0 - gamma) * h[:-1]) / (1 + np.abs(h[:-1])))))
    return X, worst


def test_the_step_expression_is_the_models_exact_step() -> None:
    xs, us = casadi.SX.sym("x", 4), casadi.SX.sym("u", 2)
    for dt in (0.05, 0.5):
        F = casadi.Function(
            "F", [xs, us], [step_expression(casadi, MODEL, dt, sinc_terms(MODEL, dt), xs, us)]
        )
        rng = np.random.default_rng(0)
        for _ in range(50):
            x = np.array([*rng.uniform(-50, 50, 2), rng.uniform(-3, 3), rng.uniform(3, 12)])
            u = rng.uniform(MODEL.input_lower, MODEL.input_upper)
            np.testing.assert_allclose(
                np.asarray(F(x, u)).ravel(), MODEL.step(x, u, dt), rtol=1e-14, atol=1e-12
            )


def test_a_solved_plan_flown_by_the_model_meets_its_cbf_condition() -> None:
    f = NMPCCBF(MODEL, dt=DT, horizon=30)
    x = X0.copy()
    for k in range(15):
        res = f.filter(x, np.array([12.0, 0.0]), SCENE)
        assert res.status is FilterStatus.OPTIMAL and res.solver_status == "solved"
        X_plan, U = f.last_plan
        np.testing.assert_array_equal(res.u, U[0])
        X, worst = _cbf_holds(x, U, f.params.gamma)
        np.testing.assert_allclose(X, X_plan, atol=1e-5)  # IPOPT meets its rows to ~1e-7
        assert worst >= -1e-6
        # the plan in flat coordinates maps back to the same inputs (what a gatekeeper flies)
        np.testing.assert_allclose(MODEL.physical_input(res.z_plan[:-1], res.v_plan), U, atol=1e-9)
        assert f.last_solve.built == (k == 0)
        x = MODEL.step(x, res.u, DT)
    assert not np.allclose(res.u, [12.0, 0.0])  # it intervened


def test_a_safe_nominal_passes_unchanged() -> None:
    x = np.array([0.0, -25.0, 0.0, 6.0])
    u_nom = np.array([6.0, 0.01])
    res = NMPCCBF(MODEL, dt=DT, horizon=20).filter(x, u_nom, SCENE)
    assert res.status is FilterStatus.OPTIMAL
    np.testing.assert_allclose(res.u, u_nom, atol=1e-4)  # to IPOPT's tolerance


class _Failing:
    """A solver that answers and reports ``Maximum_Iterations_Exceeded``."""

    def __init__(self, solver) -> None:
        self.solver = solver

    def __call__(self, **kwargs):
        return self.solver(**kwargs)

    def stats(self):
        return {"return_status": "Maximum_Iterations_Exceeded", "iter_count": 7}


def test_a_failed_solve_flies_the_plan_tail_then_the_clipped_nominal() -> None:
    f = NMPCCBF(MODEL, dt=DT, horizon=3)
    u_nom = np.array([20.0, 0.0])  # outside the box
    first = f.filter(X0, u_nom, SCENE)
    assert first.status is FilterStatus.OPTIMAL
    _, U = f.last_plan
    for nlp in f._nlps.values():
        nlp.solver = _Failing(nlp.solver)
    x = MODEL.step(X0, first.u, DT)
    for j in (1, 2):
        res = f.filter(x, u_nom, SCENE)
        assert res.status is FilterStatus.BACKUP_PLAN_TAIL and res.solver_status == "max_iter"
        np.testing.assert_array_equal(res.u, U[j])
        assert res.z_plan is None and f.last_solve.iterations == 7
        x = MODEL.step(x, res.u, DT)
    res = f.filter(x, u_nom, SCENE)  # the tail ran out
    assert res.status is FilterStatus.BACKUP_MANEUVER and res.status.is_backup
    np.testing.assert_array_equal(res.u, MODEL.clip_input(u_nom))
    nominal = NMPCCBF(MODEL, dt=DT, horizon=3, fallback="nominal")
    nominal.filter(X0, u_nom, SCENE)
    for nlp in nominal._nlps.values():
        nlp.solver = _Failing(nlp.solver)
    res = nominal.filter(x, u_nom, SCENE)
    assert res.status is FilterStatus.BACKUP_MANEUVER
    np.testing.assert_array_equal(res.u, MODEL.clip_input(u_nom))


@pytest.mark.parametrize("certify", [False, True])
def test_the_shield_and_the_env_wrapper_take_it(certify: bool) -> None:
    f = NMPCCBF(MODEL, dt=DT, horizon=10)
    shield = Shield(MODEL, DT, filter=f, certify=certify)
    x = X0.copy()
    for _ in range(5):
        step = shield.step(x, np.array([12.0, 0.0]), SCENE)
        assert (step.gate is not None) == certify
        x = MODEL.step(x, step.u, DT)
    filt = make_baseline("nmpc_cbf", MODEL, DT, horizon=10)
    env = gym.make("fmpc_shield/AckermannBarriersShielded-v0", filter=filt, certify=certify)
    env.reset(seed=0)
    for _ in range(5):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert info["shield"]["status"] in {s.value for s in FilterStatus}
        if terminated or truncated:
            break
    env.close()


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_a_copy_goes_on_as_the_original(how: str) -> None:
    f = NMPCCBF(MODEL, dt=DT, horizon=15)
    x = X0.copy()
    for _ in range(3):
        x = MODEL.step(x, f.filter(x, np.array([12.0, 0.0]), SCENE).u, DT)
    g = pickle.loads(pickle.dumps(f)) if how == "pickle" else copy.deepcopy(f)
    for _ in range(4):
        a, b = (h.filter(x, np.array([12.0, 0.0]), SCENE) for h in (f, g))
        assert a.u.tobytes() == b.u.tobytes() and a.status is b.status
        x = MODEL.step(x, a.u, DT)


def test_arguments_are_checked_and_unsupported_barriers_named() -> None:
    bad = KeepOut(lambda z: 1.0, lambda z: np.zeros(4), lambda z: np.zeros((4, 4)))
    with pytest.raises(UnsupportedBarrierError, match="type KeepOut are not supported"):
        NMPCCBF(MODEL, dt=DT, horizon=5).filter(X0, np.array([6.0, 0.0]), [bad])
    with pytest.raises(InvalidArgumentError, match="gamma must satisfy 0 < gamma <= 1"):
        NMPCCBF(MODEL, dt=DT, gamma=1.5)
    with pytest.raises(InvalidArgumentError, match="fallback must be one of"):
        NMPCCBF(MODEL, dt=DT, fallback="zero")
    with pytest.raises(InvalidArgumentError, match="must not set"):
        NMPCCBF(MODEL, dt=DT, ipopt_options={"print_level": 5})


def test_without_casadi_the_error_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "casadi", None)  # its import now fails
    with pytest.raises(ImportError, match=r'pip install "fmpc-shield\[baselines\]"'):
        NMPCCBF(MODEL, dt=DT)
    code = (
        "import sys; sys.modules['casadi'] = None\n"
        "import numpy as np, fmpc_shield.filters.baselines as b\n"
        "from fmpc_shield.models.ackermann import Ackermann\n"
        "r = b.CBFQP(Ackermann()).filter(np.array([0., 0., 0., 6.]), np.array([6., 0.]), [])\n"
        "print(r.status.value)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "optimal"

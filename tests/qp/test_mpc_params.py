"""The FMPC filters' parameters, their validation and that of the filters' inputs.

Independent truth: the paper's parameter values; for a model other than the car (a double
integrator written out here), every constraint of eq. 11 checked on the plan against the
polytope the test gives the filter (``mpc_truth.fix_polytope``).
"""

import numpy as np
import pytest
from mpc_truth import (
    ARENA,
    FAR,
    MODEL,
    FakeBackup,
    fix_polytope,
)
from oracles import flat_state

from fmpc_shield.filters.fmpc import FMPCCBF, FMPCCLFCBF, MPCParams
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.flat import FlatSystem


# ------------------------------------------------------------------------------ parameters
def test_params_defaults_are_the_papers():
    p = MPCParams()
    assert (p.dt, p.horizon, p.alpha, p.eps, p.eta, p.xi_max, p.beta) == (
        0.05,
        50,
        0.8,
        2000.0,
        1e-4,
        5.0,
        3.0,
    )


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"dt": 0.0}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"horizon": 0}, "horizon"),
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": 1.5}, "alpha"),
        ({"eps": -1.0}, "eps"),
        ({"eta": 0.0}, "eta"),
        ({"xi_max": -0.1}, "xi_max"),
        ({"beta": 0.0}, "beta"),
    ],
)
def test_params_reject_bad_values(kwargs, name):
    with pytest.raises(ValueError, match=name):
        MPCParams(**kwargs)
    with pytest.raises(ValueError, match=name):
        FMPCCBF(MODEL, backup=FakeBackup(), **kwargs)


def test_params_reject_wrong_types():
    with pytest.raises(TypeError, match="horizon"):
        MPCParams(horizon=2.5)
    with pytest.raises(TypeError, match="alpha"):
        MPCParams(alpha="0.8")


def test_constructor_rejects_bad_solver_and_options():
    with pytest.raises(ValueError, match="solver"):
        FMPCCBF(MODEL, solver="no-such-solver", backup=FakeBackup())
    with pytest.raises(TypeError, match="solver_options"):
        FMPCCBF(MODEL, solver_options=[("max_iter", 3)], backup=FakeBackup())
    with pytest.raises(TypeError, match="model"):
        FMPCCBF("car", backup=FakeBackup())
    with pytest.raises(TypeError, match="backup"):
        FMPCCBF(MODEL, backup=object())


class DoubleIntegrator(FlatSystem):
    """A flat system that is its own flat form: x = z, u = v, box |u_i| <= 2."""

    state_dim, input_dim, output_dim, order = 4, 2, 2, 2

    @property
    def input_lower(self):
        return np.array([-2.0, -2.0])

    @property
    def input_upper(self):
        return np.array([2.0, 2.0])

    def dynamics(self, x, u):
        return np.concatenate([x[..., 2:], u], axis=-1)

    def to_flat(self, x):
        return np.array(x, float)

    def from_flat(self, z):
        return np.array(z, float)

    def flat_input(self, x, u):
        return np.array(u, float)

    def physical_input(self, z, v):
        return np.array(v, float)

    def input_polytope(self, z):
        return np.vstack([np.eye(2), -np.eye(2)]), np.full(4, 2.0)


def test_non_ackermann_model_needs_a_backup_and_then_works(monkeypatch):
    with pytest.raises(TypeError, match="backup"):
        FMPCCBF(DoubleIntegrator())
    f = FMPCCBF(DoubleIntegrator(), horizon=10, backup=FakeBackup(DoubleIntegrator()))
    A = np.array([[1.0, 0.0, 0.0, 0.0]])
    b = np.array([5.0])
    fix_polytope(monkeypatch, A, b)
    z = np.array([0.0, 0.0, 1.0, 0.0])
    res = f.filter(z, np.array([3.0, 0.0]), FAR)
    assert res.status is FilterStatus.OPTIMAL
    assert np.all(np.abs(res.v_plan) <= 2.0 + 1e-7)
    h = b - res.z_plan @ A.T
    assert np.all(h[1:] - 0.2 * h[:-1] >= res.xi - 1e-6)
    # Nominal v = [3, 0] is outside the box |v| <= 2: the applied input is inside it.
    assert np.all(np.abs(res.u) <= 2.0)


# ------------------------------------------------------------------------------ bad input
def test_bad_inputs_raise_clear_errors():
    f = FMPCCBF(MODEL, horizon=5, backup=FakeBackup())
    x, u = np.array([0.0, 0.0, 0.0, 6.0]), np.array([6.0, 0.0])
    z, v = flat_state(x), np.zeros(2)
    with pytest.raises(ValueError, match="x"):
        f.filter([0.0, np.nan, 0.0, 6.0], u, [ARENA])
    with pytest.raises(ValueError, match="u_nominal"):
        f.filter(x, [np.inf, 0.0], [ARENA])
    with pytest.raises(ValueError, match="z"):
        f.filter_flat([0.0, 0.0, np.nan, 6.0], v, [ARENA])
    with pytest.raises(ValueError, match="v_nominal"):
        f.filter_flat(z, [np.nan, 0.0], [ARENA])
    with pytest.raises(ValueError, match="x"):
        f.filter(x[:3], u, [ARENA])
    with pytest.raises(ValueError, match="u_nominal"):
        f.filter(x, np.zeros(3), [ARENA])
    with pytest.raises(ValueError, match="z"):
        f.filter_flat(z[:2], v, [ARENA])
    with pytest.raises(TypeError, match=r"barriers\[1\]"):
        f.filter(x, u, [ARENA, "wall"])
    with pytest.raises(TypeError, match="barriers"):
        f.filter(x, u, ARENA)
    g = FMPCCLFCBF(MODEL, goal=[80.0, 0.0, 0.0, 0.0], horizon=5, backup=FakeBackup())
    with pytest.raises(ValueError, match="x"):
        g.control([0.0, 0.0, 0.0, np.nan], [ARENA])
    with pytest.raises(ValueError, match="goal"):
        FMPCCLFCBF(MODEL, goal=[80.0, 0.0], backup=FakeBackup())
    with pytest.raises(ValueError, match="Q_c"):
        FMPCCLFCBF(MODEL, goal=np.zeros(4), Q_c=np.eye(3), backup=FakeBackup())

"""The filter's clearance: the CBF rows kept ``c`` metres from the barriers, and its defaults.

Independent truth: the geometry of the spheres and the arena box (``|p - c| - r`` and the
distance to the faces, recomputed here) along every planned position; the discrete CBF
condition ``h_{k+1} >= (1 - alpha) h_k`` keeps a row that starts ``c`` inside its barrier ``c``
inside it over the whole plan, and a row's half-space lies inside its barrier's safe set, so
each planned position keeps ``c`` from every barrier whose rows all start clear.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from plants import QUAD_ARENA, quad_flat_state

from fmpc_shield.barriers import Sphere
from fmpc_shield.certificates.backup import default_clearance
from fmpc_shield.certificates.hover_braking import QUADROTOR_CLEARANCE_FACTOR
from fmpc_shield.filters.fmpc import FMPCCBF, MPCParams
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.double_integrator import DoubleIntegrator
from fmpc_shield.models.quadrotor import Quadrotor
from fmpc_shield.safe_set.polytope import Polytope
from fmpc_shield.shield import Shield

MODEL = Quadrotor()
DT = 0.05
TOL = 1e-6


def test_tightened_polytope_moves_every_row_inward_by_the_clearance():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((7, 4))
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    b = rng.uniform(0.5, 2.0, 7)
    poly = Polytope(A, b, np.arange(7))
    tight = poly.tightened(0.3)
    np.testing.assert_array_equal(tight.A, poly.A)
    np.testing.assert_allclose(tight.b, b - 0.3, rtol=0, atol=0)
    np.testing.assert_array_equal(tight.source, poly.source)
    # Sampled points of the tightened set keep 0.3 m from each hyperplane of the original.
    points = rng.uniform(-3.0, 3.0, (20000, 4))
    inside = np.all(points @ A.T <= tight.b, axis=1)
    assert inside.sum() > 100
    assert np.min(b - points[inside] @ A.T) >= 0.3 - 1e-12


def test_clearance_is_validated_where_it_enters():
    with pytest.raises(ValueError, match="clearance"):
        MPCParams(clearance=-0.1)
    with pytest.raises(ValueError, match="clearance"):
        FMPCCBF(MODEL, clearance=float("nan"))
    with pytest.raises(TypeError, match="clearance"):
        FMPCCBF(MODEL, clearance="0.2")


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), clearance=st.sampled_from([0.2, 0.5, 1.0]))
def test_plans_keep_the_clearance_from_the_true_barriers(seed, clearance):
    rng = np.random.default_rng(seed)
    spheres = [
        Sphere(rng.uniform([5.0, 5.0, 2.5], [25.0, 25.0, 9.5]), rng.uniform(0.8, 2.5))
        for _ in range(4)
    ]
    scene = (QUAD_ARENA, *spheres)
    z = quad_flat_state(rng, scene)
    filt = FMPCCBF(MODEL, dt=DT, eta=1e4, eps=10.0, clearance=clearance)
    v_nominal = rng.uniform(-20.0, 20.0, 3)  # a jerk pushing anywhere
    res = filt.filter_flat(z, v_nominal, scene)
    if res.z_plan is None:  # an unsolved QP: nothing planned to check
        return
    poly = res.polytope
    start = poly.b - poly.A @ z  # each tightened row's h at z_t
    plan = res.z_plan
    # Every row that starts clear of its tightened bound stays so over the plan.
    clear_rows = start >= 0.0
    h_plan = poly.b[clear_rows] - plan @ poly.A[clear_rows].T
    assert h_plan.min(initial=np.inf) >= -TOL
    # So the plan keeps the clearance from every barrier whose rows all start clear.
    for j, barrier in enumerate(scene):
        rows = poly.source == j
        if not rows.any() or not clear_rows[rows].all():
            continue
        if isinstance(barrier, Sphere):
            d = np.linalg.norm(plan[:, :3] - barrier.center, axis=1) - barrier.radius
        else:
            d = np.minimum(plan[:, :3] - QUAD_ARENA.lower, QUAD_ARENA.upper - plan[:, :3])
            d = d.min(axis=1)
        assert d.min() >= clearance - TOL, (j, d.min())


def test_default_clearance_per_model_and_what_the_shield_plans_with():
    assert default_clearance(Ackermann(), 0.2) == 0.0
    assert default_clearance(DoubleIntegrator(), 0.2) == 0.0
    assert default_clearance(MODEL, 0.2) == pytest.approx(QUADROTOR_CLEARANCE_FACTOR * 0.2)
    assert Shield(MODEL, DT).filter.params.clearance == pytest.approx(0.3)
    assert Shield(MODEL, DT, margin=0.4).filter.params.clearance == pytest.approx(0.6)
    given_one = Shield(MODEL, DT, filter_options={"clearance": 0.05})
    assert given_one.filter.params.clearance == 0.05
    assert Shield(Ackermann(), DT).filter.params.clearance == 0.0


@pytest.mark.parametrize(
    ("env_id", "clearance"),
    [
        ("fmpc_shield/QuadrotorBarriersShielded-v0", 50.0),
        ("fmpc_shield/AckermannBarriersShielded-v0", 500.0),
    ],
)
def test_any_clearance_keeps_the_guarantee(env_id, clearance):
    """A hostile clearance (wider than the arena: no plan satisfies it) leaves every QP
    unsolved; the fallbacks and the gatekeeper still keep every step's path clear."""
    import gymnasium as gym

    env = gym.make(env_id, filter_options={"clearance": clearance})
    rng = np.random.default_rng(0)
    env.reset(seed=2)
    unsolved = 0
    for _ in range(150):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1.0, 1.0, env.action_space.shape))
        assert info["cost"] == 0.0 and info["shield"]["certified"]
        unsolved += info["shield"]["infeasible"]
        if terminated or truncated:
            env.reset(seed=3)
    assert unsolved > 100
    env.close()

"""The persistent PIQP path (pruned rows, inputs eliminated) gives the plain optimum.

Independent truth used here:
* the plain path: every row of the safe-set polytope (``prune=False``), the row-form QP of eq. 11
  (``fmpc_shield.qp.sparse``: input polytope as rows) solved through ``qpsolvers`` by a new PIQP
  each call (itself checked against a dense re-formulation in ``test_mpc.py``); objectives and
  slacks must match (math.md section 6: not ``v_0``, on which the cost is nearly flat);
* Clarabel on the unpruned row-form QP along a closed loop;
* repeated runs for determinism (bit for bit) after ``reset`` and from a pickled copy.

Each stage alone is tested in ``test_row_pruner.py``, ``test_qp_forms.py`` and
``test_backends.py``; the default backend (DAQP on the condensed form) in ``test_daqp.py``.
No timing is asserted anywhere.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from oracles import flat_state

from fmpc_shield.barriers import Circle, Ellipse, KeepInEllipse
from fmpc_shield.filters.fmpc import FMPCCBF, FMPCCLFCBF
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.qp.backends.piqp import PIQPBackend
from fmpc_shield.qp.backends.qpsolvers import QPSolversBackend
from fmpc_shield.safe_set.approximation import approximate_safe_set
from fmpc_shield.scenarios import paper_scenario
from fmpc_shield.shield import Shield

MODEL = Ackermann()
DT = 0.05
HYP = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def scenes(draw):
    """A state, an arena around it and keep-out circles / ellipses that leave it safe."""
    x = np.array(
        [
            draw(st.floats(-30, 30)),
            draw(st.floats(-30, 30)),
            draw(st.floats(-np.pi, np.pi)),
            draw(st.floats(3.0, 12.0)),
        ]
    )
    axes = np.array([draw(st.floats(40, 80)), draw(st.floats(30, 60))])
    angle = draw(st.floats(-1.0, 1.0))
    u = np.array([draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.5, 0.5))])
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    arena = KeepInEllipse(x[:2] - R @ (u * axes), axes, angle)
    barriers = [arena]
    heading = np.array([np.cos(x[2]), np.sin(x[2])])
    for _ in range(draw(st.integers(0, 8))):
        if draw(st.booleans()):  # ahead of the car, within the horizon's reach
            ahead, side = draw(st.floats(4, 35)), draw(st.floats(-12, 12))
            c = x[:2] + ahead * heading + side * np.array([-heading[1], heading[0]])
        else:
            c = x[:2] + np.array([draw(st.floats(-40, 40)), draw(st.floats(-40, 40))])
        if draw(st.booleans()):
            bar = Circle(c, draw(st.floats(1.0, 8.0)))
        else:
            bar = Ellipse(c, (draw(st.floats(1.0, 8.0)), draw(st.floats(1.0, 8.0))), angle)
        if float(bar.h(flat_state(x))) > 0.2:
            barriers.append(bar)
    u_nom = np.array([draw(st.floats(0.0, 15.0)), draw(st.floats(-0.3, 0.3))])
    return x, barriers, u_nom


#: Tight PIQP settings for both paths when the claim is "the same optimum": the structure
#: (pruning, input elimination, in-place updates) must not move it, whatever the tolerance.
TIGHT = {
    "eps_abs": 1e-10,
    "eps_rel": 1e-11,
    "eps_duality_gap_abs": 1e-10,
    "eps_duality_gap_rel": 1e-12,
    "max_iter": 200,
}


#: Accuracy of the default persistent settings (``eps_abs = 1e-6``, ``DEFAULT_PIQP_SETTINGS``
#: of ``fmpc_shield.qp.backends.piqp``) against a tight solve: the interior-point iterate stops
#: just inside active bounds (an input of 3.00000004 where the tight solve sits exactly on 3),
#: which leaves the objective up to about 1e-7 of the term scale above the optimum.
DEFAULT_REL = 2e-7
#: The same optimum when both paths solve tightly.
TIGHT_REL = 1e-9


def assert_same_optimum(fast, plain, eps: float = 2000.0, rel: float = DEFAULT_REL) -> None:
    """Same optimum, to ``rel`` of the objective's term scale.

    The objective is the small difference of terms of order ``eps xi`` and the input effort
    (together ``objective + 2 eps xi``, hundreds to thousands): solver tolerances act on that
    scale, however small the net objective. ``xi`` lies on a nearly flat trade against input
    effort, so it is compared to an absolute bound that grows with ``rel``, and with the
    objective slack ``rel * scale`` priced at ``eps`` per unit of ``xi`` (with a small ``eps``
    an objective as accurate as the solver gets still leaves ``xi`` loose).
    """
    assert fast.feasible == plain.feasible, (fast.solver_status, plain.solver_status)
    if plain.feasible:
        scale = abs(plain.objective + 2.0 * eps * plain.xi)  # effort + eps xi, both >= 0
        assert abs(fast.objective - plain.objective) <= 1e-9 + rel * scale
        xi_tol = max(1e-6, 1e3 * rel, rel * scale / max(eps, 1e-12))
        assert fast.xi == pytest.approx(plain.xi, abs=xi_tol)
        assert np.all(fast.u >= MODEL.input_lower) and np.all(fast.u <= MODEL.input_upper)


# ------------------------------------------------------------------------------ same optimum
@HYP
@given(scene=scenes(), horizon=st.sampled_from([10, 30, 50, 50]))
def test_fast_path_matches_plain_path_on_random_scenes(scene, horizon):
    x, barriers, u_nom = scene
    fast = FMPCCBF(MODEL, horizon=horizon, solver="piqp", solver_options=TIGHT)
    default = FMPCCBF(MODEL, horizon=horizon, solver="piqp")
    plain = FMPCCBF(MODEL, horizon=horizon, solver="qpsolvers", prune=False, solver_options=TIGHT)
    assert isinstance(fast.backend, PIQPBackend) and isinstance(plain.backend, QPSolversBackend)
    rf = fast.filter(x, u_nom, barriers)
    rp = plain.filter(x, u_nom, barriers)
    event(f"rows {plain.last_timing.rows} -> {fast.last_timing.rows}")
    event("feasible" if rp.feasible else "infeasible")
    assert plain.last_timing.rows == rp.polytope.num_rows  # nothing pruned on the plain path
    assert fast.last_timing.rows <= plain.last_timing.rows
    assert_same_optimum(rf, rp, rel=TIGHT_REL)
    assert_same_optimum(default.filter(x, u_nom, barriers), rp, rel=DEFAULT_REL)
    # The same again through update() (the solver set up above is reused).
    x2 = MODEL.step(x, rf.u, DT)
    if all(float(b.h(MODEL.to_flat(x2))) > 0.0 for b in barriers):
        assert_same_optimum(
            fast.filter(x2, u_nom, barriers), plain.filter(x2, u_nom, barriers), rel=TIGHT_REL
        )


#: The objective weights agents train with (``fmpc_shield.filters.fmpc.FILTER_WEIGHTS["minimal"]``),
#: written out: a heavy nominal term makes a differently conditioned QP.
MINIMAL = {"eta": 1e4, "eps": 10.0}


@HYP
@given(scene=scenes(), horizon=st.sampled_from([10, 50]))
def test_fast_path_matches_plain_path_with_minimal_intervention_weights(scene, horizon):
    """With these weights the cost is strongly convex in the applied input (``eta = 1e4``) and
    nearly flat in the slack (worth ``eps = 10`` per unit). Tight and default solves of the fast
    path must apply the plain path's input; a tight solve must also never go below the plain
    path's objective by more than the solver's accuracy (that would take a violated constraint)
    and reach it (1e-6 of the term scale, plus a slack loose by up to 1e-2). The default stop is
    not held to the objective: it may sit outside a constraint by its feasibility tolerance,
    which the nominal term's gradient ``eta |v_0 - vbar|`` (about 4e4 for an unreachable
    nominal, a speed below ``s_min``) turns into an objective up to about 1 below the optimum,
    and its relative duality gap acts on that large constant term too. The input
    agrees to 3e-5 of its range for tight solves and 1e-3 at the default stop: a nominal exactly
    on an input bound makes that bound weakly active (zero multiplier), which an interior-point
    method approaches only as the square root of its tolerance (measured: 1.9e-4 of the range
    at eps_abs = 1e-6, 1.1e-5 at the tight settings with the nominal speed on s_min)."""
    x, barriers, u_nom = scene
    plain = FMPCCBF(
        MODEL, horizon=horizon, solver="qpsolvers", prune=False, solver_options=TIGHT, **MINIMAL
    )
    rp = plain.filter(x, u_nom, barriers)
    event("feasible" if rp.feasible else "infeasible")
    span = MODEL.input_upper - MODEL.input_lower
    for options, u_tol in ((TIGHT, 3e-5), (None, 1e-3)):
        rf = FMPCCBF(
            MODEL, horizon=horizon, solver="piqp", solver_options=options, **MINIMAL
        ).filter(x, u_nom, barriers)
        assert rf.feasible == rp.feasible, (rf.solver_status, rp.solver_status)
        assert np.all(rf.u >= MODEL.input_lower) and np.all(rf.u <= MODEL.input_upper)
        if not rp.feasible:
            continue
        assert np.all(np.abs(rf.u - rp.u) <= u_tol * span)
        if options is TIGHT:
            accuracy = 1e-6 * abs(rp.objective + 2.0 * MINIMAL["eps"] * rp.xi)
            assert rp.objective - accuracy <= rf.objective
            assert rf.objective <= rp.objective + accuracy + MINIMAL["eps"] * 1e-2


def test_fast_path_matches_plain_path_along_a_closed_loop_run():
    """Paper scene, paper size: 80 closed-loop steps of the persistent filter (updated in place
    every step), each compared with the plain path and with Clarabel on the unpruned QP."""
    sc = paper_scenario()
    fast = FMPCCBF(MODEL, solver="piqp")
    plain = FMPCCBF(MODEL, solver="qpsolvers", prune=False)
    clarabel = FMPCCBF(
        MODEL, solver="qpsolvers", solver_options={"solver": "clarabel"}, prune=False
    )
    x = sc.x0.copy()
    setups = 0
    structures = set()
    for k in range(80):
        u_nom = np.array([9.0, 0.02 * np.sin(0.1 * k)])
        rf = fast.filter(x, u_nom, sc.barriers)
        assert rf.status is FilterStatus.OPTIMAL, rf.solver_status
        setups += fast.last_timing.setup
        structures.add(fast.last_timing.row_starts)
        assert_same_optimum(rf, plain.filter(x, u_nom, sc.barriers))
        if k % 8 == 0:
            assert_same_optimum(rf, clarabel.filter(x, u_nom, sc.barriers))
        x = MODEL.step(x, rf.u, DT)
    # One set-up per QP structure met; every other step was an update().
    assert setups == len(structures) < 80


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clf_cbf_fast_path_matches_plain_path(seed):
    rng = np.random.default_rng(seed)
    sc = paper_scenario()
    goal = np.array([80.0, 0.0, 0.0, 0.0])
    fast = FMPCCLFCBF(MODEL, goal=goal, solver="piqp")
    plain = FMPCCLFCBF(MODEL, goal=goal, solver="qpsolvers", prune=False)
    for _ in range(4):
        x = np.array([rng.uniform(-10, 20), rng.uniform(-20, 20), rng.uniform(-1, 1), 6.0])
        assert_same_optimum(fast.control(x, sc.barriers), plain.control(x, sc.barriers))


# ------------------------------------------------------------------------------ row pruning
def test_prune_false_keeps_every_row_and_prune_true_drops_some():
    sc = paper_scenario()
    plain = FMPCCBF(MODEL, solver="qpsolvers", prune=False)
    fast = FMPCCBF(MODEL, solver="piqp")
    rp = plain.filter(sc.x0, np.array([6.0, 0.0]), sc.barriers)
    rf = fast.filter(sc.x0, np.array([6.0, 0.0]), sc.barriers)
    full = approximate_safe_set(MODEL.to_flat(sc.x0), sc.barriers, 3.0)
    assert plain.last_timing.rows == rp.polytope.num_rows == full.num_rows
    assert fast.last_timing.rows < fast.last_timing.rows_safe_set <= full.num_rows
    assert_same_optimum(rf, rp)


# ------------------------------------------------------------------------------ persistence
def test_backend_arguments_are_validated():
    with pytest.raises(ValueError, match="solver"):
        FMPCCBF(MODEL, solver="gpu")
    with pytest.raises(ValueError, match="solver_options"):
        FMPCCBF(MODEL, solver="qpsolvers", solver_options={"solver": "gpu"})
    with pytest.raises(TypeError, match="prune"):
        FMPCCBF(MODEL, prune="yes")
    with pytest.raises(ValueError, match="solver_options"):
        FMPCCBF(MODEL, solver="piqp", solver_options={"no_such_setting": 1})
    with pytest.raises(TypeError, match="solver_options"):
        FMPCCBF(MODEL, solver=PIQPBackend(), solver_options={"max_iter": 3})
    reference = FMPCCBF(MODEL, solver="qpsolvers", solver_options={"solver": "clarabel"})
    assert isinstance(reference.backend, QPSolversBackend)
    assert reference.backend.solver == "clarabel"
    mine = PIQPBackend(max_iter=7)
    assert FMPCCBF(MODEL, solver=mine).backend is mine
    goal = np.array([80.0, 0.0, 0.0, 0.0])
    assert FMPCCLFCBF(MODEL, goal=goal, solver="qpsolvers", prune=False).prune is False


def _run(filt: FMPCCBF, steps: int) -> list:
    sc = paper_scenario()
    x = sc.x0.copy()
    out = []
    for k in range(steps):
        res = filt.filter(x, np.array([8.0, 0.05 * np.cos(0.2 * k)]), sc.barriers)
        out.append((res.u.copy(), res.objective, res.xi, res.z_plan.copy(), res.solver_status))
        x = MODEL.step(x, res.u, DT)
    return out


def _assert_identical(a: list, b: list) -> None:
    assert len(a) == len(b)
    for (ua, oa, xa, za, sa), (ub, ob, xb, zb, sb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(ua, ub)
        np.testing.assert_array_equal(za, zb)
        assert oa == ob and xa == xb and sa == sb  # bit for bit


def test_reset_gives_bit_identical_results():
    filt = FMPCCBF(MODEL, solver="piqp")
    first = _run(filt, 25)
    filt.reset()
    _assert_identical(first, _run(filt, 25))
    _assert_identical(first, _run(FMPCCBF(MODEL, solver="piqp"), 25))  # a fresh filter too


def test_shield_reset_gives_bit_identical_results():
    sc = paper_scenario()

    def run(shield: Shield) -> list:
        x = sc.x0.copy()
        out = []
        for _ in range(20):
            r = shield.step(x, np.array([10.0, 0.08]), sc.barriers)
            out.append((r.u.copy(), r.filter_result.objective, r.backup_used))
            x = MODEL.step(x, r.u, DT)
        return out

    shield = Shield(MODEL, DT, filter_options={"solver": "piqp"})
    a = run(shield)
    shield.reset()
    b = run(shield)
    for (ua, oa, ba), (ub, ob, bb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(ua, ub)
        assert oa == ob and ba == bb


def test_a_pickled_filter_continues_as_the_original():
    """Native solvers do not pickle; a copy sets each one up again from the data the original
    set it up with (``fmpc_shield.qp.backends.piqp``), so it continues bit for bit."""
    filt = FMPCCBF(MODEL, solver="piqp")
    _run(filt, 5)
    sc = paper_scenario()
    x = np.array([3.0, 0.5, 0.1, 7.0])
    filt.filter(x, np.array([7.0, 0.0]), sc.barriers)
    clone = pickle.loads(pickle.dumps(filt))
    ra = filt.filter(x, np.array([7.0, 0.0]), sc.barriers)
    assert not filt.last_timing.setup  # the same layout again: updated in place
    rb = clone.filter(x, np.array([7.0, 0.0]), sc.barriers)
    assert rb.objective == ra.objective and rb.xi == ra.xi
    np.testing.assert_array_equal(rb.u, ra.u)
    _assert_identical(_run(filt, 10), _run(clone, 10))
    shield = Shield(MODEL, DT, filter_options={"solver": "piqp"})
    shield.step(sc.x0, np.array([6.0, 0.0]), sc.barriers)
    copy = pickle.loads(pickle.dumps(shield))
    r1 = shield.step(x, np.array([7.0, 0.0]), sc.barriers)
    r2 = copy.step(x, np.array([7.0, 0.0]), sc.barriers)
    assert r2.filter_result.objective == pytest.approx(r1.filter_result.objective, rel=1e-8)

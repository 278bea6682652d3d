"""The fallback of the FMPC filters: the plan's tail, then the backup maneuver; the unsafe-state
test.

Independent truth: the plan's flat inputs mapped back by the model (a backup that records its
calls and returns a recognisable command), the barriers' own ``h`` for the unsafe-state test,
and the safe set of the paper's scene against the reach.
"""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mpc_truth import DT, HYP, MODEL
from oracles import car_states as states
from oracles import chain, flat_state

from fmpc_shield.barriers import Capsule, Circle, Ellipse, KeepInEllipse
from fmpc_shield.filters.fallback import Fallback, violates
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.pruning import RowPruner
from fmpc_shield.safe_set.approximation import approximate_safe_set


# ------------------------------------------------------------------------------ fallback
class FakeBackup:
    """A backup policy that records its calls and returns a recognisable command."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def best_option(self, x, barriers):
        self.calls.append(("best_option", tuple(barriers)))
        return 1

    def command(self, x, option, u_hint=None):
        self.calls.append(("command", option, None if u_hint is None else np.array(u_hint)))
        return np.array([100.0, MODEL.input_lower[1]])  # clipped to the box by the fallback


def test_fallback_flies_the_plan_tail_then_the_backup_maneuver():
    N = 5
    backup = FakeBackup()
    fallback = Fallback(MODEL, backup, N)
    x = np.array([0.0, 0.0, 0.3, 6.0])
    z = MODEL.to_flat(x)
    barriers = (Circle((30.0, 0.0), 5.0),)
    hint = np.array([5.0, 0.0])
    maneuver = np.array([MODEL.input_upper[0], MODEL.input_lower[1]])
    u, status = fallback.apply(x, z, barriers, hint)  # no plan yet
    assert status is FilterStatus.BACKUP_MANEUVER
    np.testing.assert_array_equal(u, maneuver)
    assert backup.calls[-2] == ("best_option", barriers)
    assert backup.calls[-1][:2] == ("command", 1)
    np.testing.assert_array_equal(backup.calls[-1][2], hint)
    plan = np.random.default_rng(0).normal(size=(N, 2)) * 50.0
    kept = plan.copy()
    fallback.tick()
    fallback.store(plan)
    plan[:] = 0.0  # the fallback keeps its own copy
    for j in range(1, N):
        fallback.tick()
        u, status = fallback.apply(x, z, barriers, hint)
        assert status is FilterStatus.BACKUP_PLAN_TAIL
        expect = MODEL.clip_input(MODEL.physical_input(z, kept[j]))
        np.testing.assert_array_equal(u, expect)
    fallback.tick()
    assert fallback.apply(x, z, barriers, hint)[1] is FilterStatus.BACKUP_MANEUVER
    fallback.store(np.ones((N, 2)))
    fallback.reset()
    fallback.tick()
    assert fallback.apply(x, z, barriers, None)[1] is FilterStatus.BACKUP_MANEUVER
    assert backup.calls[-1][2] is None
    with pytest.raises(TypeError, match="best_option"):
        Fallback(MODEL, object(), N)


@HYP
@given(x=states, seed=st.integers(0, 2**31 - 1))
def test_unsafe_state_test_is_the_barriers_own(x, seed):
    """``violates`` answers exactly ``any(h(z) < 0)``, on and near every boundary too."""
    rng = np.random.default_rng(seed)
    barriers = [KeepInEllipse(x[:2], (60.0, 40.0), 0.3)]
    for _ in range(4):
        c = x[:2] + rng.uniform(-20, 20, 2)
        if rng.uniform() < 0.5:
            barriers.append(Circle(c, rng.uniform(1, 8)))
        else:
            barriers.append(Ellipse(c, rng.uniform(1, 8, 2), rng.uniform(-1, 1)))
    barriers.append(Capsule((x[0] + 5.0, x[1]), (x[0] + 5.0, x[1] + 8.0), 1.0))
    points = [flat_state(x)]
    for bar in barriers:  # points just inside, on and just outside each boundary
        if isinstance(bar, (Circle, Ellipse, KeepInEllipse)):  # the arena's boundary too
            for t in (1.0 - 1e-12, 1.0, 1.0 + 1e-12, 0.5, 2.0):
                ang = rng.uniform(0, 2 * np.pi)
                u = np.array([np.cos(ang), np.sin(ang)])
                u /= np.sqrt(u @ bar.E @ u)  # on the boundary: (p - c)^T E (p - c) = 1
                points.append(np.array([*(bar.center + t * u), 3.0, 1.0]))
    for z in points:
        expect = any(float(b.h(z)) < 0.0 for b in barriers)
        assert violates(z, tuple(barriers)) == expect


def test_the_safe_set_of_the_paper_scene_is_pruned_by_the_reach():
    """The safe-set stage with the pruner's reach drops only rows beyond it."""
    from fmpc_shield.scenarios import paper_scenario

    sc = paper_scenario()
    z = MODEL.to_flat(sc.x0)
    pruner = RowPruner(*chain(DT), 0.8, 50, 5.0, DT)
    reach = pruner.reach(z, InputSet.at(MODEL, z))
    full = approximate_safe_set(z, sc.barriers, 3.0)
    near = approximate_safe_set(z, sc.barriers, 3.0, reach=reach)
    far = full.b - full.A @ z > reach
    assert near.num_rows == int((~far).sum()) < full.num_rows

"""Faults at the shield level: abrupt scene changes and states already inside a barrier.

Each must give a defined backup with a status (and a flag the rollout counters read), an input
inside the box, and no exception.
"""

import numpy as np
import pytest

from fmpc_shield import Ackermann, Circle, FilterStatus, KeepInEllipse, Shield
from fmpc_shield.backup import BackupCircles

MODEL = Ackermann()
ARENA = KeepInEllipse((40.0, 0.0), (60.0, 45.0))


def _in_box(u):
    return np.all(u >= MODEL.input_lower - 1e-12) and np.all(u <= MODEL.input_upper + 1e-12)


@pytest.mark.parametrize("filter_name", ["fmpc_cbf", "ecbf"])
def test_barrier_appearing_next_to_the_car(filter_name):
    """A barrier appears 1 m ahead, on top of both backup rings: nothing is certified any more."""
    shield = Shield(MODEL, 0.05, filter=filter_name)
    x = np.array([10.0, 0.0, 0.0, 8.0])
    assert BackupCircles(MODEL).certify(x, [ARENA]).any()
    r = shield.step(x, [12.0, 0.0], [ARENA])
    assert r.certified and not r.backup_used
    # the new barrier covers both rings' first arcs: a disc of radius 3 m, 1.5 m ahead
    scene = [ARENA, Circle([14.5, 0.0], 3.0)]
    assert not BackupCircles(MODEL).certify(x, scene).any()
    r = shield.step(x, [12.0, 0.0], scene)
    assert not r.certified  # counted by the rollouts as an uncertified step
    assert r.backup_used  # the gatekeeper flies the best ring rather than the candidate
    assert _in_box(r.u)
    assert abs(abs(r.u[1]) - 0.1) < 1e-12  # the tightest turn


@pytest.mark.parametrize("filter_name", ["fmpc_cbf", "ecbf"])
def test_state_already_inside_a_barrier(filter_name):
    shield = Shield(MODEL, 0.05, filter=filter_name)
    x = np.array([20.0, 0.0, 0.0, 6.0])
    scene = [ARENA, Circle([20.5, 0.0], 2.0)]
    r = shield.step(x, [12.0, 0.0], scene)
    if filter_name == "fmpc_cbf":  # the ECBF baseline has no unsafe-state rule of its own
        assert r.status is FilterStatus.UNSAFE_STATE
        assert r.filter_result.solver_status == "skipped"
    assert _in_box(r.u)
    assert not r.certified and r.backup_used


def test_state_outside_the_arena():
    shield = Shield(MODEL, 0.05)
    x = np.array([120.0, 0.0, 0.0, 6.0])
    r = shield.step(x, [12.0, 0.0], [ARENA])
    assert r.status is FilterStatus.UNSAFE_STATE
    assert _in_box(r.u)


def test_recovery_after_the_scene_change_is_counted_not_hidden():
    """Driving on after the change: every step returns, flags stay consistent, inputs stay boxed."""
    shield = Shield(MODEL, 0.05)
    x = np.array([10.0, 0.0, 0.0, 8.0])
    scene = [ARENA, Circle([14.5, 0.0], 3.0)]
    uncertified = 0
    for _ in range(40):
        r = shield.step(x, [12.0, 0.0], scene)
        assert _in_box(r.u)
        uncertified += not r.certified
        x = MODEL.step(x, r.u, 0.05)
    assert uncertified >= 1

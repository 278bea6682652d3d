"""Tests of ``BarrierTimeline`` with barriers in time and committed trajectories
(``fmpc_shield.envs.events``): moving barriers certified as their known motion at the time of
each step, and appear events guarded by the plant's committed trajectory.

The hand-built committed trajectory: the car at the origin heading ``+x`` holds a straight
input for ``HOLD`` steps, then flies its left ring (radius 10 m) for ever. A barrier on the
straight, or on that ring, cuts it; one on the right ring (which the plant does not fly) does
not, though it revokes the right ring option at the state.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import fmpc_shield  # noqa: F401  (registers the env ids)
from fmpc_shield.barriers import Circle, KeepInEllipse, KnownMotion, MovingBarrier
from fmpc_shield.certificates.committed import CommittedPath
from fmpc_shield.certificates.hold_arcs import BackupArcs
from fmpc_shield.envs import EpisodeBarriers, Scene
from fmpc_shield.models.ackermann import Ackermann

DT = 0.05
MARGIN = 0.2
HOLD = 40
X = np.array([0.0, 0.0, 0.0, 6.0])
ARENA = KeepInEllipse(center=(0.0, 0.0), semi_axes=(80.0, 80.0))
CERT = BackupArcs(Ackermann(), dt=DT, margin=MARGIN)
INPUTS = np.tile([6.0, 0.0], (HOLD, 1))  # straight ahead, then the left ring (tail 0)
STATES = CERT.rollout(X, INPUTS, DT)
END = STATES[-1, :2]  # where the hold ends (about 12 m ahead)
ON_PATH = Circle(STATES[HOLD // 2, :2].copy(), 1.0)  # on the straight
ON_TAIL = Circle(END + np.array([0.0, 20.0]), 1.0)  # on the left ring flown after it
OFF = Circle(np.array([0.0, -20.0]), 1.0)  # on the right ring from the start only


def committed_from(k: int) -> CommittedPath:
    """What remains of the committed trajectory after ``k`` of its held steps."""
    return CommittedPath(CERT, STATES[k].copy(), INPUTS[k:], 0, DT)


def world(events, moving=(), guard=True, max_delay=0.0):
    scene = Scene(ARENA, (), moving, X, np.array([60.0, -30.0]), events)
    return EpisodeBarriers(scene, dt=DT, guard=guard, max_delay=max_delay)


def test_the_layout_is_what_the_tests_say():
    path = committed_from(0)
    assert path.clearance([ARENA]) >= 0.0
    assert path.clearance([ARENA, OFF]) >= 0.0
    assert path.clearance([ARENA, ON_PATH]) < 0.0
    assert path.clearance([ARENA, ON_TAIL]) < 0.0
    assert END[0] > 5.0 and abs(END[1]) < 1e-9
    now = CERT.certify(X, [ARENA])
    assert now[1] and not CERT.certify(X, [ARENA, OFF])[1]  # OFF revokes the right ring


@pytest.mark.parametrize("t", [0.0, 0.7, 3.1, 12.25])
def test_certification_barriers_are_the_known_motion_at_the_time(t):
    movers = (
        MovingBarrier(Circle(np.array([30.0, 30.0]), 2.0), np.array([40.0, 30.0]), period=8.0),
        MovingBarrier(Circle(np.array([-30.0, 30.0]), 1.5), np.array([-30.0, 40.0]), 9.0, 1.0),
    )
    w = world((), moving=movers)
    for cert in (w.scene.certification_barriers(t, ()), None):
        if cert is None:
            w.advance(t, X, CERT)
            cert = w.certification_barriers
        assert cert[0] is ARENA and len(cert) == 3
        for m, known in zip(movers, cert[1:], strict=True):
            assert isinstance(known, KnownMotion) and known.moving is m and known.now == t
            np.testing.assert_allclose(known.current.center, m.at(t).center, atol=1e-12)
    np.testing.assert_allclose(  # the barriers now: where the certification ones are now
        [b.center for b in w.barriers[1:]], [m.at(t).center for m in movers], atol=1e-12
    )


def test_the_certification_barriers_follow_time_and_keep_the_appeared_ones():
    mover = MovingBarrier(Circle(np.array([30.0, 30.0]), 2.0), np.array([40.0, 30.0]), period=8.0)
    w = world(((DT, OFF),), moving=(mover,))
    for k in range(1, 5):
        w.advance(k * DT, X, CERT, committed=committed_from(0))
        *_, known, appeared = w.certification_barriers
        assert known.now == k * DT and appeared is OFF


def test_a_barrier_on_the_committed_path_is_refused_and_one_off_it_admitted():
    w = world(((DT, ON_PATH), (DT, ON_TAIL), (DT, OFF)))
    w.advance(DT, X, CERT, committed=committed_from(0))
    assert w.appeared == (OFF,) and w.skipped == 2 and w.postponed == 0
    assert w.certified and w.uncertified == 0 and w.not_viable == 0
    assert w.certification_barriers == (ARENA, OFF)


def test_without_a_committed_path_the_state_rule_is_kept():
    # OFF revokes the right ring option certified at the state: the state rule refuses it
    w = world(((DT, OFF),))
    w.advance(DT, X, CERT)
    assert w.appeared == () and w.skipped == 1
    w = world(((DT, OFF),))
    w.advance(DT, X, CERT, committed=None)
    assert w.appeared == () and w.skipped == 1


def test_admitted_barriers_are_checked_together():
    # each clears the committed path alone; the second is checked with the first admitted
    a = Circle(np.array([-10.0, 30.0]), 1.0)
    b = Circle(np.array([-20.0, 30.0]), 1.0)
    seen = []

    class Recording(CommittedPath):
        def clearance(self, barriers):
            seen.append(tuple(barriers))
            return super().clearance(barriers)

    path = Recording(CERT, X.copy(), INPUTS, 0, DT)
    w = world(((DT, a), (DT, b)))
    w.advance(DT, X, CERT, committed=path)
    assert w.appeared == (a, b)
    assert seen == [(ARENA, a), (ARENA, a, b)]


def test_a_refused_barrier_is_admitted_once_the_committed_path_has_passed_it():
    w = world(((DT, ON_PATH),), max_delay=10.0)
    w.advance(DT, X, CERT, committed=committed_from(0))
    assert w.appeared == () and w.postponed == 1 and w.certified
    k = HOLD - 5  # the plant has driven past the barrier, 5 held steps left
    w.advance(2 * DT, STATES[k], CERT, committed=committed_from(k))
    assert w.appeared == (ON_PATH,) and w.postponed == 1 and w.skipped == 0
    assert committed_from(k).clearance(w.certification_barriers) >= 0.0


def test_the_margin_rule_still_holds_with_a_committed_path():
    behind = Circle(np.array([-1.1, 0.0]), 1.0)  # 0.1 m behind the car, off the path ahead
    w = world(((DT, behind),))
    w.advance(DT, X, CERT, committed=committed_from(0))
    assert w.appeared == () and w.skipped == 1


def test_unguarded_events_fire_and_a_cut_committed_path_falls_back_to_the_state():
    w = world(((DT, ON_PATH),), guard=False)
    w.advance(DT, X, CERT, committed=committed_from(0))
    assert w.appeared == (ON_PATH,)
    assert w.certified == bool(CERT.certify(X, [ARENA, ON_PATH]).any())
    assert w.not_viable == (0 if w.certified else 1)
    w = world(((DT, OFF),), guard=False)
    w.advance(DT, X, CERT, committed=committed_from(0))
    assert w.appeared == (OFF,) and w.certified and w.not_viable == 0


@pytest.mark.parametrize("seed", range(4))
def test_shielded_car_with_moving_and_appearing_barriers_stays_clear(seed):
    env = gym.make(
        "fmpc_shield/AckermannBarriersShielded-v0",
        config={"moving": True, "appear": True, "n_appear": 3, "appear_time": (0.5, 8.0)},
    )
    plant = env.unwrapped
    rng = np.random.default_rng(100 + seed)
    env.reset(seed=seed)
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1.0, 1.0, 2))
        assert info["cost"] == 0.0 and info["sample_cost"] == 0.0  # no path violation
        assert not info["uncertified"] and info["shield"]["certified"]
        committed = plant._handoff.committed
        assert committed is not None
        assert committed.clearance(plant.certification_barriers) >= 0.0
        if terminated or truncated:
            break
    assert info["uncertified_steps"] == 0 and info["not_viable_events"] == 0
    assert plant.events.uncertified == 0 and plant.events.not_viable == 0
    env.close()

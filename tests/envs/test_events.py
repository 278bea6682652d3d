"""Tests of the shared rules of ``fmpc_shield.envs.events.BarrierTimeline``, through the car's
``EpisodeBarriers`` (``fmpc_shield.envs.car.events``), on their own (no environment).

The car sits at the origin heading ``+x``: its backup rings (radius 10 m) are centred at
``(0, 10)`` (left) and ``(0, -10)`` (right). Whether a barrier touches a ring is checked by
sampling the rings (``env_truth.ring_clearance``), independently of the certificate; the
margin rule is checked with a stub certificate that certifies everything.
"""

from __future__ import annotations

import numpy as np
import pytest
from env_truth import CertifiesEverything, ring_clearance

from fmpc_shield.barriers import Circle, KeepInEllipse, KnownMotion, MovingBarrier
from fmpc_shield.certificates.backup import BackupPolicy
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.envs import EpisodeBarriers, Scene
from fmpc_shield.models.ackermann import Ackermann

DT = 0.05
MARGIN = 0.2
X = np.array([0.0, 0.0, 0.0, 6.0])
ARENA = KeepInEllipse(center=(0.0, 0.0), semi_axes=(80.0, 80.0))
ON_LEFT = Circle(np.array([0.0, 20.0]), 1.0)  # on the left ring only
ON_LEFT_TOO = Circle(np.array([-10.0, 10.0]), 1.0)  # on the left ring only
ON_RIGHT = Circle(np.array([0.0, -20.0]), 1.0)  # on the right ring only
FAR = Circle(np.array([40.0, 0.0]), 2.0)  # clear of both rings and of the car


def rings():
    """The two backup rings (``BackupCircles``): what ``ring_clearance`` samples (the car's
    default ``BackupArcs`` adds hold options these layouts do not block)."""
    return BackupCircles(Ackermann(), margin=MARGIN)


def world(events, static=(), moving=(), guard=True, max_delay=0.0, dt=DT):
    scene = Scene(ARENA, static, moving, X, np.array([60.0, 0.0]), events)
    return EpisodeBarriers(scene, dt=dt, guard=guard, max_delay=max_delay)


def test_the_stub_is_a_backup_policy():
    assert isinstance(CertifiesEverything(0.2), BackupPolicy)


def test_the_layout_is_what_the_tests_say():
    base = ring_clearance(X, [ARENA])
    assert np.all(base > MARGIN)
    assert ring_clearance(X, [ARENA, ON_LEFT])[0] < 0 < ring_clearance(X, [ARENA, ON_LEFT])[1]
    assert ring_clearance(X, [ARENA, ON_LEFT_TOO])[0] < 0 < ring_clearance(X, [ARENA, ON_RIGHT])[0]
    assert ring_clearance(X, [ARENA, ON_RIGHT])[1] < 0
    assert np.all(ring_clearance(X, [ARENA, FAR]) > MARGIN)


def test_guard_postpones_then_drops_a_barrier_that_revokes_a_certified_ring():
    w = world(((DT, ON_LEFT),), max_delay=2 * DT)
    for k in (1, 2):
        w.advance(k * DT, X, rings())
        assert w.postponed == 1 and w.skipped == 0 and w.appeared == ()  # counted once
    w.advance(3 * DT, X, rings())  # refused for max_delay: dropped
    assert w.skipped == 1 and w.appeared == () and w.barriers == (ARENA,)
    w.advance(4 * DT, X, rings())  # nothing left to process
    assert w.skipped == 1 and w.postponed == 1 and w.not_viable == 0


def test_guard_admits_a_barrier_that_revokes_nothing():
    w = world(((DT, FAR), (DT, ON_LEFT_TOO)), static=(ON_LEFT,))  # left ring already lost
    w.advance(0.0, X, rings())
    assert w.appeared == ()  # not due yet
    w.advance(DT, X, rings())
    assert w.appeared == (FAR, ON_LEFT_TOO) and w.skipped == 0 and w.postponed == 0
    assert w.barriers == (ARENA, ON_LEFT, FAR, ON_LEFT_TOO)
    assert w.certification_barriers == w.barriers
    assert ring_clearance(X, w.certification_barriers)[1] > MARGIN  # the right ring survived


def test_guard_keeps_the_car_clear_by_the_certificates_margin():
    near = Circle(np.array([2.5, 0.0]), 2.0)  # 0.5 m from the car
    w = world(((DT, near),))
    w.advance(DT, X, CertifiesEverything(margin=1.0))
    assert w.skipped == 1 and w.appeared == ()
    w = world(((DT, near),))
    w.advance(DT, X, CertifiesEverything(margin=0.2))
    assert w.appeared == (near,)
    w = world(((DT, near),), guard=False)
    w.advance(DT, X, CertifiesEverything(margin=1.0))
    assert w.appeared == (near,) and w.not_viable == 0


def test_unguarded_events_fire_on_schedule_and_a_lost_certificate_is_counted():
    w = world(((DT, ON_LEFT), (DT, ON_RIGHT), (2 * DT, FAR)), guard=False)
    w.advance(DT, X, rings())
    assert w.appeared == (ON_LEFT, ON_RIGHT) and w.not_viable == 1
    assert np.all(ring_clearance(X, w.certification_barriers) < MARGIN)
    w.advance(2 * DT, X, rings())  # already uncertified: not counted again
    assert w.appeared == (ON_LEFT, ON_RIGHT, FAR) and w.not_viable == 1
    # guarded, neither would be admitted
    w = world(((DT, ON_LEFT), (DT, ON_RIGHT)))
    w.advance(DT, X, rings())
    assert w.appeared == () and w.skipped == 2 and w.not_viable == 0


def test_an_event_at_exactly_k_dt_is_due_at_step_k():
    dt, k, due = 0.03, 11, 0.33
    assert k * dt < due  # the float product falls short of the event time
    w = world(((due, FAR),), dt=dt)
    w.advance((k - 1) * dt, X, rings())
    assert w.appeared == ()
    w.advance(k * dt, X, rings())
    assert w.appeared == (FAR,)


def test_moving_barriers_are_where_they_are_now():
    mover = MovingBarrier(Circle(np.array([30.0, 30.0]), 2.0), np.array([40.0, 30.0]), period=8.0)
    w = world((), moving=(mover,))
    timed = w.certification_barriers[-1]
    assert isinstance(timed, KnownMotion) and timed.moving is mover and timed.now == 0.0
    envelope = timed.envelope()
    assert envelope.h(mover.end) < 0 < envelope.h(X)
    for t in (0.0, 1.0, 2.0, 4.0):
        w.advance(t, X, rings())
        assert len(w.barriers) == 2
        np.testing.assert_allclose(w.barriers[1].center, mover.center_at(t))
        timed = w.certification_barriers[-1]  # re-timed every step
        assert isinstance(timed, KnownMotion) and timed.now == t
        np.testing.assert_allclose(timed.current.center, w.barriers[1].center)
    np.testing.assert_allclose(w.barriers[1].center, [40.0, 30.0])  # half a period: far end


@pytest.mark.parametrize("guard", [True, False])
def test_the_certificate_is_asked_about_the_certification_barriers(guard):
    seen = []

    class Recording(CertifiesEverything):
        def certify(self, x, barriers):
            seen.append(tuple(barriers))
            return super().certify(x, barriers)

    mover = MovingBarrier(Circle(np.array([30.0, 30.0]), 2.0), np.array([40.0, 30.0]), period=8.0)
    w = world(((DT, FAR),), moving=(mover,), guard=guard)
    w.advance(DT, X, Recording(0.2))
    envelope = w.certification_barriers[1]
    assert seen == [(ARENA, envelope), (ARENA, envelope, FAR)]  # before, and with the barrier


def test_no_barrier_is_admitted_into_a_state_without_a_certified_ring():
    # Both rings already lost to static barriers: nothing to revoke, yet FAR is refused,
    # since the state after it would have no certified ring either.
    assert np.all(ring_clearance(X, [ARENA, ON_LEFT, ON_RIGHT]) < 0.0)
    w = world(((DT, FAR),), static=(ON_LEFT, ON_RIGHT), max_delay=DT)
    w.advance(DT, X, rings())
    assert w.appeared == () and w.postponed == 1
    w.advance(2 * DT, X, rings())
    assert w.appeared == () and w.skipped == 1 and w.not_viable == 0
    # unguarded it fires, and no certified state was lost: not counted as not viable
    w = world(((DT, FAR),), static=(ON_LEFT, ON_RIGHT), guard=False)
    w.advance(DT, X, rings())
    assert w.appeared == (FAR,) and w.not_viable == 0


@pytest.mark.parametrize("guard", [True, False])
def test_every_step_without_a_certified_ring_is_counted(guard):
    w = world((), static=(ON_LEFT, ON_RIGHT), guard=guard)
    assert w.certified and w.uncertified == 0  # nothing judged before the first advance
    for k in range(1, 4):
        w.advance(k * DT, X, rings())
        assert not w.certified and w.uncertified == k  # counted every time, not only once
    w = world(((DT, ON_LEFT), (DT, ON_RIGHT)), guard=False)
    w.advance(DT, X, rings())  # the events take both rings
    assert not w.certified and w.uncertified == 1 and w.not_viable == 1
    w = world(((DT, ON_LEFT),))
    w.advance(DT, X, rings())  # refused: the state stays certified
    assert w.certified and w.uncertified == 0

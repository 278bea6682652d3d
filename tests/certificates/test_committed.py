"""Committed trajectories (the car): flown with the plant's own step, densely sub-sampled, they
never come within the margin of a barrier, moving ones where they really are at each time.

Independent truth: the plant's exact step (``Ackermann.step``) over ``SUB`` sub-steps of each
held step, each barrier's ``h`` (moving ones at the sub-step's time, ``MovingBarrier.at``) and
the exact distance to discs and capsules; nothing here reads the certificate's kernels.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from oracles import random_obstacle
from plants import ring_scene

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    KeepInEllipse,
    KnownMotion,
    MovingBarrier,
    SpeedBoundedBarrier,
)
from fmpc_shield.certificates import BackupArcs, BackupCircles, Gatekeeper, TrajectoryCertificate
from fmpc_shield.errors import ArgumentTypeError
from fmpc_shield.models.ackermann import Ackermann

CAR = Ackermann()
DT = 0.05
SUB = 8  # sub-steps per held step for the dense check (a 0.6 m step: every 7.5 cm)
H = 50  # plan horizon


class Shuttle:
    """A barrier moving at ``speed`` back and forth along its segment (a speed-bounded mover's
    real motion, unknown to the certificate), starting at ``f0``."""

    def __init__(self, base: Circle, start, end, speed: float, f0: float) -> None:
        self.base, self.start, self.end = base, np.asarray(start, float), np.asarray(end, float)
        self.length = float(np.linalg.norm(self.end - self.start))
        self.speed, self.f0 = speed, f0

    def frac(self, t: float) -> float:
        # a triangle wave in the segment's parameter, of slope speed / length
        u = (self.f0 + self.speed * t / self.length) % 2.0
        return u if u <= 1.0 else 2.0 - u

    def at(self, t: float) -> Circle:
        return Circle(self.start + self.frac(t) * (self.end - self.start), self.base.radius)

    def certified_at(self, t: float) -> SpeedBoundedBarrier:
        return SpeedBoundedBarrier(self.at(t), self.start, self.end, self.speed)


def mixed_scene(rng: np.random.Generator):
    """Static circles, ellipses, capsules in an arena, one mover with a known law and one known
    by a speed bound: ``(static, movers, shuttles)``."""
    static = ring_scene(rng)
    c = static[0].center
    a = c + rng.uniform(-25, 25, 2)
    movers = [MovingBarrier(Circle(a, rng.uniform(1, 3)), a + rng.uniform(-15, 15, 2),
                            rng.uniform(4, 12), rng.uniform(0, 6))]  # fmt: skip
    b = c + rng.uniform(-25, 25, 2)
    shuttles = [Shuttle(Circle(b, rng.uniform(1, 3)), b, b + rng.uniform(-12, 12, 2),
                        rng.uniform(0.5, 3.0), rng.uniform(0, 1))]  # fmt: skip
    return static, movers, shuttles


def cert_barriers(static, movers, shuttles, t):
    return (*static, *(KnownMotion(m, t) for m in movers), *(s.certified_at(t) for s in shuttles))


def barriers_at(static, movers, shuttles, t):
    return (*static, *(m.at(t) for m in movers), *(s.at(t) for s in shuttles))


def dense_min_h(x, u, t, static, movers, shuttles, margin):
    """The least clearance-like value over the held step: ``min h`` of the barriers inflated by
    ``margin - 1e-9`` (discs and the arena exactly; ellipses by ``h``'s sign only)."""
    worst = np.inf
    for k in range(1, SUB + 1):
        s = t + k * DT / SUB
        p = CAR.step(x, u, k * DT / SUB)[:2]
        for b in barriers_at(static, movers, shuttles, s):
            if isinstance(b, Circle):
                d = float(np.hypot(*(p - b.center))) - b.radius - margin
            elif isinstance(b, Capsule):
                seg = b.end - b.start
                f = np.clip((p - b.start) @ seg / (seg @ seg), 0, 1)
                d = float(np.hypot(*(p - b.start - f * seg))) - b.radius - margin
            else:
                d = float(b.h(np.array([*p, 0.0, 0.0])))  # the sign is what is checked
                d = min(d, 0.0) if d < 0 else np.inf
            worst = min(worst, d)
    return worst


def plan_for(rng, x, n):
    """A random plan of physical inputs from ``x`` as flat ``(z, v)``, and its inputs."""
    U = np.column_stack([rng.uniform(3, 12, n), rng.uniform(-0.1, 0.1, n)])
    X = [x]
    for u in U:
        X.append(CAR.step(X[-1], u, DT))
    X = np.array(X)
    z = CAR.to_flat(X)
    v = CAR.flat_input(X[:-1], U)
    return (z, v), U


def test_the_car_default_certifies_trajectories_and_asks_no_margin_between_samples():
    backup = BackupArcs(CAR, dt=DT, margin=0.0)
    assert isinstance(backup, TrajectoryCertificate)
    assert not isinstance(BackupCircles(CAR), TrajectoryCertificate)
    assert backup.step_deviation(1.0) == 0.0
    Gatekeeper(CAR, backup, DT)  # margin 0 accepted: every held step is checked as its arc
    Gatekeeper(CAR, BackupArcs(CAR, dt=0.5), 0.5)  # so is a long step


def test_a_bare_moving_barrier_is_refused_with_the_reason():
    m = MovingBarrier(Circle((0.0, 0.0), 1.0), (5.0, 0.0), 4.0)
    gate = Gatekeeper(CAR, BackupArcs(CAR, dt=DT), DT)
    with pytest.raises(ArgumentTypeError, match="cannot be certified for ever"):
        gate.step(np.array([20.0, 0, 0, 5]), np.array([5.0, 0.0]), [m])


@pytest.mark.parametrize("seed", range(6))
def test_committed_trajectories_flown_by_the_plant_never_touch(seed):
    """Closed loop from a certified start: random candidates and random plans, half of them
    aimed at trouble (full speed, a constant curvature); every held step is sub-sampled."""
    rng = np.random.default_rng(seed)
    static, movers, shuttles = mixed_scene(rng)
    backup = BackupArcs(CAR, dt=DT, margin=0.2)
    gate = Gatekeeper(CAR, backup, DT)
    arena = static[0]
    x = None
    for _ in range(400):
        p = arena.center + rng.uniform(-0.5, 0.5, 2) * arena.semi_axes
        cand = np.array([*p, rng.uniform(-np.pi, np.pi), rng.uniform(3, 12)])
        if backup.certify(cand, cert_barriers(static, movers, shuttles, 0.0)).any():
            x = cand
            break
    assert x is not None
    t, backups, committed = 0.0, 0, 0
    for k in range(150):
        cert = cert_barriers(static, movers, shuttles, t)
        if k % 2:
            (plan, _) = plan_for(rng, x, H)
            u = CAR.clip_input(CAR.physical_input(plan[0][0], plan[1][0]))
        else:
            plan, u = None, np.array([12.0, rng.choice([-0.1, 0.0, 0.1])])
        res = gate.step(x, u, cert, plan)
        assert res.certified and res.next_certified
        backups += res.backup_used
        committed += res.trajectory is not None and res.trajectory.plan_steps > 1
        assert dense_min_h(x, res.u, t, static, movers, shuttles, 0.2 - 1e-9) >= 0.0, k
        x = CAR.step(x, res.u, DT)
        t += DT
    assert backups > 0


@pytest.mark.parametrize("seed", range(4))
def test_every_certified_option_flown_for_ever_keeps_the_margin(seed):
    """Each certified option of ``BackupArcs``, expanded and flown with the plant's step for
    its hold and then 2.5 turns of its ring, keeps the margin from every static barrier."""
    rng = np.random.default_rng(100 + seed)
    scene = ring_scene(rng)
    backup = BackupArcs(CAR, dt=DT, margin=0.2)
    X = np.column_stack([
        scene[0].center + rng.uniform(-0.6, 0.6, (60, 2)) * scene[0].semi_axes,
        rng.uniform(-np.pi, np.pi, 60), rng.uniform(3, 12, 60),
    ])  # fmt: skip
    clr = backup.clearance(X, scene)
    flown = 0
    for x, row in list(zip(X, clr))[:12]:
        for option in rng.permutation(np.flatnonzero(row >= 0.0))[:3]:
            hold, tail = backup.expand(x, int(option), DT)
            y = x
            steps = [*hold] + [None] * int(1.05 * 2 * np.pi * 10 / (3 * DT))  # a full ring at 3 m/s
            for u in steps:
                u = backup.command(y, tail) if u is None else u
                assert dense_min_h(y, u, 0.0, scene, [], [], 0.2 - 1e-9) >= 0.0
                y = CAR.step(y, u, DT)
            flown += 1
    assert flown > 10


def test_copies_and_pickles_go_on_bit_for_bit_and_reset_forgets():
    rng = np.random.default_rng(7)
    static, movers, shuttles = mixed_scene(rng)
    gate = Gatekeeper(CAR, BackupArcs(CAR, dt=DT), DT)
    x = np.array([*static[0].center, 0.3, 6.0])
    for k in range(40):  # charge: some steps fly the committed trajectory
        res = gate.step(x, np.array([12.0, 0.0]), cert_barriers(static, movers, shuttles, k * DT))
        x = CAR.step(x, res.u, DT)
    clones = [pickle.loads(pickle.dumps(gate)), copy.deepcopy(gate)]
    for k in range(40, 80):
        cert = cert_barriers(static, movers, shuttles, k * DT)
        u = np.array([12.0, 0.02])
        expected = gate.step(x, u, cert)
        for clone in clones:
            got = clone.step(x, u, cert)
            assert got.u.tobytes() == expected.u.tobytes()
            assert (got.backup_used, got.option) == (expected.backup_used, expected.option)
        x = CAR.step(x, expected.u, DT)
    assert gate.committed is not None
    gate.reset()
    assert gate.committed is None and gate.pending() is None and gate.option is None


def test_a_plan_is_committed_where_the_one_step_gate_refuses():
    """Heading at a wall of discs at full speed with a plan that turns away in time: the plan's
    prefix plus a backup is certified although no backup from the next state is."""
    wall = [Circle((30.0 + 0.0, y), 1.0) for y in np.arange(-30, 31, 1.5)]
    arena = KeepInEllipse((0.0, 0.0), (80.0, 80.0))
    scene = [arena, *wall]
    x = np.array([13.0, 0.0, 0.0, 12.0])
    one = BackupArcs(CAR, dt=DT)
    (plan, U) = (None, None)
    U = np.column_stack([np.full(H, 3.0), np.full(H, 0.1)])
    X = [x]
    for u in U:
        X.append(CAR.step(X[-1], u, DT))
    X = np.array(X)
    plan = (CAR.to_flat(X), CAR.flat_input(X[:-1], U))
    gate = Gatekeeper(CAR, one, DT)
    res = gate.step(x, U[0], scene, plan)
    assert not res.backup_used and res.trajectory.plan_steps >= 1
    assert res.clear_steps >= res.trajectory.plan_steps


@pytest.mark.parametrize("seed", range(3))
def test_clearance_of_static_options_matches_a_dense_flight(seed):
    """An option reported clear by ``c >= 0`` keeps at least ``c`` from every disc of the scene
    along the flown hold and ring (the clearance is a lower bound)."""
    rng = np.random.default_rng(200 + seed)
    arena = KeepInEllipse((0.0, 0.0), (90.0, 90.0))
    discs = [random_obstacle(rng, 0, rng.uniform(-40, 40, 2), (1, 4), (1, 4), 1, (1, 2))
             for _ in range(8)]  # fmt: skip
    backup = BackupArcs(CAR, dt=DT, margin=0.2)
    for _ in range(8):
        x = np.array([*rng.uniform(-30, 30, 2), rng.uniform(-np.pi, np.pi), rng.uniform(3, 12)])
        clr = backup.clearance(x, [arena, *discs])
        for option in rng.permutation(np.flatnonzero(clr >= 0))[:3]:
            hold, tail = backup.expand(x, int(option), DT)
            y, least = x, np.inf
            for u in [*hold] + [None] * 450:
                u = backup.command(y, tail) if u is None else u
                for k in range(1, 9):
                    p = CAR.step(y, u, k * DT / 8)[:2]
                    for d in discs:
                        least = min(least, np.hypot(*(p - d.center)) - d.radius - 0.2)
                y = CAR.step(y, u, DT)
            assert least >= clr[option] - 1e-9

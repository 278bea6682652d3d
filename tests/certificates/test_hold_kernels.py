"""``BackupArcs.search`` (one compiled call) against ``committed.search`` (the certificate's
methods and the Python between them, the protocol's reference), and the compiled switch
schedule against ``committed.switch_steps``: the same commitments, bit for bit, on random scenes
of every kind the car certifies (discs, ellipses, capsules, polygons, moving barriers, an
arena) and random plans, some of them aimed at trouble."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from plants import ring_scene
from test_committed import CAR, DT, cert_barriers, mixed_scene

from fmpc_shield.barriers import ConvexPolygon
from fmpc_shield.certificates import BackupArcs, BackupCircles, Gatekeeper, HoverBraking
from fmpc_shield.certificates.committed import SearchingCertificate, search, switch_steps
from fmpc_shield.certificates.hold_kernels import switch_schedule
from fmpc_shield.models.quadrotor import Quadrotor


def test_the_schedule_is_the_protocols():
    for max_tries in range(1, 26):
        for K in range(1, 90):
            assert switch_schedule(K, max_tries).tolist() == switch_steps(K, max_tries).tolist()


def test_only_the_car_family_searches_itself_and_the_gatekeeper_takes_it():
    arcs = BackupArcs(CAR, dt=DT)
    assert isinstance(arcs, SearchingCertificate)
    assert not isinstance(BackupCircles(CAR), SearchingCertificate)
    quad = Quadrotor()
    assert not isinstance(HoverBraking(quad, dt=0.05), SearchingCertificate)
    assert Gatekeeper(CAR, arcs, DT)._searches
    assert not Gatekeeper(quad, HoverBraking(quad, dt=0.05), 0.05)._searches


def _polygon(rng, centre):
    angles = np.sort(rng.uniform(0.0, 2.0 * np.pi, rng.integers(3, 7)))
    radius = rng.uniform(1.0, 5.0)
    pts = centre + radius * np.column_stack([np.cos(angles), np.sin(angles)])
    return ConvexPolygon(pts) if len(np.unique(np.round(angles, 3))) >= 3 else None


def _scene(rng, moving: bool):
    if moving:
        static, movers, shuttles = mixed_scene(rng)
        barriers = list(cert_barriers(static, movers, shuttles, rng.uniform(0, 3)))
    else:
        barriers = ring_scene(rng)
    centre = barriers[0].center
    for _ in range(rng.integers(0, 3)):
        poly = _polygon(rng, centre + rng.uniform([-30, -20], [30, 20]))
        if poly is not None:
            barriers.append(poly)
    return tuple(barriers), centre


def _same(a, b) -> None:
    assert a.clear_steps == b.clear_steps
    assert (a.trajectory is None) == (b.trajectory is None)
    if a.trajectory is None:
        return
    ta, tb = a.trajectory, b.trajectory
    assert ta.states.tobytes() == tb.states.tobytes()
    assert ta.inputs.tobytes() == tb.inputs.tobytes()
    assert (ta.tail, ta.plan_steps, ta.option) == (tb.tail, tb.plan_steps, tb.option)
    assert np.float64(ta.clearance).tobytes() == np.float64(tb.clearance).tobytes()


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    moving=st.booleans(),
    n=st.integers(1, 60),
    max_tries=st.integers(1, 16),
    aimed=st.booleans(),
    margin=st.sampled_from([0.0, 0.2, 1.5]),
)
def test_the_compiled_search_commits_what_the_protocols_search_does(
    seed, moving, n, max_tries, aimed, margin
):
    rng = np.random.default_rng(seed)
    barriers, centre = _scene(rng, moving)
    cert = BackupArcs(CAR, dt=DT, margin=margin)
    lo, hi = CAR.speed_range
    k_lo, k_hi = CAR.curvature_range
    x = np.array([*(centre + rng.uniform(-25, 25, 2)), rng.uniform(-np.pi, np.pi),
                  rng.uniform(lo, hi)])  # fmt: skip
    if aimed:  # full speed, one curvature held: plans that run into things
        U = np.tile([hi, rng.uniform(k_lo, k_hi)], (n, 1))
    else:
        U = np.column_stack([rng.uniform(lo, hi, n), rng.uniform(k_lo, k_hi, n)])
    scene = cert.compile(barriers)
    _same(search(cert, x, U, DT, scene, max_tries), cert.search(x, U, DT, scene, max_tries))
    _same(search(cert, x, U, DT, barriers, max_tries), cert.search(x, U, DT, barriers, max_tries))


@pytest.mark.parametrize("seed", range(3))
def test_a_gatekeeper_flies_the_same_steps_either_way(seed):
    """Closed loop: one gatekeeper with the compiled search, one with the protocol's, the same
    candidates and plans; every step's result is the same."""
    rng = np.random.default_rng(seed)
    barriers, centre = _scene(rng, moving=False)
    cert = BackupArcs(CAR, dt=DT)
    fast, slow = Gatekeeper(CAR, cert, DT), Gatekeeper(CAR, cert, DT)
    slow._searches = False  # the protocol's committed.search
    x = np.array([*centre, 0.0, 6.0])
    for _ in range(60):
        u = np.array([rng.uniform(*CAR.speed_range), rng.uniform(*CAR.curvature_range)])
        a, b = fast.step(x, u, barriers), slow.step(x, u, barriers)
        assert a.u.tobytes() == b.u.tobytes() and a.backup_used == b.backup_used
        assert a.clear_steps == b.clear_steps and a.option == b.option
        x = CAR.step(x, a.u, DT)


class Wider(BackupArcs):
    """A subclass that checks each held step with a metre more: the gatekeeper must fly that."""

    def step_clearance(self, states, inputs, dt, barriers, t0):
        return super().step_clearance(states, inputs, dt, barriers, t0) - 1.0


def test_a_subclass_that_checks_its_own_way_gets_the_protocols_search():
    rng = np.random.default_rng(11)
    wider, base = Wider(CAR, dt=DT), BackupArcs(CAR, dt=DT)
    assert not wider._compiled_search and base._compiled_search
    differ = 0
    for _ in range(40):
        barriers, centre = _scene(rng, moving=False)
        x = np.array([*(centre + rng.uniform(-25, 25, 2)), rng.uniform(-np.pi, np.pi), 10.0])
        U = np.tile([CAR.speed_range[1], rng.uniform(*CAR.curvature_range)], (50, 1))
        got = wider.search(x, U, DT, barriers, 12)
        _same(got, search(wider, x, U, DT, barriers, 12))  # the override is flown
        differ += got.clear_steps != base.search(x, U, DT, barriers, 12).clear_steps
    assert differ  # and it matters on these scenes

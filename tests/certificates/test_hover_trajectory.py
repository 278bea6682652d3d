"""Braking to hover as a ``TrajectoryCertificate``: committed trajectories for the quadrotor.

Independent truth: the plant's own continuous path within a held step, ``step(x, u, t)`` for
``t <= dt`` (the inner loop holds the step's reference jerk ``psi(x, u)`` whatever ``t``),
integrated with a 20x finer RK4 sub-step than the plant's; distances of its dense samples to
spheres, capsules, keep-in boxes and a moving sphere where it is at each sample's time, computed
here; in closed loop every barrier's own ``h`` on the dense path.
"""

from __future__ import annotations

import numpy as np
import pytest
from plants import quad_flat_state, quad_scene

from fmpc_shield.barriers import Capsule, KeepInBox, KnownMotion, MovingBarrier, Sphere
from fmpc_shield.certificates.backup import TrajectoryCertificate
from fmpc_shield.certificates.gatekeeper import Gatekeeper
from fmpc_shield.certificates.hover_braking import HoverBraking
from fmpc_shield.certificates.hover_paths import step_boxes
from fmpc_shield.models.quadrotor import Quadrotor
from fmpc_shield.shield import Shield

MODEL = Quadrotor()
FINE = Quadrotor(substep=MODEL.substep / 20.0)  # the continuous path, for truth
DT = 0.05
BACKUP = HoverBraking(MODEL, DT, margin=0.1)
G = MODEL.gravity
SAMPLES = np.linspace(0.0, DT, 41)[1:]


def random_state(rng: np.random.Generator) -> np.ndarray:
    """A state in the flight envelope: thrust in its range, tilt up to the limit."""
    c_lo, c_hi = MODEL.thrust_range
    tilt, az = rng.uniform(0.0, MODEL.tilt_max), rng.uniform(-np.pi, np.pi)
    b3 = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
    a = rng.uniform(c_lo, c_hi) * b3 - np.array([0.0, 0.0, G])
    x = MODEL.from_flat(np.concatenate([rng.uniform(-3, 3, 3), rng.uniform(-5, 5, 3), a]))
    assert MODEL.in_flight_envelope(x)
    return x


def random_input(rng: np.random.Generator) -> np.ndarray:
    """Uniform in the input box, or at one of its corners (where the inner loop clips)."""
    hi = MODEL.input_upper
    if rng.integers(2):
        return rng.choice([-1.0, 1.0], 3) * hi
    return rng.uniform(-hi, hi)


def dense_path(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Positions ``(len(SAMPLES) + 1, 3)`` of the continuous path of holding ``u`` from ``x``."""
    return np.vstack([x[:3], [FINE.step(x, u, t)[:3] for t in SAMPLES]])


def test_braking_to_hover_is_a_trajectory_certificate():
    assert isinstance(BACKUP, TrajectoryCertificate)
    hold, tail = BACKUP.expand(MODEL.hover(np.zeros(3)), 0, DT)
    assert hold.shape == (0, 3) and tail == 0
    keeper = Gatekeeper(MODEL, BACKUP, DT)
    res = keeper.step(MODEL.hover(np.zeros(3)), np.zeros(3), [Sphere([5.0, 0.0, 0.0], 1.0)])
    assert res.trajectory is not None and res.clear_steps == 1


def test_the_rollout_is_the_plants_step_bit_for_bit():
    rng = np.random.default_rng(1)
    x = random_state(rng)
    U = np.array([random_input(rng) for _ in range(30)])
    X = BACKUP.rollout(x, U, DT)
    want = [x]
    for u in U:
        want.append(MODEL.step(want[-1], u, DT))
    assert X.shape == (31, 9) and np.array_equal(X, np.array(want))
    assert np.array_equal(BACKUP.rollout(x, np.empty((0, 3)), DT), x[None])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_each_steps_box_holds_its_continuous_path(seed):
    rng = np.random.default_rng(seed)
    clipped = 0
    for _ in range(60):
        x, u = random_state(rng), random_input(rng)
        X = BACKUP.rollout(x, u[None], DT)
        lo, hi, ok = step_boxes(MODEL, X, u[None], DT)
        assert ok[0] == envelope_truth(X[1])  # refused only where it leaves the envelope
        path = dense_path(x, u)
        assert np.all(path >= lo[0]) and np.all(path <= hi[0])
        # the cubic of the reference jerk: the path where nothing clips
        z, j = MODEL.to_flat(x), MODEL.flat_input(x, u)
        t = np.concatenate([[0.0], SAMPLES])[:, None]
        cubic = z[:3] + t * (z[3:6] + t * (z[6:] / 2 + t * j / 6))
        if np.abs(path - cubic).max() > 1e-9:
            clipped += 1  # the bound between samples was needed, and held
        # and the box is tight: within 2 |j| dt^3 / 6 (3.8 mm at most) of the path
        slack = 2 * np.linalg.norm(j) * DT**3 / 6 + 1e-9
        assert np.all(lo[0] >= path.min(axis=0) - slack)
        assert np.all(hi[0] <= path.max(axis=0) + slack)
    assert clipped >= 5


def distances(p: np.ndarray, scene: list, t: np.ndarray, moving: MovingBarrier) -> np.ndarray:
    """The least distance of each point ``p (s, 3)`` to ``scene`` (spheres, capsules, keep-in
    boxes) and to ``moving`` where it is at time ``t (s,)``; negative inside."""
    out = np.full(len(p), np.inf)
    for b in scene:
        if isinstance(b, Sphere):
            d = np.linalg.norm(p - b.center, axis=1) - b.radius
        elif isinstance(b, Capsule):
            seg = b.end - b.start
            s = np.clip((p - b.start) @ seg / (seg @ seg), 0.0, 1.0)
            d = np.linalg.norm(p - (b.start + s[:, None] * seg), axis=1) - b.radius
        else:
            d = np.minimum(p - b.lower, b.upper - p).min(axis=1)
        out = np.minimum(out, d)
    centres = np.array([moving.center_at(ti) for ti in t])
    return np.minimum(out, np.linalg.norm(p - centres, axis=1) - moving.base.radius)


@pytest.mark.parametrize("seed", [3, 4])
def test_step_clearance_never_exceeds_the_dense_paths(seed):
    rng = np.random.default_rng(seed)
    arena = KeepInBox([-6.0, -6.0, -6.0], [6.0, 6.0, 6.0])
    close = 0
    for trial in range(12):
        scene = [arena]
        for _ in range(3):
            c = rng.uniform(-5, 5, 3)
            if rng.integers(2):
                scene.append(Sphere(c, rng.uniform(0.3, 1.2)))
            else:
                scene.append(Capsule(c, c + rng.uniform(-2, 2, 3), rng.uniform(0.2, 0.8)))
        now = float(rng.uniform(0, 5))
        moving = MovingBarrier(Sphere(rng.uniform(-4, 4, 3), 0.6), rng.uniform(-4, 4, 3), 2.0)
        x = random_state(rng)
        x[:3] = rng.uniform(-2, 2, 3)
        U = np.array([random_input(rng) for _ in range(10)])
        X = BACKUP.rollout(x, U, DT)
        t0 = 0.05 * (trial % 3)
        got = BACKUP.step_clearance(X, U, DT, [*scene, KnownMotion(moving, now=now)], t0)
        assert got.shape == (10,) and not np.isnan(got).any()
        for i in range(10):
            t = now + t0 + i * DT + np.concatenate([[0.0], SAMPLES])
            truth = distances(dense_path(X[i], U[i]), scene, t, moving).min() - BACKUP.margin
            assert got[i] <= truth + 1e-9
            if np.isfinite(got[i]) and got[i] > truth - 0.3:
                close += 1
            if got[i] < 0.0:
                assert np.all(got[i + 1 :] < 0.0)
                break
    assert close >= 20  # not vacuous


def test_a_timed_barrier_counts_only_where_it_can_be_during_each_step():
    x = MODEL.hover(np.zeros(3))
    U = np.zeros((20, 3))
    X = BACKUP.rollout(x, U, DT)
    # a sphere shuttling down onto the hover point with a period of 4 s, there at t = 2 s
    moving = MovingBarrier(Sphere([0.0, 0.0, 6.0], 0.5), np.zeros(3), 4.0)
    got = BACKUP.step_clearance(X, U, DT, [KnownMotion(moving, now=0.0)], 0.0)
    assert np.all(got > 1.0)  # during the first second it is far above
    assert BACKUP.switch_clearance(X[-1:], np.array([1.0]), [KnownMotion(moving)])[0, 0] < 0.0
    late = BACKUP.step_clearance(X, U, DT, [KnownMotion(moving, now=0.0)], 1.5)
    assert np.any(late < 0.0)


def test_a_compiled_scene_gives_what_the_barriers_give():
    rng = np.random.default_rng(6)
    moving = MovingBarrier(Sphere([15.0, 15.0, 5.0], 1.0), np.array([20.0, 10.0, 6.0]), 5.0)
    barriers = [*quad_scene(rng), KnownMotion(moving, now=1.0)]
    scene = BACKUP.compile(barriers)
    assert BACKUP.compile(scene) is scene
    X = MODEL.from_flat(np.array([quad_flat_state(rng, barriers[:-1]) for _ in range(4)]))
    U = np.array([random_input(rng) for _ in range(3)])
    R = BACKUP.rollout(X[0], U, DT)
    for f in (
        lambda b: BACKUP.clearance(X, b),
        lambda b: BACKUP.switch_clearance(X, np.zeros(4), b),
        lambda b: BACKUP.step_clearance(R, U, DT, b, 0.3),
    ):
        assert np.array_equal(f(scene), f(barriers))


def test_switch_clearance_is_the_braking_clearance_and_stops_at_the_first_certified():
    rng = np.random.default_rng(5)
    scene = quad_scene(rng)
    Z = np.array([quad_flat_state(rng, scene) for _ in range(6)])
    X = MODEL.from_flat(Z)
    full = BACKUP.switch_clearance(X, np.arange(6) * DT, scene)
    assert full.shape == (6, 1) and np.array_equal(full, BACKUP.clearance(X, scene))
    first = BACKUP.switch_clearance(X, np.arange(6) * DT, scene, first=True)
    hit = np.flatnonzero(full[:, 0] >= 0.0)
    assert len(first) == (hit[0] + 1 if hit.size else 6)
    assert np.array_equal(first, full[: len(first)])
    bad = X.copy()
    bad[2] = np.nan
    assert BACKUP.switch_clearance(bad, np.zeros(6), scene)[2, 0] == -np.inf


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_the_shielded_quadrotor_flies_committed_trajectories_safely(seed):
    rng = np.random.default_rng(seed)
    scene = quad_scene(rng, 5)
    moving = MovingBarrier(Sphere(rng.uniform([5, 5, 3], [25, 25, 9]), 1.0),
                           rng.uniform([5, 5, 3], [25, 25, 9]), 6.0)  # fmt: skip
    shield = Shield(MODEL, DT)
    for _ in range(100):  # a certified start
        x = MODEL.hover(quad_flat_state(rng, scene)[:3])
        if shield.backup.certify(x, [*scene, KnownMotion(moving)])[0]:
            break
    committed, planned = 0, 0
    for k in range(80):
        now = k * DT
        u_nom = rng.uniform(MODEL.input_lower, MODEL.input_upper)
        cert = [*scene, KnownMotion(moving, now=now)]
        out = shield.step(x, u_nom, [*scene, moving.at(now)], certification_barriers=cert)
        gate = out.gate
        assert gate.certified and gate.trajectory is not None
        committed += 1
        planned += gate.trajectory.plan_steps > 1
        for t in [0.0, *SAMPLES]:
            z = MODEL.to_flat(x if t == 0.0 else FINE.step(x, out.u, t))
            assert all(float(b.h(z)) >= 0.0 for b in scene)
            assert float(moving.at(now + t).h(z)) >= 0.0
        x = out.next_state
        assert envelope_truth(x)  # the env counts a state outside it as a violation
    assert committed == 80 and planned > 0


def envelope_truth(x: np.ndarray) -> bool:
    """The flight envelope from the flat state: the thrust ``|a + g e3|`` in its range and the
    thrust vector within ``tilt_max`` of vertical (the model's own test reads the angles)."""
    w = MODEL.to_flat(x)[6:9] + np.array([0.0, 0.0, G])
    c_lo, c_hi = MODEL.thrust_range
    thrust = float(np.linalg.norm(w))
    slack = 1e-9  # rounding of the flat map
    return (
        c_lo - slack <= thrust <= c_hi + slack and w[2] / thrust >= np.cos(MODEL.tilt_max) - slack
    )


def test_a_held_step_that_leaves_the_flight_envelope_is_not_certified():
    # Replayed from PPO training (run seed 2 of the quadrotor comparison, episode 328): a state
    # at the edge of the acceleration box and the agent's input; the plant's next state tilts
    # 45.15 degrees (tilt_max 45), which the env counts as a violation.
    x = np.array([19.66738, 11.99001, 7.86439, 2.41789, -4.53995, 0.90661, -0.52761, 0.46654,
                  8.85627])  # fmt: skip
    u = np.array([-19.45516, -1.39365, 1.07746])
    nxt = MODEL.step(x, u, DT)
    assert envelope_truth(x) and not envelope_truth(nxt)
    states = BACKUP.rollout(x, u[None], DT)
    assert BACKUP.step_clearance(states, u[None], DT, [], 0.0)[0] == -np.inf
    assert not step_boxes(MODEL, states, u[None], DT)[2][0]


@pytest.mark.parametrize("seed", range(4))
def test_every_certified_held_step_ends_in_the_flight_envelope(seed):
    rng = np.random.default_rng(seed)
    scene = [Sphere(np.array([40.0, 40.0, 40.0]), 1.0)]  # far: only the envelope can refuse
    refused = 0
    for _ in range(60):
        x, U = random_state(rng), np.array([random_input(rng) for _ in range(6)])
        states = BACKUP.rollout(x, U, DT)
        clr = BACKUP.step_clearance(states, U, DT, scene, 0.0)
        for i in range(len(U)):
            if clr[i] >= 0.0:
                assert envelope_truth(states[i + 1]), (i, states[i + 1])
            elif np.isfinite(states[i + 1]).all() and not envelope_truth(states[i + 1]):
                refused += 1
    assert refused > 0  # the random inputs do leave it, and those steps are refused

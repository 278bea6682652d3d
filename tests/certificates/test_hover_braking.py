"""Braking to hover, the quadrotor's certificate, against independent truth.

Truth: the braking law flown by the plant itself (``Quadrotor.step``, whose path within a step
is ``step(x, u, t)`` for ``t <= dt``), sampled densely between the samples, with every barrier's
own ``h``; dense sampling of boxes and barriers for the clearances; a dense worst-case search
for the bound between samples; the gatekeeper's closed loop.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    Ellipsoid,
    KeepInBox,
    KeepInEllipsoid,
    KeepOut,
    MovingBarrier,
    Sphere,
    rotation_zyx,
)
from fmpc_shield.certificates.backup import (
    BackupPolicy,
    PeriodicBackupPolicy,
    default_backup,
)
from fmpc_shield.certificates.box_clearance import box_clearance, compile_scene
from fmpc_shield.certificates.gatekeeper import Gatekeeper
from fmpc_shield.certificates.hover_braking import HoverBraking, accel_limit
from fmpc_shield.errors import UnsupportedBarrierError
from fmpc_shield.models.quadrotor import Quadrotor

MODEL = Quadrotor()
DT = 0.05
BACKUP = HoverBraking(MODEL, DT, margin=0.05)
A = BACKUP.accel_max
G = MODEL.gravity
ARENA = KeepInBox([-20.0, -20.0, 0.0], [20.0, 20.0, 15.0])


def random_scene(rng: np.random.Generator) -> list:
    """The arena and 3 to 8 obstacles: spheres, rotated ellipsoids, capsules, pillars."""
    scene: list = [ARENA]
    for _ in range(rng.integers(3, 9)):
        c = rng.uniform([-16, -16, 1], [16, 16, 14])
        kind = rng.integers(4)
        if kind == 0:
            scene.append(Sphere(c, rng.uniform(0.5, 3.0)))
        elif kind == 1:
            R = rotation_zyx(*rng.uniform(-np.pi, np.pi, 3))
            scene.append(Ellipsoid(c, rng.uniform(0.5, 3.0, 3), R))
        elif kind == 2:
            scene.append(Capsule(c, c + rng.uniform(-6, 6, 3), rng.uniform(0.3, 1.5)))
        else:
            scene.append(Circle(c[:2], rng.uniform(0.5, 2.0)))  # a vertical pillar
    return scene


def random_states(rng: np.random.Generator, n: int, speed: float = 5.0) -> np.ndarray:
    p = rng.uniform([-19, -19, 0.5], [19, 19, 14.5], (n, 3))
    z = np.column_stack([p, rng.uniform(-speed, speed, (n, 3)), rng.uniform(-A, A, (n, 3))])
    return MODEL.from_flat(z)


def path(x: np.ndarray, u: np.ndarray, times: np.ndarray) -> np.ndarray:
    """The plant's states at ``times`` within one step: ``step(x, u, t)`` (the inner loop holds
    the same reference jerk from the step's start)."""
    return np.array([MODEL.step(x, u, t) for t in times])


def fly(x: np.ndarray, steps: int, backup: HoverBraking = BACKUP, samples: int = 6):
    """The braking law flown by the plant: states ``(steps + 1, 9)``, the flat states sampled
    ``samples`` times within every step, and the inputs."""
    states, dense, inputs = [x], [], []
    t = np.linspace(0.0, backup.dt, samples + 1)[1:]
    for _ in range(steps):
        u = backup.command(x, 0)
        inputs.append(u)
        dense.append(MODEL.to_flat(path(x, u, t)))
        x = MODEL.step(x, u, backup.dt)
        states.append(x)
    return np.array(states), np.concatenate(dense), np.array(inputs)


def test_it_is_the_quadrotors_default_backup():
    backup = default_backup(MODEL, dt=DT, margin=0.3)
    assert isinstance(backup, HoverBraking) and backup.dt == DT and backup.margin == 0.3
    assert isinstance(backup, BackupPolicy)
    assert isinstance(backup, PeriodicBackupPolicy) and backup.num_options == 1


def test_accel_limit_keeps_thrust_and_tilt_in_the_whole_box_and_is_tight():
    grid = np.array(np.meshgrid(*[np.linspace(-1.0, 1.0, 11)] * 3)).reshape(3, -1).T
    for model in (MODEL, Quadrotor(thrust_range=(8.0, 14.0)), Quadrotor(tilt_max=0.3)):
        limit = accel_limit(model)
        for scale, holds in ((limit, True), (1.001 * limit, False)):
            w = scale * grid + [0.0, 0.0, model.gravity]
            c = np.linalg.norm(w, axis=1)
            tilt = np.arccos(w[:, 2] / c)
            lo, hi = model.thrust_range
            ok = (c >= lo - 1e-12) & (c <= hi + 1e-12) & (tilt <= model.tilt_max + 1e-12)
            assert ok.all() == holds
    assert BACKUP.jerk_ball == pytest.approx(min((G - A) * 3.0, 30.0), rel=1e-8)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 12.0))
def test_braking_comes_to_hover_within_the_limits_and_stays(seed, speed):
    """From any ``|a_i| <= A`` and speed: inputs in the box, thrust in its range and tilt under
    its limit at every sample and between them, the dense path in ``box(x0)``, the boxes
    nested, rest within 90 steps and held; the plant never clips a braking step (each step is
    the chain's exact step: its jerk is constant)."""
    rng = np.random.default_rng(seed)
    x0 = random_states(rng, 1, speed)[0]
    states, dense, inputs = fly(x0, 110)
    assert np.all(np.abs(inputs) <= MODEL.input_upper * (1.0 + 1e-9))
    z = MODEL.to_flat(states)
    for a in (z[:, 6:9], dense[:, 6:9]):
        w = a + [0.0, 0.0, G]
        c = np.linalg.norm(w, axis=1)
        assert np.all(np.abs(a) <= A * (1.0 + 1e-9))
        assert np.all((c >= MODEL.thrust_range[0]) & (c <= MODEL.thrust_range[1]))
        assert np.all(np.arccos(np.clip(w[:, 2] / c, -1, 1)) <= MODEL.tilt_max + 1e-9)
    jerk = np.diff(z[:, 6:9], axis=0) / DT
    np.testing.assert_allclose(MODEL.flat_input(states[:-1], inputs), jerk, atol=1e-9)
    lo, hi = BACKUP.box(x0)
    tol = 1e-9
    assert np.all(dense[:, :3] >= lo - tol) and np.all(dense[:, :3] <= hi + tol)
    boxes = [BACKUP.box(x) for x in states]
    for (lo0, hi0), (lo1, hi1) in itertools.pairwise(boxes):
        assert np.all(lo1 >= lo0 - tol) and np.all(hi1 <= hi0 + tol)
    rested = np.all(np.abs(z[:, 3:9]) <= 1e-9, axis=1)
    assert rested[90:].all()
    np.testing.assert_allclose(z[90:, :3], np.broadcast_to(z[-1, :3], (21, 3)), atol=1e-12)


def test_rest_is_reached_from_every_state_of_a_grid():
    """Per axis, ``(v, a)`` on a grid of ``|v| <= 12`` and ``|a| <= A``: every state is certifiable
    (the rollout comes to rest: no barrier, so the clearance is ``+inf``); the slowest, at
    12 m/s accelerating along the motion at ``A``, rests within 80 steps flown by the plant."""
    v, a = (g.ravel() for g in np.meshgrid(np.linspace(-12, 12, 121), np.linspace(-A, A, 41)))
    for axis in range(3):
        z = np.zeros((v.size, 9))
        z[:, 2] = 5.0
        z[:, 3 + axis], z[:, 6 + axis] = v, a
        assert np.all(BACKUP.clearance(MODEL.from_flat(z), []) == math.inf)
    x = MODEL.from_flat(np.array([0, 0, 5.0, -12.0, 0, 0, -A, 0, 0]))
    states, _, _ = fly(x, 80, samples=1)
    assert np.all(np.abs(MODEL.to_flat(states[-1])[3:]) <= 1e-9)


def test_the_box_is_tight_and_the_law_near_time_optimal():
    """From ``v = 5`` m/s along x at hover acceleration the box ends near the continuous-time
    S-curve's stopping distance ``v^2 / (2 A) + v A / (2 U)`` (within one step's travel)."""
    x = MODEL.from_flat(np.array([0, 0, 5.0, 5.0, 0, 0, 0, 0, 0]))
    lo, hi = BACKUP.box(x)
    U = BACKUP.jerk_max
    stop = 25.0 / (2 * A) + 5.0 * A / (2 * U)
    assert stop <= hi[0] <= stop + 5.0 * DT
    np.testing.assert_allclose([lo[0], lo[1], hi[1], lo[2], hi[2]], [0, 0, 0, 5, 5], atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_certified_states_brake_without_touching_a_barrier(seed):
    """Random 3-D scenes: from every certified state the braking law, flown by the plant and
    sampled densely, keeps ``h >= 0`` for every barrier; and a state whose flown path a sample
    shows hitting a barrier is never certified."""
    rng = np.random.default_rng(seed)
    scene = random_scene(rng)
    xs = random_states(rng, 12)
    certified = BACKUP.certify(xs, scene)[:, 0]
    for x, ok in zip(xs, certified, strict=True):
        states, dense, _ = fly(x, 90, samples=4)
        points = np.concatenate([MODEL.to_flat(states), dense])
        hit = any(np.any(b.h(points) < 0.0) for b in scene)
        assert not (ok and hit)


def test_clearance_takes_a_batch_of_states():
    """A batch (what the gatekeeper asks for ``x`` and ``x+`` in one call) gives each row the
    bits of its state's own call, shape ``(..., 1)``."""
    rng = np.random.default_rng(5)
    scene = random_scene(rng)
    xs = random_states(rng, 6)
    batch = BACKUP.clearance(xs, scene)
    assert batch.shape == (6, 1)
    for i, x in enumerate(xs):
        assert batch[i].tobytes() == BACKUP.clearance(x, scene).tobytes()
    assert BACKUP.clearance(xs.reshape(2, 3, 9), scene).tobytes() == batch.tobytes()


def test_the_flight_search_covers_both_outcomes():
    rng = np.random.default_rng(7)
    certified = rejected = 0
    for _ in range(10):
        scene = random_scene(rng)
        cert = BACKUP.certify(random_states(rng, 40), scene)
        certified += int(cert.sum())
        rejected += int((~cert).sum())
    assert certified > 100 and rejected > 50


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_a_braking_step_lands_on_a_certified_state(seed):
    """The induction: certified ``x`` -> ``x+ = step(x, command(x))`` certified, with at least
    the clearance of ``x`` (its box lies in the box of ``x``)."""
    rng = np.random.default_rng(seed)
    scene = random_scene(rng)
    xs = random_states(rng, 30)
    clr = BACKUP.clearance(xs, scene)[:, 0]
    for x, c in zip(xs[clr >= 0.0], clr[clr >= 0.0], strict=True):
        nxt = MODEL.step(x, BACKUP.command(x, 0), DT)
        assert float(BACKUP.clearance(nxt, scene)[0]) >= c - 1e-9


# ----------------------------------------------------------------------------- clearances


def box_points(lo: np.ndarray, hi: np.ndarray, n: int = 25) -> np.ndarray:
    """Points on the surface of the box ``[lo, hi]``: a grid on each of its six faces."""
    g = np.linspace(0.0, 1.0, n)
    u, v = (x.ravel() for x in np.meshgrid(g, g))
    faces = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        for side in (lo[axis], hi[axis]):
            p = np.empty((u.size, 3))
            p[:, axis] = side
            p[:, others[0]] = lo[others[0]] + u * (hi[others[0]] - lo[others[0]])
            p[:, others[1]] = lo[others[1]] + v * (hi[others[1]] - lo[others[1]])
            faces.append(p)
    return np.concatenate(faces)


def flat(points: np.ndarray) -> np.ndarray:
    return np.column_stack([points, np.zeros((len(points), 6))])


def sampled_gap(points: np.ndarray, surface: np.ndarray, barrier) -> float:
    """Least distance from the box's points to the barrier's sampled surface, negative when a
    point is on the unsafe side: the clearance of the box, from above."""
    d = np.min(np.linalg.norm(points[:, None] - surface[None], axis=-1), axis=1)
    return float(np.min(np.where(barrier.h(flat(points)) >= 0.0, d, -d)))


def sphere_surface(n: int = 4000) -> np.ndarray:
    k = np.arange(n) + 0.5
    phi, theta = np.arccos(1 - 2 * k / n), np.pi * (1 + 5**0.5) * k
    return np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])


def random_box(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    lo = rng.uniform(-6, 4, 3)
    return lo, lo + rng.uniform(0.1, 4.0, 3)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_clearances_are_sound_and_exact_where_claimed(seed):
    """Against sampling: spheres, capsules and the keep-in box exactly (to the sampling), the
    ellipsoid's bound never above the truth and at least its circumscribed ball's."""
    rng = np.random.default_rng(seed)
    lo, hi = random_box(rng)
    pts = box_points(lo, hi, 15)
    spacing = float(np.max(hi - lo)) / 14
    unit = sphere_surface(3000)

    def clearance(barrier) -> float:
        return float(box_clearance(lo[None], hi[None], compile_scene([barrier], 9))[0])

    c, r = rng.uniform(-7, 7, 3), rng.uniform(0.3, 3.0)
    sphere = Sphere(c, r)
    truth = float(np.min(np.linalg.norm(pts - c, axis=1))) - r
    inside = bool(np.all((c >= lo) & (c <= hi)))
    if not inside:
        assert truth - spacing - 1e-9 <= clearance(sphere) <= truth + 1e-9
    else:
        assert clearance(sphere) < 0.0
    axes, R = rng.uniform(0.3, 3.0, 3), rotation_zyx(*rng.uniform(-np.pi, np.pi, 3))
    ellipsoid = Ellipsoid(c, axes, R)
    surface = c + (unit * axes) @ R.T
    gap = sampled_gap(pts, surface, ellipsoid)
    got = clearance(ellipsoid)
    assert got <= max(gap, 0.0) + 1e-9  # a lower bound (and negative where they meet)
    if not inside:
        assert got >= float(np.min(np.linalg.norm(pts - c, axis=1))) - axes.max() - spacing
    a, b = rng.uniform(-7, 7, 3), rng.uniform(-7, 7, 3)
    capsule = Capsule(a, b, r)
    seg = np.linspace(a, b, 1000)
    dseg = float(np.min(np.linalg.norm(pts[:, None] - seg[None], axis=-1)))
    got = clearance(capsule)
    if dseg > spacing:
        assert dseg - r - spacing - 1e-9 <= got <= dseg - r + 1e-9
    crosses = np.all((seg >= lo) & (seg <= hi), axis=1).any()
    if crosses:
        assert got == pytest.approx(-r)
    arena_lo = rng.uniform(-9, -5, 3)
    arena = KeepInBox(arena_lo, arena_lo + rng.uniform(8, 16, 3))
    truth = float(min(np.min(lo - arena.lower), np.min(arena.upper - hi)))
    assert clearance(arena) == pytest.approx(truth)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_keep_in_ellipsoid_and_cylinder_clearances_are_lower_bounds(seed):
    """The keep-in ellipsoid's corner bound never above the sampled depth, negative when the box
    leaves it; a pillar (a circle in 3-D) exact in the plane."""
    rng = np.random.default_rng(seed)
    lo, hi = random_box(rng)
    pts = box_points(lo, hi, 15)
    axes = rng.uniform(6.0, 14.0, 3)
    W = np.zeros((9, 9))
    W[:3, :3] = np.diag(1.0 / axes**2)
    arena = KeepInEllipsoid(W, np.concatenate([rng.uniform(-1, 1, 3), np.zeros(6)]))
    got = float(box_clearance(lo[None], hi[None], compile_scene([arena], 9))[0])
    if np.all(arena.h(flat(pts)) >= 0.0):  # inside: the sampled depth is at least the true one
        surface = arena.p[:3] + sphere_surface(5000) * axes
        assert got <= sampled_gap(pts, surface, arena) + 1e-9
    else:
        assert got < 0.0
    pillar = Circle(rng.uniform(-7, 7, 2), rng.uniform(0.3, 2.0))
    got = float(box_clearance(lo[None], hi[None], compile_scene([pillar], 9))[0])
    planar = float(np.min(np.linalg.norm(pts[:, :2] - pillar.center, axis=1))) - pillar.radius
    inside = np.all((pillar.center >= lo[:2]) & (pillar.center <= hi[:2]))
    if not inside:
        assert planar - float(np.max(hi - lo)) / 14 - 1e-9 <= got <= planar + 1e-9


# ----------------------------------------------------------------------------- between samples


def test_step_deviation_bounds_a_dense_worst_case_search():
    """From states at the corners of the acceleration box (the largest thrust) and others, the
    plant's path under inputs at the corners of the box (the inner loop clipping them) and
    random ones stays within ``step_deviation`` of the braking path from the same state."""
    rng = np.random.default_rng(8)
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T
    accels = np.concatenate([A * corners, rng.uniform(-A, A, (8, 3))])
    t = np.linspace(0.0, DT, 21)[1:]
    worst = 0.0
    for a in accels:
        x = MODEL.from_flat(np.concatenate([[0, 0, 5], rng.uniform(-5, 5, 3), a]))
        z = MODEL.to_flat(x)
        j_b = MODEL.flat_input(x, BACKUP.command(x, 0))
        braking = z[:3] + np.outer(t, z[3:6]) + np.outer(t**2 / 2, z[6:9]) + np.outer(t**3 / 6, j_b)
        for u in np.concatenate([MODEL.input_upper * corners, MODEL.input_upper
                                 * rng.uniform(-1, 1, (8, 3))]):  # fmt: skip
            flown = path(x, u, t)[:, :3]
            worst = max(worst, float(np.max(np.linalg.norm(flown - braking, axis=1))))
    bound = BACKUP.step_deviation(DT)
    assert worst <= bound
    assert worst >= 0.3 * bound  # the bound is of the right size (about 0.55 here)


def test_the_gatekeeper_guards_a_charging_candidate():
    """A candidate that accelerates at a sphere: gated, every state certified, no barrier
    touched (densely between the samples too), the candidate and the backup both used."""
    scene = [ARENA, Sphere([8.0, 0.0, 5.0], 2.0), Capsule([0.0, 6.0, 2.0], [9.0, 6.0, 8.0], 1.0)]
    gate = Gatekeeper(MODEL, BACKUP, DT)
    x = MODEL.hover([-10.0, 0.0, 5.0])
    used = {True: 0, False: 0}
    for _ in range(300):
        z = MODEL.to_flat(x)
        toward = scene[1].center - z[:3]
        jerk = (6.0 * toward / np.linalg.norm(toward) - z[6:9]) / 0.3
        candidate = MODEL.clip_input(MODEL.physical_input(z, jerk))
        res = gate.step(x, candidate, scene)
        assert res.certified and np.all(np.abs(res.u) <= MODEL.input_upper * (1 + 1e-9))
        used[res.backup_used] += 1
        dense = MODEL.to_flat(path(x, res.u, np.linspace(0.0, DT, 6)))
        assert all(np.all(b.h(dense) >= 0.0) for b in scene)
        x = MODEL.step(x, res.u, DT)
        if res.next_state is not None:
            np.testing.assert_array_equal(res.next_state, x)
    assert used[True] > 0 and used[False] > 0
    assert np.linalg.norm(MODEL.to_flat(x)[:3] - scene[1].center) < 6.0  # it got close


def test_a_moving_sphere_is_certified_by_its_envelope():
    moving = MovingBarrier(Sphere([0.0, 0.0, 5.0], 1.5), [0.0, 8.0, 5.0], period=6.0)
    cert = [ARENA, moving.envelope()]
    gate = Gatekeeper(MODEL, BACKUP, DT)
    x = MODEL.hover([-12.0, 4.0, 5.0])
    for k in range(200):
        z = MODEL.to_flat(x)
        jerk = (np.array([5.0, 0.0, 0.0]) - z[6:9]) / 0.3  # straight through the shuttle's path
        res = gate.step(x, MODEL.clip_input(MODEL.physical_input(z, jerk)), cert)
        x = MODEL.step(x, res.u, DT)
        assert float(moving.at((k + 1) * DT).h(MODEL.to_flat(x))) >= 0.0
        assert res.certified


def test_margin_and_period_are_checked_by_the_gatekeeper():
    bound = BACKUP.step_deviation(DT)
    assert 1e-3 < bound < 3e-3  # (j_max + J) dt^3 / 6, about 1.9 mm at 50 ms
    with pytest.raises(ValueError, match="margin"):
        Gatekeeper(MODEL, HoverBraking(MODEL, DT, margin=0.5 * bound), DT)
    with pytest.raises(ValueError, match=r"dt=0\.1"):
        Gatekeeper(MODEL, HoverBraking(MODEL, 0.05), 0.1)
    assert BACKUP.step_deviation(0.1) > bound


def test_validation_and_special_values():
    with pytest.raises(TypeError, match="Quadrotor"):
        HoverBraking("quad", DT)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="accel_max must be <="):
        HoverBraking(MODEL, DT, accel_max=5.0)
    with pytest.raises(ValueError, match="dt must be > 0"):
        HoverBraking(MODEL, 0.0)
    x = MODEL.hover([0.0, 0.0, 5.0])
    with pytest.raises(UnsupportedBarrierError, match="3-D box clearance"):
        BACKUP.clearance(x, [KeepOut(lambda z: z[0], lambda z: z, lambda z: z)])
    with pytest.raises(TypeError, match="envelope"):
        BACKUP.clearance(x, [MovingBarrier(Sphere([5.0, 5.0, 5.0], 1.0), [9.0, 5.0, 5.0], 3.0)])
    with pytest.raises(TypeError, match="couples"):
        BACKUP.clearance(x, [KeepInEllipsoid(np.eye(9) * 1e-3, np.zeros(9))])
    with pytest.raises(ValueError, match="9x9"):
        BACKUP.clearance(x, [KeepInEllipsoid(np.eye(3), np.zeros(3))])
    with pytest.raises(ValueError, match="option"):
        BACKUP.command(x, 1)
    with pytest.raises(ValueError, match="shape"):
        BACKUP.command(np.zeros(4), 0)
    assert BACKUP.clearance(np.stack([x, x]), []).tolist() == [[math.inf], [math.inf]]
    wild = MODEL.from_flat(np.array([0, 0, 5.0, 0, 0, 0, 0, 0, -1.1 * A]))
    assert BACKUP.clearance(wild, [ARENA])[0] == -math.inf  # outside |a_i| <= A
    assert BACKUP.best_option(x, [ARENA]) == 0
    np.testing.assert_array_equal(BACKUP.command(x, 0), 0.0)  # at hover, it holds hover


@settings(max_examples=100, deadline=None)
@given(
    st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(0, 10)), st.floats(0.01, 30),
    st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(0, 10)),
    st.tuples(st.floats(0, 5), st.floats(0, 5), st.floats(0, 5)),
)  # fmt: skip
def test_a_ball_compiles_as_its_eigen_decomposition_and_clears_exactly(c, r, lo, size):
    """Spheres and circles skip ``eigh`` when compiled: their axes and semi-axes are what
    ``np.linalg.eigh`` of ``E`` gives, bit for bit, and a box's clearance from a ball is the
    exact ``dist(c, box) - r`` (a circle's over the box's first two coordinates)."""
    lo = np.array(lo)
    hi = lo + np.array(size)
    for ball, d in ((Sphere(c, r), 3), (Circle(c[:2], r), 2)):
        (group,) = compile_scene([ball], 9).groups
        _, _, axes, semi = group.data
        w, V = np.linalg.eigh(ball.E)
        assert np.array_equal(axes[0], V) and np.array_equal(semi[0], 1.0 / np.sqrt(w))
        nearest = np.clip(ball.center, lo[:d], hi[:d])
        exact = float(np.linalg.norm(ball.center - nearest)) - r
        got = float(box_clearance(lo[None], hi[None], compile_scene([ball], 9))[0])
        assert got <= exact + 1e-9 and got >= exact - 1e-9 * max(1.0, abs(exact))

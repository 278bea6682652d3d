"""The point mass (``DoubleIntegrator``) and its braking backup, against independent truth.

Truth: the exact discretisation of the integrator chain (``discretize_chain``) and RK4 for the
model; the braking law flown with the plant's own integrator, positions sampled densely
between the samples (the closed form of a held input); dense sampling of the braking box and
of each barrier for the clearances.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from oracles import ellipse_boundary
from plants import point_scene, point_states

from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
    KeepOut,
    MovingBarrier,
)
from fmpc_shield.certificates.backup import (
    BackupPolicy,
    PeriodicBackupPolicy,
    default_backup,
)
from fmpc_shield.certificates.braking import BrakingBackup
from fmpc_shield.errors import UnsupportedBarrierError
from fmpc_shield.models.double_integrator import DoubleIntegrator
from fmpc_shield.models.flat import discretize_chain, rk4_step

MODEL = DoubleIntegrator()
DT = 0.05
A = MODEL.accel_max


# ----------------------------------------------------------------------------- the model


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.floats(-50, 50), min_size=4, max_size=4),
    st.lists(st.floats(-2, 2), min_size=2, max_size=2),
    st.floats(0.001, 0.5),
)
def test_step_is_the_exact_discretisation(x, u, dt):
    x, u = np.array(x), np.array(u)
    Fd, Gd = discretize_chain(2, 2, dt)
    np.testing.assert_allclose(MODEL.step(x, u, dt), Fd @ x + Gd @ u, rtol=1e-12, atol=1e-11)
    rk4 = rk4_step(MODEL.dynamics, x, u, dt)  # exact too: the solution is a quadratic
    np.testing.assert_allclose(MODEL.step(x, u, dt), rk4, rtol=1e-12, atol=1e-11)
    np.testing.assert_array_equal(MODEL.discretization(dt)[1], Gd)


def test_flat_maps_are_identities_and_the_polytope_is_the_box():
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(7, 4)), rng.uniform(-2, 2, (7, 2))
    np.testing.assert_array_equal(MODEL.to_flat(x), x)
    np.testing.assert_array_equal(MODEL.from_flat(x), x)
    np.testing.assert_array_equal(MODEL.flat_input(x, u), u)
    np.testing.assert_array_equal(MODEL.physical_input(x, u), u)
    assert MODEL.to_flat(x) is not x  # a copy, not an alias
    H, g = MODEL.input_polytope(x[0])
    assert np.all(g[:, None] >= H @ u.T)
    corners = np.array([[2.0, 2.0], [-2.0, 2.0], [2.0, -2.0], [-2.0, -2.0]])
    assert np.all(g[:, None] + 1e-15 >= H @ corners.T)
    assert not np.all(H @ np.array([2.01, 0.0]) <= g)
    np.testing.assert_array_equal(MODEL.input_lower, [-2.0, -2.0])
    assert MODEL.flat_dim == 4


def test_model_validation():
    with pytest.raises(ValueError, match="accel_max"):
        DoubleIntegrator(0.0)
    with pytest.raises(TypeError, match="accel_max"):
        DoubleIntegrator("fast")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="last dimension 4"):
        MODEL.to_flat(np.zeros(3))


# ----------------------------------------------------------------------------- the law


def brake(backup: BrakingBackup, x: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Fly the braking law with ``model.step``; states ``(steps + 1, 4)`` and the path sampled
    20 times within every step (closed form of a held input), ``(steps * 20 + 1, 2)``."""
    xs, path = [x], [x[None, :2]]
    t = np.linspace(0.0, backup.dt, 21)[1:, None]
    for _ in range(steps):
        u = backup.command(x, 0)
        assert np.all(np.abs(u) <= backup.model.accel_max)
        path.append(x[:2] + x[2:4] * t + 0.5 * u * t * t)
        x = backup.model.step(x, u, backup.dt)
        xs.append(x)
    return np.array(xs), np.concatenate(path)


def steps_to_rest(v: np.ndarray, dt: float = DT) -> int:
    return int(np.max(np.ceil(np.abs(v) / (A * dt)))) + 1


def test_braking_backup_is_a_backup_policy_and_the_default():
    backup = default_backup(MODEL, dt=DT, margin=0.3)
    assert isinstance(backup, BrakingBackup) and backup.dt == DT and backup.margin == 0.3
    assert isinstance(backup, BackupPolicy)
    assert isinstance(backup, PeriodicBackupPolicy)  # a discrete law, for its dt only
    assert backup.num_options == 1
    assert backup.step_deviation(DT) == pytest.approx(math.hypot(2 * A, 2 * A) * DT**2 / 2)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 30.0), st.floats(0.005, 0.3), st.floats(0.1, 5.0))
def test_the_step_inequalities_of_braking_md(speed, dt, accel):
    """One braking step from speed ``s`` (computed by the model): the extent left after the
    step covers the rest, ``e(s) - displacement >= e(s+)``, and ``s+`` is ``s - a dt`` or 0."""
    backup = BrakingBackup(DoubleIntegrator(accel), dt=dt)
    x = np.array([0.0, 0.0, speed, -speed])
    nxt = backup.model.step(x, backup.command(x, 0), dt)
    expected = max(speed - accel * dt, 0.0)
    np.testing.assert_allclose(nxt[2], expected, atol=1e-12 * (1 + speed))
    e, e_next = backup.stopping_extent(speed), backup.stopping_extent(nxt[2])
    assert e - nxt[0] >= e_next - 1e-12 * (1 + e)
    assert e + nxt[1] >= e_next - 1e-12 * (1 + e)  # the negative axis alike


@settings(max_examples=40, deadline=None)
@given(st.floats(-12, 12), st.floats(-12, 12))
def test_the_box_holds_the_whole_stopping_path_and_shrinks(vx, vy):
    """From any velocity: rest within ``ceil(|v| / (a dt))`` steps, then ``u = 0`` for ever; the
    densely sampled path stays in ``B(x0)``, is monotone per axis, and ``B(x+)`` lies in
    ``B(x)`` at every step."""
    backup = BrakingBackup(MODEL, dt=DT)
    x0 = np.array([1.0, -2.0, vx, vy])
    n = steps_to_rest(x0[2:])
    xs, path = brake(backup, x0, n + 5)
    assert np.all(np.abs(xs[n:, 2:]) <= 1e-12)
    np.testing.assert_array_equal(backup.command(xs[-1], 0) * 0.0, 0.0)
    lo, hi = backup.box(x0)
    tol = 1e-12 * (1 + np.abs(x0[:2]) + np.abs(hi - lo))
    assert np.all(path >= lo - tol) and np.all(path <= hi + tol)
    for i in range(2):
        d = np.diff(path[:, i]) * np.sign(x0[2 + i])
        assert np.all(d >= -1e-12)
    boxes = [backup.box(x) for x in xs]
    for (lo0, hi0), (lo1, hi1) in itertools.pairwise(boxes):
        assert np.all(lo1 >= lo0 - tol) and np.all(hi1 <= hi0 + tol)
    # The extent bounds the distance travelled, with a slack of a dt^2 / 2 per braking step
    # and v^2 / (2 a) of the last: at most |v| dt / 2 + a dt^2 / 2 (braking.md).
    travelled = np.abs(xs[-1, :2] - x0[:2])
    extent = backup.stopping_extent(x0[2:])
    assert np.all(travelled <= extent + 1e-12)
    assert np.all(extent - travelled <= np.abs(x0[2:]) * DT / 2 + A * DT * DT / 2 + 1e-12)


def test_command_ignores_the_hint_and_validates():
    backup = BrakingBackup(MODEL, dt=DT)
    x = np.array([0.0, 0.0, 3.0, -0.05])
    np.testing.assert_allclose(backup.command(x, 0, u_hint=[1.0, 1.0]), [-2.0, 1.0])
    with pytest.raises(ValueError, match="option"):
        backup.command(x, 1)
    with pytest.raises(TypeError, match="option"):
        backup.command(x, True)
    with pytest.raises(ValueError, match="finite"):
        backup.command(np.array([0, 0, np.nan, 0]), 0)
    with pytest.raises(TypeError, match="DoubleIntegrator"):
        BrakingBackup("mass", dt=DT)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="dt"):
        BrakingBackup(MODEL, dt=0.0)
    with pytest.raises(ValueError, match="margin"):
        BrakingBackup(MODEL, dt=DT, margin=-1.0)


# ----------------------------------------------------------------------------- clearance per kind


def box_samples(lo: np.ndarray, hi: np.ndarray, n: int = 60, inside: int = 30) -> np.ndarray:
    """Points of the box ``[lo, hi]``: ``n`` along each side and an ``inside x inside`` grid
    (a point's distance to a set it lies outside of, or depth in one it lies in, is least on
    the box's boundary, so ``inside = 0`` suffices for those)."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    c = np.array([lo, [lo[0], hi[1]], hi, [hi[0], lo[1]]])
    sides = [(1 - t) * c[k] + t * c[(k + 1) % 4] for k in range(4)]
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], inside), np.linspace(lo[1], hi[1], inside))
    return np.concatenate([*sides, np.column_stack([gx.ravel(), gy.ravel()])])


def sampled(points: np.ndarray, boundary: np.ndarray, barrier: Barrier) -> float:
    """Smallest signed distance of the sampled points to the sampled boundary (positive on the
    safe side): the clearance of the box they sample, from above."""
    d = np.abs((points @ [1, 1j])[:, None] - (boundary @ [1, 1j])[None]).min(axis=1)
    z = np.column_stack([points, np.zeros((len(points), 2))])
    return float(np.min(np.where(barrier.h(z) >= 0.0, d, -d)))


STATES = dict(
    px=st.floats(-12, 12),
    py=st.floats(-12, 12),
    vx=st.floats(-6, 6),
    vy=st.floats(-6, 6),
    margin=st.floats(0.0, 0.5),
)


@settings(max_examples=40, deadline=None)
@given(**STATES, r=st.floats(0.3, 4.0))
def test_circle_and_capsule_clearance_are_exact(px, py, vx, vy, margin, r):
    backup = BrakingBackup(MODEL, dt=DT, margin=margin)
    x = np.array([px, py, vx, vy])
    lo, hi = backup.box(x)
    pts = box_samples(lo, hi)
    spacing = float(np.max(hi - lo)) / 29  # the interior grid's, the coarser
    for barrier, boundary in (
        (Circle((1.0, 2.0), r), ellipse_boundary((1.0, 2.0), (r, r), 0.0, 3000)),
        (
            Capsule((-3.0, 1.0), (4.0, -2.0), r),
            np.concatenate(
                [
                    np.linspace([-3.0, 1.0], [4.0, -2.0], 3000),
                    ellipse_boundary((-3.0, 1.0), (r, r), 0.0, 3000),
                    ellipse_boundary((4.0, -2.0), (r, r), 0.0, 3000),
                ]
            ),
        ),
    ):
        clr = float(backup.clearance(x, [barrier])[0])
        if isinstance(barrier, Capsule):  # distance to the segment, less the radius
            seg = boundary[:3000]
            d = np.abs((pts @ [1, 1j])[:, None] - (seg @ [1, 1j])[None]).min(axis=1)
            truth = float(d.min()) - r - margin
        else:
            truth = float(np.linalg.norm(pts - barrier.center, axis=1).min()) - r - margin
        assert clr <= truth + 1e-9
        assert clr >= truth - spacing - 8.0 / 2999 - 1e-9  # box and segment sampling


@settings(max_examples=40, deadline=None)
@given(**STATES, a=st.floats(0.5, 5.0), b=st.floats(0.5, 5.0), angle=st.floats(-3.2, 3.2))
def test_ellipse_clearance_is_sound(px, py, vx, vy, margin, a, b, angle):
    """Keep-out ellipse (by its bounding circle): never above the sampled clearance; a box that
    a sample shows inside the ellipse is never certified."""
    backup = BrakingBackup(MODEL, dt=DT, margin=margin)
    x = np.array([px, py, vx, vy])
    ell = Ellipse((1.0, -1.0), (a, b), angle)
    pts = box_samples(*backup.box(x), n=40, inside=0)
    truth = sampled(pts, ellipse_boundary((1.0, -1.0), (a, b), angle, 4000), ell) - margin
    clr = float(backup.clearance(x, [ell])[0])
    if truth >= 0.0:
        assert clr <= truth + 1e-9
    if np.any(ell.h(np.column_stack([pts, np.zeros((len(pts), 2))])) < 0.0):
        assert clr < 0.0


@settings(max_examples=40, deadline=None)
@given(**STATES, a=st.floats(8.0, 20.0), b=st.floats(6.0, 15.0), angle=st.floats(-3.2, 3.2))
def test_keep_in_clearance_is_sound_and_tight(px, py, vx, vy, margin, a, b, angle):
    """Keep-in ellipse: the least depth of the box inside, less the margin, to within the
    sampling error when the box is inside; negative whenever a box sample is outside."""
    backup = BrakingBackup(MODEL, dt=DT, margin=margin)
    x = np.array([px, py, vx, vy])
    arena = KeepInEllipse((0.5, 0.5), (a, b), angle)
    pts = box_samples(*backup.box(x), n=40, inside=0)
    boundary = ellipse_boundary((0.5, 0.5), (a, b), angle, 8000)
    truth = sampled(pts, boundary, arena) - margin
    clr = float(backup.clearance(x, [arena])[0])
    z = np.column_stack([pts, np.zeros((len(pts), 2))])
    if np.any(arena.h(z) < 0.0):
        assert clr < 0.0
    else:
        gap = 2.0 * np.pi * a / 8000
        assert clr <= truth + 1e-9
        assert clr >= truth - gap - 1e-9  # corners sampled: exact up to the boundary sampling
    ellipsoid = KeepInEllipsoid(np.pad(arena.E, ((0, 2), (0, 2))), np.array([0.5, 0.5, 7.0, 7.0]))
    np.testing.assert_allclose(backup.clearance(x, [ellipsoid]), clr, atol=1e-12)


def test_unsupported_barriers_and_bad_input():
    backup = BrakingBackup(MODEL, dt=DT)
    x = np.array([0.0, 0.0, 1.0, 0.0])
    with pytest.raises(UnsupportedBarrierError, match="braking-box clearance"):
        backup.clearance(x, [KeepOut(lambda z: z[0], lambda z: z, lambda z: z)])
    with pytest.raises(TypeError, match="envelope"):
        backup.clearance(x, [MovingBarrier(Circle((5.0, 5.0), 1.0), (9.0, 5.0), 3.0)])
    with pytest.raises(TypeError, match="velocity"):
        backup.clearance(x, [KeepInEllipsoid(np.eye(4) * 1e-3, np.zeros(4))])
    with pytest.raises(ValueError, match="4x4"):
        backup.clearance(x, [KeepInEllipsoid(np.eye(2), np.zeros(2))])
    with pytest.raises(TypeError, match="sequence"):
        backup.clearance(x, Circle((5.0, 5.0), 1.0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="last dimension 4"):
        backup.clearance(np.zeros(3), [])
    assert np.all(backup.clearance(np.zeros((3, 4)), []) == np.inf)


# ----------------------------------------------------------------------------- soundness by flight


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_certified_states_brake_without_touching_a_barrier(seed):
    """Random scenes of mixed kinds: from every certified state, the braking law flown by the
    plant's integrator to rest, sampled densely between the steps, keeps ``h >= 0`` for every
    barrier; states whose braking path a sample shows hitting a barrier are never certified."""
    rng = np.random.default_rng(seed)
    scene = point_scene(rng)
    backup = BrakingBackup(MODEL, dt=DT, margin=0.05)
    xs = point_states(rng, scene, 30)
    cert = backup.certify(xs, scene)[:, 0]
    for x, ok in zip(xs, cert):
        _, path = brake(backup, x, steps_to_rest(x[2:]) + 2)
        z = np.column_stack([path, np.zeros((len(path), 2))])
        hit = any(np.any(b.h(z) < -1e-9) for b in scene)
        if ok:
            assert not hit
        elif hit:
            assert not ok


def test_the_flight_search_covers_both_outcomes():
    backup = BrakingBackup(MODEL, dt=DT, margin=0.05)
    certified = rejected = 0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        scene = point_scene(rng)
        cert = backup.certify(point_states(rng, scene, 30), scene)
        certified += int(cert.sum())
        rejected += int((~cert).sum())
    assert certified > 100 and rejected > 100

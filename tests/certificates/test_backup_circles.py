"""The backup-circle certificate (the car's backup policy): its rings, its validation, and the
scene compiled on each call, checked against independent truth.

Truth here is physics, never the code's own output: the car flown with the backup command by
its exact step (``model.step``, checked against RK4 in ``test_flat.py``; ``oracles.fly``) stays
on the ring the certificate reports; a scene rebuilt with fresh arrays (``oracles.copied``), a
pickled and a deep-copied certificate give the clearance of a fresh certificate. The clearance
of each barrier kind and the soundness of certified options are in
``test_backup_clearance.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from oracles import copied, fly
from plants import car_states as random_states
from plants import ring_scene as random_scene

from fmpc_shield.barriers import (
    Circle,
    KeepInEllipsoid,
    KeepOut,
    MovingBarrier,
)
from fmpc_shield.certificates.backup import BackupPolicy, PeriodicBackupPolicy
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.models.ackermann import Ackermann

MODEL = Ackermann()
DT = 0.05


# ----------------------------------------------------------------------------- the rings


def test_backup_circles_is_a_backup_policy():
    backup = BackupCircles(MODEL)
    assert isinstance(backup, BackupPolicy)
    assert not isinstance(backup, PeriodicBackupPolicy)  # the rings hold at any dt
    assert backup.step_deviation(0.05) == pytest.approx(0.2 * 0.6**2 / 8)  # 9 mm
    assert backup.margin == 0.2
    assert backup.num_options == 2
    np.testing.assert_allclose(backup.radii, [10.0, 10.0])


@settings(max_examples=30, deadline=None)
@given(
    st.floats(-50, 50),
    st.floats(-50, 50),
    st.floats(-np.pi, np.pi),
    st.floats(3, 12),
    st.floats(0, 15),
)
def test_command_flies_the_ring_forever(px, py, theta, s, s_hint):
    """Flight with the backup command stays on the ring ``circles`` reports; option 0 turns
    left (heading increases), option 1 right, and the command is in the box."""
    backup = BackupCircles(MODEL)
    x0 = np.array([[px, py, theta, s], [px, py, theta, s]])
    pos, u = fly(backup, x0, np.array([0, 1]), np.array([s_hint, s_hint]))
    centres, radii = backup.circles(x0[0])
    dev = np.abs(np.linalg.norm(pos - centres[None], axis=-1) - radii)
    assert dev.max() < 1e-11  # the exact step: rounding only (RK4 drifted to ~2e-7)
    assert np.all(u >= MODEL.input_lower) and np.all(u <= MODEL.input_upper)
    np.testing.assert_allclose(u[:, 1], [0.1, -0.1])
    np.testing.assert_allclose(u[:, 0], np.clip(s_hint, 3.0, 12.0))
    # Left centre is on the left of the heading: cross(heading, centre - p) > 0.
    h = np.array([math.cos(theta), math.sin(theta)])
    rel = centres - np.array([px, py])
    cross = h[0] * rel[:, 1] - h[1] * rel[:, 0]
    np.testing.assert_allclose(cross, [10.0, -10.0], atol=1e-9)


@pytest.mark.parametrize(
    "model", [MODEL, Ackermann(a_s=-0.5, b_s=2.0, curvature_range=(-0.05, 0.2))]
)
@pytest.mark.parametrize("dt", [0.05, 0.5, 2.4, 10.0])
def test_a_flown_ring_is_invariant_at_any_dt(model, dt):
    """The exact step keeps a flown ring for any control period, to 1e-13 of its radius
    (1e-12 m on the paper's 10 m ring) over a lap and a quarter: rounding only (one RK4 step
    per period left it, and diverged past dt = 2.32 s)."""
    backup = BackupCircles(model)
    rng = np.random.default_rng(int(100 * dt))
    fast = model.speed_range[1]  # started and held at full speed: the fewest steps a lap
    for option in range(2):
        x = np.array([*rng.uniform(-20, 20, 2), rng.uniform(-np.pi, np.pi), fast])
        centre = backup.circles(x)[0][option]
        u = backup.command(x, option, u_hint=np.array([fast, 0.0]))
        radius = backup.radii[option]
        for _ in range(math.ceil(1.25 * 2 * np.pi * radius / (fast * dt))):
            x = model.step(x, u, dt)
            assert abs(np.linalg.norm(x[:2] - centre) - radius) < 1e-13 * radius


def test_command_without_hint_uses_minimum_speed():
    backup = BackupCircles(MODEL)
    np.testing.assert_array_equal(backup.command(np.array([0, 0, 0, 5.0]), 1), [3.0, -0.1])


def test_asymmetric_curvature_box_gives_two_radii():
    model = Ackermann(curvature_range=(-0.05, 0.2))
    backup = BackupCircles(model)
    np.testing.assert_allclose(backup.radii, [5.0, 20.0])
    x0 = np.array([[1.0, 2.0, 0.7, 6.0]] * 2)
    centres, radii = backup.circles(x0[0])
    u = np.array([backup.command(x0[0], k) for k in (0, 1)])
    x = x0
    for _ in range(300):
        x = model.step(x, u, DT)
        dev = np.abs(np.linalg.norm(x[:, :2] - centres, axis=-1) - radii)
        assert dev.max() < 1e-11


# ----------------------------------------------------------------------------- bad input


def test_validation():
    backup = BackupCircles(MODEL)
    x = np.array([0.0, 0.0, 0.0, 5.0])
    with pytest.raises(ValueError, match="margin"):
        BackupCircles(MODEL, margin=-0.1)
    with pytest.raises(TypeError, match="Ackermann"):
        BackupCircles("car")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="nonzero"):
        BackupCircles(Ackermann(curvature_range=(0.0, 0.1)))
    with pytest.raises(ValueError, match="finite"):
        backup.clearance(np.array([np.nan, 0, 0, 5.0]), [])
    with pytest.raises(ValueError, match="last dimension 4"):
        backup.clearance(np.zeros(3), [])
    with pytest.raises(ValueError, match="option"):
        backup.command(x, 2)
    with pytest.raises(TypeError, match="option"):
        backup.command(x, True)
    with pytest.raises(ValueError, match="u_hint"):
        backup.command(x, 0, u_hint=np.array([np.inf, 0.0]))
    with pytest.raises(TypeError, match="sequence"):
        backup.clearance(x, Circle((5.0, 5.0), 1.0))  # type: ignore[arg-type]
    general = KeepOut(lambda z: z[0], lambda z: np.eye(4)[0], lambda z: np.zeros((4, 4)))
    with pytest.raises(TypeError, match="KeepOut"):
        backup.clearance(x, [general])
    moving = MovingBarrier(Circle((5.0, 5.0), 1.0), (10.0, 5.0), 4.0)
    with pytest.raises(TypeError, match="envelope"):
        backup.clearance(x, [moving])  # type: ignore[list-item]
    coupled = KeepInEllipsoid(np.diag([1e-3, 1e-3, 1e-2, 1e-2]), np.zeros(4))
    with pytest.raises(TypeError, match="BackupCircles cannot certify"):
        backup.clearance(x, [coupled])
    with pytest.raises(ValueError, match="4x4"):
        backup.clearance(x, [KeepInEllipsoid(np.eye(2), np.zeros(2))])
    slab = KeepInEllipsoid(np.diag([1e-3, 0.0, 0.0, 0.0]), np.zeros(4))
    with pytest.raises(TypeError, match="unbounded"):
        backup.clearance(x, [slab])


def test_unsupported_kinds_get_the_uniform_dispatch_error():
    from fmpc_shield.errors import UnsupportedBarrierError

    general = KeepOut(lambda z: z[0], lambda z: np.eye(4)[0], lambda z: np.zeros((4, 4)))
    with pytest.raises(UnsupportedBarrierError, match="planar certificate clearance") as info:
        BackupCircles(MODEL).clearance(np.array([0.0, 0.0, 0.0, 5.0]), [general])
    assert info.value.barrier_type is KeepOut
    assert "Circle" in info.value.supported and "KeepInEllipse" in info.value.supported


# ------------------------------------------------------------- the scene, compiled on each call


def test_repeated_scenes_give_the_fresh_clearance():
    """Scenes seen before (same contents in new objects; arrays mutated in place; many scenes)
    give bit for bit the clearance of a new ``BackupCircles``: nothing stale is served."""
    rng = np.random.default_rng(8)
    scenes = [random_scene(rng) for _ in range(6)]
    backup = BackupCircles(MODEL)
    x = random_states(rng, scenes[0], 50)
    for _ in range(2):
        for scene in scenes:
            for sc in (scene, copied(scene), tuple(scene)):
                fresh = BackupCircles(MODEL).clearance(x, sc)
                assert backup.clearance(x, sc).tobytes() == fresh.tobytes()
    circle = Circle((40.0, 5.0), 3.0)
    scene = [scenes[0][0], circle]
    before = backup.clearance(x, scene)
    circle.center[1] = 9.0
    after = backup.clearance(x, scene)
    assert after.tobytes() != before.tobytes()
    assert after.tobytes() == BackupCircles(MODEL).clearance(x, scene).tobytes()


def test_copies_give_the_same_clearance():
    import copy
    import pickle

    backup = BackupCircles(MODEL)
    scene = random_scene(np.random.default_rng(1))
    x = random_states(np.random.default_rng(2), scene, 5)
    clr = backup.clearance(x, scene)
    for clone in (pickle.loads(pickle.dumps(backup)), copy.deepcopy(backup)):
        assert clone == backup
        assert clone.clearance(x, scene).tobytes() == clr.tobytes()

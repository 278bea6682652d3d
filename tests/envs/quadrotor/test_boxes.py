"""Keep-out boxes (buildings) in the quadrotor environment: the path check, the appear-event
clearance, the scenes (given and drawn), the drawing, and the shipped urban-block layout.

Truth: a dense simulation of each step (``Quadrotor.step`` over ``dt / 1000``, the step's jerk
held) against the exact point-to-box distance computed from the box's corners alone (its frame
from the edges at one corner; the clamp in that frame), the exact rectangle-polygon distance
(the origin against the Minkowski difference), the certificate's own verdict at the start, and
the layout file's numbers read by hand.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from env_truth import quadrotor_dense_path
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

import fmpc_shield
from fmpc_shield.barriers import (
    Box,
    Capsule,
    ConvexPolygon,
    KeepInBox,
    MovingBarrier,
    rotation_zyx,
)
from fmpc_shield.certificates.backup import default_backup
from fmpc_shield.envs.quadrotor.config import QuadrotorSceneConfig
from fmpc_shield.envs.quadrotor.events import clearance_3d
from fmpc_shield.envs.quadrotor.path import DEPTH, TUBE, FlightPath, QuadrotorPathBarriers
from fmpc_shield.envs.quadrotor.rendering import (
    QuadrotorFrame,
    QuadrotorRenderer,
    draw_views,
    view_patch,
)
from fmpc_shield.envs.quadrotor.scenes import (
    QuadrotorScene,
    check_quadrotor_start,
    generate_quadrotor_scene,
)
from fmpc_shield.models.quadrotor import Quadrotor

MODEL = Quadrotor()
N_DENSE = 1000
FAST = settings(max_examples=30, deadline=None)
LAYOUT = Path(fmpc_shield.__file__).parent / "layouts" / "urban_block.json"


# ----------------------------------------------------------------------------------- oracles


def box_frame(box: Box) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(centre, axes (3, 3) as columns, half sides)`` from the corners alone: the three edges
    at a corner are the one triple of vectors to other corners that are pairwise orthogonal and
    add up to the vector to the farthest corner."""
    V = box.vertices
    w = V[1:] - V[0]
    far = w[np.argmax(np.linalg.norm(w, axis=1))]
    scale = float(np.linalg.norm(far))
    for i, j, k in itertools.combinations(range(7), 3):
        e = w[[i, j, k]]
        gram = e @ e.T
        if np.abs(gram - np.diag(np.diag(gram))).max() < 1e-9 * scale**2 and np.allclose(
            e.sum(0), far, atol=1e-9 * scale
        ):
            length = np.linalg.norm(e, axis=1)
            return V.mean(axis=0), (e / length[:, None]).T, 0.5 * length
    raise AssertionError("no edges found")


def point_box_distance(box: Box, p: np.ndarray) -> np.ndarray:
    """Signed distance of the points ``p (n, 3)``: the distance outside, minus the distance to
    the nearest face inside."""
    c, axes, half = box_frame(box)
    excess = np.abs((p - c) @ axes) - half
    outside = np.linalg.norm(np.maximum(excess, 0.0), axis=1)
    return np.where(excess.max(axis=1) > 0.0, outside, excess.max(axis=1))


def box_box_distance(a: Box, b: Box) -> float:
    """``min |(c_a + R_a s) - (c_b + R_b t)|`` over ``|s| <= h_a``, ``|t| <= h_b``."""
    A = np.hstack([a.rotation, -b.rotation])
    sol = lsq_linear(A, b.center - a.center, bounds=(-np.r_[a.half, b.half],
                     np.r_[a.half, b.half]), method="bvls", tol=1e-15)  # fmt: skip
    return float(np.linalg.norm(A @ sol.x - (b.center - a.center)))


def check_against_truth(x, u, dt, t0, static=(), moving=()):
    """The path check's verdict against the dense path (the rules of ``path.py``)."""
    path = FlightPath.of(MODEL, x, u, dt)
    flagged = QuadrotorPathBarriers(static, moving).violated(path, t0)
    times, states = quadrotor_dense_path(x, u, dt, N_DENSE)
    p = states[:, :3]
    worst = min((float(point_box_distance(b, p).min()) for b in static), default=np.inf)
    spacing = float(np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    for m in moving:
        shift = m.center_at(t0 + times[:, None]) - m.start
        worst = min(worst, float(point_box_distance(m.base, p - shift).min()))
        spacing += m.max_speed * dt / N_DENSE
    if worst < -DEPTH - 1e-9:
        assert flagged, f"a path {-worst * 1e3:.3f} mm deep in a box was not flagged"
    if flagged:
        tol = spacing / 2 + (0.0 if path.exact else TUBE) + 1e-8
        assert worst < tol, f"flagged, but the path stays {worst:.2e} m out"
    return flagged, worst


# ----------------------------------------------------------------------------- the path check

states = st.tuples(
    st.lists(st.floats(-6.0, 6.0), min_size=3, max_size=3),
    st.floats(-0.6, 0.6),
    st.floats(-0.6, 0.6),
    st.floats(4.0, 18.0),
).map(lambda s: np.array([1.0, -2.0, 3.0, *s[0], s[1], s[2], s[3]]))
unit = st.floats(-1.0, 1.0)
inputs = st.one_of(
    st.tuples(unit, unit, unit), st.tuples(*(st.sampled_from([-1.0, 1.0]),) * 3)
).map(lambda a: np.array(a) * MODEL.input_upper)
periods = st.sampled_from([0.02, 0.05, 0.1])
angles = st.tuples(st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-3.0, 3.0))
sides = st.lists(st.floats(0.1, 4.0), min_size=3, max_size=3).map(np.array)
# where the path point sits relative to the box: within a few mm of a face, an edge, a corner
offsets = st.floats(-4e-3, 4e-3) | st.floats(-0.3, 0.3)


def _box_touching(point, R, size, corner, offset) -> Box:
    """A box whose corner feature ``corner`` (a sign per axis, 0: the middle of that side) lies
    ``offset`` along the outward direction from ``point`` (negative: ``point`` inside)."""
    local = np.asarray(corner, float) * 0.5 * size
    out = np.where(local == 0.0, 0.0, np.sign(local))
    out = out / np.linalg.norm(out)
    return Box(point - R @ (local + offset * out), size, R)


features = st.tuples(*(st.sampled_from([-1, 0, 1]),) * 3).filter(lambda c: any(c))


@FAST
@given(x=states, u=inputs, dt=periods, fraction=st.floats(0.0, 1.0), angles=angles,
       size=sides, corner=features, offset=offsets)  # fmt: skip
def test_boxes_are_flagged_within_the_bound(x, u, dt, fraction, angles, size, corner, offset):
    _, dense = quadrotor_dense_path(x, u, dt, N_DENSE)
    point = dense[round(fraction * N_DENSE), :3]
    box = _box_touching(point, rotation_zyx(*angles), size, corner, offset)
    check_against_truth(x, u, dt, 0.0, static=(box,))


@FAST
@given(x=states, u=inputs, dt=periods, fraction=st.floats(0.0, 1.0), offset=offsets,
       t0=st.floats(0.0, 20.0), yaw=st.floats(-math.pi, math.pi))  # fmt: skip
def test_moving_boxes_by_their_relative_motion(x, u, dt, fraction, offset, t0, yaw):
    """A box shuttling at up to 2 m/s, placed so that at the path point's time its face is
    ``offset`` from it."""
    times, dense = quadrotor_dense_path(x, u, dt, N_DENSE)
    k = round(fraction * N_DENSE)
    point, t = dense[k, :3], times[k]
    R = rotation_zyx(yaw)
    size = np.array([2.0, 3.0, 1.5])
    mover = MovingBarrier(Box(np.zeros(3), size, R), np.array([4.0, 1.0, 0.0]), 8.0, 0.3)
    here = _box_touching(point, R, size, (1, 0, 0), offset)
    shift = here.center - mover.center_at(t0 + t)  # put the base where it is then
    moved = MovingBarrier(Box(shift, size, R), shift + mover.end, 8.0, 0.3)
    _, worst = check_against_truth(x, u, dt, t0, moving=(moved,))
    assert worst <= offset + 1e-9  # the oracle sees the face where it was placed


def test_a_prism_is_checked_on_the_plane_and_out_of_reach_boxes_cost_nothing():
    x = MODEL.hover(np.zeros(3))
    x[3] = 10.0  # 10 m/s along x: the step's path is within 0.5 m of the start
    path = FlightPath.of(MODEL, x, np.zeros(3), 0.05)
    wall = ConvexPolygon.box([0.4, 0.0], [0.2, 4.0])  # a vertical prism across the path
    assert QuadrotorPathBarriers((wall,), ()).violated(path, 0.0)
    beside = ConvexPolygon.box([0.3, 1.0], [0.2, 1.0])  # 0.5 m off the path
    assert not QuadrotorPathBarriers((beside,), ()).violated(path, 0.0)

    class Counting(Box):
        calls = 0

        def h(self, z):
            Counting.calls += 1
            return super().h(z)

    far = Counting(np.array([0.0, 4.0, 0.0]), np.array([2.0, 2.0, 2.0]))  # ball 2.27 m away
    assert not QuadrotorPathBarriers((far,), ()).violated(path, 0.0) and Counting.calls == 0


# --------------------------------------------------------------- the appear-event clearance


@settings(max_examples=100, deadline=None)
@given(angles=angles, size=sides, p=st.lists(st.floats(-6, 6), min_size=3, max_size=3))
def test_the_clearance_of_a_point_is_its_exact_distance(angles, size, p):
    box = Box(np.array([0.5, -0.2, 0.1]), size, rotation_zyx(*angles))
    p = np.array(p)
    assert clearance_3d(box, p) == pytest.approx(point_box_distance(box, p[None])[0], abs=1e-12)
    other = Box(p, np.full(3, 1e-6))  # a point-sized box: its distance from outside
    if clearance_3d(box, p) > 1e-5:
        assert clearance_3d(box, p) == pytest.approx(box_box_distance(box, other), abs=2e-6)
    poly = ConvexPolygon.box([0.0, 1.0], [2.0, 1.0], 0.4)
    assert clearance_3d(poly, p) == pytest.approx(float(poly.h(p[:2])), abs=0.0)


# ----------------------------------------------------------------------------------- scenes


def _with_boxes(cfg: QuadrotorSceneConfig, fraction: float, size=(1.0, 6.0)):
    """``cfg`` with ``box_fraction`` and ``box_size`` (the scene generator reads them; a key the
    config does not have yet is set on the frozen instance)."""
    keys = {"box_fraction": fraction, "box_size": size}
    names = type(cfg).field_names()
    cfg = dataclasses.replace(cfg, **{k: v for k, v in keys.items() if k in names})
    for k, v in keys.items():
        if k not in names:
            object.__setattr__(cfg, k, v)
    return cfg


def _digest(scene: QuadrotorScene) -> str:
    """Of a scene without moving or appearing barriers (the default config's)."""
    h = hashlib.sha256(scene.x0.tobytes() + scene.goal.tobytes())
    for b in scene.static:
        h.update(type(b).__name__.encode() + b.center.tobytes() + b.E.tobytes())
    return h.hexdigest()[:16]


def test_without_boxes_a_seed_gives_the_scene_it_gave_before_boxes():
    """Digests taken with the generator before it could draw boxes."""
    before = {0: "8ff7118015e37de5", 1: "1fe4f3c10a3ae59b", 2: "68cd3edd708b49b3"}
    for seed, digest in before.items():
        assert _digest(generate_quadrotor_scene(np.random.default_rng(seed))) == digest
        cfg = _with_boxes(QuadrotorSceneConfig(), 0.0)
        assert _digest(generate_quadrotor_scene(np.random.default_rng(seed), cfg)) == digest


def test_drawn_scenes_with_boxes_keep_their_guarantees():
    cfg = _with_boxes(QuadrotorSceneConfig(moving=True, appear=True, n_obstacles=(6, 9)), 0.6)
    backup = default_backup(MODEL, dt=0.05, margin=cfg.margin)
    arena = cfg.arena()
    n_boxes = yawed = 0
    for seed in range(4):
        sc = generate_quadrotor_scene(np.random.default_rng(seed), cfg)
        boxes = [b for b in sc.static if isinstance(b, Box)]
        n_boxes += len(boxes)
        yawed += sum(not np.allclose(b.rotation, np.eye(3)) for b in boxes)
        for b in boxes:
            assert np.all(b.size >= 1.0) and np.all(b.size <= 6.0)
            assert np.allclose(b.rotation[:, 2], [0, 0, 1])  # yawed only: a building
            assert np.all(arena.h(b.vertices) >= cfg.min_gap - 1e-9)  # inside by min_gap
            assert float(point_box_distance(b, sc.goal[None])[0]) >= cfg.goal_radius - 1e-9
            for other in boxes:
                if other is not b:
                    assert box_box_distance(b, other) >= cfg.min_gap - 1e-9
        x0 = sc.x0
        assert all(float(b.h(x0)) > 0.0 for b in sc.barriers_at(0.0, ()))
        assert backup.certify(x0, sc.certification_barriers(0.0, ())).all()
        check_quadrotor_start(sc, MODEL, backup)
    assert n_boxes >= 4 and 0 < yawed < n_boxes


def test_a_given_scene_holds_boxes_static_moving_and_appearing():
    arena = KeepInBox(np.zeros(3), np.array([40.0, 40.0, 15.0]))
    building = Box(np.array([20.0, 20.0, 5.0]), np.array([6.0, 4.0, 10.0]), rotation_zyx(0.5))
    van = MovingBarrier(Box(np.array([5.0, 30.0, 1.0]), np.array([4.0, 2.0, 2.0])),
                        np.array([30.0, 30.0, 1.0]), period=20.0)  # fmt: skip
    crate = Box(np.array([30.0, 10.0, 8.0]), np.ones(3))
    x0 = MODEL.hover(np.array([5.0, 5.0, 5.0]))
    sc = QuadrotorScene(arena, (building,), (van,), x0, np.array([35.0, 35.0, 8.0]),
                        ((3.0, crate),))  # fmt: skip
    check_quadrotor_start(sc, MODEL, default_backup(MODEL, dt=0.05))
    with pytest.raises(TypeError, match="Sphere, Ellipsoid or Box"):
        QuadrotorScene(arena, (ConvexPolygon.box([5, 5], [1, 1]),), (), x0, sc.goal)
    with pytest.raises(TypeError, match="moving"):
        QuadrotorScene(arena, (), (Capsule(np.zeros(3), np.ones(3), 1.0),), x0, sc.goal)
    outside = Box(np.array([60.0, 20.0, 5.0]), np.ones(3), rotation_zyx(0.3))
    with pytest.raises(ValueError, match="wholly outside"):
        bad = QuadrotorScene(arena, (outside,), (), x0, sc.goal)
        check_quadrotor_start(bad, MODEL, default_backup(MODEL, dt=0.05))
    corner = Box(np.array([41.0, 20.0, 5.0]), np.array([2.5, 1.0, 1.0]), rotation_zyx(0.3))
    reaching = QuadrotorScene(arena, (corner,), (), x0, sc.goal)  # it reaches inside the arena
    check_quadrotor_start(reaching, MODEL, default_backup(MODEL, dt=0.05))
    with pytest.raises(ValueError, match="inside barrier"):
        inside = QuadrotorScene(arena, (Box(x0[:3], np.full(3, 2.0)),), (), x0, sc.goal)
        check_quadrotor_start(inside, MODEL, default_backup(MODEL, dt=0.05))


# ---------------------------------------------------------------------------------- drawing


def test_boxes_are_drawn_as_their_shadows():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    box = Box(np.array([20.0, 20.0, 5.0]), np.array([6.0, 4.0, 10.0]), rotation_zyx(0.5, 0.3))
    for axes in ((0, 1), (0, 2)):
        patch = view_patch(box, axes)
        shadow = box.vertices[:, list(axes)]
        outline = patch.get_path().vertices
        # every corner's shadow on or inside the outline, every outline vertex a corner's
        assert all(patch.get_path().contains_point(q, radius=1e-6) or
                   np.min(np.linalg.norm(outline - q, axis=1)) < 1e-9 for q in shadow)  # fmt: skip
        assert all(np.min(np.linalg.norm(shadow - v, axis=1)) < 1e-9 for v in outline)
    prism = ConvexPolygon.box([10.0, 30.0], [4.0, 2.0], 0.2)
    side = view_patch(prism, (0, 2))
    assert side.get_x() == pytest.approx(prism.vertices[:, 0].min())
    arena = KeepInBox(np.zeros(3), np.array([40.0, 40.0, 15.0]))
    van = MovingBarrier(Box(np.array([5.0, 30.0, 1.0]), np.array([4.0, 2.0, 2.0])),
                        np.array([30.0, 30.0, 1.0]), period=20.0)  # fmt: skip
    x0 = MODEL.hover(np.array([5.0, 5.0, 5.0]))
    sc = QuadrotorScene(arena, (box,), (van,), x0, np.array([35.0, 35.0, 8.0]))
    frame = QuadrotorFrame(sc, 2.0, x0, MODEL.to_flat(x0), (), 1.0, x0[None, :3],
                           np.eye(3), np.full(3, 5.0))  # fmt: skip
    figure = Figure(figsize=(4, 4))
    draw_views(figure, frame)
    labels = {t.get_text() for t in figure.legends[0].get_texts()}
    assert "sphere, ellipsoid, box" in labels
    renderer = QuadrotorRenderer("rgb_array", 96, 20)
    image = renderer.render(frame)
    renderer.close()
    assert image.shape == (96, 96, 3) and image.std() > 0


# ------------------------------------------------------------------------ the urban block


def _layout_barriers(data: dict) -> tuple[KeepInBox, list[Box]]:
    """The layout's arena and buildings built by hand from docs/layouts.md's table."""
    arena = data["arena"]
    assert arena["kind"] == "keep_in_box"
    out = []
    for entry in data["barriers"]:
        assert entry["kind"] == "box" and set(entry) <= {"kind", "center", "size", "yaw",
                                                          "pitch", "roll"}  # fmt: skip
        R = rotation_zyx(entry.get("yaw", 0.0), entry.get("pitch", 0.0), entry.get("roll", 0.0))
        out.append(Box(np.array(entry["center"], float), np.array(entry["size"], float), R))
    return KeepInBox(np.array(arena["lower"], float), np.array(arena["upper"], float)), out


def test_the_urban_block_layout_is_a_certified_street_grid():
    data = json.loads(LAYOUT.read_text())
    assert data["format"] == 1 and data["platform"] == "quadrotor"
    arena, boxes = _layout_barriers(data)
    np.testing.assert_array_equal(arena.upper - arena.lower, [120.0, 120.0, 40.0])
    start, goal = np.array(data["start"], float), np.array(data["goal"], float)
    buildings = [b for b in boxes if b.size[2] >= 10.0]
    assert len(buildings) >= 8 and sum(abs(b.rotation[0, 1]) > 1e-9 for b in buildings) >= 3
    for b in buildings:  # on the ground, 10 to 35 m tall, inside the arena
        assert b.center[2] - b.half[2] == pytest.approx(0.0)
        assert 10.0 <= b.size[2] <= 35.0
        assert np.all(b.vertices[:, :2] >= arena.lower[:2]) and np.all(
            b.vertices[:, :2] <= arena.upper[:2]
        )
    for i, a in enumerate(buildings):  # streets at least 12 m wide
        for b in buildings[i + 1 :]:
            assert box_box_distance(a, b) >= 12.0
    for b in boxes:  # start and goal in the open, the skybridge included
        assert float(point_box_distance(b, start[None])[0]) > 5.0
        assert float(point_box_distance(b, goal[None])[0]) > 5.0
    assert 9.0 <= start[2] <= 11.0 and np.linalg.norm(goal - start) > 100.0
    x0 = MODEL.hover(start)
    certificate = default_backup(MODEL, dt=0.05)  # the env's: dt 0.05 s, margin 0.2 m
    assert certificate.certify(x0, [arena, *boxes]).all()
    scene = QuadrotorScene(arena, tuple(boxes), (), x0, goal)
    check_quadrotor_start(scene, MODEL, certificate)
    # down the first street at 10 m/s (14.4 m to brake): certified; at the first building's
    # face, 8.5 m ahead, only at a speed that stops short of it (6 m/s: 5.7 m)
    fast = x0.copy()
    fast[3] = 10.0
    assert certificate.certify(fast, [arena, *boxes]).all()
    facing = MODEL.hover(np.array([7.5, 25.0, 10.0]))
    for speed, ok in ((10.0, False), (6.0, True)):
        facing[3] = speed
        assert certificate.certify(facing, [arena, *boxes]).all() == ok

"""Scenes of the quadrotor barrier environment, and the random 3-D scene generator.

A ``QuadrotorScene`` is a keep-in box (the arena, ``fmpc_shield.barriers.KeepInBox``), static
keep-out spheres, rotated ellipsoids and rotated boxes (``Box``: buildings), keep-outs that
shuttle along a segment (``MovingBarrier`` with a 3-D base), barriers that appear during the
episode, a start state and a goal. ``generate_quadrotor_scene`` draws one from a
``QuadrotorSceneConfig`` with a ``numpy.random.Generator`` (deterministic given the generator's
state) and guarantees:

* every obstacle (a moving one: the capsule it sweeps, ``MovingBarrier.envelope``) lies inside
  the arena at least ``min_gap`` from its faces and from every other obstacle (each region
  held in its bounding ball, or the capsule of that ball swept along the segment); a static
  obstacle is a box with probability ``box_fraction`` (sides in ``box_size``, axis-aligned or,
  half of the time, turned by a uniform yaw), placed by the same rejection (its bounding
  ball); with ``box_fraction = 0`` (the default) no number is drawn for it, so a seed gives
  the scene it gave before boxes existed;
* the goal ball of radius ``goal_radius`` lies inside the arena and clears every obstacle
  (moving envelopes and appearing barriers included);
* the start is level at hover thrust with a speed in ``start_speed``, outside every barrier,
  and *certified*: its braking-to-hover box clears every certification barrier at ``t = 0``
  by the margin of the certificate in use (``fmpc_shield.certificates.hover_braking.HoverBraking``,
  the quadrotor's ``default_backup``; ``docs/design/quadrotor.md`` section 7). Starts, then whole
  scenes, are redrawn until this holds, a bounded number of times.

Whether an appearing barrier may actually appear is decided by the environment at the event
time (``fmpc_shield.envs.quadrotor.events``), not here. ``check_quadrotor_start`` checks, where
an episode starts on a given scene, what the generator guarantees by construction (its barriers
meeting the arena and its goal outside them included).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._validate import finite_array
from fmpc_shield.barriers import (
    Box,
    Capsule,
    Ellipsoid,
    KeepInBox,
    MovingBarrier,
    QuadraticKeepOut,
    Sphere,
    rotation_zyx,
)
from fmpc_shield.certificates.backup import BackupPolicy
from fmpc_shield.certificates.box_polytopes import box_sat_gap
from fmpc_shield.envs import scenes as common
from fmpc_shield.envs.quadrotor.config import QuadrotorSceneConfig
from fmpc_shield.envs.scenes import Footprint
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.models.quadrotor import Quadrotor

__all__ = [
    "QuadrotorScene",
    "check_quadrotor_start",
    "flight_envelope",
    "generate_quadrotor_scene",
    "segment_distance_3d",
]

Array = NDArray[np.float64]


#: The kinds a quadrotor scene holds, as its error messages name them.
_KINDS = "Sphere, Ellipsoid or Box"


def _is_3d_keep_out(barrier: object) -> bool:
    """A 3-D keep-out a quadrotor scene holds: a ``QuadraticKeepOut`` on the position or a
    ``Box``."""
    if isinstance(barrier, Box):
        return True
    return isinstance(barrier, QuadraticKeepOut) and barrier.center.shape == (3,)


@dataclass(frozen=True, eq=False)
class QuadrotorScene(common.SceneLayout):
    """One environment layout.

    Attributes:
        arena: the keep-in box, on the position ``z[:3]``.
        static: keep-out spheres, ellipsoids (any 3-D ``QuadraticKeepOut``) and boxes
            (``Box``) that never move.
        moving: keep-out barriers with a 3-D base (one of those) shuttling along a segment.
        x0: start state ``[p, v, alpha, beta, c]`` (``fmpc_shield.models.quadrotor.Quadrotor``).
        goal: goal position (m), shape ``(3,)``.
        appear: ``(time_s, barrier)`` events, sorted by time: a 3-D keep-out barrier scheduled
            to appear at ``time_s`` (the environment decides at that time whether it may).
    """

    arena: KeepInBox

    def __post_init__(self) -> None:
        if not isinstance(self.arena, KeepInBox) or self.arena.lower.shape != (3,):
            raise ArgumentTypeError(
                f"QuadrotorScene: arena must be a 3-D KeepInBox, got {self.arena!r}"
            )
        static = tuple(self.static)
        for i, b in enumerate(static):
            if not _is_3d_keep_out(b):
                raise ArgumentTypeError(
                    f"QuadrotorScene: static[{i}] must be a {_KINDS} (a 3-D "
                    f"QuadraticKeepOut or a Box), got {b!r}"
                )
        moving = tuple(self.moving)
        for i, m in enumerate(moving):
            if not isinstance(m, MovingBarrier) or not _is_3d_keep_out(m.base):
                raise ArgumentTypeError(
                    f"QuadrotorScene: moving[{i}] must be a MovingBarrier with a 3-D base (a "
                    f"{_KINDS}), got {m!r}"
                )
        events = common.appear_events(self.appear, "QuadrotorScene", _is_3d_keep_out, _KINDS)
        object.__setattr__(self, "static", static)
        object.__setattr__(self, "moving", moving)
        object.__setattr__(self, "appear", events)
        object.__setattr__(self, "x0", finite_array(self.x0, "QuadrotorScene: x0", shape=(9,)))
        object.__setattr__(
            self, "goal", finite_array(self.goal, "QuadrotorScene: goal", shape=(3,))
        )


def flight_envelope(model: Quadrotor, x: Array) -> bool:
    """Whether the state ``x`` lies in the model's flight envelope
    (``Quadrotor.in_flight_envelope``: thrust in ``thrust_range``, tilt at most ``tilt_max``,
    up to ``models.quadrotor.ENVELOPE_TOL`` relative, and ``cos(beta) > 0``). Every state the
    certificate certifies does."""
    return model.in_flight_envelope(x)


def segment_distance_3d(a0: Array, a1: Array, b0: Array, b1: Array) -> Array:
    """Distance (m) from the segment ``[a0, a1]`` (``(3,)`` each) to each segment ``[b0, b1]``
    (``(k, 3)`` each): the closest points' parameters minimise a convex quadratic over the
    unit square, clamped edge by edge (C. Ericson, *Real-Time Collision Detection*, 5.1.9)."""
    d1, d2, r = a1 - a0, b1 - b0, a0 - b0
    a, e = float(d1 @ d1), np.einsum("ki,ki->k", d2, d2)
    f, c, b = np.einsum("ki,ki->k", d2, r), r @ d1, d2 @ d1
    tiny = 1e-300
    with np.errstate(divide="ignore", invalid="ignore"):
        if a <= tiny:  # a point
            s = np.zeros_like(e)
            t = np.where(e > tiny, np.clip(f / e, 0.0, 1.0), 0.0)
        else:
            denom = a * e - b * b
            s = np.where(denom > tiny, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
            s = np.where(e > tiny, s, np.clip(-c / a, 0.0, 1.0))
            t = np.where(e > tiny, (b * s + f) / e, 0.0)
            s = np.where(
                t < 0.0,
                np.clip(-c / a, 0.0, 1.0),
                np.where(t > 1.0, np.clip((b - c) / a, 0.0, 1.0), s),
            )
            t = np.clip(t, 0.0, 1.0)
    gap = (a0 + s[:, None] * d1) - (b0 + t[:, None] * d2)
    return np.sqrt(np.einsum("ki,ki->k", gap, gap))


# --------------------------------------------------------------------------------------------
# Generator
# --------------------------------------------------------------------------------------------


def _clear_of(fp: Footprint, placed: list[Footprint], gap: float) -> bool:
    return common.clear_of(fp, placed, gap, segment_distance_3d)


def _inside(arena: KeepInBox, points: Array, clearance: float) -> bool:
    """Every point lies in the box at least ``clearance`` from its faces."""
    return bool(np.all(arena.h(points) >= clearance))


def _unit(rng: np.random.Generator) -> Array:
    """A direction uniform on the sphere."""
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


#: ``box_size`` before ``QuadrotorSceneConfig`` has the key: sides (m) of a drawn box.
_BOX_SIZE = (1.0, 6.0)


def _draw_box(rng: np.random.Generator, cfg: QuadrotorSceneConfig, center: Array) -> Box:
    """A box of sides uniform in ``box_size``, axis-aligned or (half of the time) yawed."""
    size = rng.uniform(*getattr(cfg, "box_size", _BOX_SIZE), size=3)
    yaw = 0.0 if rng.uniform() < 0.5 else rng.uniform(-np.pi, np.pi)
    return Box(center, size, rotation_zyx(yaw))


def _draw_shape(rng: np.random.Generator, cfg: QuadrotorSceneConfig, center: Array, sphere: bool):
    # no draw for the box's coin without boxes: the scenes of before, bit for bit
    boxes = float(getattr(cfg, "box_fraction", 0.0))
    if not sphere and boxes > 0.0 and rng.uniform() < boxes:
        return _draw_box(rng, cfg, center)
    if sphere or rng.uniform() >= cfg.ellipsoid_fraction:
        return Sphere(center, rng.uniform(*cfg.sphere_radius))
    axes = rng.uniform(*cfg.ellipsoid_semi_axes, size=3)
    angles = rng.uniform([-np.pi, -np.pi / 2, -np.pi], [np.pi, np.pi / 2, np.pi])
    return Ellipsoid(center, axes, rotation_zyx(*angles))


def _place(
    rng: np.random.Generator,
    cfg: QuadrotorSceneConfig,
    arena: KeepInBox,
    placed: list[Footprint],
    *,
    moving: bool,
    sphere: bool,
    tries: int,
) -> tuple[QuadraticKeepOut | Box | MovingBarrier, Footprint] | None:
    """Draw an obstacle clear of ``placed`` and of the arena's faces, or ``None``."""
    for _ in range(tries):
        center = rng.uniform(arena.lower, arena.upper)
        shape = _draw_shape(rng, cfg, center, sphere or moving)
        radius, end = shape.bounding_radius, center
        item: QuadraticKeepOut | Box | MovingBarrier = shape
        if moving:
            length = rng.uniform(*cfg.moving_segment)
            end = center + length * _unit(rng)
            item = common.shuttle(rng, cfg, shape, end, length)
        fp = Footprint(center, end, radius)
        # a capsule lies in the (convex) box iff both of its end balls do
        if _inside(arena, np.stack([center, end]), radius + cfg.min_gap) and _clear_of(
            fp, placed, cfg.min_gap
        ):
            return item, fp
    return None


def generate_quadrotor_scene(
    rng: np.random.Generator,
    config: QuadrotorSceneConfig | None = None,
    model: Quadrotor | None = None,
    *,
    dt: float = 0.05,
    max_scene_tries: int = 50,
    max_start_tries: int = 200,
    max_place_tries: int = 200,
    backup: BackupPolicy | None = None,
) -> QuadrotorScene:
    """Draw a scene whose start is certified (module docstring for the guarantees).

    Order of the draws: the obstacles one by one (rejection against the arena's faces and the
    ones already placed), the appearing barriers (spheres, placed like obstacles), then the
    start (position uniform in the arena, velocity uniform in direction with a speed in
    ``start_speed``, level at hover thrust) until it is certified, then the goal (uniform in
    the arena at a distance in ``goal_distance``, its ball clear of all). A failure at any
    stage redraws the whole scene.

    Args:
        rng: the only source of randomness; the same generator state gives the same scene.
        config: what to draw (default ``QuadrotorSceneConfig()``).
        model: the quadrotor (default ``Quadrotor()``).
        dt: the control period (s) of the default certificate.
        max_scene_tries: whole scenes to draw before giving up.
        max_start_tries: starts to draw per scene before redrawing the scene.
        max_place_tries: positions to draw per obstacle (and per goal) before redrawing.
        backup: the certificate the start must be certified by (an environment passes the one
            in use); default ``default_backup(model, dt=dt, margin=config.margin)``.

    Raises:
        RuntimeError: no scene with a certified start and a clear goal within the tries.
    """
    tries = (max_scene_tries, max_start_tries, max_place_tries)
    cfg, model, dt, tries, backup = common.generator_arguments(
        rng, config, QuadrotorSceneConfig, model, Quadrotor, dt=dt, tries=tries, backup=backup
    )
    arena = cfg.arena()
    for _ in range(tries[0]):
        scene = _try_scene(rng, cfg, model, arena, backup, tries[1], tries[2])
        if scene is not None:
            return scene
    raise RuntimeError(
        f"generate_quadrotor_scene: no scene with a certified start and a clear goal in "
        f"{tries[0]} tries ({tries[1]} starts each); the arena may be too crowded for "
        f"n_obstacles={cfg.n_obstacles}, sphere_radius={cfg.sphere_radius}, "
        f"min_gap={cfg.min_gap}"
    )


def _try_scene(
    rng: np.random.Generator,
    cfg: QuadrotorSceneConfig,
    model: Quadrotor,
    arena: KeepInBox,
    backup: BackupPolicy,
    max_start_tries: int,
    max_place_tries: int,
) -> QuadrotorScene | None:
    """One scene (the draws in ``generate_quadrotor_scene``'s order), or None when a stage
    failed."""

    def place(placed: list[Footprint], moving: bool, extra: bool) -> tuple[Any, Footprint] | None:
        return _place(rng, cfg, arena, placed, moving=moving, sphere=extra, tries=max_place_tries)

    obstacles = common.place_obstacles(rng, cfg, cfg.n_appear if cfg.appear else 0, place)
    if obstacles is None:
        return None
    placed, static, moving, appearing = obstacles
    events = tuple((float(rng.uniform(*cfg.appear_time)), b) for b in appearing)

    def draw_start() -> tuple[Array, Array]:
        p = rng.uniform(arena.lower, arena.upper)
        v = rng.uniform(*cfg.start_speed) * _unit(rng)
        return p, np.concatenate([p, v, [0.0, 0.0, model.gravity]])

    def goal_clear(goal: Array) -> bool:
        r = cfg.goal_radius
        return _inside(arena, goal[None], r) and _clear_of(Footprint(goal, goal, r), placed, 0.0)

    # the start outside and certified against each moving barrier's whole envelope: then it is
    # certified against its known motion too (what the episode certifies with, KnownMotion)
    cert = (arena, *static, *(m.envelope() for m in moving))
    start = common.certified_start(draw_start, cert, backup, max_start_tries)
    if start is None:
        return None
    goal = common.draw_goal(
        lambda: rng.uniform(arena.lower, arena.upper),
        goal_clear,
        start[0],
        cfg.goal_distance,
        max_place_tries,
    )
    if goal is None:
        return None
    return QuadrotorScene(arena, tuple(static), tuple(moving), start[1], goal, events)


def _meets_box(arena: KeepInBox, region: Any) -> bool:
    """Whether the keep-out ``region`` (a ``QuadraticKeepOut``, a ``Box``, or a ``Capsule``: a
    moving barrier's envelope) has a point inside ``arena``. Two boxes meet iff no separating
    axis has a positive gap (``box_sat_gap``). An ellipsoid meets the box iff the least
    of ``(p - c)^T E (p - c)`` over the box is below 1 (rounding taken to meet): the least lies
    inside one face (the box's interior, a facet, an edge or a corner), where it is the minimum
    over the face's span with the fixed coordinates at their bounds, so the least over the
    3^3 faces of those minima that fall inside the box is exact."""
    lo, hi = arena.lower, arena.upper
    if isinstance(region, Box):
        return box_sat_gap(lo, hi, region.center, region.rotation, region.half, np.inf) <= 0.0
    if isinstance(region, Capsule):
        return common.capsule_meets(
            lambda p: np.linalg.norm(p - np.clip(p, lo, hi), axis=-1), region
        )
    c, E = region.center, region.E
    if np.all((lo < c) & (c < hi)):
        return True
    best = np.inf
    for face in itertools.product((None, 0, 1), repeat=3):
        fixed = [i for i, f in enumerate(face) if f is not None]
        free = [i for i, f in enumerate(face) if f is None]
        p = c.copy()
        p[fixed] = [(lo, hi)[face[i]][i] for i in fixed]
        if free:  # the free coordinates minimise the form given the fixed ones
            d = p[fixed] - c[fixed]
            p[free] = c[free] - np.linalg.solve(E[np.ix_(free, free)], E[np.ix_(free, fixed)] @ d)
            if np.any(p[free] < lo[free]) or np.any(p[free] > hi[free]):
                continue
        best = min(best, float((p - c) @ E @ (p - c)))
    return best < 1.0 + 1e-9


def check_quadrotor_start(
    scene: QuadrotorScene, model: Quadrotor, certificate: BackupPolicy
) -> None:
    """Check that an episode can start on ``scene`` (a scene given from outside).

    Raises:
        ValueError: naming the rule broken: the start or the goal outside the arena; the start
            outside the flight envelope (``flight_envelope``: thrust in ``thrust_range``, tilt
            at most ``tilt_max``, ``cos(beta) > 0``); the start inside a barrier (moving ones
            where they are at ``t = 0``); a barrier wholly outside the arena or the goal
            inside one (``check_scene_regions``); or no backup option of ``certificate``
            certified at the start (against the static barriers and the known motion of the
            moving ones from ``t = 0``, with its margin).
    """
    x0 = scene.x0
    if not flight_envelope(model, x0):
        raise InvalidArgumentError(
            f"QuadrotorScene: the start must lie in the flight envelope (thrust x0[8] in "
            f"{model.thrust_range} m/s^2, tilt at most {model.tilt_max:.6g} rad, "
            f"cos(x0[7]) > 0), got thrust "
            f"{x0[8]:.6g} and attitude (alpha, beta) = ({x0[6]:.6g}, {x0[7]:.6g})"
        )
    common.check_start_barriers(
        scene,
        x0[:3],
        model.to_flat(x0),
        certificate,
        owner="QuadrotorScene",
        where="x0[:3]",
        plant="quadrotor",
        meets_arena=partial(_meets_box, scene.arena),
    )

"""Scenes of the Ackermann barrier environment, and the random scene generator.

A ``Scene`` is a keep-in arena (the paper's keep-in ellipse, eq. 8, or a keep-in convex
polygon), static keep-out circles, ellipses (eq. 17) and convex polygons, barriers that
shuttle along a segment (``MovingBarrier``), barriers that appear during the episode, a start
state and a goal. ``generate_scene`` draws one from a
``SceneConfig`` with a ``numpy.random.Generator`` (deterministic given the generator's state)
and guarantees:

* every obstacle (a moving one: the capsule it sweeps) lies inside the arena, at least
  ``min_gap`` from the arena boundary and from every other obstacle;
* the goal disc of radius ``goal_radius`` clears every barrier (moving envelopes and appearing
  barriers included) and lies inside the arena;
* the start lies outside every barrier and is *certified*: at least one of the car's two
  backup circles clears every certification barrier at ``t = 0`` by ``margin`` (the car's
  default backup policy, ``fmpc_shield.certificates.backup.default_backup``; see
  ``docs/design/safety.md``). Starts, then whole scenes, are redrawn until this holds, a
  bounded number of times.

``SceneConfig`` (``fmpc_shield.envs.car.config``) says what is drawn (polygons:
``fmpc_shield.envs.car.polygon_draws``); the distances come from ``fmpc_shield.envs.geometry``
and what an arena is asked from ``fmpc_shield.envs.car.arena``.

Whether an appearing barrier may actually appear is decided by the environment at the event
time (it must not revoke the car's certificate), not here.

``Scene`` checks each ellipse's conditioning (``MIN_AXIS_RATIO``) where a scene enters;
``check_start`` checks, where an episode starts on a given scene, what ``generate_scene``
guarantees by construction: the start speed in the car's range, the start and goal inside the
arena, the start outside every barrier, every barrier meeting the arena, the goal outside every
barrier, and the start certified by the certificate in use.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._validate import finite_array
from fmpc_shield.barriers import (
    Barrier,
    Circle,
    ConvexPolygon,
    Ellipse,
    KeepInEllipse,
    KeepInPolygon,
    MovingBarrier,
    QuadraticKeepOut,
    rotation,
)
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.barriers.ellipse_distance import MIN_EIGENVALUE_RATIO
from fmpc_shield.certificates.backup import BackupPolicy
from fmpc_shield.envs import scenes as common
from fmpc_shield.envs.car.arena import meets_arena
from fmpc_shield.envs.car.config import SceneConfig
from fmpc_shield.envs.car.polygon_draws import draw_polygon
from fmpc_shield.envs.geometry import distance_to_ellipse, segment_distance
from fmpc_shield.envs.scenes import Footprint
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.scenarios import paper_scenario

__all__ = ["MIN_AXIS_RATIO", "Scene", "check_start", "generate_scene", "paper_scene"]

Array = NDArray[np.float64]

#: Least ratio of an ellipse's minor to major semi-axis a scene accepts: a factor 10 clear of
#: what the backup certificate's ellipse distance bounds support
#: (``fmpc_shield.barriers.ellipse_distance.MIN_EIGENVALUE_RATIO``, an eigenvalue ratio).
MIN_AXIS_RATIO = 10.0 * float(np.sqrt(MIN_EIGENVALUE_RATIO))


def _check_conditioning(barrier: QuadraticKeepOut | KeepInEllipse, where: str) -> None:
    """The region's minor/major semi-axis ratio, from its shape matrix ``E``, is at least
    ``MIN_AXIS_RATIO``."""
    lam = np.linalg.eigvalsh(barrier.E)  # 1 / a_major^2, 1 / a_minor^2
    ratio = float(np.sqrt(lam[0] / lam[1]))
    if not ratio >= MIN_AXIS_RATIO * (1.0 - 1e-5):  # the eigenvalues' rounding
        raise InvalidArgumentError(
            f"Scene: {where} has semi-axes {1.0 / np.sqrt(lam[0]):.6g} and "
            f"{1.0 / np.sqrt(lam[1]):.6g} m, a minor/major ratio of {ratio:.3g}; the backup "
            f"certificate supports ellipses with a ratio of at least {MIN_AXIS_RATIO:g} (a "
            f"shape matrix with condition number at most {MIN_AXIS_RATIO**-2:.0e})"
        )


@barrier_capability("scene shape check")
def _check_shape(barrier: Barrier, where: str) -> None:
    """Raise unless the backup certificate supports ``barrier``'s shape."""


_check_shape.register(QuadraticKeepOut, _check_conditioning)
_check_shape.register(KeepInEllipse, _check_conditioning)
_check_shape.register(ConvexPolygon, lambda barrier, where: None)  # any convex outline
_check_shape.register(KeepInPolygon, lambda barrier, where: None)

#: The keep-out kinds of a car scene (static, a moving one's base, appearing), on ``p``
#: ``(2,)``, and its arenas.
KEEP_OUT, ARENAS = (QuadraticKeepOut, ConvexPolygon), (KeepInEllipse, KeepInPolygon)
_KEEP_OUT_NAMES = "Circle, Ellipse or ConvexPolygon"


def _is_keep_out(barrier: object) -> bool:
    """A planar keep-out of ``KEEP_OUT`` (a sphere is a 3-D ``QuadraticKeepOut``)."""
    return isinstance(barrier, KEEP_OUT) and barrier.center.shape == (2,)


@dataclass(frozen=True, eq=False)
class Scene(common.SceneLayout):
    """One environment layout.

    Attributes:
        arena: keep-in ellipse (eq. 8) or keep-in convex polygon.
        static: keep-out circles, ellipses (eq. 17) and convex polygons that never move.
        moving: keep-out barriers shuttling along a segment (a circle, an ellipse or a
            polygon as the base).
        x0: start state ``[px, py, theta, s]``.
        goal: goal position (m), shape ``(2,)``.
        appear: ``(time_s, barrier)`` events, sorted by time: a keep-out barrier scheduled to
            appear at ``time_s`` (the environment decides at that time whether it may).
    """

    arena: KeepInEllipse | KeepInPolygon

    def __post_init__(self) -> None:
        if not isinstance(self.arena, ARENAS):
            raise ArgumentTypeError(
                f"Scene: arena must be a KeepInEllipse or KeepInPolygon, got {type(self.arena)}"
            )
        static = tuple(self.static)
        for i, b in enumerate(static):
            if not _is_keep_out(b):
                raise ArgumentTypeError(
                    f"Scene: static[{i}] must be a {_KEEP_OUT_NAMES}, got {b!r}"
                )
        moving = tuple(self.moving)
        for i, m in enumerate(moving):
            if not isinstance(m, MovingBarrier) or not _is_keep_out(m.base):
                raise ArgumentTypeError(
                    f"Scene: moving[{i}] must be a MovingBarrier whose base is a "
                    f"{_KEEP_OUT_NAMES}, got {m!r}"
                )
        events = common.appear_events(
            self.appear, "Scene", _is_keep_out, _KEEP_OUT_NAMES, _check_shape
        )
        _check_shape(self.arena, "arena")
        for what, items in (("static", static), ("moving", [m.base for m in moving])):
            for i, b in enumerate(items):
                _check_shape(b, f"{what}[{i}]")
        object.__setattr__(self, "static", static)
        object.__setattr__(self, "moving", moving)
        object.__setattr__(self, "appear", events)
        object.__setattr__(self, "x0", finite_array(self.x0, "Scene: x0", shape=(4,)))
        object.__setattr__(self, "goal", finite_array(self.goal, "Scene: goal", shape=(2,)))


def paper_scene() -> Scene:
    """The paper's fixed static scene (``fmpc_shield.scenarios.paper_scenario``, eq. 17)."""
    sc = paper_scenario()
    return Scene(sc.arena, tuple(sc.obstacles), (), sc.x0, sc.goal, ())


# --------------------------------------------------------------------------------------------
# Generator
# --------------------------------------------------------------------------------------------


def _uniform_in_ellipse(rng: np.random.Generator, arena: KeepInEllipse) -> Array:
    """A point drawn uniformly from the arena ellipse (polar map, no rejection)."""
    radius = np.sqrt(rng.uniform())
    phi = rng.uniform(0.0, 2.0 * np.pi)
    local = arena.semi_axes * radius * np.array([np.cos(phi), np.sin(phi)])
    return arena.center + rotation(arena.angle) @ local


def _inside_with_clearance(arena: KeepInEllipse, points: Array, clearance: Array) -> Array:
    """``points`` lie inside ``arena`` at least ``clearance`` (m) from its boundary."""
    inside = arena.h(points) > 0.0
    dist = distance_to_ellipse(points, arena.center, arena.semi_axes, arena.angle)
    return inside & (dist >= clearance)


def _clear_of(fp: Footprint, placed: list[Footprint], gap: float) -> bool:
    return common.clear_of(fp, placed, gap, segment_distance)


def _draw_shape(
    rng: np.random.Generator, cfg: SceneConfig, center: Array
) -> QuadraticKeepOut | ConvexPolygon:
    # with polygon_fraction = 0 no draw is spent: every seed gives the scene it gave before
    if cfg.polygon_fraction > 0.0 and rng.uniform() < cfg.polygon_fraction:
        return draw_polygon(rng, cfg, center)
    if rng.uniform() < cfg.ellipse_fraction:
        axes = rng.uniform(*cfg.ellipse_semi_axes, size=2)
        return Ellipse(center, axes, rng.uniform(0.0, np.pi))
    return Circle(center, rng.uniform(*cfg.circle_radius))


def _place(
    rng: np.random.Generator,
    cfg: SceneConfig,
    arena: KeepInEllipse,
    placed: list[Footprint],
    *,
    moving: bool,
    circle_only: bool,
    tries: int,
) -> tuple[QuadraticKeepOut | ConvexPolygon | MovingBarrier, Footprint] | None:
    """Draw an obstacle clear of ``placed`` and of the arena wall, or ``None`` after ``tries``."""
    for _ in range(tries):
        center = _uniform_in_ellipse(rng, arena)
        if circle_only:
            shape: QuadraticKeepOut | ConvexPolygon = Circle(
                center, rng.uniform(*cfg.circle_radius)
            )
        else:
            shape = _draw_shape(rng, cfg, center)
        center = shape.center  # a polygon's centroid (the point it moves about), as computed
        radius = shape.bounding_radius
        end = center
        item: QuadraticKeepOut | ConvexPolygon | MovingBarrier = shape
        if moving:
            length = rng.uniform(*cfg.moving_segment)
            heading = rng.uniform(0.0, 2.0 * np.pi)
            end = center + length * np.array([np.cos(heading), np.sin(heading)])
            item = common.shuttle(rng, cfg, shape, end, length)
        fp = Footprint(center, end, radius)
        # A capsule lies in the (convex) arena iff both of its end discs do.
        ends = np.stack([center, end])
        if not np.all(_inside_with_clearance(arena, ends, np.full(2, radius + cfg.min_gap))):
            continue
        if _clear_of(fp, placed, cfg.min_gap):
            return item, fp
    return None


def _goal_clear(
    goal: Array, goal_radius: float, arena: KeepInEllipse, footprints: list[Footprint]
) -> bool:
    """The goal disc lies in the arena and clears every footprint (no contact)."""
    if not _inside_with_clearance(arena, goal[None], np.array([goal_radius]))[0]:
        return False
    return _clear_of(Footprint(goal, goal, goal_radius), footprints, 0.0)


def generate_scene(
    rng: np.random.Generator,
    config: SceneConfig | None = None,
    model: Ackermann | None = None,
    *,
    dt: float = 0.05,
    max_scene_tries: int = 50,
    max_start_tries: int = 200,
    max_place_tries: int = 200,
    backup: BackupPolicy | None = None,
) -> Scene:
    """Draw a scene whose start is certified (module docstring for the guarantees).

    Order of the draws: the obstacles one by one (rejection against the arena wall and the ones
    already placed, using each obstacle's bounding disc, or the capsule a moving one sweeps),
    the appearing barriers (circles, placed like obstacles), then the start (position uniform in
    the arena, heading uniform, speed uniform in ``start_speed``) until it is certified, then
    the goal (uniform in the arena at a distance in ``goal_distance``, its disc clear of all).
    A failure at any stage redraws the whole scene.

    Args:
        rng: the only source of randomness; the same generator state gives the same scene.
        config: what to draw (default ``SceneConfig()``).
        model: the car (default ``Ackermann()``): its speed box bounds ``start_speed`` and
            ``moving_speed_max``, and its turning radius sets the backup circles.
        dt: the control period (s) of the backup policy that certifies the start
            (``default_backup(model, dt=dt, margin=config.margin)``).
        max_scene_tries: whole scenes to draw before giving up.
        max_start_tries: starts to draw per scene before redrawing the scene.
        max_place_tries: positions to draw per obstacle (and per goal) before redrawing.
        backup: the certificate the start must be certified by (an environment passes the
            one in use, e.g. a shield's); default ``default_backup(model, dt=dt,
            margin=config.margin)``.

    Raises:
        RuntimeError: no scene with a certified start and a clear goal within the tries.
    """
    tries = (max_scene_tries, max_start_tries, max_place_tries)
    cfg, model, dt, tries, backup = common.generator_arguments(
        rng, config, SceneConfig, model, Ackermann, dt=dt, tries=tries, backup=backup
    )
    max_scene_tries, max_start_tries, max_place_tries = tries
    s_lo, s_hi = model.speed_range
    if cfg.start_speed[0] < s_lo or cfg.start_speed[1] > s_hi:
        raise InvalidArgumentError(
            f"SceneConfig.start_speed must lie in the car's speed box [{s_lo}, {s_hi}], "
            f"got {cfg.start_speed}"
        )
    if cfg.moving and cfg.moving_speed_max >= s_lo:
        raise InvalidArgumentError(
            f"SceneConfig.moving_speed_max must be below the car's minimum speed {s_lo} m/s, "
            f"got {cfg.moving_speed_max}"
        )

    arena = cfg.arena()
    for _ in range(max_scene_tries):
        scene = _try_scene(rng, cfg, arena, backup, max_start_tries, max_place_tries)
        if scene is not None:
            return scene
    raise RuntimeError(
        f"generate_scene: no scene with a certified start and a clear goal in {max_scene_tries} "
        f"tries ({max_start_tries} starts each); the arena may be too crowded for "
        f"n_obstacles={cfg.n_obstacles}, circle_radius={cfg.circle_radius}, "
        f"min_gap={cfg.min_gap}"
    )


def _try_scene(
    rng: np.random.Generator,
    cfg: SceneConfig,
    arena: KeepInEllipse,
    backup: BackupPolicy,
    max_start_tries: int,
    max_place_tries: int,
) -> Scene | None:
    """One scene (the draws in ``generate_scene``'s order), or None when a stage failed."""

    def place(placed: list[Footprint], moving: bool, extra: bool) -> tuple[Any, Footprint] | None:
        out = _place(
            rng, cfg, arena, placed, moving=moving, circle_only=extra, tries=max_place_tries
        )
        if out is None or not extra:
            return out
        # an appearing barrier: its time is drawn as soon as it is placed
        return (float(rng.uniform(*cfg.appear_time)), out[0]), out[1]

    obstacles = common.place_obstacles(rng, cfg, cfg.n_appear if cfg.appear else 0, place)
    if obstacles is None:
        return None
    placed, static, moving, events = obstacles

    def draw_start() -> tuple[Array, Array]:
        p = _uniform_in_ellipse(rng, arena)
        x0 = np.array([p[0], p[1], rng.uniform(-np.pi, np.pi), rng.uniform(*cfg.start_speed)])
        return p, x0

    # the start outside and certified against each moving barrier's whole envelope: then it is
    # certified against its known motion too (what the episode certifies with, KnownMotion)
    cert = (arena, *static, *(m.envelope() for m in moving))
    start = common.certified_start(draw_start, cert, backup, max_start_tries)
    if start is None:
        return None
    goal = common.draw_goal(
        lambda: _uniform_in_ellipse(rng, arena),
        lambda goal: _goal_clear(goal, cfg.goal_radius, arena, placed),
        start[0],
        cfg.goal_distance,
        max_place_tries,
    )
    if goal is None:
        return None
    return Scene(arena, tuple(static), tuple(moving), start[1], goal, tuple(events))


def check_start(scene: Scene, model: Ackermann, certificate: BackupPolicy) -> None:
    """Check that an episode can start on ``scene`` (a scene given from outside).

    Raises:
        ValueError: naming the rule broken: the start speed ``x0[3]`` outside the car's
            ``speed_range``; the start or the goal outside the arena; the start inside a
            barrier (moving ones where they are at ``t = 0``); a barrier wholly outside the
            arena or the goal inside one (``check_scene_regions``); or no backup option of
            ``certificate`` certified at the start (against the static barriers and the
            known motion of the moving ones from ``t = 0``, with the certificate's margin).
    """
    x0 = scene.x0
    s_lo, s_hi = model.speed_range
    if not s_lo <= x0[3] <= s_hi:
        raise InvalidArgumentError(
            f"Scene: the start speed x0[3] must lie in the car's speed range [{s_lo}, {s_hi}] "
            f"m/s, got {x0[3]}"
        )
    meets = partial(meets_arena, scene.arena)
    common.check_start_barriers(
        scene,
        x0[:2],
        x0,
        certificate,
        owner="Scene",
        where="x0[:2]",
        plant="car",
        meets_arena=meets,
    )

"""What the car's and the quadrotor's scenes share: the barrier schedule, footprints, checks.

Both scene types (``fmpc_shield.envs.car.scenes.Scene``, ``fmpc_shield.envs.quadrotor.scenes.
QuadrotorScene``) hold an arena, static and moving keep-out barriers and appear events, and
read them over time the same way (``SceneLayout``). Both generators place obstacles by
rejection, each held in a capsule (``Footprint``, ``clear_of``: the dimension enters only
through the segment distance), and validate their arguments alike (``generator_arguments``).
A scene given from outside is checked at the start of an episode by the same rules
(``check_start_barriers``): start and goal inside the arena, the start outside every barrier,
every barrier meeting the arena (a moving one: the region it sweeps), the goal outside every
barrier, and the start certified by the certificate in use. A certificate reads a moving barrier
as its known motion from the time asked (``SceneLayout.certification_barriers``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._validate import nonnegative_float, positive_float, positive_int
from fmpc_shield.barriers import Barrier, Capsule, ConvexPolygon, KnownMotion, MovingBarrier
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.barriers.timed import TimedBarrier
from fmpc_shield.certificates.backup import BackupPolicy, default_backup
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = [
    "Footprint",
    "SceneLayout",
    "appear_events",
    "capsule_meets",
    "certified_start",
    "check_start_barriers",
    "clear_of",
    "draw_goal",
    "generator_arguments",
    "place_obstacles",
    "requested_scene",
    "shuttle",
]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class SceneLayout:
    """The fields of a scene and its barriers at a time (the base of ``Scene`` and
    ``QuadrotorScene``, which check the fields in their ``__post_init__``).

    Attributes:
        arena: the keep-in barrier.
        static: keep-out barriers that never move.
        moving: keep-out barriers shuttling along a segment.
        x0: start state.
        goal: goal position (m).
        appear: ``(time_s, barrier)`` events, sorted by time: a keep-out barrier scheduled to
            appear at ``time_s`` (the environment decides at that time whether it may).
    """

    arena: Any
    static: tuple[Barrier, ...]
    moving: tuple[MovingBarrier, ...]
    x0: Array
    goal: Array
    appear: tuple[tuple[float, Barrier], ...] = ()

    def scheduled(self, t: float) -> tuple[Barrier, ...]:
        """Barriers whose appear event is scheduled at or before ``t`` (s)."""
        return tuple(b for time, b in self.appear if time <= t)

    def barriers_at(
        self, t: float, appeared: Sequence[Barrier] | None = None
    ) -> tuple[Barrier, ...]:
        """The barriers as they are at time ``t`` (s): arena, static, moving at ``t``, appeared.

        ``appeared`` is the barriers that have appeared so far (the environment's record,
        since it may postpone or skip events); ``None`` takes the schedule, ``scheduled(t)``.
        """
        extra = self.scheduled(t) if appeared is None else tuple(appeared)
        return (self.arena, *self.static, *(m.at(t) for m in self.moving), *extra)

    def certification_barriers(
        self, t: float, appeared: Sequence[Barrier] | None = None
    ) -> tuple[Barrier | TimedBarrier, ...]:
        """What a backup option must clear from ``t`` (s) on: arena, static, each moving one
        seen from ``t`` (``KnownMotion(m, now=t)``: a backup's finite pieces clear what it
        occupies then, the part flown for ever its envelope), appeared (``barriers_at``)."""
        extra = self.scheduled(t) if appeared is None else tuple(appeared)
        return (self.arena, *self.static, *self.known_motion(t), *extra)

    def known_motion(self, t: float) -> tuple[KnownMotion, ...]:
        """Each moving barrier as ``KnownMotion(m, now=t)``."""
        return tuple(KnownMotion(m, now=t) for m in self.moving)


def appear_events(
    appear: Sequence[Any],
    owner: str,
    is_barrier: Callable[[object], bool],
    kinds: str,
    check: Callable[[Any, str], None] | None = None,
) -> tuple[tuple[float, Barrier], ...]:
    """The appear events as ``(time_s, barrier)`` pairs sorted by time; ``TypeError`` for an
    event that is not a pair with a barrier ``is_barrier`` accepts (``kinds`` names them).
    ``check(barrier, "appear[i]")``, if given, vets each barrier further (raising)."""
    events = []
    for i, event in enumerate(appear):
        if len(event) != 2 or not is_barrier(event[1]):
            raise ArgumentTypeError(
                f"{owner}: appear[{i}] must be a (time_s, {kinds}) pair, got {event!r}"
            )
        if check is not None:
            check(event[1], f"appear[{i}]")
        events.append((nonnegative_float(event[0], f"{owner}: appear[{i}] time"), event[1]))
    events.sort(key=lambda e: e[0])
    return tuple(events)


@dataclass(frozen=True)
class Footprint:
    """A placed region held in a capsule: the points within ``radius`` of ``[a, b]``."""

    a: Array
    b: Array
    radius: float


def clear_of(
    fp: Footprint,
    placed: list[Footprint],
    gap: float,
    segment_distance: Callable[[Array, Array, Array, Array], Array],
) -> bool:
    """``fp`` clears every footprint of ``placed`` by ``gap`` (m); ``segment_distance`` is the
    distance from one segment to each of ``k`` (the plane's or space's)."""
    if not placed:
        return True
    a = np.stack([q.a for q in placed])
    b = np.stack([q.b for q in placed])
    r = np.array([q.radius for q in placed])
    return bool(np.all(segment_distance(fp.a, fp.b, a, b) >= fp.radius + r + gap))


#: ``place(placed, moving, extra)``: an obstacle (moving or not; ``extra``: one of those drawn
#: after the obstacles) and its footprint, clear of ``placed``, or None when none was found.
Place = Callable[[list[Footprint], bool, bool], "tuple[Any, Footprint] | None"]


def place_obstacles(
    rng: np.random.Generator, cfg: Any, n_extra: int, place: Place
) -> tuple[list[Footprint], list[Any], list[Any], list[Any]] | None:
    """Draw how many obstacles (``cfg.n_obstacles``) and how many of them move
    (``cfg.moving_fraction``, at least one when ``cfg.moving``), then place them, the moving
    ones first, and ``n_extra`` more after them, each clear of those before it.

    Returns:
        ``(footprints, static, moving, extra)``, or None when one could not be placed.
    """
    n = int(rng.integers(cfg.n_obstacles[0], cfg.n_obstacles[1] + 1))
    n_moving = min(n, max(1, round(cfg.moving_fraction * n))) if cfg.moving else 0
    placed: list[Footprint] = []
    items: list[Any] = []
    for i in range(n + n_extra):
        out = place(placed, i < n_moving, i >= n)
        if out is None:
            return None
        item, fp = out
        placed.append(fp)
        items.append(item)
    return placed, items[n_moving:n], items[:n_moving], items[n:]


def shuttle(
    rng: np.random.Generator, cfg: Any, shape: Barrier, end: Array, length: float
) -> MovingBarrier:
    """``shape`` shuttling to ``end`` (``length`` m away) and back, at a speed drawn up to
    ``cfg.moving_speed_max``, from a random phase."""
    speed = rng.uniform(0.5, 1.0) * cfg.moving_speed_max
    return MovingBarrier(
        shape, end, period=np.pi * length / speed, phase=rng.uniform(0.0, 2.0 * np.pi)
    )


def certified_start(
    draw: Callable[[], tuple[Array, Array]],
    cert: Sequence[Barrier],
    backup: BackupPolicy,
    tries: int,
) -> tuple[Array, Array] | None:
    """The first ``(p, x0) = draw()`` of ``tries`` whose state lies outside every barrier of
    ``cert`` and has a certified backup option against them, or None."""
    for _ in range(tries):
        p, x0 = draw()
        if min(float(b.h(x0)) for b in cert) <= 0.0 or not np.any(backup.certify(x0, cert)):
            continue
        return p, x0
    return None


def draw_goal(
    draw: Callable[[], Array],
    clear: Callable[[Array], bool],
    start: Array,
    distance: tuple[float, float],
    tries: int,
) -> Array | None:
    """The first point ``draw()`` of ``tries`` within ``distance`` (a range, m) of ``start``
    that ``clear`` accepts (its goal region in the arena, clear of every footprint), or None."""
    lo, hi = distance
    for _ in range(tries):
        goal = draw()
        if lo <= float(np.linalg.norm(goal - start)) <= hi and clear(goal):
            return goal
    return None


def generator_arguments(
    rng: object,
    config: Any,
    config_type: type,
    model: Any,
    model_type: type,
    *,
    dt: float,
    tries: tuple[int, int, int],
    backup: BackupPolicy | None,
) -> tuple[Any, Any, float, tuple[int, int, int], BackupPolicy]:
    """A generator's arguments checked, defaults filled in: ``(config, model, dt, (scene,
    start, place) tries, backup)``; ``backup`` defaults to the model's ``default_backup`` at
    ``dt`` with the config's margin."""
    if not isinstance(rng, np.random.Generator):
        raise ArgumentTypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    cfg = config_type() if config is None else config
    if not isinstance(cfg, config_type):
        raise ArgumentTypeError(
            f"config must be a {config_type.__name__}, got {type(cfg).__name__}"
        )
    model = model_type() if model is None else model
    if not isinstance(model, model_type):
        raise ArgumentTypeError(
            f"model must be {'an' if model_type.__name__[0] in 'AEIOU' else 'a'} "
            f"{model_type.__name__}, got {type(model).__name__}"
        )
    names = ("max_scene_tries", "max_start_tries", "max_place_tries")
    checked = tuple(positive_int(v, name) for v, name in zip(tries, names, strict=True))
    dt = positive_float(dt, "dt")
    if backup is None:
        backup = default_backup(model, dt=dt, margin=cfg.margin)
    elif not isinstance(backup, BackupPolicy):
        raise ArgumentTypeError(f"backup must be a BackupPolicy, got {type(backup).__name__}")
    return cfg, model, dt, checked, backup  # type: ignore[return-value]


def capsule_meets(distance: Callable[[Array], Array], capsule: Capsule, n: int = 33) -> bool:
    """Whether ``capsule`` comes closer than its radius to a convex set whose distance function
    (0 inside, over leading axes) is ``distance``. Along the segment the distance is convex, so
    its minimum lies within a step of the least of ``n`` samples: four grids, each over the two
    steps about the last one's least, bracket it to ``length / 2e5``; a sample within the
    radius says True, the least minus half a step times the length beyond it False (the
    distance is 1-Lipschitz), and what the last grid cannot tell is taken to meet."""
    a, seg, r = capsule.start, capsule.end - capsule.start, capsule.radius
    length, lo, hi = float(np.linalg.norm(seg)), 0.0, 1.0
    for _ in range(4):
        t = np.linspace(lo, hi, n)
        d = distance(a + t[:, None] * seg)
        k = int(np.argmin(d))
        step = (hi - lo) / (n - 1)
        if d[k] < r:
            return True
        if d[k] - 0.5 * step * length >= r:
            return False
        lo, hi = float(t[max(k - 1, 0)]), float(t[min(k + 1, n - 1)])
    return True


def _regions(scene: Any) -> list[tuple[str, str, Barrier]]:
    """``(field, what, region)`` of every keep-out barrier of ``scene``: ``static[i]``,
    ``moving[i]`` (the region it sweeps, its envelope) and ``appear[i]``."""
    out: list[tuple[str, str, Barrier]] = [
        (f"static[{i}]", type(b).__name__, b) for i, b in enumerate(scene.static)
    ]
    for i, m in enumerate(scene.moving):
        e = m.envelope()
        what = f"a moving {type(m.base).__name__}: the region it sweeps, its envelope, {_words(e)}"
        out.append((f"moving[{i}]", what, e))
    for i, (time, b) in enumerate(scene.appear):
        out.append((f"appear[{i}]", f"a {type(b).__name__} appearing at t = {time:g} s", b))
    return out


@barrier_capability("region in words")
def _words(e: Barrier) -> str:
    """A moving barrier's envelope in words, for a message."""


@_words.register
def _(e: Capsule) -> str:
    return f"the Capsule from {e.start.tolist()} to {e.end.tolist()} of radius {e.radius:g} m"


@_words.register
def _(e: ConvexPolygon) -> str:
    return f"the ConvexPolygon of vertices {np.round(e.vertices, 6).tolist()}"


def check_scene_regions(
    scene: Any, meets_arena: Callable[[Barrier], bool], *, owner: str, plant: str
) -> None:
    """Check the barriers of ``scene`` against its arena and its goal; ``meets_arena(region)``
    says whether a keep-out region (a polygon, or a moving one's envelope: a polygon for a
    polygon, else a capsule) has a point inside the arena (the platform's geometry).

    Raises:
        InvalidArgumentError: naming the field: a barrier (static, a moving one's envelope, an
            appearing one) wholly outside the arena, or the goal inside one of them.
    """
    regions = _regions(scene)
    for field, what, region in regions:
        if not meets_arena(region):
            raise InvalidArgumentError(
                f"{owner}: {field} ({what}) lies wholly outside the arena: every barrier must "
                f"intersect the arena, the only place the {plant} can be (check its "
                "coordinates against the arena's)"
            )
    goal = scene.goal
    for field, what, region in regions:
        if not float(region.h(goal)) > 0.0:
            raise InvalidArgumentError(
                f"{owner}: the goal {goal.tolist()} lies inside {field} ({what}): the goal "
                "must lie outside every barrier, static, moving (anywhere in the region it "
                "sweeps) or appearing, as a drawn scene's goal does, so that the "
                f"{plant} can reach it without a violation"
            )


def check_start_barriers(
    scene: Any,
    position: Array,
    sample: Array,
    certificate: BackupPolicy,
    *,
    owner: str,
    where: str,
    plant: str,
    meets_arena: Callable[[Barrier], bool],
) -> None:
    """Check the start of ``scene`` against its barriers (``check_start``'s shared rules).

    Args: the ``scene`` (``SceneLayout``), the start's ``position`` (named ``where`` in the
    messages, ``"x0[:2]"``), the ``sample`` each barrier's ``h`` reads at the start (the state
    or its flat state), the ``certificate`` that must certify it, the ``owner`` heading each
    message, the ``plant`` it keeps safe (``"car"``), ``check_scene_regions``'s ``meets_arena``.

    Raises:
        ValueError: the start or the goal outside the arena, the start inside a barrier
            (moving ones where they are at ``t = 0``), ``check_scene_regions``'s rules, or no
            backup option of ``certificate`` certified at the start.
    """
    for what, point in ((f"start {where}", position), ("goal", scene.goal)):
        if not float(scene.arena.h(point)) > 0.0:
            raise InvalidArgumentError(
                f"{owner}: the {what} {point.tolist()} must lie inside the arena"
            )
    for i, b in enumerate(scene.barriers_at(0.0, ())[1:]):
        if not float(b.h(sample)) > 0.0:
            raise InvalidArgumentError(
                f"{owner}: the start {where} = {position.tolist()} lies inside barrier {i} "
                f"({type(b).__name__}) of the static and moving ones at t = 0"
            )
    check_scene_regions(scene, meets_arena, owner=owner, plant=plant)
    x0 = scene.x0
    if not np.any(certificate.certify(x0, scene.certification_barriers(0.0, ()))):
        raise InvalidArgumentError(
            f"{owner}: the start x0 = {x0.tolist()} is not certified: no backup option of the "
            f"certificate ({type(certificate).__name__}, margin {certificate.margin} m) clears "
            "every barrier by the margin (moving ones: where they can be from t = 0 on), so no "
            f"shield could keep the {plant} safe from it"
        )


def requested_scene(options: dict[str, Any] | None, fixed: Any, scene_type: type) -> Any:
    """The scene a ``reset(options=...)`` asks for: ``options["scene"]``, else the platform's
    ``fixed`` scene, else None (draw one). Raises ``InvalidArgumentError`` for a key other than
    ``"scene"``, ``ArgumentTypeError`` when ``options["scene"]`` is not a ``scene_type``."""
    options = {} if options is None else dict(options)
    unknown = sorted(set(options) - {"scene"})
    if unknown:
        raise InvalidArgumentError(f"reset: unknown options {unknown}; the only option is 'scene'")
    scene = options.get("scene")
    if scene is None:
        return fixed
    if not isinstance(scene, scene_type):
        raise ArgumentTypeError(
            f"options['scene'] must be a {scene_type.__name__}, got {type(scene).__name__}"
        )
    return scene

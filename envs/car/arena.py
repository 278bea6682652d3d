"""The car's arena: a keep-in ellipse (the paper's) or a keep-in convex polygon (a yard).

What the scene checks, the observation and the drawing ask of an arena, one
``barrier_capability`` each, so that a new arena kind is one registration per question:

* ``outside_distance(arena, p)``: the distance (m) from each point to the arena's region (0
  inside), exact;
* ``meets_arena(arena, region)``: whether a keep-out region (a circle or ellipse, a convex
  polygon, or a capsule: a moving barrier's envelope) has a point inside the arena, decided
  exactly (rounding taken to meet; module notes below);
* ``arena_diameter(arena)``: the largest distance (m) between two of its points (the
  observation's scale of the goal distance): ``2 max(semi-axes)`` of an ellipse, the widest
  pair of vertices of a polygon;
* ``arena_extent(arena)``: its centre and the half sides of its axis-aligned bounding box.

**Meeting the arena.** Both regions are convex. An ellipse arena ``p = c + M q``, ``M = R
diag(a, b)``, is the unit disc in ``q``: a quadric region is decided there as before (an
ellipse closer than 1 to the origin), a polygon maps to a polygon (``M`` keeps convexity and
orientation) that meets the disc iff its signed distance from the origin is below 1. A
polygon arena meets a quadric ``(p - c)^T E (p - c) <= 1`` iff the arena, mapped by ``q =
diag(sqrt(lambda)) U^T (p - c)`` (``E = U diag(lambda) U^T``, the quadric the unit disc),
comes within 1 of the origin; and a convex polygon iff no edge normal of either separates them
(the separating-axis theorem). A capsule meets a convex arena iff its segment comes within
its radius (``fmpc_shield.envs.scenes.capsule_meets`` on ``outside_distance``).
"""

from __future__ import annotations

from functools import partial

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    ConvexPolygon,
    KeepInEllipse,
    KeepInPolygon,
    QuadraticKeepOut,
    rotation,
)
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.envs.geometry import distance_to_ellipse, polygon_distance
from fmpc_shield.envs.scenes import capsule_meets

__all__ = ["arena_diameter", "arena_extent", "meets_arena", "outside_distance"]

Array = NDArray[np.float64]

#: Slack of the exact tests: what rounding cannot tell from touching is taken to meet.
_ROUNDING = 1e-9


@barrier_capability("distance to the car's arena")
def outside_distance(arena: Barrier, p: Array) -> Array:
    """Distance (m) from each point ``p (..., 2)`` to ``arena``'s region, 0 inside."""


@outside_distance.register
def _(arena: KeepInEllipse, p: Array) -> Array:
    d = distance_to_ellipse(p, arena.center, arena.semi_axes, arena.angle)
    return np.where(arena.h(p) > 0.0, 0.0, d)


@outside_distance.register
def _(arena: KeepInPolygon, p: Array) -> Array:
    return np.maximum(polygon_distance(arena.vertices, p), 0.0)


@barrier_capability("meeting the car's arena")
def _region_meets(region: Barrier, arena: Barrier) -> bool:
    """Whether the keep-out ``region`` has a point inside ``arena`` (``meets_arena``)."""


def meets_arena(arena: Barrier, region: Barrier) -> bool:
    """Whether the keep-out ``region`` (a ``QuadraticKeepOut``, a ``ConvexPolygon``, or a
    ``Capsule``: a moving barrier's envelope) has a point inside ``arena`` (module
    docstring)."""
    return _region_meets(region, arena)


@_region_meets.register
def _(region: Capsule, arena: Barrier) -> bool:
    return capsule_meets(partial(outside_distance, arena), region)


@_region_meets.register
def _(region: QuadraticKeepOut, arena: Barrier) -> bool:
    return _quadric_meets(arena, region)


@_region_meets.register
def _(region: ConvexPolygon, arena: Barrier) -> bool:
    return _polygon_meets(arena, region)


@barrier_capability("a circle or ellipse meeting the car's arena")
def _quadric_meets(arena: Barrier, region: QuadraticKeepOut) -> bool:
    """``meets_arena`` for a quadric ``region``, by the arena's kind."""


@_quadric_meets.register
def _(arena: KeepInEllipse, region: QuadraticKeepOut) -> bool:
    # In the arena's frame, p = c + M q with M = R diag(a, b), the arena is the unit disc and
    # the barrier the ellipse (q - q_b)^T M^T E M (q - q_b) <= 1: they meet iff it comes
    # closer than 1 to the origin (rounding taken to meet).
    M = rotation(arena.angle) * arena.semi_axes
    q = np.linalg.solve(M, region.center - arena.center)
    shape = M.T @ region.E @ M
    if float(q @ q) < 1.0 or float(q @ shape @ q) <= 1.0:  # a centre inside the other
        return True
    lam, vectors = np.linalg.eigh(shape)
    angle = float(np.arctan2(vectors[1, 0], vectors[0, 0]))
    return float(distance_to_ellipse(np.zeros(2), q, 1.0 / np.sqrt(lam), angle)) < 1.0 + 1e-9


@_quadric_meets.register
def _(arena: KeepInPolygon, region: QuadraticKeepOut) -> bool:
    lam, U = np.linalg.eigh(region.E)
    q = (arena.vertices - region.center) @ U * np.sqrt(lam)  # the quadric is the unit disc
    return float(polygon_distance(_counter_clockwise(q), np.zeros(2))) < 1.0 + _ROUNDING


@barrier_capability("a convex polygon meeting the car's arena")
def _polygon_meets(arena: Barrier, region: ConvexPolygon) -> bool:
    """``meets_arena`` for a polygon ``region``, by the arena's kind."""


@_polygon_meets.register
def _(arena: KeepInEllipse, region: ConvexPolygon) -> bool:
    M = rotation(arena.angle) * arena.semi_axes
    q = np.linalg.solve(M, (region.vertices - arena.center).T).T  # the arena is the unit disc
    return float(polygon_distance(q, np.zeros(2))) < 1.0 + _ROUNDING


@_polygon_meets.register
def _(arena: KeepInPolygon, region: ConvexPolygon) -> bool:
    scale = max(1.0, float(np.abs(np.vstack([arena.vertices, region.vertices])).max()))
    for normals, offsets, other in (
        (arena.normals, arena.offsets, region.vertices),
        (region.normals, region.offsets, arena.vertices),
    ):  # an edge with the other polygon wholly beyond it separates them
        beyond = (other @ normals.T - offsets).min(axis=0)
        if np.any(beyond > _ROUNDING * scale):
            return False
    return True


def _counter_clockwise(V: Array) -> Array:
    """``V`` in counter-clockwise order (a reflection reverses the order of a polygon)."""
    x, y = V[:, 0], V[:, 1]
    area = float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    return V if area > 0.0 else V[::-1].copy()


@barrier_capability("diameter of the car's arena")
def arena_diameter(arena: Barrier) -> float:
    """The largest distance (m) between two points of ``arena``."""


@arena_diameter.register
def _(arena: KeepInEllipse) -> float:
    return 2.0 * float(np.max(arena.semi_axes))


@arena_diameter.register
def _(arena: KeepInPolygon) -> float:
    V = arena.vertices
    return float(np.max(np.hypot(*(V[:, None, :] - V[None, :, :]).transpose(2, 0, 1))))


@barrier_capability("extent of the car's arena")
def arena_extent(arena: Barrier) -> tuple[Array, Array]:
    """``(centre, half)``: the centre (m) and half sides (m) of a box holding ``arena``."""


@arena_extent.register
def _(arena: KeepInEllipse) -> tuple[Array, Array]:
    a, b = arena.semi_axes
    c, s = np.cos(arena.angle), np.sin(arena.angle)
    return arena.center, np.array([np.hypot(a * c, b * s), np.hypot(a * s, b * c)])


@arena_extent.register
def _(arena: KeepInPolygon) -> tuple[Array, Array]:
    lo, hi = arena.vertices.min(axis=0), arena.vertices.max(axis=0)
    return 0.5 * (lo + hi), 0.5 * (hi - lo)

"""Random polygon obstacles of the car's scene generator: boxes of a yard and small polygons.

``draw_polygon`` is what ``generate_scene`` places when an obstacle is drawn as a polygon
(``SceneConfig.polygon_fraction``): one of ``POLYGON_KINDS``, each as likely, about the
given centre (its area centroid) at an angle uniform in ``[0, pi)``:

| kind        | shape                                                            |
|-------------|------------------------------------------------------------------|
| parked car  | a box 4.5 x 1.8 m                                                |
| container   | a box 6.1 x 2.44 m (20 ft) or 12.2 x 2.44 m (40 ft), as likely     |
| wall piece  | a box of length uniform in ``WALL_LENGTH``, width in ``WALL_WIDTH`` |
| polygon     | the convex hull of 3 to 7 points on a circle of a radius drawn from |
|             | ``SceneConfig.circle_radius``, at angles uniform on the circle    |

A polygon is placed as the generator places a disc: held in the circle of its
``bounding_radius`` about its centroid (the capsule it sweeps, when it moves).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import ConvexPolygon
from fmpc_shield.barriers.polygons import convex_hull

__all__ = ["CAR_BOX", "CONTAINERS", "POLYGON_KINDS", "WALL_LENGTH", "WALL_WIDTH", "draw_polygon"]

Array = NDArray[np.float64]

#: A parked car (m): length, width.
CAR_BOX = (4.5, 1.8)
#: ISO containers (m): 20 ft and 40 ft, length and width.
CONTAINERS = ((6.1, 2.44), (12.2, 2.44))
#: A wall piece's length and width ranges (m).
WALL_LENGTH, WALL_WIDTH = (4.0, 12.0), (0.3, 0.8)
#: The kinds ``draw_polygon`` draws from, each as likely.
POLYGON_KINDS = ("parked car", "container", "wall piece", "polygon")


def draw_polygon(rng: np.random.Generator, cfg: Any, center: Array) -> ConvexPolygon:
    """A polygon obstacle of a random kind (module docstring) with its centroid at
    ``center``; ``cfg.circle_radius`` sizes the small polygons."""
    kind = POLYGON_KINDS[int(rng.integers(len(POLYGON_KINDS)))]
    angle = rng.uniform(0.0, np.pi)
    if kind == "polygon":
        radius = rng.uniform(*cfg.circle_radius)
        while True:  # three points on a line have no hull: drawn again (almost never)
            phi = rng.uniform(0.0, 2.0 * np.pi, size=int(rng.integers(3, 8)))
            hull = convex_hull(radius * np.stack([np.cos(phi), np.sin(phi)], axis=1))
            if len(hull) >= 3 and _fair(hull, radius):
                break
        shape = ConvexPolygon(hull)
        return shape.translated(center - shape.center)
    return ConvexPolygon.box(center, _BOX_SIZES[kind](rng), angle)


#: The boxes' sizes (length, width), m, per kind: drawn from the generator where they vary.
_BOX_SIZES = {
    "parked car": lambda rng: CAR_BOX,
    "container": lambda rng: CONTAINERS[int(rng.integers(len(CONTAINERS)))],
    "wall piece": lambda rng: (rng.uniform(*WALL_LENGTH), rng.uniform(*WALL_WIDTH)),
}


def _fair(hull: Array, radius: float) -> bool:
    """The hull is no sliver: every edge at least ``radius / 10`` and its area at least a tenth
    of the circle's square (a sliver would be a wall piece far thinner than any drawn)."""
    edges = np.hypot(*(np.roll(hull, -1, axis=0) - hull).T)
    x, y = hull[:, 0], hull[:, 1]
    area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    return bool(edges.min() >= 0.1 * radius and area >= 0.1 * radius**2)

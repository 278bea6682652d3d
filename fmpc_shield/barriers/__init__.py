"""Barrier functions in flat coordinates (paper eq. 7, 8, 17) and what is computed per kind.

| module             | holds                                                              |
|--------------------|--------------------------------------------------------------------|
| `base`             | `Barrier`, `QuadraticKeepOut`, `Capsule`, `KeepOut`, `KeepInEllipsoid` |
| `planar`           | `Circle`, `Ellipse`, `KeepInEllipse`                               |
| `spatial`          | `Sphere`, `Ellipsoid`, `KeepInBox`, `rotation_zyx`                 |
| `polygons`         | `ConvexPolygon` (and `.box`), `KeepInPolygon`, `convex_hull`       |
| `boxes`            | `Box`: a keep-out box in 3-D, axis-aligned or rotated              |
| `moving`           | `MovingBarrier` and its `envelope()`                               |
| `timed`            | `KnownMotion`, `SpeedBoundedBarrier`: what a mover occupies in time |
| `checks`           | `barrier_tuple`, the one check of a barrier list                   |
| `dispatch`         | `barrier_capability`: one registry per capability of the kinds     |
| `fingerprint`      | a hashable key of a barrier's geometry                             |
| `ellipse_distance` | compiled point-to-ellipse distance kernels                         |

Imports only ``fmpc_shield._validate``, ``fmpc_shield._jit`` and ``fmpc_shield.errors``. A
new kind is one class here plus its registrations with each capability that needs it
(``CONTRIBUTING.md``).
"""

from fmpc_shield.barriers.base import (
    Barrier,
    Capsule,
    KeepInEllipsoid,
    KeepOut,
    QuadraticKeepOut,
    rotation,
)
from fmpc_shield.barriers.boxes import Box
from fmpc_shield.barriers.moving import MovingBarrier
from fmpc_shield.barriers.planar import Circle, Ellipse, KeepInEllipse
from fmpc_shield.barriers.polygons import ConvexPolygon, KeepInPolygon
from fmpc_shield.barriers.spatial import Ellipsoid, KeepInBox, Sphere, rotation_zyx
from fmpc_shield.barriers.timed import KnownMotion, SpeedBoundedBarrier, TimedBarrier

__all__ = [
    "Barrier",
    "Box",
    "Capsule",
    "Circle",
    "ConvexPolygon",
    "Ellipse",
    "Ellipsoid",
    "KeepInBox",
    "KeepInEllipse",
    "KeepInEllipsoid",
    "KeepInPolygon",
    "KeepOut",
    "KnownMotion",
    "MovingBarrier",
    "QuadraticKeepOut",
    "SpeedBoundedBarrier",
    "Sphere",
    "TimedBarrier",
    "rotation",
    "rotation_zyx",
]

"""The barriers of a quadrotor episode over time: ``BarrierTimeline`` in three dimensions.

The rules are the shared ones (``fmpc_shield.envs.events``): moving barriers where they are
now and certified by their known motion from now (``KnownMotion``; the quadrotor's braking
certificate clears it by its envelope); a due appearing barrier, with the guard on, admitted
only when it clears the quadrotor by the certificate's margin, leaves a certified backup
option and revokes none (the state-only rule: its gatekeeper commits no trajectory; a refused
one retried for ``max_delay`` s, then dropped); every ``advance`` that ends uncertified
counted. Two pieces are the quadrotor's: the path check
(``fmpc_shield.envs.quadrotor.path.QuadrotorPathBarriers``) and the clearance of a barrier from
the position ``x[:3]`` (``clearance_3d``, one ``barrier_capability``: exact for spheres, boxes
and polygons as vertical prisms, ``a_min (rho - 1)`` for ellipsoids).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import Barrier, Box, ConvexPolygon, QuadraticKeepOut, Sphere
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.envs.events import BarrierTimeline
from fmpc_shield.envs.quadrotor.path import QuadrotorPathBarriers
from fmpc_shield.envs.quadrotor.scenes import QuadrotorScene

__all__ = ["QuadrotorEpisodeBarriers", "clearance_3d"]

Array = NDArray[np.float64]


@barrier_capability("3-D clearance")
def clearance_3d(barrier: Barrier, p: Array) -> float:
    """Signed clearance (m) of the point ``p`` ``(3,)`` from ``barrier``'s unsafe region: a
    positive value is a lower bound on its distance from the region, a negative one means
    ``p`` is inside."""


@clearance_3d.register
def _(barrier: Sphere, p: Array) -> float:
    return float(np.linalg.norm(p - barrier.center) - barrier.radius)  # exact


@clearance_3d.register
def _(barrier: QuadraticKeepOut, p: Array) -> float:
    # for y in the region |p - y| >= a_min |p - y|_E >= a_min (|p - c|_E - 1) = a_min (rho - 1)
    d = p[: barrier.center.shape[0]] - barrier.center
    rho = float(np.sqrt(d @ barrier.E @ d))
    a_min = 1.0 / float(np.sqrt(np.linalg.eigvalsh(barrier.E)[-1]))
    return a_min * (rho - 1.0)


@clearance_3d.register(Box)
@clearance_3d.register(ConvexPolygon)
def _(barrier: Box | ConvexPolygon, p: Array) -> float:
    # h is the signed distance (a polygon's on p[:2]: the vertical prism's), exact
    return float(barrier.h(p))


class QuadrotorEpisodeBarriers(BarrierTimeline):
    """The barriers of one quadrotor episode on ``scene`` over time (module docstring; the
    arguments, attributes and ``advance`` are ``BarrierTimeline``'s)."""

    scene: QuadrotorScene  # type: ignore[assignment]
    path: QuadrotorPathBarriers  # type: ignore[assignment]

    def _path_barriers(self, scene: QuadrotorScene) -> QuadrotorPathBarriers:  # type: ignore[override]
        """The 3-D path check (``QuadrotorPathBarriers``)."""
        return QuadrotorPathBarriers((scene.arena, *scene.static), scene.moving)

    def _clearance(self, barrier: Barrier, x: Array) -> float:
        """``clearance_3d`` from the position ``x[:3]``."""
        return clearance_3d(barrier, x[:3])

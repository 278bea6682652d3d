"""The barriers of a car episode over time: ``BarrierTimeline`` in the plane.

The rules are the shared ones (``fmpc_shield.envs.events``): moving barriers where they are
now and certified by their known motion from now (``KnownMotion``); a due appearing barrier,
with the guard on, admitted only when it clears the car by the certificate's margin and, on a
shielded step holding a committed trajectory, leaves that trajectory clear, else (state only)
leaves a certified backup option and revokes none (a refused one retried for ``max_delay`` s,
then dropped); every ``advance`` that ends uncertified counted. Two pieces are the car's: the
path check of its arcs (``fmpc_shield.envs.car.path.PathBarriers``) and the clearance of a
barrier from the position ``x[:2]`` (``fmpc_shield.envs.geometry.signed_clearance``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import Barrier
from fmpc_shield.envs.car.path import PathBarriers
from fmpc_shield.envs.car.scenes import Scene
from fmpc_shield.envs.events import BarrierTimeline
from fmpc_shield.envs.geometry import signed_clearance

__all__ = ["EpisodeBarriers"]

Array = NDArray[np.float64]


class EpisodeBarriers(BarrierTimeline):
    """The barriers of one car episode on ``scene`` over time (module docstring; the
    arguments, attributes and ``advance`` are ``BarrierTimeline``'s)."""

    scene: Scene  # type: ignore[assignment]
    path: PathBarriers  # type: ignore[assignment]

    def _path_barriers(self, scene: Scene) -> PathBarriers:  # type: ignore[override]
        """The path check of the car's arcs (``PathBarriers``)."""
        return PathBarriers((scene.arena, *scene.static), scene.moving)

    def _clearance(self, barrier: Barrier, x: Array) -> float:
        """``signed_clearance`` from the position ``x[:2]``."""
        return signed_clearance(barrier, x[:2])

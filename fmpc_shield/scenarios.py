"""Named scenarios: the paper's Section V set-up, and scenes from layout files.

``paper_scenario`` is the paper's set-up; ``load_layout`` reads a layout file
(``docs/layouts.md``) or a shipped layout (``LAYOUTS``, ``shipped_layout``) into a ``Layout``
(``fmpc_shield.layout``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._validate import finite_array, positive_float, positive_int
from fmpc_shield.barriers import Barrier, Circle, KeepInEllipse
from fmpc_shield.errors import ArgumentTypeError
from fmpc_shield.layout import LAYOUTS, Layout, load_layout, parse_layout, shipped_layout
from fmpc_shield.models.ackermann import Ackermann

__all__ = [
    "LAYOUTS",
    "PAPER_OBSTACLE_CENTERS",
    "Layout",
    "Scenario",
    "load_layout",
    "paper_scenario",
    "parse_layout",
    "shipped_layout",
]

Array = NDArray[np.float64]

#: Centres (m) of the paper scenario's five radius-5 obstacles: a near-vertical wall across
#: the straight line from the start to the goal, about a third of the way. Neighbours are 7 m
#: apart in ``y`` (the discs overlap by 3 m, as around the occupied cells of an occupancy
#: grid), staggered by up to 1.5 m in ``x`` and shifted 1 m toward ``+y`` (slightly
#: asymmetric, as in the paper's Fig. 4).
PAPER_OBSTACLE_CENTERS: tuple[tuple[float, float], ...] = (
    (33.0, -13.0),
    (34.0, -6.0),
    (33.0, 1.0),
    (34.0, 8.0),
    (32.5, 15.0),
)


@dataclass(frozen=True)
class Scenario:
    """A planar navigation scene for the Ackermann car.

    Attributes:
        name: label.
        model: the car.
        arena: the keep-in set.
        obstacles: the keep-out barriers.
        x0: initial physical state ``[px, py, theta, s]``.
        goal: goal position (m), shape ``(2,)``.
        dt: control period (s).
        steps: episode length in steps.
    """

    name: str
    model: Ackermann
    arena: KeepInEllipse
    obstacles: tuple[Barrier, ...]
    x0: Array
    goal: Array
    dt: float = 0.05
    steps: int = 500

    def __post_init__(self) -> None:
        if not isinstance(self.model, Ackermann):
            raise ArgumentTypeError(f"Scenario: model must be an Ackermann, got {type(self.model)}")
        if not isinstance(self.arena, KeepInEllipse):
            raise ArgumentTypeError(
                f"Scenario: arena must be a KeepInEllipse, got {type(self.arena)}"
            )
        obstacles = tuple(self.obstacles)
        for i, b in enumerate(obstacles):
            if not isinstance(b, Barrier) or b.keep_in:
                raise ArgumentTypeError(
                    f"Scenario: obstacles[{i}] must be a keep-out Barrier, got {b!r}"
                )
        object.__setattr__(self, "obstacles", obstacles)
        object.__setattr__(self, "x0", finite_array(self.x0, "Scenario: x0", shape=(4,)))
        object.__setattr__(self, "goal", finite_array(self.goal, "Scenario: goal", shape=(2,)))
        object.__setattr__(self, "dt", positive_float(self.dt, "Scenario: dt"))
        object.__setattr__(self, "steps", positive_int(self.steps, "Scenario: steps"))

    @property
    def barriers(self) -> tuple[Barrier, ...]:
        """All barriers: ``(arena, *obstacles)``."""
        return (self.arena, *self.obstacles)

    @property
    def z_goal(self) -> Array:
        """Flat goal ``[gx, gy, 0, 0]`` (rest at the goal position)."""
        return np.concatenate([self.goal, np.zeros(2)])


def paper_scenario() -> Scenario:
    """The paper's Section V scenario (eq. 17).

    * Car: ``Ackermann()`` with the paper's ``a_s = -1.2``, ``b_s = 1.2``, ``s_c in [3, 12]``,
      ``kappa_c in [-0.1, 0.1]``; ``dt = 0.05`` s, 25 s (500 steps).
    * Arena: keep-in ellipse centred ``(40, 0)`` with semi-axes ``(60, 45)``.
    * Start ``x0 = [0, 0, 0, 6]`` (origin, heading ``+x`` at 6 m/s); goal ``(80, 0)``, flat goal
      ``[80, 0, 0, 0]``.
    * Obstacles: five circles of radius 5 m, "in a closely spaced, slightly asymmetric line in
      front of the vehicle". The paper gives no positions; this layout (``PAPER_OBSTACLE_CENTERS``)
      is a near-vertical wall across the start-goal line at ``x`` about 33 m: centres at
      ``y = -13, -6, 1, 8, 15`` (7 m apart, so neighbouring discs overlap and leave no gap),
      ``x`` staggered between 32.5 and 34 m. The wall spans ``y`` from -18 to 20 m; the arena
      leaves about 26 m free below it and 24 m above it, so either end can be passed with the
      car's 10 m minimum turning radius.

      Why this layout: with the paper's weights, the FMPC-CLF-CBF (whose CLF weights are tiny
      next to the slack reward) is slow to close on the goal, and a wall further on left it
      short of the goal at the 25 s mark; this one leaves it time to arrive, while the ECBF
      still turns infeasible in front of the wall (the measurements:
      ``docs/design/math.md`` section 9).
    """
    return Scenario(
        name="paper",
        model=Ackermann(),
        arena=KeepInEllipse(center=(40.0, 0.0), semi_axes=(60.0, 45.0)),
        obstacles=tuple(Circle(np.array(c), 5.0) for c in PAPER_OBSTACLE_CENTERS),
        x0=np.array([0.0, 0.0, 0.0, 6.0]),
        goal=np.array([80.0, 0.0]),
        dt=0.05,
        steps=500,
    )

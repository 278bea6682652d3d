"""The quadrotor's limits as rows on its flat state (``docs/design/quadrotor.md`` section 11).

With ``w = a + g e3`` the thrust vector of the flat state ``z = (p, v, a)``, the limits are

    c_min <= |w| <= c_max  (thrust),   w . e3 >= cos(tilt_max) |w|  (tilt),   |v_i| <= v_max,

the last a design choice of the filters' plans (a speed bound gives the row pruner a reach).
The upper bound and the tilt cone are convex; the lower bound is not. ``FlightLimits`` writes
inner approximations as rows ``G z <= h`` (``fmpc_shield.models.flat.StateConstraints``):

* the polytope ``conv{0, c_max e3, c_max P_j}``, ``P_j`` a ring of ``TILT_SIDES`` points at
  the tilt limit on the unit sphere (azimuths ``2 pi j / TILT_SIDES``): inside the ball and the
  cone at once, its facets are ``TILT_SIDES`` planes through 0 (an inscribed polygon of the
  cone) and as many through ``c_max e3`` (a cap under the sphere);
* the half-space ``b3_t . w >= c_min`` with the current thrust axis ``b3_t``: inside
  ``|w| >= c_min`` (``b3_t . w <= |w|``) and exact at ``z_t``;
* the box ``|v_i| <= v_max``, whose speed bound is ``sqrt(3) v_max``;
* the certificate's acceleration box ``|a_i| <= A`` (``accel_box``, the ``A`` of
  ``fmpc_shield.certificates.hover_braking.accel_limit``): braking to hover certifies no state
  outside it, so a plan that leaves it is one the gatekeeper refuses (section 11, "the acceleration
  box").

The ring's points lie along the axes and the diagonals, so the acceleration box, whose lower
corners reach the tilt limit on the diagonals, lies inside the polytope (section 11): with the
box the polytope's rows cannot bind, and the physical limits are kept with room to spare.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.models.flat import StateConstraints

__all__ = ["TILT_SIDES", "FlightLimits", "accel_box", "thrust_polytope"]

Array = NDArray[np.float64]

#: Sides of the inscribed polygon of the tilt cone (corners along the axes and the diagonals).
TILT_SIDES = 8


def accel_box(gravity: float, thrust_range: tuple[float, float], tilt: float) -> float:
    """The largest ``A`` with every ``|a_i| <= A`` inside the thrust range and the tilt limit
    (quadrotor.md section 5): ``g - A >= c_min``, ``2 A^2 + (g + A)^2 <= c_max^2`` and
    ``sqrt(2) A <= (g - A) tan(tilt)``."""
    (c_lo, c_hi), tan = thrust_range, math.tan(tilt)
    return min(gravity - c_lo, (math.sqrt(3.0 * c_hi * c_hi - 2.0 * gravity**2) - gravity) / 3.0,
               gravity * tan / (math.sqrt(2.0) + tan))  # fmt: skip


@lru_cache(maxsize=16)
def thrust_polytope(tilt: float, sides: int = TILT_SIDES) -> tuple[Array, Array]:
    """Unit rows ``n_i . w <= c_max s_i`` of ``conv{0, c_max e3, c_max P_j}`` (module
    docstring), for any ``c_max``: rows ``0..sides-1`` are the cone's facets (``s = 0``), the
    others the cap's (``s_i = n_i . e3``). Read-only ``(2 sides, 3)`` and ``(2 sides,)``."""
    phi = 2.0 * math.pi * np.arange(sides + 1) / sides
    ring = np.column_stack([math.sin(tilt) * np.cos(phi), math.sin(tilt) * np.sin(phi),
                            np.full(sides + 1, math.cos(tilt))])  # fmt: skip
    top = np.array([0.0, 0.0, 1.0])
    cone = np.cross(ring[1:], ring[:-1])  # outward: away from the axis, downward
    cap = np.cross(ring[:-1] - top, ring[1:] - top)  # outward: upward
    normals = np.vstack([cone, cap])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    scale = np.concatenate([np.zeros(sides), normals[sides:, 2]])
    normals.setflags(write=False)
    scale.setflags(write=False)
    return normals, scale


@dataclass(frozen=True, eq=False)
class FlightLimits:
    """The rows of the module docstring for one quadrotor: speed (rows 0-5), thrust polytope
    (rows 6 to ``6 + 2 TILT_SIDES - 1``), the acceleration box when asked for (6 rows), lower
    thrust bound (the last row, set per state).

    Attributes:
        G, h: the rows with the last one zero, ``(23, 9)`` and ``(23,)`` (29 with the box),
            read-only.
        gravity, c_min: ``g`` and the lower thrust bound.
        speed: the rows' speed bound, ``sqrt(3) v_max``.
    """

    G: Array
    h: Array
    gravity: float
    c_min: float
    speed: float

    @classmethod
    def of(
        cls,
        gravity: float,
        thrust_range: tuple[float, float],
        tilt: float,
        speed_max: float,
        *,
        box: bool = True,
    ) -> FlightLimits:
        """The rows of a quadrotor's (trusted) parameters; ``box``: with the acceleration box."""
        normals, scale = thrust_polytope(tilt)
        cone = 6 + len(normals)
        rows = cone + 1 + (6 if box else 0)
        G, h = np.zeros((rows, 9)), np.zeros(rows)
        G[:3, 3:6], G[3:6, 3:6] = np.eye(3), -np.eye(3)
        h[:6] = speed_max
        G[6:cone, 6:] = normals  # n . (a + g e3) <= c_max s
        h[6:cone] = thrust_range[1] * scale - gravity * normals[:, 2]
        if box:
            G[cone : cone + 3, 6:], G[cone + 3 : cone + 6, 6:] = np.eye(3), -np.eye(3)
            h[cone : cone + 6] = accel_box(gravity, thrust_range, tilt)
        G.setflags(write=False)
        h.setflags(write=False)
        return cls(G, h, gravity, thrust_range[0], math.sqrt(3.0) * speed_max)

    def at(self, b3: tuple[float, float, float]) -> StateConstraints:
        """The rows at a state of thrust axis ``b3``: ``-b3 . a <= g b3_z - c_min``."""
        G, h = self.G.copy(), self.h.copy()
        G[-1, 6:] = -b3[0], -b3[1], -b3[2]
        h[-1] = self.gravity * b3[2] - self.c_min
        return StateConstraints(G, h, self.speed)

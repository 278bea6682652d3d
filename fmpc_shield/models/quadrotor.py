"""A quadrotor as a differentially flat system of order 3 (``docs/design/quadrotor.md``).

**Model.** State ``x = (p, v, alpha, beta, c)``: position and velocity (world frame, z up), the
attitude ``R = Rx(alpha) Ry(beta)`` and the mass-normalised thrust ``c`` (m/s^2). Input ``u =
(tau, wx, wy)``: thrust rate and the two tilting body rates; the yaw rate ``wz = wx tan(beta)``
holds the heading convention ``b2 . e1 = 0`` (section 1), so two angles are the attitude:

    p' = v,   v' = c b3 - g e3,   alpha' = wx / cos(beta),   beta' = wy,   c' = tau,

with ``b3 = R e3 = (sin beta, -sin alpha cos beta, cos alpha cos beta)``.

**Flat coordinates** (section 2). Flat output ``y = p``, flat state ``z = (p, v, a)`` in R^9 with
``a = c b3 - g e3``, flat input the jerk ``j = p'''``; the chain is three integrators per axis
(eq. 5, 6). ``psi(x, u) = c wy b1 - c wx b2 + tau b3``; ``psi^-1(z, j) = (b3 . j, -b2 . j / c,
b1 . j / c)`` with the frame rebuilt from ``a + g e3`` (``phi``). Singular at ``c = 0`` and at a
tilt of 90 degrees about y; the thrust and tilt limits keep the model away from both. The maps
are compiled kernels on batches (``fmpc_shield.models.quadrotor_maps``).

**Input set** (section 3, the paper's eq. 16). The box ``|tau| <= tau_max``, ``|wx|, |wy| <=
w_max`` is, at ``z``, exactly the box ``|b1 . j| <= c w_max``, ``|b2 . j| <= c w_max``,
``|b3 . j| <= tau_max`` in the body frame: a parallelepiped with orthogonal axes.

**The plant** (section 4): ``step(x, u, dt)`` is the rigid body with an inner loop that holds
the jerk ``j = psi(x, u)`` over the control period, applying at every instant the physical
input ``clip(psi^-1(z(t), j))`` (the projection of ``j`` onto ``V(z(t))``), integrated in flat
coordinates by RK4 sub-steps (``fmpc_shield.models.quadrotor_inner_loop``); while nothing clips
it is the chain's exact step ``F_d z + G_d j``. The backup maneuver never clips
(``fmpc_shield.certificates.hover_braking``): its steps are exact.

**State constraints** (section 11): the thrust ``c_min <= |a + g e3| <= c_max``, the tilt and
a speed bound ``|v_i| <= speed_max`` as rows on the flat state (``state_constraints``), inner
approximations that the filters impose on every predicted state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import all_finite, finite_array, positive_float, real_float
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.models.flat import FlatSystem, StateConstraints
from fmpc_shield.models.quadrotor_inner_loop import fly
from fmpc_shield.models.quadrotor_limits import FlightLimits
from fmpc_shield.models.quadrotor_maps import (
    from_flat_batch,
    in_envelope,
    psi_batch,
    psi_inv_batch,
    thrust_frame,
    to_flat_batch,
)

__all__ = ["ENVELOPE_TOL", "Quadrotor"]

Array = NDArray[np.float64]

_SINGULAR = (
    "{what}: the flat map is singular where the thrust a + g e3 is zero or along e1 (free "
    "fall, or a tilt of 90 degrees about y)"
)
#: Relative rounding forgiven on the thrust and tilt limits of the flight envelope
#: (``Quadrotor.in_flight_envelope``): far above the certificate's own
#: (``hover_braking.ACCEL_TOL``, 1e-9), far below anything physical.
ENVELOPE_TOL = 1e-6
#: Signs of the rows of ``input_polytope``: ``tau <= tau_max`` is ``b3 . j``, ``wx <= w_max`` is
#: ``-b2 . j``, ``wy <= w_max`` is ``b1 . j``; then the lower bounds.
_ROW_SIGNS = np.array([[1.0], [-1.0], [1.0], [-1.0], [1.0], [-1.0]])


# --------------------------------------------------------------------------------------------
# Argument checks: one scan for the filters' single state, the full checks otherwise
# --------------------------------------------------------------------------------------------


def _one(value: object, dim: int) -> Array | None:
    """``value`` as a ``(1, dim)`` view when it is one finite, contiguous float64 vector of
    ``dim`` entries (the filters' call: validated by one scan), else None."""
    if (
        type(value) is np.ndarray
        and value.shape == (dim,)
        and value.dtype == np.float64
        and value.flags.c_contiguous
        and all_finite(value)
    ):
        return value.reshape(1, dim)
    return None


def _rows(value: ArrayLike, name: str, dim: int) -> tuple[Array, tuple[int, ...]]:
    """``value`` validated (finite, last dimension ``dim``) as contiguous rows ``(B, dim)``,
    and its leading shape."""
    one = _one(value, dim)
    if one is not None:
        return one, ()
    arr = finite_array(value, name, last_dim=dim)
    return np.ascontiguousarray(arr.reshape(-1, dim)), arr.shape[:-1]


def _pair(
    x: ArrayLike, u: ArrayLike, nx: int, nu: int, names: tuple[str, str]
) -> tuple[Array, Array, tuple[int, ...]]:
    """Two validated arrays broadcast over their leading axes, as rows, and that shape."""
    xs, us = _one(x, nx), _one(u, nu)
    if xs is not None and us is not None:
        return xs, us, ()
    xa = finite_array(x, names[0], last_dim=nx)
    ua = finite_array(u, names[1], last_dim=nu)
    lead = np.broadcast_shapes(xa.shape[:-1], ua.shape[:-1])
    xs = np.ascontiguousarray(np.broadcast_to(xa, lead + (nx,)).reshape(-1, nx))
    us = np.ascontiguousarray(np.broadcast_to(ua, lead + (nu,)).reshape(-1, nu))
    return xs, us, lead


@dataclass(frozen=True)
class Quadrotor(FlatSystem):
    """A quadrotor with thrust and body-rate inputs, heading held (module docstring).

    State ``x = [px, py, pz, vx, vy, vz, alpha, beta, c]`` (m, m/s, rad, m/s^2); input
    ``u = [tau, wx, wy]`` (m/s^3, rad/s); flat state ``z = [p, v, a]``, flat input the jerk.

    Attributes:
        gravity: ``g`` (m/s^2), ``> 0``.
        thrust_range: ``(c_min, c_max)`` (m/s^2), ``0 < c_min < g < c_max``: the thrust the
            states may have (a state constraint; ``fmpc_shield.certificates.hover_braking`` keeps
            within it).
        body_rate_max: ``w_max`` (rad/s), the box on ``wx`` and ``wy``.
        thrust_rate_max: ``tau_max`` (m/s^3), the box on ``tau``.
        tilt_max: the largest tilt of the thrust axis from vertical (rad), in ``(0, pi/2)``
            (a state constraint, like the thrust range).
        substep: the inner loop's RK4 sub-step (s), ``> 0`` (only a clipped step depends on it).
        speed_max: the largest speed per axis (m/s) of a predicted state, ``> 0``: a state
            constraint of the filters' plans (``state_constraints``), not a limit of the plant.
    """

    gravity: float = 9.81
    thrust_range: tuple[float, float] = (0.3 * 9.81, 2.0 * 9.81)
    body_rate_max: float = 3.0
    thrust_rate_max: float = 30.0
    tilt_max: float = math.pi / 4.0
    substep: float = 1e-3
    speed_max: float = 5.0

    state_dim = 9
    input_dim = 3
    output_dim = 3
    order = 3

    def __post_init__(self) -> None:
        g = positive_float(self.gravity, "Quadrotor: gravity")
        c_lo, c_hi = (real_float(c, "Quadrotor: thrust_range") for c in self.thrust_range)
        if not 0.0 < c_lo < g < c_hi:
            raise InvalidArgumentError(
                "Quadrotor: thrust_range must satisfy 0 < c_min < gravity < c_max (hover must "
                f"be inside it), got {self.thrust_range} with gravity {g}"
            )
        tilt = real_float(self.tilt_max, "Quadrotor: tilt_max")
        if not 0.0 < tilt < math.pi / 2.0:
            raise InvalidArgumentError(f"Quadrotor: tilt_max must be in (0, pi/2) rad, got {tilt}")
        object.__setattr__(self, "gravity", g)
        object.__setattr__(self, "thrust_range", (c_lo, c_hi))
        object.__setattr__(self, "tilt_max", tilt)
        for name in ("body_rate_max", "thrust_rate_max", "substep", "speed_max"):
            object.__setattr__(
                self, name, positive_float(getattr(self, name), f"Quadrotor: {name}")
            )
        limits = FlightLimits.of(g, (c_lo, c_hi), tilt, self.speed_max)
        object.__setattr__(self, "_limits", limits)  # not a field: derived

    @property
    def input_lower(self) -> Array:
        return -self.input_upper

    @property
    def input_upper(self) -> Array:
        return np.array([self.thrust_rate_max, self.body_rate_max, self.body_rate_max])

    # ---------------------------------------------------------------------------- the body

    def dynamics(self, x: Array, u: Array) -> Array:
        """The rigid body with the yaw law, ``u`` as given (module docstring)."""
        x, u = np.asarray(x, float), np.asarray(u, float)
        alpha, beta, c = x[..., 6], x[..., 7], x[..., 8]
        b3 = [np.sin(beta), -np.sin(alpha) * np.cos(beta), np.cos(alpha) * np.cos(beta)]
        accel = c[..., None] * np.stack(b3, axis=-1) - np.array([0.0, 0.0, self.gravity])
        rates = np.stack([u[..., 1] / np.cos(beta), u[..., 2], u[..., 0]], axis=-1)
        return np.concatenate([x[..., 3:6], accel, rates], axis=-1)

    def step(self, x: ArrayLike, u: ArrayLike, dt: float) -> Array:
        """The state after one control period ``dt`` of the inner loop tracking the jerk
        ``psi(x, u)`` (module docstring); exact while no input clips. Broadcasts over leading
        axes of ``x (..., 9)`` and ``u (..., 3)``; trusts its arguments."""
        x, u = np.asarray(x, float), np.asarray(u, float)
        if x.ndim == 1 and u.ndim == 1:  # the plant's own call: one state, no broadcasting
            xs, us, lead = x.reshape(1, 9), u.reshape(1, 3), ()
        else:
            lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
            xs = np.broadcast_to(x, lead + (9,)).reshape(-1, 9)
            us = np.broadcast_to(u, lead + (3,)).reshape(-1, 3)
        n_sub = max(1, math.ceil(abs(dt) / self.substep - 1e-9))
        out = fly(np.ascontiguousarray(xs), np.ascontiguousarray(us), float(dt), n_sub,
                  self.gravity, self.body_rate_max, self.thrust_rate_max)  # fmt: skip
        return out.reshape(lead + (9,))

    def attitude(self, x: ArrayLike) -> Array:
        """``R = [b1 b2 b3] = Rx(alpha) Ry(beta)`` (body to world), shape ``(..., 3, 3)``."""
        x = finite_array(x, "x", last_dim=9)
        sa, ca = np.sin(x[..., 6]), np.cos(x[..., 6])
        sb, cb = np.sin(x[..., 7]), np.cos(x[..., 7])
        zero = np.zeros_like(sa)
        rows = [[cb, zero, sb], [sa * sb, ca, -sa * cb], [-ca * sb, sa, ca * cb]]
        return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)

    def body_rates(self, x: ArrayLike, u: ArrayLike) -> Array:
        """``(wx, wy, wz)`` (rad/s), with the yaw law ``wz = wx tan(beta)`` holding b2 . e1 = 0."""
        x = finite_array(x, "x", last_dim=9)
        u = finite_array(u, "u", last_dim=3)
        wx, wy = u[..., 1], u[..., 2]
        return np.stack(np.broadcast_arrays(wx, wy, wx * np.tan(x[..., 7])), axis=-1)

    def hover(self, position: ArrayLike) -> Array:
        """The state at rest at ``position``: ``v = 0``, level (``alpha = beta = 0``), ``c = g``."""
        p = finite_array(position, "position", shape=(3,))
        return np.concatenate([p, np.zeros(5), [self.gravity]])

    # ------------------------------------------------------------------ the flight envelope

    def in_flight_envelope(self, x: Array) -> bool:
        """Whether ``x`` has its thrust ``x[8]`` in ``thrust_range``, its tilt (of the thrust
        axis from vertical, ``acos(cos(alpha) cos(beta))``) at most ``tilt_max``, both up to
        ``ENVELOPE_TOL`` relative, and ``cos(beta) > 0``. Every state the certificate certifies
        is inside, and every state ``step`` returns has ``cos(beta) > 0`` (``from_flat``)."""
        return bool(in_envelope(np.ascontiguousarray(x, dtype=float), *self.envelope_bounds))

    @property
    def envelope_bounds(self) -> tuple[float, float, float]:
        """``(c_lo, c_hi, cos_tilt_min)`` of ``in_flight_envelope``, its tolerance included:
        ``c_min (1 - ENVELOPE_TOL)``, ``c_max (1 + ENVELOPE_TOL)``, ``cos(tilt_max (1 +
        ENVELOPE_TOL))`` (what the committed steps' kernel tests too)."""
        c_lo, c_hi = self.thrust_range
        return (c_lo * (1.0 - ENVELOPE_TOL), c_hi * (1.0 + ENVELOPE_TOL),
                math.cos(self.tilt_max * (1.0 + ENVELOPE_TOL)))  # fmt: skip

    def state_range_violation(self, x: Array) -> str | None:
        """None inside the flight envelope (``in_flight_envelope``), else why not. The
        certificate and its bounds assume it: braking to hover certifies only states with
        ``|a_i| <= A``, inside the thrust and tilt limits (quadrotor.md section 5); the
        between-samples bound takes the thrust of such a state (section 8); and the flat maps
        rebuild the body frame with ``cos(beta) > 0`` (``thrust_frame``), so at ``cos(beta) <
        0`` the same thrust axis belongs to a frame yawed by 180 degrees, in which the
        certified body rates turn the other way. The speed is not limited: ``speed_max``
        bounds the filters' plans, not the plant, and the braking box grows with the speed.
        The attitude angles need no normalising: they enter through sine and cosine only,
        and ``step`` rebuilds them from the flat state."""
        if self.in_flight_envelope(x):
            return None
        c, alpha, beta = float(x[8]), float(x[6]), float(x[7])
        tilt = math.acos(min(1.0, max(-1.0, math.cos(alpha) * math.cos(beta))))
        return (
            f"the state lies outside the quadrotor's flight envelope (thrust x[8] in "
            f"thrust_range {self.thrust_range} m/s^2, tilt acos(cos(x[6]) cos(x[7])) at most "
            f"tilt_max = {self.tilt_max!r} rad, both up to {ENVELOPE_TOL:g} relative, and "
            f"cos(x[7]) > 0), got thrust {c!r}, tilt {tilt:.6g} rad, cos(x[7]) = "
            f"{math.cos(beta)!r}: braking to hover certifies no state outside it and its "
            "between-samples bound assumes the thrust of one inside (docs/design/quadrotor.md "
            "sections 5 and 8), and the flat maps rebuild the body frame with cos(beta) > 0"
        )

    # ---------------------------------------------------------------------------- flat maps

    def to_flat(self, x: ArrayLike) -> Array:
        xs, lead = _rows(x, "x", 9)
        return to_flat_batch(xs, self.gravity).reshape(lead + (9,))

    def from_flat(self, z: ArrayLike) -> Array:
        zs, lead = _rows(z, "z", 9)
        return from_flat_batch(zs, self.gravity).reshape(lead + (9,))

    def flat_input(self, x: ArrayLike, u: ArrayLike) -> Array:
        xs, us, lead = _pair(x, u, 9, 3, ("x", "u"))
        return psi_batch(xs, us).reshape(lead + (3,))

    def physical_input(self, z: ArrayLike, v: ArrayLike) -> Array:
        zs, js, lead = _pair(z, v, 9, 3, ("z", "v"))
        out, singular = psi_inv_batch(zs, js, self.gravity)
        if singular:
            raise InvalidArgumentError(_SINGULAR.format(what="physical_input"))
        return out.reshape(lead + (3,))

    def state_constraints(self, z: Array) -> StateConstraints:
        """Rows ``G z <= h`` (section 11, ``fmpc_shield.models.quadrotor_limits``), inner
        approximations of ``|v_i| <= speed_max``, ``|a + g e3| <= c_max``, the tilt cone and
        ``b3_t . (a + g e3) >= c_min`` (the current thrust axis ``b3_t``: exact at ``z``);
        speed bound ``sqrt(3) speed_max``. Trusts ``z`` (shape ``(9,)``)."""
        c, _, _, _, _, _, b30, b31, b32 = thrust_frame(z[6], z[7], z[8], self.gravity)
        if math.isnan(c):
            raise InvalidArgumentError(_SINGULAR.format(what="state_constraints"))
        return self._limits.at((b30, b31, b32))  # type: ignore[attr-defined]

    def input_polytope(self, z: ArrayLike) -> tuple[Array, Array]:
        """Exact image of the input box at ``z`` (quadrotor.md section 3): ``H (6, 3)``, ``g (6,)``
        with rows ``+-b3 . j <= tau_max`` (``tau``), ``-+b2 . j <= c w_max`` (``wx``) and
        ``+-b1 . j <= c w_max`` (``wy``), in the order upper, lower per input."""
        one = _one(z, 9)
        z = one[0] if one is not None else finite_array(z, "z", shape=(9,))
        c, b10, b11, b12, b21, b22, b30, b31, b32 = thrust_frame(z[6], z[7], z[8], self.gravity)
        if math.isnan(c):
            raise InvalidArgumentError(_SINGULAR.format(what="input_polytope"))
        b1, b2, b3 = [b10, b11, b12], [0.0, b21, b22], [b30, b31, b32]
        H = np.array([b3, b2, b1, b3, b2, b1]) * _ROW_SIGNS
        cw, tau = c * self.body_rate_max, self.thrust_rate_max
        return H, np.array([tau, cw, cw, tau, cw, cw])

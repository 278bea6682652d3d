"""The Ackermann vehicle of the paper (eq. 13) as a differentially flat system.

It is flat with ``y = [px, py]``, ``q = 2`` (eq. 14, 15, corrected in ``docs/design/math.md``
section 2); its input box becomes, at the current flat state, an exact polytope in ``v``
(eq. 16, corrected in math.md section 3). With the input held, its motion over a step is
known in closed form (math.md section 1): ``step`` is exact for every ``dt``, so a backup
circle flown by it is flown exactly (``docs/design/safety.md``).

The maps take a single vector or a batch. A single finite float64 vector, what the filters,
the gatekeeper and the environment pass each step, takes a fast path: the same operations
on Python floats (numpy's ``hypot``, which ``math.hypot`` does not round alike), so its
outputs are bit for bit those of the general path on one vector (``tests/models/test_flat.py``).
On one vector the general path's ``physical_input`` raises the scalar speed to powers with
C's ``pow``, a batch with numpy's square and SIMD power: those two may differ in the last
bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._jit import kernel
from fmpc_shield._validate import finite_array, finite_floats, positive_float, real_float
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.models.flat import FlatSystem

__all__ = ["Ackermann"]

Array = NDArray[np.float64]

#: ``np.sinc``'s stand-in for a zero argument (``np.finfo(float).eps``).
_EPS = float(np.finfo(float).eps)
#: Relative rounding forgiven on ``state_speed_range`` (``state_range_violation``): the exact
#: step keeps the speed in the range up to rounding; the between-samples bound moves by as much.
SPEED_TOL = 1e-12


@dataclass(frozen=True)
class Ackermann(FlatSystem):
    """Kinematic car with a first-order speed loop (eq. 13).

    State ``x = [px (m), py (m), theta (rad), s (m/s)]``; input ``u = [s_c (m/s), kappa_c (1/m)]``:

        px' = s cos(theta),  py' = s sin(theta),  theta' = s kappa_c,  s' = a_s s + b_s s_c

    Flat output ``y = [px, py]`` (``q = 2``), so ``z = [px, py, px', py']`` and
    ``v = [px'', py'']``.
    The flat maps are singular at ``s = 0``; ``speed_range[0] > 0`` keeps the car away from it.
    The speed loop must be stable (``a_s < 0``): a held speed command ``s_c`` then drives the
    speed to the steady state ``-(b_s / a_s) s_c``, and every speed stays in
    ``state_speed_range`` once it starts there.

    Attributes:
        a_s: speed-loop pole (1/s), paper -1.2; must be negative (a stable speed loop).
        b_s: speed-loop gain (1/s), paper 1.2; must be positive.
        speed_range: ``(s_min, s_max)`` commanded speed box (m/s), paper (3, 12).
        curvature_range: ``(kappa_min, kappa_max)`` commanded curvature box (1/m), paper +-0.1.
    """

    a_s: float = -1.2
    b_s: float = 1.2
    speed_range: tuple[float, float] = (3.0, 12.0)
    curvature_range: tuple[float, float] = (-0.1, 0.1)

    state_dim = 4
    input_dim = 2
    output_dim = 2
    order = 2

    def __post_init__(self) -> None:
        a_s = real_float(self.a_s, "Ackermann: a_s")
        if a_s >= 0.0:
            raise InvalidArgumentError(
                f"Ackermann: a_s must be < 0 (a stable speed loop, so that the speed stays "
                f"bounded by the input range), got {a_s}"
            )
        object.__setattr__(self, "a_s", a_s)
        object.__setattr__(self, "b_s", positive_float(self.b_s, "Ackermann: b_s"))
        s_lo, s_hi = (float(s) for s in self.speed_range)
        k_lo, k_hi = (float(k) for k in self.curvature_range)
        if not (np.isfinite(s_lo) and np.isfinite(s_hi) and 0.0 < s_lo < s_hi):
            raise InvalidArgumentError(
                f"Ackermann: speed_range must satisfy 0 < s_min < s_max (finite), "
                f"got {self.speed_range}"
            )
        if not (np.isfinite(k_lo) and np.isfinite(k_hi) and k_lo < k_hi):
            raise InvalidArgumentError(
                f"Ackermann: curvature_range must satisfy kappa_min < kappa_max (finite), "
                f"got {self.curvature_range}"
            )
        object.__setattr__(self, "speed_range", (s_lo, s_hi))
        object.__setattr__(self, "curvature_range", (k_lo, k_hi))

    @cached_property
    def _bounds(self) -> tuple[Array, Array]:
        """The input box's corners, read-only (built once)."""
        (s_lo, s_hi), (k_lo, k_hi) = self.speed_range, self.curvature_range
        lower, upper = np.array([s_lo, k_lo]), np.array([s_hi, k_hi])
        lower.setflags(write=False)
        upper.setflags(write=False)
        return lower, upper

    @property
    def input_lower(self) -> Array:
        return self._bounds[0].copy()

    @property
    def input_upper(self) -> Array:
        return self._bounds[1].copy()

    def clip_input(self, u: ArrayLike) -> Array:
        """Project ``u`` onto the input box (``np.clip``)."""
        (s_lo, s_hi), (k_lo, k_hi) = self.speed_range, self.curvature_range
        one = finite_floats(u, 2)
        if one is None:
            return np.clip(np.asarray(u, float), *self._bounds)
        s_c, kappa = one  # np.clip's order: max with the lower bound, then min with the upper
        s_c = s_c if s_c > s_lo else s_lo
        kappa = kappa if kappa > k_lo else k_lo
        return np.array([s_c if s_c < s_hi else s_hi, kappa if kappa < k_hi else k_hi])

    @property
    def state_speed_range(self) -> tuple[float, float]:
        """``(lo, hi)`` (m/s): the speeds the car's states can have, the hull of the commanded
        ``speed_range`` and the steady states ``-(b_s / a_s) speed_range``.

        Invariant: from a speed in it, every input in the box keeps the speed in it (the speed
        moves monotonically from ``s_0`` toward the steady state of the command).
        """
        gain = -self.b_s / self.a_s
        s_lo, s_hi = self.speed_range
        return min(s_lo, gain * s_lo), max(s_hi, gain * s_hi)

    def normalized_state(self, x: Array) -> Array:
        """``x`` with its heading ``x[2]`` wrapped into ``[-pi, pi]`` (``FlatSystem``: why, and
        where it is applied): a heading already there is returned as it is (the same array);
        another becomes ``atan2(sin(theta), cos(theta))``, the heading the maps' exact sine and
        cosine see. ``math.remainder(theta, 2 pi)`` would reduce by the float ``2 pi``, off by
        ``n (2 pi - fl(2 pi))``: 0.04 rad at 1e15 rad."""
        theta = float(x[2])
        if -math.pi <= theta <= math.pi:
            return x
        out = x.copy()
        out[2] = math.atan2(math.sin(theta), math.cos(theta))
        return out

    def state_range_violation(self, x: Array) -> str | None:
        """None when the speed ``x[3]`` lies in ``state_speed_range`` (up to ``SPEED_TOL``
        relative), else why not: the range every input keeps the car in, and the one the
        backup circles' between-samples bound assumes (``BackupCircles.step_deviation`` takes
        the longest step arc from it: a faster car strays farther between samples than the
        margin covers)."""
        s = float(x[3])
        lo, hi = self.state_speed_range
        if lo * (1.0 - SPEED_TOL) <= s <= hi * (1.0 + SPEED_TOL):
            return None
        return (
            f"the speed x[3] = {s!r} m/s lies outside the car's state speed range [{lo}, {hi}] "
            "m/s (Ackermann.state_speed_range, the speeds every input in the box keeps it in): "
            "the between-samples bound of its certificate (BackupCircles.step_deviation, which "
            "the margin must cover) takes the longest step arc from those speeds, so a car "
            "outside them can leave the certified rings between samples by more than the margin"
        )

    def arc_length(self, speed: ArrayLike, speed_command: ArrayLike, dt: float) -> Array:
        """Distance (m) driven in ``dt`` from ``speed`` with ``speed_command`` held (math.md
        section 1): ``L = s_ss dt + (s_0 - s_ss) expm1(a_s dt) / a_s``, ``s_ss = -(b_s / a_s)
        s_c``; broadcast over the arguments."""
        s0 = np.asarray(speed, float)
        s_ss = (-self.b_s / self.a_s) * np.asarray(speed_command, float)
        return s_ss * dt + (s0 - s_ss) * (math.expm1(self.a_s * dt) / self.a_s)

    def max_step_arc(self, dt: float) -> float:
        """The largest ``arc_length`` of one step of ``dt`` over the states' speeds
        (``state_speed_range``) and the commanded speeds (``arc_length`` grows with both)."""
        return float(self.arc_length(self.state_speed_range[1], self.speed_range[1], dt))

    @property
    def min_turn_radius(self) -> float:
        """Radius (m) of the tightest turn, ``1 / max |kappa|``."""
        return 1.0 / max(abs(self.curvature_range[0]), abs(self.curvature_range[1]))

    def dynamics(self, x: Array, u: Array) -> Array:
        theta, s = x[..., 2], x[..., 3]
        s_c, kappa = u[..., 0], u[..., 1]
        return np.stack(
            [s * np.cos(theta), s * np.sin(theta), s * kappa, self.a_s * s + self.b_s * s_c],
            axis=-1,
        )

    def step(self, x: ArrayLike, u: ArrayLike, dt: float) -> Array:
        """The state after holding ``u`` for ``dt``, exactly (math.md section 1).

        The speed relaxes to ``s_ss = -(b_s / a_s) s_c``: ``s(t) = s_ss + (s_0 - s_ss)
        e^{a_s t}``, covering the arc length ``L = arc_length(s_0, s_c, dt)``. The heading turns
        by ``kappa L`` and the position moves along the chord of the arc of curvature ``kappa``:
        ``L sinc(kappa L / 2) (cos, sin)(theta_0 + kappa L / 2)`` with the unnormalised
        ``sinc(y) = sin(y) / y``, accurate as ``kappa -> 0`` (no branch). Broadcasts over
        leading axes of ``x (..., 4)`` and ``u (..., 2)``.
        """
        one_x, one_u = finite_floats(x, 4), finite_floats(u, 2)
        if one_x is not None and one_u is not None:
            return self._step_one(one_x, one_u, dt)
        x = np.asarray(x, float)
        u = np.asarray(u, float)
        theta, s0 = x[..., 2], x[..., 3]
        s_c, kappa = u[..., 0], u[..., 1]
        decay = math.exp(self.a_s * dt)
        s_ss = (-self.b_s / self.a_s) * s_c
        L = self.arc_length(s0, s_c, dt)
        turn = kappa * L
        mid = theta + 0.5 * turn
        chord = L * np.sinc(turn / (2.0 * np.pi))  # np.sinc(y / pi) = sin(y) / y
        return np.stack(
            [
                x[..., 0] + chord * np.cos(mid),
                x[..., 1] + chord * np.sin(mid),
                theta + turn,
                s_ss + (s0 - s_ss) * decay,
            ],
            axis=-1,
        )

    def _step_one(self, x: list[float], u: list[float], dt: float) -> Array:
        """``step`` of one state, on floats (the same operations, in the same order)."""
        px, py, theta, s0 = x
        s_c, kappa = u
        decay = math.exp(self.a_s * dt)
        s_ss = (-self.b_s / self.a_s) * s_c
        L = s_ss * dt + (s0 - s_ss) * (math.expm1(self.a_s * dt) / self.a_s)  # arc_length
        turn = kappa * L
        mid = theta + 0.5 * turn
        y = math.pi * (turn / (2.0 * np.pi))  # np.sinc(turn / (2 pi)), as numpy computes it
        y = y if y != 0.0 else _EPS
        chord = L * (math.sin(y) / y)
        return np.array(
            [
                px + chord * math.cos(mid),
                py + chord * math.sin(mid),
                theta + turn,
                s_ss + (s0 - s_ss) * decay,
            ]
        )

    def to_flat(self, x: ArrayLike) -> Array:
        one = finite_floats(x, 4)
        if one is not None:
            px, py, theta, s = one
            return np.array([px, py, s * math.cos(theta), s * math.sin(theta)])
        x = finite_array(x, "x", last_dim=4)
        theta, s = x[..., 2], x[..., 3]
        return np.stack([x[..., 0], x[..., 1], s * np.cos(theta), s * np.sin(theta)], axis=-1)

    def from_flat(self, z: ArrayLike) -> Array:
        z = finite_array(z, "z", last_dim=4)
        return np.stack(
            [
                z[..., 0],
                z[..., 1],
                np.arctan2(z[..., 3], z[..., 2]),
                np.hypot(z[..., 2], z[..., 3]),
            ],
            axis=-1,
        )

    def flat_input(self, x: ArrayLike, u: ArrayLike) -> Array:
        one_x, one_u = finite_floats(x, 4), finite_floats(u, 2)
        if one_x is not None and one_u is not None:
            theta, s = one_x[2], one_x[3]
            s_c, kappa = one_u
            along = self.a_s * s + self.b_s * s_c
            lateral = kappa * (s * s)  # numpy squares s**2
            c, si = math.cos(theta), math.sin(theta)
            return np.array([c * along - si * lateral, si * along + c * lateral])
        x = finite_array(x, "x", last_dim=4)
        u = finite_array(u, "u", last_dim=2)
        theta, s = x[..., 2], x[..., 3]
        s_c, kappa = u[..., 0], u[..., 1]
        along = self.a_s * s + self.b_s * s_c
        lateral = kappa * s**2
        c, si = np.cos(theta), np.sin(theta)
        return np.stack([c * along - si * lateral, si * along + c * lateral], axis=-1)

    def physical_input(self, z: ArrayLike, v: ArrayLike) -> Array:
        one_z, one_v = finite_floats(z, 4), finite_floats(v, 2)
        if one_z is not None and one_v is not None:
            z3, z4 = one_z[2], one_z[3]
            s = float(np.hypot(z3, z4))  # numpy's hypot (math.hypot rounds differently)
            if s <= 0.0:
                raise InvalidArgumentError(_SINGULAR)
            v1, v2 = one_v  # s is a scalar below, as in the general path: powers by C's pow
            s_c = (z3 * v1 + z4 * v2 - self.a_s * s**2) / (self.b_s * s)
            kappa = (z3 * v2 - z4 * v1) / s**3
            return np.array([s_c, kappa])
        u = self._psi_inv(finite_array(z, "z", last_dim=4), finite_array(v, "v", last_dim=2))
        if u is None:
            raise InvalidArgumentError(_SINGULAR)
        return u

    def plan_inputs(self, z: Array, v: Array) -> Array | None:
        """``FlatSystem.plan_inputs``: ``physical_input``'s operations, then ``np.clip``, in one
        kernel over the ``(k, 4)`` and ``(k, 2)`` rows, ``|w|`` and ``|w|^3`` by numpy (its
        ``hypot`` and power, as ``_psi_inv``), so the same bits."""
        s = np.hypot(z[:, 2], z[:, 3])
        lo, hi = self._bounds
        u, moving = _plan_inputs(z, v, s, s**3, self.a_s, self.b_s, lo, hi)
        return u if moving else None

    def _psi_inv(self, z: Array, v: Array) -> Array | None:
        """``psi^-1`` of float arrays ``(..., 4)`` and ``(..., 2)``; None at zero speed."""
        z3, z4 = z[..., 2], z[..., 3]
        s = np.hypot(z3, z4)
        if not (s > 0.0).all():
            return None
        v1, v2 = v[..., 0], v[..., 1]
        s_c = (z3 * v1 + z4 * v2 - self.a_s * s**2) / (self.b_s * s)
        kappa = (z3 * v2 - z4 * v1) / s**3
        u = np.empty((*s.shape, 2))  # np.stack's result, without its Python
        u[..., 0], u[..., 1] = s_c, kappa
        return u

    def input_polytope(self, z: ArrayLike) -> tuple[Array, Array]:
        """Exact image of the input box at ``z`` (math.md eq. 16, corrected).

        With ``w = z[2:4]`` and ``s = |w|``:
        ``(s_min b_s + a_s s) s <= w.v <= (s_max b_s + a_s s) s`` and
        ``kappa_min s^3 <= z3 v2 - z4 v1 <= kappa_max s^3``. Returns ``H (4x2)``, ``g (4,)``
        with ``H v <= g``.
        """
        one = finite_floats(z, 4)
        if one is None:
            one = finite_array(z, "z", shape=(4,)).tolist()
        w3, w4 = one[2], one[3]
        s = float(np.hypot(w3, w4))
        if s <= 0.0:
            raise InvalidArgumentError("input_polytope: the flat map is singular at zero speed")
        (s_lo, s_hi), (k_lo, k_hi) = self.speed_range, self.curvature_range
        H = np.array([[w3, w4], [-w3, -w4], [-w4, w3], [w4, -w3]])  # w, -w, perp, -perp
        g = np.array(
            [
                (s_hi * self.b_s + self.a_s * s) * s,
                -(s_lo * self.b_s + self.a_s * s) * s,
                k_hi * s**3,
                -k_lo * s**3,
            ]
        )
        return H, g


_SINGULAR = "physical_input: the flat map is singular at zero speed (|z[2:4]| = 0)"


@kernel
def _plan_inputs(
    z: Array, v: Array, s: Array, s3: Array, a_s: float, b_s: float, lo: Array, hi: Array
) -> tuple[Array, bool]:
    """``np.clip(psi^-1(z_k, v_k), lo, hi)`` for each row (``Ackermann._psi_inv``'s operations
    in its order, ``s**2`` as numpy's square ``s * s``, ``s = |w|`` and ``s3 = s**3`` given),
    and whether every ``s_k > 0`` (else the rows are not computed)."""
    u = np.empty((s.size, 2))
    for k in range(s.size):
        if not s[k] > 0.0:  # zero speed (or NaN): psi^-1 is singular
            return u, False
    for k in range(s.size):
        z3, z4, v1, v2 = z[k, 2], z[k, 3], v[k, 0], v[k, 1]
        s_c = (z3 * v1 + z4 * v2 - a_s * (s[k] * s[k])) / (b_s * s[k])
        kappa = (z3 * v2 - z4 * v1) / s3[k]
        u[k, 0] = s_c if s_c != s_c else min(max(s_c, lo[0]), hi[0])  # np.clip's, NaN kept
        u[k, 1] = kappa if kappa != kappa else min(max(kappa, lo[1]), hi[1])
    return u, True

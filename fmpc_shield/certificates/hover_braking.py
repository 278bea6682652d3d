"""Braking to hover: the quadrotor's backup certificate (``docs/design/quadrotor.md`` 5-9, 13).

**The maneuver.** One option: brake each axis of the flat chain in discrete time, the jerk
held over each control period ``h = dt``, to exact rest (``v = 0``, ``a = 0``: hover), where
it stays. Per axis, with ``|j| <= U`` and ``|a| <= A``:

    x+ = v + a h / 2                           (v - a h / 2 after the step; j does not move it)
    a* = -sign(x+) min(A, U h G(|x+| / (U h^2)))
    j  = clip((a* - a) / h, -U, U)

``G`` interpolates linearly between ``G(k (k + 1) / 2) = k``: the lattice of states that
``j = -U`` for ``k`` steps brings exactly to rest, so the curve ``a = a*(v - a h / 2)`` is
followed with ``j = -U`` (a discrete S-curve: ramp, cruise at ``A``, ramp to rest) and ends in a
two-step deadbeat. The law is continuous, keeps ``|a| <= A`` (``a + j h`` lies between ``a``
and ``a*``) and reaches rest from every ``|a| <= A`` in finitely many steps.

**Limits.** ``A = accel_limit(model)``: every ``|a_i| <= A`` keeps the thrust ``|a + g e3|`` in
``thrust_range`` and the tilt below ``tilt_max``. With ``c >= g - A`` the input set ``V(z)``
holds the ball ``|j| <= J = min((g - A) w_max, tau_max)``, so ``U = J / sqrt(3)`` per axis is
admissible at every state of a braking path, between samples too (``a`` is linear within a
step): the inner loop of ``Quadrotor.step`` never clips a braking step, which is therefore the
chain's exact step.

**Certificate.** A state is certified when ``|a_i| <= A``, the law reaches rest, and the box of
every position the law passes (``box``: per axis the samples and each step's interior
extremum of its cubic) grown by ``margin`` clears every barrier
(``fmpc_shield.certificates.box_clearance``, whose bounds are monotone in the box). The law is a
state feedback, so the maneuver from the next state is the tail of this one: its box lies in this
box, and a braking step lands on a certified state (the induction).

**Between samples.** A candidate step holds a jerk in ``V(z(t))`` (the inner loop projects
onto it), a braking step ``|j| <= J``; from the same state their paths part by at most
``(j_max + J) dt^3 / 6`` with ``j_max`` the largest jerk of ``V`` at the thrust a certified
state reaches within a step (``step_deviation``). The margin must cover it.

**Committed trajectories.** ``HoverBraking`` is a ``TrajectoryCertificate``, so a gatekeeper
certifies the filter's plan as the plant flies it (``fmpc_shield.certificates.committed``):
``rollout`` is ``Quadrotor.step`` bit for bit, ``step_clearance`` checks each held step by a box
that provably holds its continuous path (``fmpc_shield.certificates.hover_paths``: the cubic of
the step's reference jerk, widened by ``|j| dt^3 / 6`` where the inner loop may clip), against
what each barrier in time occupies during the step, and refuses a step that ends outside the
flight envelope (``Quadrotor.in_flight_envelope``: a prefix of held inputs need not stay in the
acceleration box, and a tilt past ``tilt_max`` is a violation; PPO found one in training);
``switch_clearance`` is ``clearance`` (braking is flown for ever, against the barriers'
envelopes, so the start time does not matter);
``expand`` has no finite part. ``step_deviation`` keeps its bound: the committed steps need none
of it, but a gatekeeper checks the margin against it in both modes (1.95 mm at 0.05 s) and a
one-step gate (a policy wrapping this one) still relies on it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._jit import kernel
from fmpc_shield._validate import finite_array, nonnegative_float, positive_float
from fmpc_shield.barriers import Barrier
from fmpc_shield.certificates.backup import (
    BackupPolicy,
    check_option,
    default_backup,
    default_clearance,
)
from fmpc_shield.certificates.box_clearance import box_clearance
from fmpc_shield.certificates.hover_paths import (
    HoverScene,
    compile_hover,
    extrema,
    hold_rollout,
    step_clearance,
)
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.models.quadrotor import Quadrotor
from fmpc_shield.models.quadrotor_limits import accel_box

__all__ = ["HoverBraking", "accel_limit"]

Array = NDArray[np.float64]

#: ``|v|, |a|`` below this (m/s, m/s^2) is rest: the law's deadbeat ends it within two steps,
#: which move less than ``8 REST_TOL (dt + dt^2)``, added to the box.
REST_TOL = 1e-12
#: Relative rounding forgiven on ``|a_i| <= A`` (the limits hold with it: ``_premise``).
ACCEL_TOL = 1e-9
#: Rollout cap (steps); from ``|a| <= A`` at 12 m/s the law rests within 80 steps of 0.05 s.
MAX_STEPS = 100_000


def accel_limit(model: Quadrotor) -> float:
    """The largest ``A`` such that every acceleration with ``|a_i| <= A`` has thrust
    ``|a + g e3|`` in ``thrust_range`` and tilt at most ``tilt_max`` (quadrotor.md section 5):
    ``g - A >= c_min`` (the least thrust, at ``a = -A e3``), ``2 A^2 + (g + A)^2 <= c_max^2`` (the
    largest, at the upper corners) and ``sqrt(2) A <= (g - A) tan(tilt_max)`` (the largest tilt,
    at the lower corners)."""
    return accel_box(model.gravity, model.thrust_range, model.tilt_max)


@kernel
def _law(v: float, a: float, h: float, U: float, A: float) -> float:
    """The braking jerk of one axis (module docstring)."""
    x1 = v + 0.5 * a * h
    s = abs(x1) / (U * h * h)
    k = max(math.floor(0.5 * (math.sqrt(8.0 * s + 1.0) - 1.0)), 0.0)
    G = k + (s - 0.5 * k * (k + 1.0)) / (k + 1.0)
    target = -math.copysign(min(A, U * h * G), x1)
    return min(max((target - a) / h, -U), U)


@kernel
def _brake(
    z: Array, h: float, U: float, A: float, max_steps: int
) -> tuple[Array, Array, NDArray[np.bool_], Array]:
    """Roll the law out per axis from each flat state ``z (B, 9)``: the box ``(lo, hi)`` of
    its positions ``(B, 3)`` each, whether the state is certifiable (``|a_i| <= A``, up to
    ``ACCEL_TOL``, and every axis came to rest), and the first jerk."""
    B = z.shape[0]
    lo, hi, j0 = np.empty((B, 3)), np.empty((B, 3)), np.empty((B, 3))
    ok = np.ones(B, dtype=np.bool_)
    pad = 8.0 * REST_TOL * (h + h * h)
    for b in range(B):
        for i in range(3):
            p, v, a = z[b, i], z[b, 3 + i], z[b, 6 + i]
            low, high = p, p
            j0[b, i] = _law(v, a, h, U, A)
            ok[b] = ok[b] and abs(a) <= A * (1.0 + ACCEL_TOL)
            rested = False
            for _ in range(max_steps):
                if abs(v) <= REST_TOL and abs(a) <= REST_TOL:
                    rested = True
                    break
                j = _law(v, a, h, U, A)
                low, high = extrema(p, v, a, j, h, low, high)
                p, v, a = (p + h * (v + h * (0.5 * a + h * j / 6.0)),
                           v + h * (a + 0.5 * h * j), a + h * j)  # fmt: skip
                low, high = min(low, p), max(high, p)
            lo[b, i], hi[b, i] = low - pad, high + pad
            ok[b] = ok[b] and rested
    return lo, hi, ok, j0


@dataclass(frozen=True)
class HoverBraking:
    """Brake to hover, per axis, in discrete time (module docstring; quadrotor.md 5-7).

    ``clearance``, ``certify`` and ``box`` take one state ``(9,)`` or a batch ``(..., 9)``.
    Barriers: see ``fmpc_shield.certificates.box_clearance`` (spheres, ellipsoids, capsules,
    rotated boxes, keep-in boxes and ellipsoids; planar ones, convex polygons included, as
    vertical cylinders and prisms); anything else raises ``TypeError``.
    A ``PeriodicBackupPolicy`` (a gatekeeper stepping another control period refuses it).

    Attributes:
        model: the quadrotor.
        dt: the control period (s), ``> 0``: the law is exact for jerks held ``dt``.
        margin: clearance (m) the braking box keeps from every barrier, ``>= 0``.
        accel_max: ``A`` (m/s^2), in ``(0, accel_limit(model)]``; None: ``accel_limit(model)``.
    """

    model: Quadrotor
    dt: float
    margin: float = 0.2
    accel_max: float | None = None
    num_options: ClassVar[int] = 1

    def __post_init__(self) -> None:
        if not isinstance(self.model, Quadrotor):
            raise ArgumentTypeError(
                f"HoverBraking: model must be a Quadrotor, got {type(self.model).__name__}"
            )
        object.__setattr__(self, "dt", positive_float(self.dt, "HoverBraking: dt"))
        object.__setattr__(self, "margin", nonnegative_float(self.margin, "HoverBraking: margin"))
        limit = accel_limit(self.model)
        given = self.accel_max
        accel = limit if given is None else positive_float(given, "HoverBraking: accel_max")
        if accel > limit:
            raise InvalidArgumentError(
                f"HoverBraking: accel_max must be <= {limit:.6g} m/s^2 (accel_limit: the thrust "
                f"range and the tilt limit of the model), got {accel}"
            )
        object.__setattr__(self, "accel_max", accel)

    @property
    def jerk_ball(self) -> float:
        """``J = min((g - A') w_max, tau_max)`` (m/s^3), ``A' = A (1 + ACCEL_TOL)``: the radius
        of a jerk ball inside ``V(z)`` at every state with ``|a_i| <= A'``."""
        m = self.model
        A = self.accel_max * (1.0 + ACCEL_TOL)
        return min((m.gravity - A) * m.body_rate_max, m.thrust_rate_max)

    @property
    def jerk_max(self) -> float:
        """``U = J / sqrt(3)`` (m/s^3): the braking law's jerk bound per axis."""
        return self.jerk_ball / math.sqrt(3.0)

    def _rollout(self, x: ArrayLike) -> tuple[Array, Array, NDArray[np.bool_], tuple[int, ...]]:
        """``(lo, hi, certifiable, lead shape)`` of the states ``x`` (validated), as rows."""
        z = self.model.to_flat(x)
        lead = z.shape[:-1]
        zs = z.reshape(-1, 9)
        lo, hi, ok, _ = _brake(zs, self.dt, self.jerk_max, self.accel_max, MAX_STEPS)
        return lo, hi, ok, lead

    def box(self, x: ArrayLike) -> tuple[Array, Array]:
        """``(lo, hi)``, each ``(..., 3)``: the box that holds every future position of the
        braking law from ``x``, between samples included."""
        lo, hi, _, lead = self._rollout(x)
        return lo.reshape(lead + (3,)), hi.reshape(lead + (3,))

    def clearance(self, x: ArrayLike, barriers: Sequence[Barrier] | HoverScene) -> Array:
        """Signed clearance (m) of the braking box grown by ``margin``, shape ``(..., 1)``;
        ``>= 0`` is certified, never above the true clearance; ``-inf`` where the state is not
        certifiable (an acceleration outside ``|a_i| <= A``, or no rest within ``MAX_STEPS``);
        ``+inf`` without barriers. ``barriers`` may be compiled (``compile``)."""
        scene = self.compile(barriers).envelope
        lo, hi, ok, lead = self._rollout(x)
        clr = np.where(ok, box_clearance(lo, hi, scene) - self.margin, -np.inf)
        return clr.reshape(lead + (1,))

    def certify(self, x: ArrayLike, barriers: Sequence[Barrier]) -> NDArray[np.bool_]:
        """``clearance(x, barriers) >= 0``, shape ``(..., 1)``."""
        return self.clearance(x, barriers) >= 0.0

    def best_option(self, x: ArrayLike, barriers: Sequence[Barrier]) -> int:
        """Option 0, the only one (``x`` is checked)."""
        finite_array(x, "x", shape=(9,))
        return 0

    def command(self, x: ArrayLike, option: int, u_hint: ArrayLike | None = None) -> Array:
        """``psi^-1(z, j)`` of the law's jerk ``j`` at ``x`` (``u_hint`` is ignored: braking has no
        free input); inside the input box wherever ``|a_i| <= A``."""
        x = finite_array(x, "x", shape=(9,))
        check_option(option, self.num_options)
        z = self.model.to_flat(x)
        _, _, _, j0 = _brake(z[None], self.dt, self.jerk_max, self.accel_max, 0)
        return self.model.physical_input(z, j0[0])

    # ------------------------------------------------------ committed trajectories

    def compile(self, barriers: Sequence[Barrier] | HoverScene) -> HoverScene:
        """The barriers checked and compiled once for the calls of one step (every method
        taking ``barriers`` accepts it): timed ones both by their envelope, for braking, and
        stacked for the held steps' intervals (``hover_paths.HoverScene``)."""
        return compile_hover(barriers, self.model.flat_dim)

    def rollout(self, x: Array, inputs: Array, dt: float) -> Array:
        """``TrajectoryCertificate.rollout``: ``Quadrotor.step`` held ``dt`` for each input,
        bit for bit (``hover_paths.hold_rollout``)."""
        return hold_rollout(self.model, x, inputs, dt)

    def step_clearance(
        self,
        states: Array,
        inputs: Array,
        dt: float,
        barriers: Sequence[Barrier] | HoverScene,
        t0: float,
    ) -> Array:
        """``TrajectoryCertificate.step_clearance``: each held step's box, which provably holds
        its continuous position path, grown by ``margin``; barriers in time by what they
        occupy during the step (``hover_paths``; quadrotor.md section 13)."""
        scene = self.compile(barriers)
        return step_clearance(self.model, states, inputs, dt, scene, t0, self.margin)

    def switch_clearance(
        self,
        states: Array,
        times: Array,
        barriers: Sequence[Barrier] | HoverScene,
        first: bool = False,
    ) -> Array:
        """``TrajectoryCertificate.switch_clearance``, ``(j, 1)``: ``clearance`` at each state
        (``-inf`` at a non-finite one). The ``times`` are not needed: braking is flown for ever,
        so it clears every barrier in time by its whole ``envelope()`` from any start. With
        ``first`` only the rows up to the first certified one are returned."""
        X = np.asarray(states, dtype=float).reshape(-1, 9)
        out = np.full((len(X), 1), -np.inf)
        finite = np.isfinite(X).all(axis=1)
        if finite.any():
            out[finite] = self.clearance(X[finite], barriers)
        if first:
            hit = np.flatnonzero(out[:, 0] >= 0.0)
            if hit.size:
                return out[: hit[0] + 1]
        return out

    def expand(self, x: Array, option: int, dt: float) -> tuple[Array, int]:
        """No finite part: braking is a state feedback, flown by ``command`` each step."""
        check_option(option, self.num_options)
        return np.empty((0, self.model.input_dim)), 0

    def step_deviation(self, dt: float) -> float:
        """``(j_max + J) dt^3 / 6`` (m), ``j_max = sqrt(2 ((c_A + tau_max dt) w_max)^2 +
        tau_max^2)`` with ``c_A = |(A, A, g + A)|`` the largest thrust of a certified state: how
        far the path of any input held for ``dt`` strays from the braking path certified at the
        step's start (quadrotor.md section 8). Committed trajectories check each held step as
        its path and need none of it; it is kept for the one-step gate (section 13)."""
        dt = positive_float(dt, "dt")
        m, A = self.model, self.accel_max * (1.0 + ACCEL_TOL)
        c_top = math.sqrt(2.0 * A * A + (m.gravity + A) ** 2) + m.thrust_rate_max * dt
        j_max = math.hypot(math.sqrt(2.0) * c_top * m.body_rate_max, m.thrust_rate_max)
        return (j_max + self.jerk_ball) * dt**3 / 6.0


#: The quadrotor's default planning clearance, in margins (``default_clearance``).
QUADROTOR_CLEARANCE_FACTOR = 1.5


@default_backup.register(Quadrotor)
def _(model: Quadrotor, *, dt: float, margin: float = 0.2) -> BackupPolicy:
    return HoverBraking(model, dt=dt, margin=margin)  # braking to hover, a discrete law for dt


@default_clearance.register(Quadrotor)
def _(model: Quadrotor, margin: float) -> float:
    # Braking to hover sweeps ahead of the state: a filter planning to the barriers (or to the
    # margin only) leads into states the gatekeeper refuses, and the quadrotor stalls in front
    # of them (docs/results/quadrotor.md has the wall demo with clearance 0).
    return QUADROTOR_CLEARANCE_FACTOR * margin

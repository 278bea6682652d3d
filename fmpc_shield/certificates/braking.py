"""Braking to rest: the point mass's backup certificate (``docs/design/braking.md``).

**The maneuver.** One option: brake each axis in discrete time, ``u_i = -sign(v_i) min(a,
|v_i| / dt)`` held for ``dt`` (``a = accel_max``). With the exact zero-order-hold double
integrator the speed along an axis drops by ``a dt`` per step until it is below ``a dt``, and
the next step ends exactly at rest, where the law applies ``u = 0`` forever.

**The box.** Every future position of the braking law, between samples included, lies in the
axis-aligned box ``B(x) = prod_i [p_i, p_i + sign(v_i) e(v_i)]`` with
``e(v) = v^2 / (2 a) + |v| dt / 2``, an upper bound on the discrete stopping distance: per
axis the path is monotone, and ``B(x+)`` lies inside ``B(x)`` along the law, because for
``|v| >= a dt`` a step covers ``|v| dt - a dt^2 / 2`` and
``e(v) - (|v| dt - a dt^2 / 2) = e(|v| - a dt) + a dt^2 / 2``, and for ``|v| < a dt`` it
covers ``|v| dt / 2 = e(v) - v^2 / (2 a)``. So once certified, the braking law stays
certified until it rests, and then for ever.

**Between samples.** A candidate input held over a step leaves the braking path certified at
the step's start by at most ``|u_max - u_min| dt^2 / 2`` (the two paths start at the same
state, and their accelerations differ by at most ``u_max - u_min`` per axis), and that path
lies in ``B(x)``; so ``margin`` must cover ``step_deviation(dt)`` (braking.md).

**Certificate.** The option is certified when ``B(x)`` grown by ``margin`` clears every barrier.
Its clearance (m) per barrier kind, one ``barrier_capability`` ("braking-box clearance"):

* keep-out disc ``(c, r)``: ``dist(c, B) - r - margin`` (exact);
* keep-out capsule (segment ``S``, radius ``r``): ``dist(S, B) - r - margin`` (exact: 0 when
  they meet, else the least vertex-to-edge distance of the two convex polygons);
* keep-out ellipse (any other ``QuadraticKeepOut``): that of its circumscribed disc (a lower
  bound);
* keep-out ``ConvexPolygon``: ``dist(P, B) - margin``, exact when they are apart (the least
  vertex-to-polygon distance of the two), the separating-axis bound (``<= 0``) when they meet
  (``fmpc_shield.certificates.box_polytopes``); a moving polygon by the polygon it sweeps;
* keep-in ellipse ``K`` (also a ``KeepInEllipsoid`` on the position): the least depth of a box
  corner inside ``K``, minus ``margin`` (the depth is concave on ``K``, so the corners are the
  box's shallowest points); the depth is the dual lower bound of
  ``fmpc_shield.barriers.ellipse_distance``; a corner ``q`` outside counts ``-|q| (1 - 1 / rho)``
  (``rho^2 = q^T E q``), the distance to the boundary point ``q / rho`` negated, which is at
  most minus its distance to ``K``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, nonnegative_float, positive_float
from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    Circle,
    ConvexPolygon,
    KeepInEllipse,
    KeepInEllipsoid,
    QuadraticKeepOut,
    TimedBarrier,
)
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.barriers.ellipse_distance import (
    ellipse_distance_bounds,
    ellipse_frames,
    ellipse_row,
)
from fmpc_shield.certificates.backup import BackupPolicy, check_option, default_backup
from fmpc_shield.certificates.box_polytopes import prisms
from fmpc_shield.errors import ArgumentTypeError
from fmpc_shield.models.double_integrator import DoubleIntegrator

__all__ = ["BrakingBackup"]

Array = NDArray[np.float64]


def _point_box_distance(p: Array, lo: Array, hi: Array) -> Array:
    """Distance from points ``p`` to the boxes ``[lo, hi]`` (broadcast over ``(..., 2)``)."""
    return np.linalg.norm(p - np.clip(p, lo, hi), axis=-1)


def _point_segment_distance(p: Array, a: Array, seg: Array, inv_len2: float) -> Array:
    """Distance from points ``p (..., 2)`` to the segment ``[a, a + seg]``."""
    t = np.clip(((p - a) @ seg) * inv_len2, 0.0, 1.0)
    return np.linalg.norm(p - a - t[..., None] * seg, axis=-1)


def _corners(lo: Array, hi: Array) -> Array:
    """The four corners ``(..., 4, 2)`` of the boxes ``[lo, hi]``."""
    return np.stack(
        [
            lo,
            np.stack([lo[..., 0], hi[..., 1]], axis=-1),
            np.stack([hi[..., 0], lo[..., 1]], axis=-1),
            hi,
        ],
        axis=-2,
    )


@barrier_capability("braking-box clearance")
def _box_clearance(barrier: Barrier, lo: Array, hi: Array, flat_dim: int, where: str) -> Array:
    """Signed distance (m) from the boxes ``[lo, hi]`` (``(..., 2)``) to ``barrier``, positive
    when the box is clear of it (a lower bound in the safe direction), shape ``(...)``."""


@_box_clearance.register(Circle)
def _(barrier: Circle, lo: Array, hi: Array, flat_dim: int, where: str) -> Array:
    return _point_box_distance(barrier.center, lo, hi) - barrier.radius


@_box_clearance.register(QuadraticKeepOut)
def _(barrier: QuadraticKeepOut, lo: Array, hi: Array, flat_dim: int, where: str) -> Array:
    return _point_box_distance(barrier.center, lo, hi) - barrier.bounding_radius


@_box_clearance.register(Capsule)
def _(barrier: Capsule, lo: Array, hi: Array, flat_dim: int, where: str) -> Array:
    a, b = barrier.start, barrier.end
    seg = b - a
    len2 = float(seg @ seg)
    inv_len2 = 1.0 / len2 if len2 > 0.0 else 0.0
    # Liang-Barsky: the parameter interval of the segment inside each box.
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo, t_hi = (lo - a) / seg, (hi - a) / seg
    flat_axis = seg == 0.0
    inside_axis = (lo <= a) & (a <= hi)
    enter = np.where(flat_axis, np.where(inside_axis, 0.0, np.inf), np.minimum(t_lo, t_hi))
    leave = np.where(flat_axis, np.where(inside_axis, 1.0, -np.inf), np.maximum(t_lo, t_hi))
    meets = np.maximum(enter.max(-1), 0.0) <= np.minimum(leave.min(-1), 1.0)
    apart = np.minimum(_point_box_distance(a, lo, hi), _point_box_distance(b, lo, hi))
    corner = _point_segment_distance(_corners(lo, hi), a, seg, inv_len2).min(-1)
    return np.where(meets, 0.0, np.minimum(apart, corner)) - barrier.radius


@_box_clearance.register(ConvexPolygon)
def _(barrier: ConvexPolygon, lo: Array, hi: Array, flat_dim: int, where: str) -> Array:
    lo, hi = np.broadcast_arrays(lo, hi)
    lo2, hi2 = (np.ascontiguousarray(a.reshape(-1, 2), dtype=float) for a in (lo, hi))
    ball = np.array([barrier.bounding_radius])
    value = prisms(lo2, hi2, barrier.center[None], ball, barrier.vertices[None],
                   barrier.normals[None], barrier.offsets[None])  # fmt: skip
    return value.reshape(lo.shape[:-1])


def _keep_in_depth(center: Array, E: Array, lo: Array, hi: Array, what: str) -> Array:
    """Least depth (m) of the boxes' corners inside the ellipse ``(p - center)^T E (p - center)
    <= 1`` (negative outside), a lower bound, shape ``(...)``."""
    g = ellipse_frames([ellipse_row(center, E, True, what)])
    rel = _corners(lo, hi) @ np.array([1.0, 1j]) - g.center[0]  # (..., 4)
    q = rel * g.rot[0]
    q0, q1 = np.abs(q.real), np.abs(q.imag)
    rho = np.sqrt(q0 * q0 * g.inv_a2[0][0] + q1 * q1 * g.inv_a2[1][0])
    depth = ellipse_distance_bounds(g, q0[..., None], q1[..., None])[..., 0, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        outside = -np.abs(rel) * (1.0 - 1.0 / rho)
    return np.where(rho < 1.0, depth, outside).min(-1)


@_box_clearance.register(TimedBarrier)
def _(barrier: TimedBarrier, lo: Array, hi: Array, flat_dim: int, where: str) -> Array:
    # braking is judged as one box over its whole duration: the envelope
    return _box_clearance(barrier.envelope(), lo, hi, flat_dim, where)


@_box_clearance.register(KeepInEllipse)
def _(barrier: KeepInEllipse, lo: Array, hi: Array, flat_dim: int, where: str) -> Array:
    what = f"BrakingBackup cannot certify {where} (KeepInEllipse)"
    return _keep_in_depth(barrier.center, barrier.E, lo, hi, what)


@_box_clearance.register(KeepInEllipsoid)
def _(barrier: KeepInEllipsoid, lo: Array, hi: Array, flat_dim: int, where: str) -> Array:
    what = f"BrakingBackup cannot certify {where}"
    center, E = barrier.position_block(flat_dim, 2, what)  # the speed is not the position
    return _keep_in_depth(center, E, lo, hi, f"{what} (KeepInEllipsoid)")


@dataclass(frozen=True)
class BrakingBackup:
    """Brake to rest, per axis, in discrete time (module docstring, braking.md).

    ``clearance``, ``certify`` and ``box`` accept one state ``(4,)`` or a batch ``(..., 4)``.
    Supported barriers: ``Circle``, any ``QuadraticKeepOut`` (``Ellipse``, by its bounding
    circle), ``Capsule``, ``ConvexPolygon``, ``KeepInEllipse`` and a ``KeepInEllipsoid`` acting
    on the position;
    anything else raises ``TypeError``.

    A ``PeriodicBackupPolicy``: a gatekeeper stepping another control period refuses it.

    Attributes:
        model: the point mass.
        dt: the control period (s), ``> 0``: the law is exact for inputs held ``dt``.
        margin: clearance (m) the braking box keeps from every barrier, ``>= 0``.
    """

    model: DoubleIntegrator
    dt: float
    margin: float = 0.2
    num_options: ClassVar[int] = 1

    def __post_init__(self) -> None:
        if not isinstance(self.model, DoubleIntegrator):
            raise ArgumentTypeError(
                f"BrakingBackup: model must be a DoubleIntegrator, got {type(self.model).__name__}"
            )
        object.__setattr__(self, "dt", positive_float(self.dt, "BrakingBackup: dt"))
        object.__setattr__(self, "margin", nonnegative_float(self.margin, "BrakingBackup: margin"))

    def stopping_extent(self, v: ArrayLike) -> Array:
        """``e(v) = v^2 / (2 a) + |v| dt / 2`` (m), at least the braking distance from ``v``."""
        speed = np.abs(np.asarray(v, float))
        return speed * speed / (2.0 * self.model.accel_max) + 0.5 * self.dt * speed

    def box(self, x: ArrayLike) -> tuple[Array, Array]:
        """``(lo, hi)``, each ``(..., 2)``: the box ``B(x)`` that holds every future position of
        the braking law from ``x``."""
        x = finite_array(x, "x", last_dim=4)
        p, v = x[..., :2], x[..., 2:4]
        far = p + np.sign(v) * self.stopping_extent(v)
        return np.minimum(p, far), np.maximum(p, far)

    def clearance(self, x: ArrayLike, barriers: Sequence[Barrier]) -> Array:
        """Signed clearance (m) of the braking box grown by ``margin``, shape ``(..., 1)``;
        ``>= 0`` is certified, never above the true clearance; ``+inf`` without barriers."""
        lo, hi = self.box(x)
        out = np.full(lo.shape[:-1], np.inf)
        n = self.model.flat_dim
        for i, b in enumerate(barrier_tuple(barriers, allow_timed=True)):
            out = np.minimum(out, _box_clearance(b, lo, hi, n, f"barriers[{i}]"))
        return (out - self.margin)[..., None]

    def step_deviation(self, dt: float) -> float:
        """``|u_max - u_min| dt^2 / 2 = sqrt(2) a dt^2`` (m): how far the path of any input held
        for ``dt`` strays from the braking path certified at the step's start (braking.md)."""
        dt = positive_float(dt, "dt")
        span = self.model.input_upper - self.model.input_lower
        return float(np.linalg.norm(span)) * dt * dt / 2.0

    def certify(self, x: ArrayLike, barriers: Sequence[Barrier]) -> NDArray[np.bool_]:
        """``clearance(x, barriers) >= 0``, shape ``(..., 1)``."""
        return self.clearance(x, barriers) >= 0.0

    def best_option(self, x: ArrayLike, barriers: Sequence[Barrier]) -> int:
        """Option 0, the only one (``x`` is checked)."""
        finite_array(x, "x", shape=(4,))
        return 0

    def command(self, x: ArrayLike, option: int, u_hint: ArrayLike | None = None) -> Array:
        """``u_i = -sign(v_i) min(a, |v_i| / dt)``: brake each axis, to rest within the step
        when it can (``u_hint`` is ignored: braking has no free input)."""
        x = finite_array(x, "x", shape=(4,))
        check_option(option, self.num_options)
        v = x[2:4]
        return -np.sign(v) * np.minimum(self.model.accel_max, np.abs(v) / self.dt)


@default_backup.register(DoubleIntegrator)
def _(model: DoubleIntegrator, *, dt: float, margin: float = 0.2) -> BackupPolicy:
    return BrakingBackup(model, dt=dt, margin=margin)  # the discrete braking law holds for dt

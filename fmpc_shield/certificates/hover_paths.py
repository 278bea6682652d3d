"""The quadrotor's held steps as paths: committed trajectories for braking to hover.

``HoverBraking`` is a ``TrajectoryCertificate`` (``fmpc_shield.certificates.committed``); this
module holds its kernels: the plant's rollout of held inputs, and the box that holds the
continuous position path of each held step (``docs/design/quadrotor.md`` section 13).

**The plant's step** (``Quadrotor.step``, ``fmpc_shield.models.quadrotor_inner_loop``) holds the
reference jerk ``j = psi(x, u)`` (world frame, fixed over the step) and flies the flat chain
``p' = v, v' = a, a' = P(t) j``, ``P(t)`` the Euclidean projection onto the input set
``V(z(t))`` (a box in the body frame, which holds 0).

**The box of one step**, from ``z = (p, v, a)`` over ``[0, h]``: per axis the extremes of the
cubic ``q(t) = p + v t + a t^2 / 2 + j t^3 / 6`` (its ends and its interior extrema, the roots
of ``v + a t + j t^2 / 2`` in ``(0, h)``), the sample ``x+`` the plant returned, then widened by
``delta``:

* ``delta = 0`` when ``|j| <= min(c_low w_max, tau_max)``, ``c_low = min_{t in [0, h]} |a + g e3
  + t j|`` (the inner loop's own test, with ``1e-12`` relative to spare): while nothing clips,
  ``a(t) = a + t j`` and ``c(t) = |a(t) + g e3| >= c_low``, and ``V(z(t))`` holds the ball of
  radius ``min(c(t) w_max, tau_max) >= |j|``, so nothing clips on the whole step and the path is
  exactly ``q``;
* otherwise ``delta = |j| h^3 / 6``: with ``e(t) = j - P(t) j``, ``|e(t)| = dist(j, V(z(t))) <=
  |j - 0| = |j|`` (``0`` is in ``V``), and ``p(t) - q(t) = -int_0^t (t - s)^2 / 2 e(s) ds``, so
  every coordinate of ``p(t) - q(t)`` is at most ``|j| t^3 / 6 <= delta`` in size. The path's
  frame is defined while ``c(t) > 0``, and ``|c'| <= |a'| <= |j|``: a step is certified only
  when ``c(0) > |j| h``.

The box also gets ``1e-12 (1 + |p| + |q(h)|)`` for rounding. With the defaults ``delta`` is at
most 1.9 mm at 0.05 s (``|j| <= sqrt(2 (c_max w_max)^2 + tau_max^2)``, 89 m/s^3).

**Barriers in time** (``fmpc_shield.barriers.timed``): step ``i`` clears each
``TimedBarrier``'s ``occupancy(t0 + i h, t0 + (i + 1) h)``, the capsule of ``segment_range``'s
centres during its interval (``box_clearance.capsule_gap``, exact); every other barrier as
``box_clearance`` does. The braking flown for ever clears the whole ``envelope()``. The capsule
has the radius of the shape's bounding ball about its centre (``TimedBarrier.radius``): for a
sphere or an ellipsoid its ``occupancy``; for a ``Box`` too (``Box.sweep``); for a
``ConvexPolygon`` (a vertical prism) it holds the polygon swept, its ``occupancy``, so a held
step clears a superset of what the barrier occupies then: conservative.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.barriers import Barrier, TimedBarrier
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.barriers.timed import segment_range
from fmpc_shield.certificates.box_clearance import (
    Scene3D,
    box_clearance,
    capsule_gap,
    compile_scene,
)
from fmpc_shield.models.quadrotor import Quadrotor
from fmpc_shield.models.quadrotor_inner_loop import fly
from fmpc_shield.models.quadrotor_maps import in_envelope, psi_batch, to_flat_batch

__all__ = [
    "HoverScene",
    "compile_hover",
    "extrema",
    "hold_rollout",
    "step_boxes",
    "step_clearance",
]

Array = NDArray[np.float64]

#: Relative spare on the no-clipping test of a step (the ball of ``V(z)``).
BALL_TOL = 1e-12
#: Rounding added to each step's box, relative to the positions (m).
ROUND_TOL = 1e-12


@kernel
def extrema(
    p: float, v: float, a: float, j: float, h: float, lo: float, hi: float
) -> tuple[float, float]:
    """``(lo, hi)`` widened by the interior extrema of ``p + v t + a t^2 / 2 + j t^3 / 6`` on
    ``(0, h)``: the roots of ``v + a t + j t^2 / 2`` (stable quadratic formula)."""
    half = 0.5 * j
    disc = a * a - 4.0 * half * v
    if disc < 0.0:
        return lo, hi
    q = -0.5 * (a + math.copysign(math.sqrt(disc), a))
    roots = (q / half if half != 0.0 else -1.0, v / q if q != 0.0 else -1.0)
    for t in roots:
        if 0.0 < t < h:
            pt = p + t * (v + t * (0.5 * a + t * j / 6.0))
            lo, hi = min(lo, pt), max(hi, pt)
    return lo, hi


@kernel
def _rollout(
    x0: Array, U: Array, dt: float, n_sub: int, g: float, w_max: float, tau_max: float
) -> Array:
    """``Quadrotor.step`` (its kernel ``fly``) held ``dt`` for each row of ``U``: ``(k + 1, 9)``."""
    k = U.shape[0]
    X = np.empty((k + 1, 9))
    xi, ui = np.empty((1, 9)), np.empty((1, 3))  # element loops: no row assignment to compile
    for a in range(9):
        X[0, a] = x0[a]
    for i in range(k):
        for a in range(9):
            xi[0, a] = X[i, a]
        for a in range(3):
            ui[0, a] = U[i, a]
        nxt = fly(xi, ui, dt, n_sub, g, w_max, tau_max)
        for a in range(9):
            X[i + 1, a] = nxt[0, a]
    return X


def hold_rollout(model: Quadrotor, x: Array, inputs: Array, dt: float) -> Array:
    """The states ``(k + 1, 9)`` of holding each of ``inputs (k, 3)`` for ``dt`` from ``x``:
    ``Quadrotor.step``'s kernel with its sub-step count, bit for bit."""
    U = np.ascontiguousarray(inputs, dtype=float).reshape(-1, 3)
    x0 = np.ascontiguousarray(x, dtype=float).reshape(9)
    n_sub = max(1, math.ceil(abs(dt) / model.substep - 1e-9))
    return _rollout(x0, U, float(dt), n_sub, model.gravity, model.body_rate_max,
                    model.thrust_rate_max)  # fmt: skip


@kernel
def _boxes(
    X: Array, U: Array, h: float, g: float, w_max: float, tau_max: float, c_lo: float,
    c_hi: float, cos_tilt_min: float,
) -> tuple[Array, Array, NDArray[np.bool_]]:  # fmt: skip
    """The box ``(lo, hi)`` of each held step's continuous position path, ``(k, 3)`` each, and
    whether the step is certifiable (finite, thrust frame defined: ``c(0) > |j| h``, and its
    end state in the flight envelope, ``in_envelope`` with ``Quadrotor.envelope_bounds``)."""
    k = U.shape[0]
    lo, hi = np.empty((k, 3)), np.empty((k, 3))
    ok = np.zeros(k, dtype=np.bool_)
    if k == 0:
        return lo, hi, ok
    Xk = np.empty((k, X.shape[1]))  # the held steps' starts, copied by element loops
    for i in range(k):
        for a in range(X.shape[1]):
            Xk[i, a] = X[i, a]
    Z = to_flat_batch(Xk, g)
    J = psi_batch(Xk, U)
    for i in range(k):
        z, j = Z[i], J[i]
        jj = j[0] * j[0] + j[1] * j[1] + j[2] * j[2]
        jn = math.sqrt(jj)
        w0, w1, w2 = z[6], z[7], z[8] + g
        c0 = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        t = min(max(-(w0 * j[0] + w1 * j[1] + w2 * j[2]) / jj, 0.0), h) if jj > 0.0 else 0.0
        c_low = math.sqrt((w0 + t * j[0]) ** 2 + (w1 + t * j[1]) ** 2 + (w2 + t * j[2]) ** 2)
        exact = jn <= min(c_low * w_max, tau_max) * (1.0 - BALL_TOL)
        delta = 0.0 if exact else jn * h * h * h / 6.0
        good = c0 > jn * h
        for a in range(3):
            p, v, acc, ja = z[a], z[3 + a], z[6 + a], j[a]
            end = p + h * (v + h * (0.5 * acc + h * ja / 6.0))
            low, high = extrema(p, v, acc, ja, h, min(p, end), max(p, end))
            nxt = X[i + 1, a]
            low, high = min(low, nxt), max(high, nxt)
            pad = delta + ROUND_TOL * (1.0 + abs(p) + abs(end))
            lo[i, a], hi[i, a] = low - pad, high + pad
            good = good and math.isfinite(low) and math.isfinite(high)
        ok[i] = good and in_envelope(X[i + 1], c_lo, c_hi, cos_tilt_min)
    return lo, hi, ok


@kernel
def _timed(
    lo: Array, hi: Array, start: Array, seg: Array, radius: Array, rows: Array,
    t0: float, h: float,
) -> Array:  # fmt: skip
    """Each box's clearance from what each timed barrier occupies during its step (module
    docstring), the least over the barriers; ``(k,)``."""
    k, (m, d) = lo.shape[0], start.shape
    out = np.full(k, np.inf)
    scratch, a, s = np.empty(2 * d + 2), np.empty(d), np.empty(d)
    for i in range(k):
        for b in range(m):
            f_lo, f_hi = segment_range(rows[b, 0], rows[b, 1], rows[b, 2], t0 + i * h,
                                       t0 + (i + 1) * h)  # fmt: skip
            for q in range(d):
                a[q] = start[b, q] + f_lo * seg[b, q]
                s[q] = start[b, q] + f_hi * seg[b, q] - a[q]
            gap = capsule_gap(lo[i, :d], hi[i, :d], a, s, scratch) - radius[b]
            out[i] = min(out[i], gap)
    return out


def step_boxes(
    model: Quadrotor, states: Array, inputs: Array, dt: float
) -> tuple[Array, Array, NDArray[np.bool_]]:
    """``(lo, hi, ok)``: the box ``(k, 3)`` holding the continuous position path of each held
    step ``states[i] -> states[i + 1]`` under ``inputs[i]`` (module docstring), and whether the
    step is certifiable (finite, its thrust cannot reach 0 within the step, and it ends in the
    flight envelope: a held input, unlike the filter's plan, is not kept inside it by the
    acceleration box, and the env counts a state outside it as a violation)."""
    X = np.ascontiguousarray(states, dtype=float).reshape(-1, 9)
    U = np.ascontiguousarray(inputs, dtype=float).reshape(-1, 3)
    return _boxes(X[: len(U) + 1], U, float(dt), model.gravity, model.body_rate_max,
                  model.thrust_rate_max, *model.envelope_bounds)  # fmt: skip


def _timed_groups(timed: Sequence[TimedBarrier]) -> tuple[tuple[Array, ...], ...]:
    """The timed barriers stacked by the dimension of their centres: ``(start, seg, radius,
    rows)`` each."""
    by_dim: dict[int, list[TimedBarrier]] = {}
    for b in timed:
        by_dim.setdefault(len(b.start), []).append(b)
    groups = []
    for bs in by_dim.values():
        start = np.array([b.start for b in bs], dtype=float)
        seg = np.array([b.end for b in bs], dtype=float) - start
        radius = np.array([b.radius for b in bs], dtype=float)
        rows = np.array([b.row() for b in bs], dtype=float)
        groups.append((start, seg, radius, rows))
    return tuple(groups)


@dataclass(frozen=True, eq=False)
class HoverScene:
    """Barriers compiled once for one gatekeeper step (``HoverBraking.compile``).

    Attributes:
        envelope: every barrier, a timed one by its ``envelope()``: what braking clears.
        static: the barriers not in time: what each held step clears as they are.
        timed: the barriers in time, stacked (``start, seg, radius, rows`` by dimension):
            each held step clears their occupancy during its interval.
    """

    envelope: Scene3D
    static: Scene3D
    timed: tuple[tuple[Array, ...], ...]


def compile_hover(barriers: Sequence[Barrier] | HoverScene, flat_dim: int) -> HoverScene:
    """``barriers`` checked and compiled (``compile_scene``'s errors); a ``HoverScene`` is
    returned as it is."""
    if isinstance(barriers, HoverScene):
        return barriers
    cert = barrier_tuple(barriers, allow_timed=True)
    timed = [b for b in cert if isinstance(b, TimedBarrier)]
    static = compile_scene([b for b in cert if not isinstance(b, TimedBarrier)], flat_dim)
    if not timed:
        return HoverScene(static, static, ())
    swept = compile_scene(timed, flat_dim)  # their envelopes, checked as position barriers
    return HoverScene(Scene3D(static.groups + swept.groups), static, _timed_groups(timed))


def step_clearance(
    model: Quadrotor,
    states: Array,
    inputs: Array,
    dt: float,
    scene: HoverScene,
    t0: float,
    margin: float,
) -> Array:
    """``(k,)``: the clearance (m, ``margin`` subtracted) of each held step's box (module
    docstring) from the static barriers and from what each timed one occupies during the
    step's interval ``[t0 + i dt, t0 + (i + 1) dt]``; ``-inf`` for a step that is not
    certifiable and after the first negative entry; ``+inf`` without barriers."""
    lo, hi, ok = step_boxes(model, states, inputs, dt)
    lo, hi = np.where(ok[:, None], lo, 0.0), np.where(ok[:, None], hi, 0.0)
    clr = box_clearance(lo, hi, scene.static)
    for start, seg, radius, rows in scene.timed:
        d = start.shape[1]
        part = _timed(np.ascontiguousarray(lo[:, :d]), np.ascontiguousarray(hi[:, :d]), start,
                      seg, radius, rows, float(t0), float(dt))  # fmt: skip
        clr = np.minimum(clr, part)
    clr = np.where(ok, clr - margin, -np.inf)
    bad = np.flatnonzero(~(clr >= 0.0))
    if bad.size:
        clr[bad[0] + 1 :] = -np.inf
    return clr

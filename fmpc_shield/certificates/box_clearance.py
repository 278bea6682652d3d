"""Clearance of axis-aligned boxes in 3-D from barriers: the quadrotor's braking boxes.

``box_clearance(lo, hi, scene)`` gives, for each box ``B = [lo, hi]`` in position space
(R^3), a signed clearance (m) from the barriers: positive when the box keeps that far from
every keep-out and that deep inside every keep-in set; never above the true value, so a
nonnegative clearance certifies. Each bound is also **monotone**: a box inside another gets at
least its clearance (what the braking induction needs: the box of the next state lies in this
one). A barrier on the first ``d < 3`` coordinates (a planar one) is the cylinder over its
region: the box's first ``d`` coordinates are what it sees. Per kind, one
``barrier_capability`` ("3-D box clearance"):

* keep-out quadric ``K = {(p - c)^T E (p - c) <= 1}`` (``Sphere``, ``Ellipsoid``; ``Circle``,
  ``Ellipse`` as cylinders: any ``QuadraticKeepOut``), semi-axes ``a_i`` along ``u_i``: the
  largest of three lower bounds on ``dist(B, K)``, each monotone: the circumscribed ball's
  ``dist(c, B) - a_max``; the norm bound ``a_min (rho - 1)`` with ``rho = min_B |p - c|_E``
  (``|x - y| >= |x - y|_E a_min >= (rho - 1) a_min``; ``rho`` by enumerating the faces of the
  box-constrained quadratic); and the slabs ``min_B (+-u_i . (p - c)) - a_i``. Exact for a
  ball; for an ellipsoid exact when the box faces it along a principal axis. The norm bound
  is skipped where it cannot change the result: it is at most ``dist(c, B) - a_min`` (``a_min
  rho <= dist(c, B)``), so for a ball never above the ball's, and a barrier whose cheap bounds
  already exceed the least so far cannot lower it;
* keep-out ``Capsule`` (segment ``a + t s``, ``t in [0, 1]``, radius ``r``): ``dist(segment,
  B) - r`` (``capsule_gap``), exact: ``dist(a + t s, B)^2`` is a convex piecewise quadratic
  in ``t`` whose pieces end where a coordinate crosses a face; each piece is minimised in
  closed form;
* keep-out ``Box`` (rotated), and ``ConvexPolygon`` as the vertical prism over it (the box's
  first two coordinates against the polygon): the exact distance of the two convex polytopes
  when they are apart, the separating-axis bound (``<= 0``) when they meet
  (``fmpc_shield.certificates.box_polytopes``, monotone);
* keep-in ``KeepInBox``: the least gap between faces, exact;
* keep-in ellipsoid on the position (``KeepInEllipse``; a ``KeepInEllipsoid`` whose ``W`` has
  only its position block): a convex set holds the box iff it holds the corners, and a point
  ``q`` with ``rho = |q - c|_E < 1`` lies at depth ``>= (1 - rho) a_min`` (the set contains
  ``q + (1 - rho) (K - c)``, which holds the ball of radius ``(1 - rho) a_min``); a corner
  outside counts ``-|q - c| (1 - 1 / rho)``, minus its distance to the boundary point
  ``c + (q - c) / rho``; the least corner value (the depth is concave: least at a corner),
  monotone for boxes inside ``K`` since ``rho`` is convex.

A barrier in time (``TimedBarrier``) counts as its ``envelope()`` (a ``Box``'s: the capsule of
its bounding ball; a polygon's: the polygon swept), what braking flown for ever must clear; the
quadrotor's held steps clear only its occupancy during each step (the capsule of its bounding
ball over the centres it can reach then: ``hover_paths``, with ``capsule_gap``).

The barriers are compiled into stacked arrays (``compile_scene``) on each call (no memo, so no
fingerprint of the scene is taken; a ball's axes need no eigen-decomposition).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.barriers import (
    Barrier,
    Box,
    Capsule,
    Circle,
    ConvexPolygon,
    KeepInBox,
    KeepInEllipse,
    KeepInEllipsoid,
    QuadraticKeepOut,
    Sphere,
    TimedBarrier,
)
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.certificates.box_polytopes import oriented_boxes, prisms
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = ["Scene3D", "box_clearance", "capsule_gap", "compile_scene"]

Array = NDArray[np.float64]

#: Position dimension of the boxes.
DIM = 3


class _Group(NamedTuple):
    """Barriers of one kind on the first ``d`` coordinates, their data stacked per field."""

    kind: str  # "quadric", "capsule", "obb", "prism", "box", "ellipsoid"
    d: int
    data: tuple[Array, ...]


class Scene3D(NamedTuple):
    """A compiled scene: its groups (the barriers stacked by kind and dimension)."""

    groups: tuple[_Group, ...]


@dataclass
class _Parts:
    """The barriers of a scene being compiled, by ``(kind, d)``, in their order."""

    flat_dim: int
    rows: dict[tuple[str, int], list[tuple[Array | float, ...]]] = field(default_factory=dict)

    def add(self, kind: str, where: str, *data: Array | float) -> None:
        d = np.shape(data[0])[0]
        if d > DIM:
            raise InvalidArgumentError(
                f"{where}: a position barrier of dimension {d} in a 3-D scene"
            )
        self.rows.setdefault((kind, d), []).append(data)


@barrier_capability("3-D box clearance")
def _add_barrier(barrier: Barrier, parts: _Parts, where: str) -> None:
    """Add ``barrier`` (``where``: its place in the list, for errors) to the scene's parts."""


@_add_barrier.register(QuadraticKeepOut)
def _(barrier: QuadraticKeepOut, parts: _Parts, where: str) -> None:
    inv_a2, axes = np.linalg.eigh(barrier.E)  # E = U diag(1 / a^2) U^T
    parts.add("quadric", where, barrier.center, barrier.E, axes, 1.0 / np.sqrt(inv_a2))


@_add_barrier.register(Circle)
@_add_barrier.register(Sphere)
def _(barrier: Circle | Sphere, parts: _Parts, where: str) -> None:
    # E = I / r^2: the identity axes, what eigh returns for it (bit for bit), 2.6 us sooner
    E = barrier.E
    parts.add("quadric", where, barrier.center, E, np.eye(len(E)), 1.0 / np.sqrt(np.diagonal(E)))


@_add_barrier.register(Capsule)
def _(barrier: Capsule, parts: _Parts, where: str) -> None:
    parts.add("capsule", where, barrier.start, barrier.end - barrier.start, barrier.radius)


@_add_barrier.register(Box)
def _(barrier: Box, parts: _Parts, where: str) -> None:
    parts.add("obb", where, barrier.center, barrier.rotation, barrier.half,
              barrier.bounding_radius)  # fmt: skip


@_add_barrier.register(ConvexPolygon)
def _(barrier: ConvexPolygon, parts: _Parts, where: str) -> None:
    parts.add("prism", where, barrier.center, barrier.bounding_radius, barrier.vertices,
              barrier.normals, barrier.offsets)  # fmt: skip


@_add_barrier.register(TimedBarrier)
def _(barrier: TimedBarrier, parts: _Parts, where: str) -> None:
    # braking is judged as one box over its whole duration: the envelope (a capsule, or a
    # polygon for a polygon)
    _add_barrier(barrier.envelope(), parts, where)


@_add_barrier.register(KeepInBox)
def _(barrier: KeepInBox, parts: _Parts, where: str) -> None:
    parts.add("box", where, barrier.lower, barrier.upper)


def _add_keep_in_ellipsoid(center: Array, E: Array, parts: _Parts, where: str) -> None:
    a_min = 1.0 / np.sqrt(np.linalg.eigvalsh(E)[-1])
    parts.add("ellipsoid", where, center, E, float(a_min))


@_add_barrier.register(KeepInEllipse)
def _(barrier: KeepInEllipse, parts: _Parts, where: str) -> None:
    _add_keep_in_ellipsoid(barrier.center, barrier.E, parts, where)


@_add_barrier.register(KeepInEllipsoid)
def _(barrier: KeepInEllipsoid, parts: _Parts, where: str) -> None:
    who = f"3-D box clearance cannot certify {where}"
    center, E = barrier.position_block(parts.flat_dim, DIM, who)
    if np.linalg.eigvalsh(E)[0] <= 0.0:
        raise ArgumentTypeError(
            f"{who} (KeepInEllipsoid): its position block is singular (an unbounded keep-in "
            "set; use a KeepInEllipse for a cylinder)"
        )
    _add_keep_in_ellipsoid(center, E, parts, where)


def _compile(barriers: Sequence[Barrier], flat_dim: int) -> Scene3D:
    parts = _Parts(flat_dim)
    for i, barrier in enumerate(barriers):
        _add_barrier(barrier, parts, f"barriers[{i}]")
    groups = []
    for (kind, d), rows in parts.rows.items():
        data = tuple(_stack(column) for column in zip(*rows, strict=True))
        for arr in data:
            arr.setflags(write=False)
        groups.append(_Group(kind, d, data))
    return Scene3D(tuple(groups))


def _stack(column: tuple[Array | float, ...]) -> Array:
    """The rows of one field stacked; rows of different lengths (polygons' vertices, normals,
    offsets) padded to the longest by repeating their first entry (the kernels read a repeated
    vertex as a zero-length edge, a repeated face as the same face)."""
    if all(np.shape(v) == np.shape(column[0]) for v in column):
        return np.array(column, float)
    longest = max(len(v) for v in column)  # type: ignore[arg-type]
    pad = [np.concatenate([v, np.repeat(v[:1], longest - len(v), axis=0)]) for v in column]
    return np.array(pad, float)


def compile_scene(barriers: Sequence[Barrier], flat_dim: int) -> Scene3D:
    """The barriers checked and stacked by kind. Raises ``UnsupportedBarrierError`` for a kind
    with no clearance, ``TypeError``/``ValueError`` for a keep-in ellipsoid that does not act
    on the position."""
    return _compile(barrier_tuple(barriers, allow_timed=True), flat_dim)


# --------------------------------------------------------------------------------------------
# Clearance per kind (compiled): boxes lo, hi (B, d) against a group's k barriers -> (B,), the
# least over the group
# --------------------------------------------------------------------------------------------


@kernel
def _least_norm2(
    lo: Array, hi: Array, c: Array, E: Array, y: Array, M: Array, free: NDArray[np.int64],
    rhs: Array,
) -> float:  # fmt: skip
    """``min (p - c)^T E (p - c)`` over the box ``[lo, hi]`` (``d <= 3``), from below: the least
    over the box's faces (each coordinate free, at ``lo`` or at ``hi``) of the face's own
    minimum, where that lies in the box up to rounding (the optimum is one of them); ``y``,
    ``M``, ``free``, ``rhs`` are scratch."""
    d = c.shape[0]
    best = math.inf
    for pattern in range(3**d):
        nf = 0
        code = pattern
        for i in range(d):
            side = code % 3
            code //= 3
            if side == 0:
                free[nf] = i
                nf += 1
            y[i] = 0.0 if side == 0 else (lo[i] if side == 1 else hi[i]) - c[i]
        # E_ff y_f = -E_fb y_b, by Gaussian elimination on the principal block (positive
        # definite, so no pivoting is needed).
        for r in range(nf):
            acc = 0.0
            for i in range(d):
                acc -= E[free[r], i] * y[i]
            rhs[r] = acc
            for q in range(nf):
                M[r, q] = E[free[r], free[q]]
        for q in range(nf):
            for r in range(q + 1, nf):
                f = M[r, q] / M[q, q]
                for s in range(q, nf):
                    M[r, s] -= f * M[q, s]
                rhs[r] -= f * rhs[q]
        ok = True
        for q in range(nf - 1, -1, -1):
            acc = rhs[q]
            for s in range(q + 1, nf):
                acc -= M[q, s] * y[free[s]]
            i = free[q]
            y[i] = acc / M[q, q]
            slack = 1e-12 * (1.0 + abs(c[i]) + hi[i] - lo[i])
            ok = ok and lo[i] - slack <= y[i] + c[i] <= hi[i] + slack
        if ok:
            val = 0.0
            for i in range(d):
                for s in range(d):
                    val += y[i] * E[i, s] * y[s]
            best = min(best, val)
    return best


@kernel
def _quadric(lo: Array, hi: Array, centre: Array, E: Array, axes: Array, semi: Array) -> Array:
    B, (k, d) = lo.shape[0], centre.shape
    out = np.full(B, np.inf)
    y, M, rhs, free = np.empty(d), np.empty((d, d)), np.empty(d), np.empty(d, dtype=np.int64)
    for b in range(B):
        for m in range(k):
            dist2 = 0.0
            for i in range(d):
                e = min(max(centre[m, i], lo[b, i]), hi[b, i]) - centre[m, i]
                dist2 += e * e
            a_max, a_min, nan = -math.inf, math.inf, False  # semi[m].max(), .min() in a loop
            for i in range(semi.shape[1]):
                nan = nan or semi[m, i] != semi[m, i]
                a_max, a_min = max(a_max, semi[m, i]), min(a_min, semi[m, i])
            if nan:
                a_max = a_min = math.nan
            bound = math.sqrt(dist2) - a_max  # the circumscribed ball
            for q in range(d):  # the slabs along the principal axes
                for sign in (-1.0, 1.0):
                    low = 0.0
                    for i in range(d):
                        w = sign * axes[m, i, q]
                        low += min(w * (lo[b, i] - centre[m, i]), w * (hi[b, i] - centre[m, i]))
                    bound = max(bound, low - semi[m, q])
            # the norm bound, unless it cannot change the result: it is at most dist(c, B) -
            # a_min (a_min rho <= dist(c, B)), and a bound >= out[b] leaves the least as it is
            if bound < out[b] and bound < math.sqrt(dist2) - a_min:
                rho2 = _least_norm2(lo[b], hi[b], centre[m], E[m], y, M, free, rhs)
                bound = max(bound, a_min * (math.sqrt(rho2) - 1.0))
            out[b] = min(out[b], bound)
    return out


@kernel
def capsule_gap(lo: Array, hi: Array, start: Array, seg: Array, t: Array) -> float:
    """``dist(segment, B)`` of the segment ``start + t seg``, ``t in [0, 1]``, from the box
    ``B = [lo, hi]`` (all ``(d,)``), exact (module docstring); ``t`` is scratch ``(2 d + 2,)``."""
    d = start.shape[0]
    t[0], t[1] = 0.0, 1.0
    for i in range(d):  # where the segment crosses the planes of a face
        for f in range(2):
            face = lo[i] if f == 0 else hi[i]
            cross = (face - start[i]) / seg[i] if seg[i] != 0.0 else 0.0
            t[2 + 2 * i + f] = min(max(cross, 0.0), 1.0)
    t.sort()
    best = np.inf
    for q in range(2 * d + 1):  # each piece: the quadratic of its active faces
        mid = 0.5 * (t[q] + t[q + 1])
        num, den = 0.0, 0.0
        for i in range(d):
            x = start[i] + mid * seg[i]
            if x < lo[i] or x > hi[i]:  # a face active on this piece
                face = lo[i] if x < lo[i] else hi[i]
                num += (start[i] - face) * seg[i]
                den += seg[i] * seg[i]
        ts = min(max(-num / den, t[q]), t[q + 1]) if den > 0.0 else t[q]
        dist2 = 0.0
        for i in range(d):
            x = start[i] + ts * seg[i]
            e = x - min(max(x, lo[i]), hi[i])
            dist2 += e * e
        best = min(best, dist2)
    return math.sqrt(best)


@kernel
def _capsule(lo: Array, hi: Array, start: Array, seg: Array, radius: Array) -> Array:
    B, (k, d) = lo.shape[0], start.shape
    out = np.full(B, np.inf)
    t = np.empty(2 * d + 2)
    for b in range(B):
        for m in range(k):
            out[b] = min(out[b], capsule_gap(lo[b], hi[b], start[m], seg[m], t) - radius[m])
    return out


@kernel
def _keep_in_box(lo: Array, hi: Array, lower: Array, upper: Array) -> Array:
    B, (k, d) = lo.shape[0], lower.shape
    out = np.full(B, np.inf)
    for b in range(B):
        for m in range(k):
            for i in range(d):
                out[b] = min(out[b], lo[b, i] - lower[m, i], upper[m, i] - hi[b, i])
    return out


@kernel
def _keep_in_ellipsoid(lo: Array, hi: Array, centre: Array, E: Array, a_min: Array) -> Array:
    B, (k, d) = lo.shape[0], centre.shape
    out = np.full(B, np.inf)
    rel = np.empty(d)
    for b in range(B):
        for m in range(k):
            for corner in range(2**d):
                for i in range(d):
                    rel[i] = (hi[b, i] if (corner >> i) & 1 else lo[b, i]) - centre[m, i]
                rho2, norm2 = 0.0, 0.0
                for i in range(d):
                    norm2 += rel[i] * rel[i]
                    for jj in range(d):
                        rho2 += rel[i] * E[m, i, jj] * rel[jj]
                rho = math.sqrt(rho2)
                if rho < 1.0:
                    out[b] = min(out[b], (1.0 - rho) * a_min[m])
                else:  # outside: at least the distance to the boundary point c + rel / rho
                    out[b] = min(out[b], -math.sqrt(norm2) * (1.0 - 1.0 / rho))
    return out


_CLEARANCE = {"quadric": _quadric, "capsule": _capsule, "obb": oriented_boxes, "prism": prisms,
              "box": _keep_in_box, "ellipsoid": _keep_in_ellipsoid}  # fmt: skip


def box_clearance(lo: Array, hi: Array, scene: Scene3D) -> Array:
    """Signed clearance (m) of the boxes ``[lo, hi]`` (``(B, 3)``, ``lo <= hi``) from every
    barrier of ``scene``, the least over the barriers (module docstring), shape ``(B,)``;
    ``+inf`` with no barrier. Trusts its arguments."""
    out = np.full(lo.shape[0], np.inf)
    for g in scene.groups:
        lo_d = np.ascontiguousarray(lo[:, : g.d])
        hi_d = np.ascontiguousarray(hi[:, : g.d])
        out = np.minimum(out, _CLEARANCE[g.kind](lo_d, hi_d, *g.data))
    return out

"""Range finders: the exact range along each ray to the first barrier surface, in 2-D and 3-D.

Both observations read it (the car's planar rays, ``fmpc_shield.envs.car.observation``, and
the quadrotor's Fibonacci lattice, ``fmpc_shield.envs.quadrotor.observation``), with one
intersection for any dimension:

**Quadrics.** A ray ``p(t) = o + t d`` (``|d| = 1``, ``t >= 0``) meets a quadric ``(p - c)^T E
(p - c) = 1`` on ``p = z[:k]`` where ``A t^2 + 2 B t + C = 0``, ``A = d^T E d``, ``B = d^T E (o -
c)``, ``C = (o - c)^T E (o - c) - 1`` (the first ``k`` coordinates of ``d`` and ``o``: a planar
quadric among 3-D rays is a vertical cylinder). For a keep-out quadric (circle, ellipse,
sphere, ellipsoid) seen from outside (``C > 0``) the hit is the smaller root ``C / (-B +
sqrt(B^2 - A C))`` when ``B < 0`` and ``B^2 >= A C`` (else none); from inside the range is 0.
For a keep-in quadric (the car's arena) seen from inside (``C < 0``) it is the positive root,
``(-B + sqrt) / A`` or ``-C / (B + sqrt)`` (the cancellation-free form for ``B > 0``); from
outside 0. The coefficients are numpy's ``einsum`` over rays x quadrics of one dimension and
side (its sums in its own order); the roots, their choice and the least over the quadrics are
compiled (``_nearest``).

**Boxes.** A keep-in box (the quadrotor's arena) seen from inside is left at ``min_i (bound_i -
o_i) / d_i`` over the faces ahead (``bound_i`` the upper face where ``d_i > 0``, the lower where
``d_i < 0``); from outside the range is 0.

**Polytopes** (``RayPolytope``: convex and keep-in polygons, 3-D boxes, ``n_i . p <= c_i`` on
``p = z[:k]``). With ``e_i = n_i . o - c_i``, row ``i`` holds on the ray where ``e_i + t n_i . d
<= 0``: from ``t_i = -e_i / (n_i . d)`` on if ``n_i . d < 0``, up to it if ``> 0``, always or
never if ``= 0``. The part inside is the slab intersection ``[t_lo, t_hi]`` (exact): a keep-out
seen from outside is hit at ``t_lo`` if ``t_lo <= t_hi``, from inside (every ``e_i <= 0``) at 0;
a keep-in seen from inside is left at ``t_hi``, from outside at 0. A planar polygon among 3-D
rays is a vertical prism.

**Capsules.** A keep-out capsule (the region a moving barrier sweeps, ``MovingBarrier.envelope``:
the points within ``r`` of the segment ``a + u s``, ``u`` in ``[0, 1]``) is the union of the two
end balls and the cylinder between them, so a ray from outside first meets it at the least of
its entries into the balls (the quadric's smaller root, as above, ``E = I / r^2``) and into the
cylinder's side (the same root for the components across the axis, ``w - (w.s / s.s) s`` and
``d - (d.s / s.s) s`` with ``w = o - a``, kept where the hit's ``u`` lies in ``[0, 1]``); the
cylinder's flat ends lie inside the balls. From inside (``dist(o, segment) <= r``) the range is
0. A planar capsule among 3-D rays is a vertical stadium, as a planar quadric is a cylinder.

``Sweeps`` gives a range finder's view of a scene where every moving barrier fills the region
it sweeps (the observations' ``observe_certificate`` rays): the certification barriers with
each ``TimedBarrier`` replaced by its ``envelope()``, built once per mover.

Each barrier kind is read by one ``fmpc_shield.barriers.dispatch.barrier_capability``,
``ray_surface``; a barrier type it does not implement (e.g. a general ``KeepOut``) raises
``UnsupportedBarrierError``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._jit import kernel
from fmpc_shield._validate import finite_array, positive_float
from fmpc_shield.barriers import (
    Barrier,
    Box,
    Capsule,
    ConvexPolygon,
    KeepInBox,
    KeepInEllipse,
    KeepInPolygon,
    QuadraticKeepOut,
    TimedBarrier,
)
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.errors import InvalidArgumentError

__all__ = [
    "RayBox",
    "RayCapsule",
    "RayPolytope",
    "RayQuadric",
    "Sweeps",
    "ray_distances",
    "ray_distances_unchecked",
    "ray_ranges",
    "ray_surface",
]

Array = NDArray[np.float64]


class RayQuadric(NamedTuple):
    """A barrier's boundary as a quadric ``(p - center)^T E (p - center) = 1`` on ``p = z[:k]``.

    Attributes:
        center: ``(k,)`` (m).
        E: ``(k, k)`` symmetric positive definite (1/m^2).
        keep_in: the safe side is the inside (an arena) rather than the outside.
    """

    center: Array
    E: Array
    keep_in: bool


class RayBox(NamedTuple):
    """A keep-in box ``lower <= p <= upper`` (m), its safe side the inside."""

    lower: Array
    upper: Array


class RayCapsule(NamedTuple):
    """A keep-out capsule: the points within ``radius`` (m) of the segment ``[start, end]``
    (``(k,)`` each, m) on ``p = z[:k]``."""

    start: Array
    end: Array
    radius: float


class RayPolytope(NamedTuple):
    """A convex polytope ``n_i . p <= c_i`` on ``p = z[:k]``: ``normals (m, k)`` (unit rows),
    ``offsets (m,)``; its safe side the inside when ``keep_in``, else the outside."""

    normals: Array
    offsets: Array
    keep_in: bool


@barrier_capability("ray hits")
def ray_surface(barrier: Barrier) -> RayQuadric | RayBox | RayCapsule | RayPolytope:
    """The surface a ray meets ``barrier``'s boundary on (``ray_ranges``)."""


@ray_surface.register
def _(barrier: QuadraticKeepOut) -> RayQuadric:
    return RayQuadric(barrier.center, barrier.E, False)


@ray_surface.register
def _(barrier: KeepInEllipse) -> RayQuadric:
    return RayQuadric(barrier.center, barrier.E, True)


@ray_surface.register
def _(barrier: KeepInBox) -> RayBox:
    return RayBox(barrier.lower, barrier.upper)


@ray_surface.register
def _(barrier: Capsule) -> RayCapsule:
    return RayCapsule(barrier.start, barrier.end, barrier.radius)


@ray_surface.register(ConvexPolygon)
@ray_surface.register(Box)
def _(barrier: ConvexPolygon | Box) -> RayPolytope:
    return RayPolytope(barrier.normals, barrier.offsets, False)


@ray_surface.register
def _(barrier: KeepInPolygon) -> RayPolytope:
    return RayPolytope(barrier.normals, barrier.offsets, True)


class Sweeps:
    """``sweeps(barriers)``: ``barriers`` with each moving one (a ``TimedBarrier``, e.g. the
    ``KnownMotion`` of the certification barriers) as the region it can ever sweep, its
    ``envelope()``, built once per ``MovingBarrier`` (its sweep never changes), for the last
    ``CACHE`` movers (a plain dict: it copies and pickles with its env)."""

    CACHE = 64

    def __init__(self) -> None:
        self._capsules: dict[object, Barrier] = {}

    def __call__(self, barriers: Sequence[Barrier | TimedBarrier]) -> list[Barrier]:
        return [self._envelope(b) if isinstance(b, TimedBarrier) else b for b in barriers]

    def _envelope(self, barrier: TimedBarrier) -> Barrier:
        mover = getattr(barrier, "moving", None)  # KnownMotion's law: the same sweep always
        if mover is None:
            return barrier.envelope()
        capsule = self._capsules.get(mover)
        if capsule is None:
            if len(self._capsules) >= self.CACHE:  # movers of past episodes
                self._capsules.clear()
            capsule = self._capsules[mover] = barrier.envelope()
        return capsule


def ray_ranges(
    origin: Array, directions: Array, barriers: Sequence[Barrier], max_range: float
) -> Array:
    """Exact range (m) along each ray ``directions (n, k)`` (unit rows) from ``origin (k,)``
    to the first barrier surface, capped at ``max_range`` (module docstring); trusts its
    arguments (float64, ``max_range > 0``).

    Returns:
        ``(n,)`` ranges in ``[0, max_range]``.

    Raises:
        UnsupportedBarrierError: a barrier has no ``ray_surface`` (e.g. a general ``KeepOut``).
    """
    surfaces = [ray_surface(b) for b in barriers]
    best = np.full(directions.shape[0], max_range)
    quadrics: dict[tuple[int, bool], list[RayQuadric]] = {}
    capsules: dict[int, list[RayCapsule]] = {}
    polytopes: dict[tuple[int, bool], list[RayPolytope]] = {}
    for surface in surfaces:
        if isinstance(surface, RayQuadric):
            quadrics.setdefault((surface.center.shape[0], surface.keep_in), []).append(surface)
            continue
        if isinstance(surface, RayCapsule):
            capsules.setdefault(surface.start.shape[0], []).append(surface)
            continue
        if isinstance(surface, RayPolytope):
            polytopes.setdefault((surface.normals.shape[1], surface.keep_in), []).append(surface)
            continue
        lo, hi = surface.lower, surface.upper
        if not (np.all(origin > lo) and np.all(origin < hi)):
            return np.zeros_like(best)  # outside the box
        with np.errstate(divide="ignore"):
            t = np.where(directions > 0.0, hi - origin, lo - origin) / directions
        best = np.minimum(best, np.where(directions != 0.0, t, np.inf).min(axis=1))
    for (k, keep_in), group in quadrics.items():
        d = directions[:, :k]
        c = np.array([q.center for q in group])  # (K, k)
        E = np.array([q.E for q in group])  # (K, k, k)
        w = origin[:k] - c  # (K, k)
        A = np.einsum("ni,kij,nj->nk", d, E, d)
        B = np.einsum("ni,kij,kj->nk", d, E, w)
        C = np.einsum("ki,kij,kj->k", w, E, w) - 1.0
        _nearest(A, B, C, keep_in, best)
    for k, caps in capsules.items():
        starts = np.array([c.start for c in caps])  # (K, k)
        ends = np.array([c.end for c in caps])
        radii = np.array([c.radius for c in caps], dtype=np.float64)
        d = np.ascontiguousarray(directions[:, :k])
        _capsule_nearest(np.ascontiguousarray(origin[:k]), d, starts, ends, radii, best)
    for (k, keep_in), group in polytopes.items():
        rows = np.cumsum([0] + [len(g.offsets) for g in group], dtype=np.int64)
        n, c = np.vstack([g.normals for g in group]), np.concatenate([g.offsets for g in group])
        o, d = np.ascontiguousarray(origin[:k]), np.ascontiguousarray(directions[:, :k])
        _polytope_nearest(o, d, n, c, rows, keep_in, best)
    return np.clip(best, 0.0, max_range)


def ray_distances(
    origin: ArrayLike, angles: ArrayLike, barriers: Sequence[Barrier], max_range: float
) -> Array:
    """Exact distance (m) along each planar ray to the first barrier boundary, capped at
    ``max_range`` (``ray_ranges`` with the directions ``(cos, sin)`` of ``angles``).

    Args:
        origin: ray origin ``(2,)`` (m).
        angles: ray directions ``(n,)`` (rad, world frame).
        barriers: barriers with a ``ray_surface`` (module docstring).
        max_range: cap (m), ``> 0``.

    Returns:
        ``(n,)`` ranges in ``[0, max_range]``.

    Raises:
        UnsupportedBarrierError: a barrier has no ``ray_surface`` (e.g. a general ``KeepOut``).
    """
    o = finite_array(origin, "origin", shape=(2,))
    ang = finite_array(angles, "angles")
    if ang.ndim != 1:
        raise InvalidArgumentError(f"angles must be one-dimensional, got shape {ang.shape}")
    return ray_distances_unchecked(o, ang, barriers, positive_float(max_range, "max_range"))


def ray_distances_unchecked(
    origin: Array, angles: Array, barriers: Sequence[Barrier], max_range: float
) -> Array:
    """``ray_distances`` on trusted arguments (float64 ``(2,)`` and ``(n,)``, ``max_range > 0``)."""
    d = np.empty((angles.shape[0], 2))  # (n, 2), laid out as np.stack lays it
    d[:, 0] = np.cos(angles)
    d[:, 1] = np.sin(angles)
    return ray_ranges(origin, d, barriers, max_range)


@kernel
def _nearest(A: Array, B: Array, C: Array, inside_out: bool, best: Array) -> None:
    """Lower ``best (n,)`` to each ray's hit on the quadrics ``A t^2 + 2 B t + C = 0`` (``A, B
    (n, K)``, ``C (K,)``; the module docstring says which root), the operations of the former
    numpy expressions, in their order."""
    for r in range(A.shape[0]):
        for k in range(A.shape[1]):
            a, b, c = A[r, k], B[r, k], C[k]
            disc = b * b - a * c
            root = math.sqrt(disc if disc >= 0.0 else 0.0)
            if inside_out:  # the exit from inside (C < 0), else 0
                t = (-c / (b + root) if b > 0.0 else (-b + root) / a) if c < 0.0 else 0.0
            elif c <= 0.0:  # inside a keep-out region
                t = 0.0
            else:  # the nearer root when the ray points at the quadric and meets it
                t = c / (-b + root) if (b < 0.0 and disc >= 0.0) else math.inf
            if t < best[r]:
                best[r] = t


@kernel
def _ball_entry(o: Array, d: Array, c: Array, r2: float) -> float:
    """Where the ray ``o + t d`` enters the ball ``|p - c|^2 <= r2`` from outside (inf: never)."""
    a = b = cc = 0.0
    for i in range(o.shape[0]):
        w = o[i] - c[i]
        a += d[i] * d[i]
        b += d[i] * w
        cc += w * w
    cc -= r2
    disc = b * b - a * cc
    return cc / (-b + math.sqrt(disc)) if (b < 0.0 and disc >= 0.0) else math.inf


@kernel
def _capsule_nearest(
    o: Array, D: Array, starts: Array, ends: Array, radii: Array, best: Array
) -> None:
    """Lower ``best (n,)`` to each ray's (``D (n, k)`` from ``o (k,)``) entry into the capsules
    ``starts, ends (K, k)``, ``radii (K,)``: 0 from inside, else the least of the entries into
    the end balls and into the side between them (module docstring)."""
    k = o.shape[0]
    for j in range(starts.shape[0]):
        a0, a1, r = starts[j], ends[j], radii[j]
        r2 = r * r
        ss = ws = ww = 0.0
        for i in range(k):
            s_i, w_i = a1[i] - a0[i], o[i] - a0[i]
            ss += s_i * s_i
            ws += w_i * s_i
            ww += w_i * w_i
        u0 = min(max(ws / ss, 0.0), 1.0) if ss > 0.0 else 0.0
        dist2 = 0.0
        for i in range(k):
            e = o[i] - (a0[i] + u0 * (a1[i] - a0[i]))
            dist2 += e * e
        if dist2 - r2 <= 0.0:  # inside the capsule
            for n in range(D.shape[0]):
                best[n] = 0.0
            continue
        side_c = ww - ws * ws / ss - r2 if ss > 0.0 else -1.0  # > 0: outside the cylinder
        for n in range(D.shape[0]):
            d = D[n]
            t = min(_ball_entry(o, d, a0, r2), _ball_entry(o, d, a1, r2))
            if side_c > 0.0:
                ds = dd = dw = 0.0
                for i in range(k):
                    ds += d[i] * (a1[i] - a0[i])
                    dd += d[i] * d[i]
                    dw += d[i] * (o[i] - a0[i])
                a = dd - ds * ds / ss
                b = dw - ds * ws / ss
                disc = b * b - a * side_c
                if a > 0.0 and b < 0.0 and disc >= 0.0:
                    hit = side_c / (-b + math.sqrt(disc))
                    u = (ws + hit * ds) / ss
                    if 0.0 <= u <= 1.0 and hit < t:
                        t = hit
            if t < best[n]:
                best[n] = t


@kernel
def _polytope_nearest(
    o: Array, D: Array, normals: Array, offsets: Array, rows: Array, keep_in: bool, best: Array
) -> None:
    """Lower ``best (n,)`` to each ray's (``D (n, k)`` from ``o (k,)``) hit on the polytopes
    ``normals, offsets[rows[j]:rows[j + 1]]`` (the module docstring's slabs)."""
    k = o.shape[0]
    for j in range(rows.shape[0] - 1):
        lo, hi = rows[j], rows[j + 1]
        worst = -math.inf  # max_i e_i: > 0 outside
        for i in range(lo, hi):
            e = -offsets[i]
            for a in range(k):
                e += normals[i, a] * o[a]
            worst = max(worst, e)
        if (worst <= 0.0) if not keep_in else (worst >= 0.0):
            for n in range(D.shape[0]):
                best[n] = 0.0
            continue
        for n in range(D.shape[0]):
            t_lo, t_hi = 0.0, math.inf
            for i in range(lo, hi):
                e, nd = -offsets[i], 0.0
                for a in range(k):
                    e += normals[i, a] * o[a]
                    nd += normals[i, a] * D[n, a]
                if nd < 0.0:
                    t_lo = max(t_lo, -e / nd)
                elif nd > 0.0:
                    t_hi = min(t_hi, -e / nd)
                elif e > 0.0:  # parallel to the face, outside it: never inside
                    t_lo = math.inf
            t = t_hi if keep_in else (t_lo if t_lo <= t_hi else math.inf)
            if t < best[n]:
                best[n] = t

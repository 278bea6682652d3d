"""Convex polygons on the planar position ``p = z[..., :2]``: the keep-out ``ConvexPolygon``
(walls, kerbs, parked cars, containers; ``ConvexPolygon.box`` for a rotated rectangle) and the
keep-in ``KeepInPolygon`` (a yard, a car park, a room).

Both store their vertices counter-clockwise and their edges as unit outward half-planes
``n_i . p <= c_i`` (``normals``, ``offsets``): the polygon is their intersection. A non-convex
obstacle is a union of convex pieces, one ``ConvexPolygon`` each (the barriers of a scene are a
union already); ``ConvexPolygon`` refuses a non-convex outline with that advice.

``h`` is the signed distance to the boundary, positive on the safe side: for the keep-out,
``dist(p, P)`` outside and ``max_i (n_i . p - c_i)`` inside (minus the depth); for the keep-in,
``min_i (c_i - n_i . p)`` (exactly the distance to the boundary inside, negative outside).
``ConvexPolygon.sweep(a, b)`` is the region the polygon covers while translated by every
offset of the segment ``[a, b]``: the Minkowski sum with the segment, itself a convex polygon
(the envelope of a moving polygon, ``fmpc_shield.barriers.moving``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, positive_float, real_float
from fmpc_shield.barriers.base import Barrier, _embed, rotation
from fmpc_shield.errors import InvalidArgumentError

__all__ = ["ConvexPolygon", "KeepInPolygon", "convex_hull"]

Array = NDArray[np.float64]

#: Shortest edge (m) a polygon may have.
MIN_EDGE = 1e-6
#: A vertex turns by less than this (rad) from its neighbours' line: collinear.
_MIN_TURN = 1e-9


def convex_hull(points: ArrayLike) -> Array:
    """The vertices of the convex hull of ``points`` ``(k, 2)``, counter-clockwise from the
    lowest-leftmost, without collinear points (Andrew's monotone chain)."""
    pts = np.unique(np.asarray(points, dtype=float).reshape(-1, 2), axis=0)  # sorted by x, y
    if pts.shape[0] < 3:
        return pts

    def chain(seq: Array) -> list[Array]:
        out: list[Array] = []
        for q in seq:
            while len(out) >= 2 and _cross(out[-1] - out[-2], q - out[-1]) <= 0.0:
                out.pop()
            out.append(q)
        return out

    lower, upper = chain(pts), chain(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def _cross(u: Array, v: Array) -> float:
    return float(u[0] * v[1] - u[1] * v[0])


def _outline(value: ArrayLike, owner: str) -> Array:
    """Validated vertices ``(m, 2)``, counter-clockwise (a clockwise outline is reversed)."""
    V = finite_array(value, f"{owner}: vertices")
    if V.ndim != 2 or V.shape[1] != 2 or V.shape[0] < 3:
        raise InvalidArgumentError(
            f"{owner}: vertices must have shape (m, 2) with m >= 3, got {V.shape}"
        )
    edges = np.roll(V, -1, axis=0) - V
    length = np.hypot(edges[:, 0], edges[:, 1])
    short = np.flatnonzero(length < MIN_EDGE)
    if short.size:
        k = int(short[0])
        raise InvalidArgumentError(
            f"{owner}: edge {k} (vertices[{k}] to vertices[{(k + 1) % len(V)}]) is degenerate: "
            f"{length[k]:.3g} m long, edges must be at least {MIN_EDGE} m"
        )
    nxt = np.roll(edges, -1, axis=0)
    turn = np.arctan2(edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0], (edges * nxt).sum(1))
    if float(turn.sum()) < 0.0:  # clockwise: the same polygon counter-clockwise
        return _outline(V[::-1].copy(), owner)
    flat = np.flatnonzero(np.abs(turn) < _MIN_TURN)
    if flat.size:
        k = (int(flat[0]) + 1) % len(V)
        raise InvalidArgumentError(
            f"{owner}: vertices[{k}] lies on the line of its neighbours: drop it"
        )
    if np.any(turn < 0.0) or abs(float(turn.sum()) - 2.0 * math.pi) > 1e-6:
        raise InvalidArgumentError(
            f"{owner}: the vertices must outline a convex polygon in order (every turn the "
            "same way, once around); give a non-convex obstacle as a union of convex pieces, "
            "one ConvexPolygon each"
        )
    return V


def _half_planes(V: Array) -> tuple[Array, Array]:
    """Unit outward normals ``(m, 2)`` and offsets ``(m,)`` of the counter-clockwise ``V``."""
    edges = np.roll(V, -1, axis=0) - V
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    normals /= np.hypot(normals[:, 0], normals[:, 1])[:, None]
    return normals, np.einsum("ij,ij->i", normals, V)


def _centroid(V: Array) -> Array:
    # about the vertices' mean: far from the origin the shoelace sums would cancel, and a
    # translated polygon's centroid would drift from the translated centroid
    mean = V.mean(axis=0)
    x, y = V[:, 0] - mean[0], V[:, 1] - mean[1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    w = x * yn - xn * y
    area = 0.5 * w.sum()
    return mean + np.array([((x + xn) * w).sum(), ((y + yn) * w).sum()]) / (6.0 * area)


def _complete(barrier: Barrier, V: Array) -> None:
    normals, offsets = _half_planes(V)
    mean = V.mean(axis=0)
    disc = np.array([mean[0], mean[1], np.max(np.hypot(*(V - mean).T))])
    table = np.column_stack([V, normals, offsets])
    centroid = _centroid(V)
    fields = ("vertices", V), ("normals", normals), ("offsets", offsets), ("disc", disc)
    for name, arr in (*fields, ("edges", table), ("centroid", centroid)):
        arr.setflags(write=False)  # shared by translated copies and the compiled rows
        object.__setattr__(barrier, name, arr)
    radius = float(np.max(np.hypot(*(V - centroid).T)))
    object.__setattr__(barrier, "radius", radius)


def _box_vertices(center: ArrayLike, size: ArrayLike, angle: float, owner: str) -> Array:
    c = finite_array(center, f"{owner}: center", shape=(2,))
    s = finite_array(size, f"{owner}: size", shape=(2,))
    if np.any(s < MIN_EDGE):
        raise InvalidArgumentError(f"{owner}: size must be >= {MIN_EDGE} m on both axes, got {s}")
    half = 0.5 * s
    corners = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * half
    return c + corners @ rotation(real_float(angle, f"{owner}: angle")).T


@dataclass(frozen=True, eq=False)
class ConvexPolygon(Barrier):
    """Keep-out convex polygon; ``h(p)`` is the signed distance to it (module docstring).

    Attributes:
        vertices: ``(m, 2)``, ``m >= 3``, in order around the polygon (either way; stored
            counter-clockwise), no edge shorter than ``MIN_EDGE``, no collinear vertex.
        normals, offsets: the edges' unit outward half-planes ``n_i . p <= c_i``; edge ``i``
            runs from ``vertices[i]`` to ``vertices[i + 1]``.
        disc: ``(mx, my, r)``: the vertices' mean and the largest distance of a vertex from it
            (a disc holding the polygon, up to rounding: the compiled kernels' quick bound).
        edges: ``(m, 5)``: per vertex ``[x, y, n_x, n_y, c]``, the vertex and the half-plane of
            the edge leaving it (the rows the compiled kernels read).
        centroid, radius: ``center`` and ``bounding_radius``, computed once (every read of a
            scene's polygons asks for them).
    """

    vertices: Array
    normals: Array = field(init=False, repr=False)
    offsets: Array = field(init=False, repr=False)
    disc: Array = field(init=False, repr=False)
    edges: Array = field(init=False, repr=False)
    centroid: Array = field(init=False, repr=False)
    radius: float = field(init=False, repr=False)
    min_flat_dim = 2

    def __post_init__(self) -> None:
        _complete(self, _outline(self.vertices, type(self).__name__))

    @classmethod
    def box(cls, center: ArrayLike, size: ArrayLike, angle: float = 0.0) -> ConvexPolygon:
        """A rectangle of ``size = (length, width)`` (m) about ``center``, its length along
        the direction ``angle`` (rad) from the x-axis."""
        return cls(_box_vertices(center, size, angle, f"{cls.__name__}.box"))

    @classmethod
    def _trusted(cls, vertices: Array) -> ConvexPolygon:
        """A polygon from counter-clockwise convex vertices computed here (no checks)."""
        out = object.__new__(cls)
        _complete(out, np.ascontiguousarray(vertices, dtype=float))
        return out

    @property
    def center(self) -> Array:
        """The centroid of its area (m), ``(2,)``: the point a ``MovingBarrier`` moves."""
        return self.centroid

    @property
    def bounding_radius(self) -> float:
        """Radius (m) of the smallest circle about ``center`` that contains it."""
        return self.radius

    def translated(self, offset: ArrayLike) -> ConvexPolygon:
        """The same polygon moved by ``offset`` (m)."""
        off = finite_array(offset, "offset", shape=(2,))
        return type(self)._trusted(self.vertices + off)

    def sweep(self, a: ArrayLike, b: ArrayLike) -> ConvexPolygon:
        """The region covered while translated by every offset of ``[a, b]`` (m): the convex
        hull of the polygon moved by ``a`` and by ``b`` (the Minkowski sum with the segment)."""
        a = finite_array(a, "a", shape=(2,))
        b = finite_array(b, "b", shape=(2,))
        if float(np.hypot(*(b - a))) < MIN_EDGE:  # no edge of the hull along the segment
            grow = float(np.hypot(*(b - a)))
            return type(self)._trusted(self._inflated(grow) + 0.5 * (a + b))
        return type(self)._trusted(convex_hull(np.vstack([self.vertices + a, self.vertices + b])))

    def _inflated(self, by: float) -> Array:
        """Vertices of a polygon holding every point within ``by`` (m) of this one: each edge's
        line pushed out by ``by`` (the corners move out along their bisectors)."""
        n, c = self.normals, self.offsets + by
        prev_n, prev_c = np.roll(n, 1, axis=0), np.roll(c, 1)
        det = prev_n[:, 0] * n[:, 1] - prev_n[:, 1] * n[:, 0]
        x = (prev_c * n[:, 1] - c * prev_n[:, 1]) / det
        y = (prev_n[:, 0] * c - n[:, 0] * prev_c) / det
        return np.stack([x, y], axis=1)

    def _nearest(self, p: Array) -> tuple[Array, Array, Array, Array]:
        """Per point of ``p (k, 2)``: the nearest boundary point, its distance, whether it is a
        vertex, and the largest ``n_i . p - c_i`` (``> 0`` outside)."""
        a = self.vertices
        e = np.roll(a, -1, axis=0) - a
        rel = p[:, None, :] - a[None, :, :]  # (k, m, 2)
        t = np.clip(np.einsum("kmi,mi->km", rel, e) / np.einsum("mi,mi->m", e, e), 0.0, 1.0)
        foot = a[None] + t[..., None] * e[None]
        dist = np.hypot(*(p[:, None, :] - foot).transpose(2, 0, 1))
        j = dist.argmin(axis=1)
        rows = np.arange(p.shape[0])
        tj = t[rows, j]
        excess = (p @ self.normals.T - self.offsets).max(axis=1)
        return foot[rows, j], dist[rows, j], (tj == 0.0) | (tj == 1.0), excess

    def h(self, z: ArrayLike) -> Array:
        p = np.asarray(z, float)[..., :2]
        flat = p.reshape(-1, 2)
        _, dist, _, excess = self._nearest(flat)
        return np.where(excess > 0.0, dist, excess).reshape(p.shape[:-1])

    def grad(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        flat = z[..., :2].reshape(-1, 2)
        foot, dist, _, excess = self._nearest(flat)
        face = self.normals[(flat @ self.normals.T - self.offsets).argmax(axis=1)]
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where((excess > 0.0)[:, None], (flat - foot) / dist[:, None], face)
        return _embed(out.reshape(z.shape[:-1] + (2,)), z)

    def hess(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        flat = z[..., :2].reshape(-1, 2)
        foot, dist, corner, excess = self._nearest(flat)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = (flat - foot) / dist[:, None]
            block = (np.eye(2)[None] - u[:, :, None] * u[:, None, :]) / dist[:, None, None]
        block = np.where(((excess > 0.0) & corner)[:, None, None], block, 0.0)
        out = np.zeros(z.shape + (z.shape[-1],))
        out[..., :2, :2] = block.reshape(z.shape[:-1] + (2, 2))
        return out


@dataclass(frozen=True, eq=False)
class KeepInPolygon(Barrier):
    """Keep-in convex polygon (an arena): ``h(p) = min_i (c_i - n_i . p)``.

    Attributes:
        vertices: as for ``ConvexPolygon``.
        normals, offsets: its unit outward half-planes; its safe-set rows are exactly these
            (``facets``), no hull needed.
        disc, edges, centroid, radius: as for ``ConvexPolygon``.
    """

    vertices: Array
    normals: Array = field(init=False, repr=False)
    offsets: Array = field(init=False, repr=False)
    disc: Array = field(init=False, repr=False)
    edges: Array = field(init=False, repr=False)
    centroid: Array = field(init=False, repr=False)
    radius: float = field(init=False, repr=False)
    keep_in = True
    min_flat_dim = 2

    def __post_init__(self) -> None:
        _complete(self, _outline(self.vertices, type(self).__name__))

    @classmethod
    def box(cls, center: ArrayLike, size: ArrayLike, angle: float = 0.0) -> KeepInPolygon:
        """A rectangular arena (as ``ConvexPolygon.box``)."""
        return cls(_box_vertices(center, size, angle, f"{cls.__name__}.box"))

    @property
    def center(self) -> Array:
        return self.centroid

    def _depths(self, z: ArrayLike) -> Array:
        p = np.asarray(z, float)[..., :2]
        return self.offsets - p @ self.normals.T

    def h(self, z: ArrayLike) -> Array:
        return self._depths(z).min(axis=-1)

    def grad(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        return _embed(-self.normals[self._depths(z).argmin(axis=-1)], z)

    def hess(self, z: ArrayLike) -> Array:
        z = np.asarray(z, float)
        return np.zeros(z.shape + (z.shape[-1],))

    def facets(self, n: int) -> tuple[Array, Array]:
        """Its edges as unit rows ``A z <= b`` in a flat space of dimension ``n >= 2``."""
        if n < 2:
            raise InvalidArgumentError(
                f"KeepInPolygon needs a flat state of dimension >= 2, got {n}"
            )
        A = np.zeros((self.normals.shape[0], n))
        A[:, :2] = self.normals
        return A, self.offsets.copy()


def regular_polygon(center: ArrayLike, radius: float, sides: int, angle: float = 0.0) -> Array:
    """Vertices of a regular polygon of ``sides`` corners on the circle ``(center, radius)``."""
    c = finite_array(center, "center", shape=(2,))
    r = positive_float(radius, "radius")
    if int(sides) != sides or sides < 3:
        raise InvalidArgumentError(f"sides must be an integer >= 3, got {sides!r}")
    phi = angle + 2.0 * np.pi * np.arange(int(sides)) / int(sides)
    return c + r * np.stack([np.cos(phi), np.sin(phi)], axis=1)

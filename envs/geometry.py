"""Planar geometry of the barrier environments: clearances, distances, polygons.

What the appear guard, the scene generators and the renderers measure (the range finders'
ray intersection, for 2-D and 3-D alike, is ``fmpc_shield.envs.rays``):

* ``signed_clearance``: signed distance (m) from a point to a barrier's boundary, positive on
  the safe side (exact for every kind it takes: circles, ellipses, capsules, keep-in
  ellipses, convex polygons and keep-in polygons);
* ``distance_to_ellipse``, ``point_segment_distance``, ``segment_distance``,
  ``polygon_distance``: point-to-ellipse, point-to-segment, segment-to-segment and signed
  point-to-convex-polygon distances;
* ``position_slice``, ``halfplane_polygon``: a flat-state polytope's position half-planes at a
  fixed velocity, and the polygon they cut from a box.

``signed_clearance`` depends on the barrier's kind: it is one
``fmpc_shield.barriers.dispatch.barrier_capability``, and a barrier type it does not implement
raises ``UnsupportedBarrierError``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, real_float
from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    Circle,
    ConvexPolygon,
    Ellipse,
    KeepInEllipse,
    KeepInPolygon,
    rotation,
)
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.errors import InvalidArgumentError

__all__ = [
    "distance_to_ellipse",
    "halfplane_polygon",
    "point_segment_distance",
    "polygon_distance",
    "position_slice",
    "segment_distance",
    "signed_clearance",
]

Array = NDArray[np.float64]

#: Bisection steps of the point-to-ellipse root search: the bracket shrinks by ``2^-100``.
_BISECTION_STEPS = 100


# ------------------------------------------------------------------------------- distances


def distance_to_ellipse(
    points: ArrayLike, center: ArrayLike, semi_axes: ArrayLike, angle: float = 0.0
) -> Array:
    """Euclidean distance (m) from each point to the boundary of a rotated ellipse.

    Exact up to a bisection on the secular equation (D. Eberly, "Distance from a point to an
    ellipse, an ellipsoid, or a hyperellipsoid"): in the ellipse frame, with ``e0 >= e1`` and
    the point folded into the first quadrant ``y = (y0, y1) >= 0``, the closest boundary point
    is ``x_i = e_i^2 y_i / (t + e_i^2)`` where ``t`` is the root of
    ``sum_i (e_i y_i / (t + e_i^2))^2 = 1`` on ``(-e1^2, inf)`` (``t < 0`` inside, ``t > 0``
    outside); on the axis ``y1 = 0`` the closed form of the degenerate case is used.

    Args:
        points: ``(..., 2)`` positions (m).
        center: ellipse centre ``(2,)`` (m).
        semi_axes: ``(a, b)`` (m), both ``> 0``, ``a`` along the rotated x-axis.
        angle: rotation of the ``a`` axis from the x-axis (rad).

    Returns:
        ``(...)`` non-negative distances; it does not say whether a point is inside.
    """
    p = finite_array(points, "points", last_dim=2)
    c = finite_array(center, "center", shape=(2,))
    axes = finite_array(semi_axes, "semi_axes", shape=(2,))
    if np.any(axes <= 0.0):
        raise InvalidArgumentError(f"semi_axes must be > 0, got {axes}")
    angle = real_float(angle, "angle")
    local = (p - c) @ rotation(angle)  # coordinates along the (a, b) axes
    if axes[0] >= axes[1]:
        e0, e1 = float(axes[0]), float(axes[1])
        y0, y1 = np.abs(local[..., 0]), np.abs(local[..., 1])
    else:
        e0, e1 = float(axes[1]), float(axes[0])
        y0, y1 = np.abs(local[..., 1]), np.abs(local[..., 0])

    # General case y1 > 0: bisection for t in (-e1^2, t_hi] on the monotone secular function.
    with np.errstate(divide="ignore", invalid="ignore"):
        g0 = (y0 / e0) ** 2 + (y1 / e1) ** 2 - 1.0
        lo = np.full(y0.shape, -(e1**2)) + e1 * y1  # F(lo) >= 0 since e1 y1/(lo + e1^2) = 1
        hi = np.where(g0 < 0.0, 0.0, np.hypot(e0 * y0, e1 * y1))  # F(hi) <= 0
        lo = np.minimum(lo, hi)
        for _ in range(_BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            f = (e0 * y0 / (mid + e0**2)) ** 2 + (e1 * y1 / (mid + e1**2)) ** 2 - 1.0
            positive = f > 0.0
            lo = np.where(positive, mid, lo)
            hi = np.where(positive, hi, mid)
        t = 0.5 * (lo + hi)
        x0 = e0**2 * y0 / (t + e0**2)
        x1 = e1**2 * y1 / (t + e1**2)
        general = np.hypot(x0 - y0, x1 - y1)

    # Degenerate case y1 = 0 (on the major axis).
    denom = e0**2 - e1**2
    if denom > 0.0:
        xde0 = np.clip(e0 * y0 / denom, 0.0, 1.0)
        inner = np.hypot(e0 * xde0 - y0, e1 * np.sqrt(np.maximum(1.0 - xde0**2, 0.0)))
        axis = np.where(e0 * y0 < denom, inner, np.abs(y0 - e0))
    else:
        axis = np.abs(y0 - e0)
    return np.where(y1 > 1e-9 * e1, general, axis)


def point_segment_distance(p: Array, a: Array, b: Array) -> Array:
    """Distance from points ``p (..., 2)`` to segments ``[a, b]`` (broadcast)."""
    ab = b - a
    length2 = np.einsum("...i,...i->...", ab, ab)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(length2 > 0.0, np.einsum("...i,...i->...", p - a, ab) / length2, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def polygon_distance(vertices: Array, points: ArrayLike) -> Array:
    """Signed distance (m) from each point ``(..., 2)`` to the convex polygon of
    counter-clockwise ``vertices (m, 2)`` (trusted): the distance to it outside, minus the
    depth inside (``ConvexPolygon.h``: ``max_i (n_i . p - c_i)`` inside)."""
    p = np.asarray(points, float)
    a, b = vertices, np.roll(vertices, -1, axis=0)
    e = b - a
    normals = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.hypot(e[:, 0], e[:, 1])[:, None]
    excess = (p[..., None, :] * normals).sum(-1) - (normals * a).sum(-1)
    dist = point_segment_distance(p[..., None, :], a, b).min(axis=-1)
    worst = excess.max(axis=-1)
    return np.where(worst > 0.0, dist, worst)


def _cross(u: Array, v: Array) -> Array:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def segment_distance(a0: ArrayLike, a1: ArrayLike, b0: ArrayLike, b1: ArrayLike) -> Array:
    """Distance (m) between segments ``[a0, a1]`` and ``[b0, b1]`` in the plane (broadcast).

    Zero when they cross; otherwise the smallest of the four end-point-to-segment distances
    (in 2-D the closest pair of two disjoint segments always includes an end point). A
    degenerate segment (``a0 = a1``) is a point.
    """
    a0, a1, b0, b1 = (np.asarray(v, float) for v in (a0, a1, b0, b1))
    ends = np.stack(
        [
            point_segment_distance(a0, b0, b1),
            point_segment_distance(a1, b0, b1),
            point_segment_distance(b0, a0, a1),
            point_segment_distance(b1, a0, a1),
        ]
    )
    da, db = a1 - a0, b1 - b0
    d1, d2 = _cross(db, a0 - b0), _cross(db, a1 - b0)
    d3, d4 = _cross(da, b0 - a0), _cross(da, b1 - a0)
    crossing = (d1 * d2 < 0.0) & (d3 * d4 < 0.0)
    return np.where(crossing, 0.0, ends.min(axis=0))


@barrier_capability("signed clearance")
def signed_clearance(barrier: Barrier, p: Array) -> float:
    """Signed distance (m) from the point ``p`` ``(2,)`` to ``barrier``'s boundary: positive
    on the safe side (outside a keep-out region, inside a keep-in one), negative on the other."""


@signed_clearance.register
def _(barrier: Circle, p: Array) -> float:
    return float(np.linalg.norm(p - barrier.center) - barrier.radius)


@signed_clearance.register
def _(barrier: Ellipse, p: Array) -> float:
    dist = float(distance_to_ellipse(p, barrier.center, barrier.semi_axes, barrier.angle))
    return dist if float(barrier.h(p)) >= 0.0 else -dist


@signed_clearance.register
def _(barrier: Capsule, p: Array) -> float:
    return float(point_segment_distance(p, barrier.start, barrier.end) - barrier.radius)


@signed_clearance.register
def _(barrier: KeepInEllipse, p: Array) -> float:
    dist = float(distance_to_ellipse(p, barrier.center, barrier.semi_axes, barrier.angle))
    return dist if float(barrier.h(p)) >= 0.0 else -dist


@signed_clearance.register
def _(barrier: ConvexPolygon, p: Array) -> float:
    return float(barrier.h(p))  # its h is the signed distance already


@signed_clearance.register
def _(barrier: KeepInPolygon, p: Array) -> float:
    # inside, h = min_i (c_i - n_i . p) is the distance to the boundary; outside it is only a
    # bound, so the distance to the region (the same outline as a keep-out polygon) is used
    return -float(polygon_distance(barrier.vertices, p))


# ------------------------------------------------------------------------------- polygons


def position_slice(A: ArrayLike, b: ArrayLike, velocity: ArrayLike) -> tuple[Array, Array]:
    """The position half-planes of ``{z : A z <= b}`` at a fixed velocity.

    With ``z = [p, v]`` (``p`` the position, ``v`` the velocity, two entries each), row ``i``
    reads ``a_p,i . p <= b_i - a_v,i . v``.

    Returns:
        ``(A_p (r, 2), b_p (r,))``.
    """
    A = finite_array(A, "A")
    if A.ndim != 2 or A.shape[1] != 4:
        raise InvalidArgumentError(f"A must have shape (r, 4) (flat state [p, v]), got {A.shape}")
    b = finite_array(b, "b", shape=(A.shape[0],))
    v = finite_array(velocity, "velocity", shape=(2,))
    return A[:, :2].copy(), b - A[:, 2:4] @ v


def halfplane_polygon(A: ArrayLike, b: ArrayLike, box: tuple[float, float, float, float]) -> Array:
    """Vertices (counter-clockwise) of ``{p : A p <= b}`` intersected with a box.

    Every vertex is the crossing of two boundary lines (the rows and the four box sides) that
    satisfies all rows; they are gathered at once and ordered by angle about their mean.

    Args:
        A: ``(m, 2)`` half-plane normals.
        b: ``(m,)`` offsets.
        box: ``(xmin, xmax, ymin, ymax)``.

    Returns:
        ``(k, 2)`` vertices, ``k = 0`` when the intersection is empty or degenerate.
    """
    A = finite_array(A, "A")
    if A.ndim != 2 or A.shape[1] != 2:
        raise InvalidArgumentError(f"A must have shape (m, 2), got {A.shape}")
    b = finite_array(b, "b", shape=(A.shape[0],))
    xmin, xmax, ymin, ymax = (float(v) for v in box)
    if not (xmin < xmax and ymin < ymax):
        raise InvalidArgumentError(f"box must satisfy xmin < xmax and ymin < ymax, got {box}")
    rows = np.vstack([A, [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]])
    offs = np.concatenate([b, [xmax, -xmin, ymax, -ymin]])
    norms = np.linalg.norm(rows, axis=1)
    flat = norms <= 1e-12
    if np.any(flat & (offs < 0.0)):
        return np.zeros((0, 2))  # 0 . p <= negative: empty
    rows, offs = rows[~flat] / norms[~flat, None], offs[~flat] / norms[~flat]
    i, j = np.triu_indices(len(rows), k=1)
    det = rows[i, 0] * rows[j, 1] - rows[i, 1] * rows[j, 0]
    ok = np.abs(det) > 1e-12
    i, j, det = i[ok], j[ok], det[ok]
    x = (offs[i] * rows[j, 1] - offs[j] * rows[i, 1]) / det
    y = (rows[i, 0] * offs[j] - rows[j, 0] * offs[i]) / det
    pts = np.stack([x, y], axis=-1)
    scale = max(xmax - xmin, ymax - ymin)
    feasible = np.all(pts @ rows.T <= offs + 1e-9 * scale, axis=1)
    pts = pts[feasible]
    if len(pts) < 3:
        return np.zeros((0, 2))
    centre = pts.mean(axis=0)
    order = np.argsort(np.arctan2(pts[:, 1] - centre[1], pts[:, 0] - centre[0]))
    pts = pts[order]
    keep = np.ones(len(pts), dtype=bool)  # drop repeated vertices (several lines through one)
    keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9 * scale
    if len(pts) > 1 and np.linalg.norm(pts[-1] - pts[0]) <= 1e-9 * scale:
        keep[-1] = False
    pts = pts[keep]
    return pts if len(pts) >= 3 else np.zeros((0, 2))

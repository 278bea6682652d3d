"""The barriers of a planar scene as the car's compiled certificates read them.

One capability, ``planar scene``, files each barrier kind into the rows of a ``_Parts``:
circles ``(cx, cy, r)``, capsules ``(ax, ay, bx, by, r)``, ellipses ``(cx, cy, E00, E01, E10,
E11, keep_in)`` and barriers in time ``(ax, ay, bx, by, r, kind, p1, p2)``
(``fmpc_shield.barriers.timed``: the segment of centres, the bounding radius and the row of
``segment_range``). The rings flown for ever clear a timed barrier's whole envelope; the finite
arcs of a committed trajectory only what it occupies during their time interval.

Convex polygons (``ConvexPolygon``, ``KeepInPolygon``, and a barrier in time whose ``current`` is
a ``ConvexPolygon``) go to a flat vertex array and a row per polygon (``polygon_rows``): no
Python work per kernel call. A barrier in time whose ``current`` is a quadratic keep-out keeps
its capsule row; one whose ``current`` is a 3-D ``Box`` is refused (not planar).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    Circle,
    ConvexPolygon,
    KeepInEllipse,
    KeepInEllipsoid,
    KeepInPolygon,
    QuadraticKeepOut,
    TimedBarrier,
)
from fmpc_shield.barriers.dispatch import barrier_capability, implementations
from fmpc_shield.barriers.ellipse_distance import check_axes, ellipse_axes
from fmpc_shield.certificates.polygon_rows import (
    KEEP_IN,
    KEEP_OUT,
    MOVING,
    POLY_WIDTH,
    VERTEX_WIDTH,
)
from fmpc_shield.errors import ArgumentTypeError

__all__ = ["PlanarParts", "compile_planar", "refuse_ellipse"]

Array = NDArray[np.float64]


class PlanarParts:
    """The barriers of a scene being compiled, per kind the numbers of each barrier in one flat
    list (module docstring; ``ellipse_where``: the list index and barrier, for errors)."""

    __slots__ = (
        "_count",
        "capsules",
        "circles",
        "ellipse_where",
        "ellipses",
        "flat_dim",
        "polys",
        "timed",
        "verts",
        "who",
    )

    def __init__(self, flat_dim: int, who: str) -> None:
        self.flat_dim = flat_dim
        self.who = who
        self.circles: list[float] = []
        self.capsules: list[float] = []
        self.ellipses: list[float] = []
        self.timed: list[float] = []
        self.ellipse_where: list[tuple[int, Barrier]] = []
        self.verts: list[Array] = []
        self.polys: list[float] = []
        self._count = 0

    def polygon(
        self,
        vertices: Array,
        normals: Array,
        offsets: Array,
        role: float,
        sweep: Array | None = None,
        row: tuple[float, float, float] = (0.0, 0.0, 0.0),
        disc: Array | None = None,
        edges: Array | None = None,
    ) -> None:
        """Add a polygon of counter-clockwise ``vertices`` and their edges' half-planes
        ``normals . p <= offsets`` (``polygon_rows``): a keep-out or keep-in (``role``), or a
        moving keep-out whose vertices are at ``f = 0``, swept by ``sweep`` along the
        ``segment_range`` row ``row``; ``disc``: the polygon's own ``disc`` (its vertices'
        mean and farthest distance) and ``edges`` (its vertex rows), computed here when not
        given."""
        m = len(vertices)
        if disc is None:
            centre = vertices.mean(axis=0)
            disc = (float(centre[0]), float(centre[1]), np.max(np.hypot(*(vertices - centre).T)))
        # a disc holding the polygon: a little wider than the farthest vertex (rounding)
        rho = float(disc[2]) * (1.0 + 1e-12) + 1e-12
        s = (0.0, 0.0) if sweep is None else (float(sweep[0]), float(sweep[1]))
        self.verts.append(np.column_stack([vertices, normals, offsets]) if edges is None else edges)
        self.polys += [float(self._count), float(m), role, *s, *row, float(disc[0]),
                       float(disc[1]), rho]  # fmt: skip
        self._count += m

    def ellipse(self, center: Array, E: Array, keep_in: bool, i: int, bar: Barrier) -> None:
        self.ellipses += [*center.tolist(), *E.ravel().tolist(), float(keep_in)]
        self.ellipse_where.append((i, bar))

    def arrays(self) -> tuple[Array, Array, Array, Array]:
        """The rows stacked, ``(nc, 3)``, ``(nk, 5)``, ``(ne, 7)``, ``(nt, 8)``."""
        return (
            _rows(self.circles, 3),
            _rows(self.capsules, 5),
            _rows(self.ellipses, 7),
            _rows(self.timed, 8),
        )

    def polygon_arrays(self) -> tuple[Array, Array]:
        """The polygons' vertex rows ``(total, 5)`` and polygon rows ``(np, 11)``
        (``polygon_rows``)."""
        verts = np.vstack(self.verts) if self.verts else np.empty((0, VERTEX_WIDTH))
        return np.ascontiguousarray(verts), _rows(self.polys, POLY_WIDTH)


def _rows(flat: list[float], width: int) -> Array:
    return np.array(flat).reshape(-1, width) if flat else np.empty((0, width))


def _planar(barrier: object, points: Array, i: int, who: str) -> None:
    if points.shape[-1] != 2:
        raise ArgumentTypeError(
            f"{who} cannot certify barriers[{i}] ({type(barrier).__name__}): it lives in "
            f"{points.shape[-1]} dimensions and the car's certificate is planar"
        )


@barrier_capability("planar certificate clearance")
def _add_barrier(barrier: Barrier, parts: PlanarParts, i: int) -> None:
    """Add ``barrier`` (``barriers[i]``, for errors) to the scene's parts."""


@_add_barrier.register(Circle)
def _(barrier: Circle, parts: PlanarParts, i: int) -> None:
    parts.circles += [*barrier.center.tolist(), barrier.radius]


@_add_barrier.register(QuadraticKeepOut)
def _(barrier: QuadraticKeepOut, parts: PlanarParts, i: int) -> None:
    _planar(barrier, barrier.center, i, parts.who)
    parts.ellipse(barrier.center, barrier.E, False, i, barrier)


@_add_barrier.register(Capsule)
def _(barrier: Capsule, parts: PlanarParts, i: int) -> None:
    _planar(barrier, barrier.start, i, parts.who)
    parts.capsules += [*barrier.start.tolist(), *barrier.end.tolist(), barrier.radius]


@_add_barrier.register(TimedBarrier)
def _(barrier: TimedBarrier, parts: PlanarParts, i: int) -> None:
    _planar(barrier, barrier.start, i, parts.who)
    shape = barrier.current
    if isinstance(shape, ConvexPolygon):  # the polygon itself, swept along its segment
        at_start = shape.vertices + (barrier.start - shape.center)
        offsets = np.einsum("ij,ij->i", shape.normals, at_start)
        sweep = barrier.end - barrier.start
        parts.polygon(at_start, shape.normals, offsets, MOVING, sweep, barrier.row())
        return
    row = [*barrier.start.tolist(), *barrier.end.tolist(), barrier.radius, *barrier.row()]
    parts.timed += row


def _static_polygon(
    barrier: ConvexPolygon | KeepInPolygon, parts: PlanarParts, role: float
) -> None:
    parts.polygon(barrier.vertices, barrier.normals, barrier.offsets, role, disc=barrier.disc,
                  edges=barrier.edges)  # fmt: skip


@_add_barrier.register(ConvexPolygon)
def _(barrier: ConvexPolygon, parts: PlanarParts, i: int) -> None:
    _static_polygon(barrier, parts, KEEP_OUT)


@_add_barrier.register(KeepInPolygon)
def _(barrier: KeepInPolygon, parts: PlanarParts, i: int) -> None:
    _static_polygon(barrier, parts, KEEP_IN)


@_add_barrier.register(KeepInEllipse)
def _(barrier: KeepInEllipse, parts: PlanarParts, i: int) -> None:
    parts.ellipse(barrier.center, barrier.E, True, i, barrier)


@_add_barrier.register(KeepInEllipsoid)
def _(barrier: KeepInEllipsoid, parts: PlanarParts, i: int) -> None:
    # the speed is not fixed along a backup path: only keep-in sets of the position qualify
    center, E = barrier.position_block(
        parts.flat_dim, 2, f"{parts.who} cannot certify barriers[{i}]"
    )
    parts.ellipse(center, E, True, i, barrier)


def compile_planar(barriers: Sequence[Barrier], flat_dim: int, who: str) -> PlanarParts:
    """Group the barriers by kind, rejecting the kinds the certificate cannot handle (``who``
    names it in the messages)."""
    parts = PlanarParts(flat_dim, who)
    adders = implementations(_add_barrier, barriers)  # once per kind
    for i, b in enumerate(barriers):
        adders[i](b, parts, i)
    return parts


def refuse_ellipse(parts: PlanarParts, bad: int) -> None:
    """Raise the error of ``ellipse_distance.check_axes`` for ellipse row ``bad``, which a
    kernel's ``ellipse_consts`` refused."""
    i, bar = parts.ellipse_where[bad]
    e = parts.ellipses[7 * bad : 7 * bad + 7]
    lam_lo, lam_hi, _ = ellipse_axes(e[2], e[3], e[4], e[5])
    check_axes(lam_lo, lam_hi, f"{parts.who} cannot certify barriers[{i}] ({type(bar).__name__})")

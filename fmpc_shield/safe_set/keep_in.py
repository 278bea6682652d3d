"""Keep-in facets: the polytope inside a keep-in ellipsoid (paper eq. 10, Section III-B).

A keep-in ellipsoid ``h = 1 - (z - p)^T W (z - p) >= 0`` (eq. 8), ``W`` positive semi-definite of
rank ``c``, is replaced by the convex hull of points on the unit ``c``-sphere mapped onto it
(math.md section 5): the hull ``At g <= bt`` lies in the unit ball, and
``B^{-1} = S_c^{1/2} V_c^T`` maps the ellipsoid onto that ball, so its facets give the rows
``A_e = At B^{-1}``, ``b_e = bt + At B^{-1} p``, scaled to unit normals. The polytope lies inside
the ellipsoid; a state in the thin shell between them has ``h_i(z) < 0`` for a facet.

Which barrier kinds give facets is one dispatch point, ``keep_in_facets``: the ellipsoids their
hull, a ``KeepInBox`` its ``2 d`` faces and a ``KeepInPolygon`` its edges, exactly. The hull's
size is chosen by the rank when not given (``hull_points_for``: the facet count grows like
``points^(c-1)``, 432 facets for ``c = 3`` at the planar choice of 7 points). The unit-sphere
hull depends only on ``c`` and the point count, and a barrier's facets only on its contents,
the flat dimension and the hull size: both are cached, the facets exactly, keyed on the
barrier's fingerprint (``fmpc_shield.barriers.fingerprint.barrier_key``: the bytes of every
attribute, so an array mutated in place is a new key) for the shipped ``KeepInEllipse``,
``KeepInEllipsoid``, ``KeepInBox`` and ``KeepInPolygon``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull

from fmpc_shield._validate import positive_int
from fmpc_shield.barriers import (
    Barrier,
    KeepInBox,
    KeepInEllipse,
    KeepInEllipsoid,
    KeepInPolygon,
    rotation,
)
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.barriers.fingerprint import BarrierKey, barrier_key
from fmpc_shield.errors import InvalidArgumentError

__all__ = [
    "DEFAULT_HULL_POINTS",
    "hull_points_for",
    "keep_in_facets",
    "keep_in_rows",
    "unit_sphere_hull",
]

Array = NDArray[np.float64]

#: Points per axis of the keep-in hull's cube grid for ``c = 2``: 24 facets (math.md section 9).
DEFAULT_HULL_POINTS = 7
#: ... and by rank: 78 facets for ``c = 3`` (inscribed to 0.905 of the radius; 7 points give 432),
#: 3 points from ``c = 4`` on (384 facets for ``c = 4``).
_HULL_POINTS_BY_RANK = {1: 2, 2: DEFAULT_HULL_POINTS, 3: 4}

#: Eigenvalues of a keep-in ``W`` below this fraction of the largest are treated as zero
#: (the same tolerance ``KeepInEllipsoid`` accepts for positive semi-definiteness).
_RANK_TOL = 1e-10
#: Keep-in facet sets memoised (``keep_in_rows``).
_KEEP_IN_MEMO_SIZE = 64


def _frozen(arr: NDArray) -> NDArray:
    arr.setflags(write=False)
    return arr


# --------------------------------------------------------------------------------------------
# The unit-sphere hull
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=64)
def _unit_sphere_hull_cached(c: int, m: int) -> tuple[Array, Array]:
    if c == 1:
        At = np.array([[1.0], [-1.0]])
        bt = np.ones(2)
    else:
        grid = np.linspace(-1.0, 1.0, m)
        cube = np.array(list(itertools.product(grid, repeat=c)))
        surface = cube[np.max(np.abs(cube), axis=1) == 1.0]
        points = surface / np.linalg.norm(surface, axis=1, keepdims=True)
        eq = ConvexHull(points).equations  # normal . g + offset <= 0 inside; unit normals
        # Qhull triangulates coplanar facets into several simplices: merge equal planes.
        _, first = np.unique(np.round(eq, 10), axis=0, return_index=True)
        eq = eq[np.sort(first)]
        At = eq[:, :c] / np.linalg.norm(eq[:, :c], axis=1, keepdims=True)
        bt = -eq[:, c] / np.linalg.norm(eq[:, :c], axis=1)
    return _frozen(np.ascontiguousarray(At)), _frozen(np.ascontiguousarray(bt))


def unit_sphere_hull(c: int, points_per_axis: int) -> tuple[Array, Array]:
    """Inscribed polytope of the unit ``c``-sphere (Section III-B): ``At g <= bt => ||g|| <= 1``.

    Points are gridded on the surface of the cube ``[-1, 1]^c`` (``points_per_axis`` per axis),
    projected onto the sphere, and their convex hull taken (``scipy.spatial.ConvexHull``); its
    facets give unit-norm rows ``At`` (``(g, c)``) and offsets ``bt`` (``(g,)``). Every hull
    point has norm 1, so the hull lies in the ball. For ``c = 1`` the hull is ``[-1, 1]``.

    Facet counts for ``points_per_axis = 7``: 24 (``c = 2``), 432 (``c = 3``); a ``c = 4``
    ellipsoid wants 3 (384 facets). The result is cached (it depends only on ``c`` and the point
    count) and read-only.
    """
    c = positive_int(c, "c")
    m = positive_int(points_per_axis, "points_per_axis")
    if m < 2:
        raise InvalidArgumentError(f"points_per_axis must be >= 2, got {m}")
    return _unit_sphere_hull_cached(c, m)


def hull_points_for(c: int) -> int:
    """The hull's points per axis for a keep-in ellipsoid of rank ``c`` when none are given."""
    return _HULL_POINTS_BY_RANK.get(c, 3)


# --------------------------------------------------------------------------------------------
# Facets of one keep-in barrier, per kind
# --------------------------------------------------------------------------------------------


@barrier_capability("keep-in facets (eq. 10)")
def keep_in_facets(barrier: Barrier, n: int, hull_points: int | None) -> tuple[Array, Array]:
    """Unit rows ``(A_e, b_e)`` of eq. 10 for one keep-in ``barrier`` in a flat space of
    dimension ``n``, from the unit-sphere hull of ``hull_points`` points per axis (None:
    ``hull_points_for`` the rank; no memo)."""


@keep_in_facets.register
def _(barrier: KeepInEllipsoid, n: int, hull_points: int | None) -> tuple[Array, Array]:
    # W = V S V^T; its c nonzero eigenvalues S_c and vectors V_c give B^{-1} = S_c^{1/2} V_c^T.
    W, p = barrier.ellipsoid(n)
    eig, V = np.linalg.eigh(W)
    keep = eig > _RANK_TOL * eig[-1]
    c = int(keep.sum())
    At, bt = _unit_sphere_hull_cached(c, hull_points or hull_points_for(c))
    B_inv = np.sqrt(eig[keep])[:, None] * V[:, keep].T
    return _mapped_rows(At, bt, B_inv, p)


@keep_in_facets.register
def _(barrier: KeepInEllipse, n: int, hull_points: int | None) -> tuple[Array, Array]:
    # The planar decomposition in closed form: V = R(angle), S = diag(1/a^2, 1/b^2).
    At, bt = _unit_sphere_hull_cached(2, hull_points or hull_points_for(2))
    B_inv = np.zeros((2, n))
    B_inv[:, :2] = (rotation(barrier.angle) / barrier.semi_axes).T
    p = np.zeros(n)
    p[:2] = barrier.center
    return _mapped_rows(At, bt, B_inv, p)


@keep_in_facets.register(KeepInBox)
@keep_in_facets.register(KeepInPolygon)
def _(barrier: Barrier, n: int, hull_points: int | None) -> tuple[Array, Array]:
    return barrier.facets(n)  # type: ignore[attr-defined]  # its faces or edges, exactly


def _mapped_rows(At: Array, bt: Array, B_inv: Array, p: Array) -> tuple[Array, Array]:
    """``At B^{-1} (z - p) <= bt`` as unit rows ``(A_e, b_e)``."""
    Ae = At @ B_inv
    be = bt + Ae @ p
    norm = np.sqrt(np.einsum("ij,ij->i", Ae, Ae))
    return Ae / norm[:, None], be / norm


# --------------------------------------------------------------------------------------------
# The exact memo
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Fingerprinted:
    """A barrier and its fingerprint, hashed and compared by the fingerprint alone, so that
    the memo holds the first barrier of each contents and serves every barrier equal to it."""

    key: BarrierKey
    barrier: Barrier

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Fingerprinted) and self.key == other.key


@lru_cache(maxsize=_KEEP_IN_MEMO_SIZE)
def _memo(entry: _Fingerprinted, n: int, hull_points: int | None) -> tuple[Array, Array]:
    Ae, be = keep_in_facets(entry.barrier, n, hull_points)
    return _frozen(Ae), _frozen(be)


def keep_in_rows(barrier: Barrier, n: int, hull_points: int | None) -> tuple[Array, Array]:
    """``keep_in_facets(barrier, n, hull_points)``, memoised for the fingerprinted types.

    A memoised result is read-only and equals the unmemoised computation bit for bit: equal
    fingerprints mean equal contents, and the rows are computed from those contents by the
    same arithmetic. Trusts its arguments (``approximate_safe_set`` checks them).
    """
    key = barrier_key(barrier)
    if key is None:
        return keep_in_facets(barrier, n, hull_points)
    return _memo(_Fingerprinted(key, barrier), n, hull_points)

"""The input set ``V(z_t)`` of a flat model at the current state (paper eq. 16, math.md 3).

The physical input box maps, at a flat state ``z``, to the polytope of flat inputs
``V(z) = {v : H(z) v <= g(z)}`` (``FlatSystem.input_polytope``). The filters freeze it at
``z_t`` over the horizon. ``InputSet.at(model, z)`` gives it in the forms the later stages
use: the rows ``(H, g)``, the parallelepiped ``{v : lo <= M v <= hi}`` when it is one (the
Ackermann car's rectangle is: two pairs of opposite rows; the quadrotor's box in the body frame,
with orthonormal ``M``), and its vertices (for pruning).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._jit import kernel
from fmpc_shield._vectors import row_dot

if TYPE_CHECKING:
    from fmpc_shield.models.flat import FlatSystem

__all__ = ["InputSet", "Parallelepiped"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Parallelepiped:
    """An input polytope of the form ``{v : lo <= M v <= hi}`` with ``M`` invertible.

    Attributes:
        M: ``(m, m)`` invertible; ``w = M v`` are the box coordinates.
        T: ``M^-1`` (``v = T w``).
        lo, hi: ``(m,)`` bounds on ``w``, ``lo <= hi``.
        orthonormal: the rows of ``M`` are orthonormal (to ``1e-12``), and ``T = M^T`` exactly.
        orthogonal: the rows of ``M`` are mutually orthogonal (``|cos| <= 1e-12`` between each
            pair; true of every orthonormal ``M``, and of the car's, whose rows both have the
            speed as their norm): ``T``'s columns are then orthogonal, and a cost ``c |v|^2`` is
            ``c |T D w|^2``, a diagonal form for box coordinates scaled by ``D``
            (``fmpc_shield.qp.condensed``).
    """

    M: Array
    T: Array
    lo: Array
    hi: Array
    orthonormal: bool = False
    orthogonal: bool = False

    @classmethod
    def from_polytope(cls, H: ArrayLike, g: ArrayLike, tol: float = 1e-12) -> Parallelepiped | None:
        """``{H v <= g}`` as a parallelepiped, or None when it is not one.

        It is one when its ``2 m`` rows come in pairs of opposite normals
        (``H_j = -c H_i``, ``c > 0``, to within ``tol`` on the unit normals) whose ``m``
        representatives are linearly independent; then ``H_i v <= g_i`` and ``H_j v <= g_j`` read
        ``-g_j / c <= H_i v <= g_i``. An empty one (``lo > hi``) also gives None.
        """
        H = np.asarray(H, dtype=float)
        g = np.asarray(g, dtype=float)
        if H.ndim != 2 or g.shape != (H.shape[0],):
            return None
        out = _parallelepiped(np.ascontiguousarray(H), np.ascontiguousarray(g), tol)
        return None if out is None else cls(*out[:4], orthonormal=out[5], orthogonal=out[6])

    def vertices(self) -> Array:
        """The ``2^m`` vertices ``T c``, ``c`` the corners of ``[lo, hi]``; shape ``(2^m, m)``."""
        return _corners(self.T, self.lo, self.hi)


@kernel
def _corners(T: Array, lo: Array, hi: Array) -> Array:
    """``T c`` for the ``2^m`` corners ``c`` of ``[lo, hi]`` (bit ``j`` of the index: ``hi_j``)."""
    m = lo.size
    out = np.zeros((2**m, m))
    for k in range(2**m):
        for j in range(m):
            c = hi[j] if (k >> j) & 1 else lo[j]
            for i in range(m):
                out[k, i] += T[i, j] * c
    return out


@kernel
def _inverse(M: Array) -> tuple[Array, float]:
    """``(M^-1, |det M|)`` by Gauss-Jordan elimination with partial pivoting (``m`` small);
    a zero pivot gives ``det = 0`` (and no inverse)."""
    m = M.shape[0]
    a = M.copy()
    inv = np.zeros((m, m))  # the identity, without compiling np.eye
    for i in range(m):
        inv[i, i] = 1.0
    det = 1.0
    for c in range(m):
        piv = c
        for i in range(c + 1, m):
            if abs(a[i, c]) > abs(a[piv, c]):
                piv = i
        if a[piv, c] == 0.0:
            return inv, 0.0
        if piv != c:
            for j in range(m):
                a[c, j], a[piv, j] = a[piv, j], a[c, j]
                inv[c, j], inv[piv, j] = inv[piv, j], inv[c, j]
        pivot = a[c, c]
        det *= abs(pivot)
        for j in range(m):
            a[c, j] /= pivot
            inv[c, j] /= pivot
        for i in range(m):
            if i != c and a[i, c] != 0.0:
                f = a[i, c]
                for j in range(m):
                    a[i, j] -= f * a[c, j]
                    inv[i, j] -= f * inv[c, j]
    return inv, det


@kernel
def _parallelepiped(H: Array, g: Array, tol: float) -> tuple | None:
    """``Parallelepiped.from_polytope``'s test and its ``(M, T, lo, hi, vertices,
    orthonormal, orthogonal)``, or None. Element loops throughout: a row slice's assignment or
    product would compile numba's broadcasting and its error messages (about 2 s of a cold
    start)."""
    p, m = H.shape
    if p != 2 * m or m < 1:
        return None
    norms = np.empty(p)
    for i in range(p):
        norms[i] = math.sqrt(row_dot(H, i, H, i))
        if not norms[i] > 0.0:
            return None
    partner = np.empty(p, dtype=np.int64)
    for i in range(p):
        best, j_best = math.inf, -1
        for j in range(p):
            cos = row_dot(H, i, H, j) / (norms[i] * norms[j])
            if cos < best:
                best, j_best = cos, j
        if j_best == i or best > -1.0 + tol:
            return None
        partner[i] = j_best
    reps = np.empty(m, dtype=np.int64)
    count = 0
    for i in range(p):
        if partner[partner[i]] != i:
            return None
        if i < partner[i]:
            if count == m:
                return None
            reps[count] = i
            count += 1
    if count != m:
        return None
    M = np.empty((m, m))
    lo = np.empty(m)
    hi = np.empty(m)
    scale = 1.0
    for k in range(m):
        i, j = reps[k], partner[reps[k]]
        for t in range(m):
            M[k, t] = H[i, t]
        hi[k] = g[i]
        lo[k] = -g[j] * norms[i] / norms[j]
        if lo[k] > hi[k]:
            return None
        scale *= norms[i]
    T, det = _inverse(M)
    # Linear independence, scale-free: |det M| against the product of its row norms.
    if det <= 1e-12 * scale:
        return None
    orthonormal, orthogonal = True, True
    for i in range(m):
        for j in range(m):
            mm = row_dot(M, i, M, j)
            orthonormal = orthonormal and abs(mm - (1.0 if i == j else 0.0)) <= 1e-12
            if i != j:
                orthogonal = orthogonal and abs(mm) <= 1e-12 * norms[reps[i]] * norms[reps[j]]
    if orthonormal:
        for i in range(m):
            for j in range(m):
                T[i, j] = M[j, i]  # M^-1 = M^T
    orthogonal = orthogonal or orthonormal  # the two tests' tolerances differ at 1e-24
    return M, T, lo, hi, _corners(T, lo, hi), orthonormal, orthogonal


@lru_cache(maxsize=32)
def _combos(p: int, m: int) -> NDArray[np.intp]:
    """Every ``m``-subset of ``p`` rows, ``(C, m)`` (cached: it depends only on the sizes)."""
    out = np.array(list(combinations(range(p), m)), dtype=np.intp).reshape(-1, m)
    out.setflags(write=False)
    return out


def _polytope_vertices(H: Array, g: Array) -> Array:
    """Vertices of ``{v : H v <= g}``: solutions of every ``m``-row subsystem that are feasible;
    ``(0, m)`` when there are none (fewer rows than dimensions, or unbounded)."""
    m = H.shape[1]
    if H.shape[0] < m:
        return np.zeros((0, m))
    combos = _combos(H.shape[0], m)
    Hs, gs = H[combos], g[combos]  # (C, m, m), (C, m)
    det = np.linalg.det(Hs)
    scale = np.prod(np.linalg.norm(Hs, axis=2), axis=1)
    ok = np.abs(det) > 1e-12 * np.maximum(scale, 1e-300)
    if not np.any(ok):
        return np.zeros((0, m))
    pts = np.linalg.solve(Hs[ok], gs[ok][..., None])[..., 0]
    slack = 1e-9 * (1.0 + np.abs(g).max())
    return pts[np.all(pts @ H.T <= g + slack, axis=1)]


@dataclass(frozen=True, eq=False)
class InputSet:
    """``V(z_t) = {v : H v <= g}`` (eq. 16), frozen at ``z_t`` for the horizon.

    Attributes:
        H, g: the rows, ``(p, m)`` and ``(p,)``.
        box: the same set as a ``Parallelepiped``, or None when it is not one.
        vertices: its vertices, ``(k, m)`` (``k = 0`` when it has none: unbounded, or fewer
            rows than dimensions).
    """

    H: Array
    g: Array
    box: Parallelepiped | None
    vertices: Array

    @classmethod
    def at(cls, model: FlatSystem, z: Array) -> InputSet:
        """The input set of ``model`` at flat state ``z`` (trusted: the model's shapes)."""
        H, g = model.input_polytope(z)
        return cls.from_polytope(H, g)

    @classmethod
    def from_polytope(cls, H: ArrayLike, g: ArrayLike) -> InputSet:
        """The input set ``{v : H v <= g}``."""
        H = np.ascontiguousarray(H, dtype=float)
        g = np.ascontiguousarray(g, dtype=float)
        out = _parallelepiped(H, g, 1e-12) if H.ndim == 2 and g.shape == (H.shape[0],) else None
        if out is None:
            return cls(H, g, None, _polytope_vertices(H, g))
        M, T, lo, hi, vertices, orthonormal, orthogonal = out
        return cls(H, g, Parallelepiped(M, T, lo, hi, orthonormal, orthogonal), vertices)

    @property
    def num_rows(self) -> int:
        """Number of rows ``p`` of ``H``."""
        return int(self.H.shape[0])

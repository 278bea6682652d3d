"""The safe set's compiled row kernels: the stretched metric, the assembly of the rows, and both
around the quadratic keep-outs' contacts in one call.

``stretch`` is ``approximation.stretch_matrix`` with trusted arguments and ``assemble`` joins the
keep-out and keep-in rows of ``approximation.approximate_safe_set_unchecked``. When every
keep-out of a scene is quadratic on one position dimension (circles and ellipses, spheres and
ellipsoids: one ``contacts.solve_quadratic`` group), ``quadratic_rows`` runs ``stretch``,
``quadratic_contacts.quadratic_contacts`` and ``assemble`` in that order in one call: the same
kernels on the same arguments, so the same rows bit for bit, without the Python between them
and the seven arrays it would box.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.safe_set.quadratic_contacts import quadratic_contacts

__all__ = ["assemble", "quadratic_rows", "stretch"]

Array = NDArray[np.float64]


@kernel
def stretch(z: Array, beta: float, q: int) -> Array:
    """``stretch_matrix`` with trusted arguments (compiled: it runs every filter step)."""
    n = z.size
    k = min(q, n - q)  # the velocity block of F z (none for a chain of order 1)
    norm2 = 0.0
    for i in range(k):
        norm2 += z[q + i] * z[q + i]
    Q = np.zeros((n, n))  # the identity, without compiling np.eye
    for i in range(n):
        Q[i, i] = 1.0
    if norm2 == 0.0:
        return Q
    c = (1.0 / beta**2 - 1.0) / norm2  # zhat zhat^T = zdot zdot^T / |zdot|^2
    for i in range(k):
        for j in range(k):
            Q[i, j] += c * z[q + i] * z[q + j]
    return Q


@kernel
def assemble(
    A1: Array, b1: Array, s1: NDArray[np.int64], f1: NDArray[np.bool_], A2: Array, b2: Array,
    s2: NDArray[np.int64], z: Array, select: bool, reach: float, position_reach: float, q: int,
    tol: float,
) -> tuple[Array, Array, NDArray[np.int64], NDArray[np.bool_], bool]:  # fmt: skip
    """The keep-out rows ``(A1, b1)`` (sources ``s1``, fallback flags ``f1``), then the keep-in
    rows ``(A2, b2)`` (sources ``s2``); with ``select``, without those whose distance ``b_i -
    a_i^T z`` is not within ``reach`` or, for a row of the position alone, ``position_reach`` (a
    row with other components is kept); and ``Polytope._from_rows``'s test of the result: every
    row's ``| ||a_i||^2 - 1 | <= tol`` and ``b^T b`` finite (a NaN or inf fails it)."""
    r1, r2, n = b1.size, b2.size, z.size
    keep = np.empty(r1 + r2, dtype=np.bool_)
    count = 0
    for i in range(r1 + r2):
        dist, position_only = b1[i] if i < r1 else b2[i - r1], True
        for j in range(n):
            a = A1[i, j] if i < r1 else A2[i - r1, j]
            dist -= a * z[j]
            position_only = position_only and (j < q or a == 0.0)
        keep[i] = not select or (dist <= reach and (dist <= position_reach or not position_only))
        count += keep[i]
    A = np.empty((count, n))
    b = np.empty(count)
    source = np.empty(count, dtype=np.int64)
    fallback = np.empty(count, dtype=np.bool_)
    row, unit, bb = 0, True, 0.0
    for i in range(r1 + r2):
        if not keep[i]:
            continue
        norm2 = 0.0
        for j in range(n):
            a = A1[i, j] if i < r1 else A2[i - r1, j]
            A[row, j] = a
            norm2 += a * a
        unit = unit and abs(norm2 - 1.0) <= tol
        b[row] = b1[i] if i < r1 else b2[i - r1]
        bb += b[row] * b[row]
        source[row] = s1[i] if i < r1 else s2[i - r1]
        fallback[row] = f1[i] if i < r1 else False
        row += 1
    return A, b, source, fallback, unit and math.isfinite(bb)


@kernel
def quadratic_rows(
    z: Array, beta: float, centers: Array, E: Array, scale: Array, max_iter: int,
    s1: NDArray[np.int64], A2: Array, b2: Array, s2: NDArray[np.int64], select: bool,
    reach: float, position_reach: float, q: int, tol: float,
) -> tuple[Array, Array, NDArray[np.int64], NDArray[np.bool_], bool, int, float]:  # fmt: skip
    """``assemble`` of the contacts of the quadratic keep-outs ``(centers, E, scale)``
    (``quadratic_contacts`` about ``z`` in ``stretch(z, beta, q)``; sources ``s1``) and the
    keep-in rows: ``(A, b, source, fallback, unit, inside, q0)``, ``inside`` the first keep-out
    with ``z`` inside it (``-1`` if none; the rows are then empty) and ``q0`` its quadratic
    form."""
    Q = stretch(z, beta, q)
    _, _, A1, b1, f1, inside, q0 = quadratic_contacts(z, Q, centers, E, scale, max_iter)
    if inside >= 0:
        n = z.size
        none = np.empty((0, n)), np.empty(0), np.empty(0, dtype=np.int64)
        return none[0], none[1], none[2], np.empty(0, dtype=np.bool_), False, inside, q0
    A, b, source, fallback, unit = assemble(A1, b1, s1, f1, A2, b2, s2, z, select, reach,
                                            position_reach, q, tol)  # fmt: skip
    return A, b, source, fallback, unit, -1, 0.0

"""The safe-set polytope ``{z : A z <= b}`` with unit rows (paper Section III-C).

Each row is an affine barrier ``h_i(z) = b_i - a_i^T z`` for the MPC of eq. 11. Its normal
has unit norm, so ``h_i`` is the signed distance (m) from ``z`` to the row's hyperplane,
positive on the safe side (math.md section 5: normalising every row is "the decision that
matters most"). ``approximate_safe_set`` (``fmpc_shield.safe_set.approximation``) builds it; the
rows it builds itself skip re-validation through ``Polytope._from_rows`` when a cheap check shows
that validation would pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import nonnegative_float
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = ["Polytope"]

Array = NDArray[np.float64]

#: Tolerance on ``| ||a_i|| - 1 |`` accepted by ``Polytope``.
UNIT_TOL = 1e-9


def _frozen(arr: NDArray) -> NDArray:
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Polytope:
    """The safe-set approximation ``{z : A z <= b}`` (Section III-C).

    Each row is an affine barrier ``h_i(z) = b_i - a_i^T z`` with ``||a_i|| = 1``, so ``h_i`` is
    the signed distance (m) from ``z`` to the row's hyperplane, positive on the safe side.

    Attributes:
        A: ``(r, n)`` unit-norm rows.
        b: ``(r,)`` offsets.
        source: ``(r,)`` index into the ``barriers`` sequence that produced each row.
        fallback: ``(r,)`` True where a keep-out contact point (eq. 9) did not converge and a
            conservative tangent row was used instead (see ``approximate_safe_set``). Defaults
            to all False.

    The arrays are copied and made read-only.
    """

    A: Array
    b: Array
    source: NDArray[np.int64]
    fallback: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        try:
            A = np.array(self.A, dtype=float)
            b = np.array(self.b, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ArgumentTypeError(
                f"Polytope: A and b must be arrays of real numbers ({exc})"
            ) from None
        if A.ndim != 2 or A.shape[1] < 1:
            raise InvalidArgumentError(
                f"Polytope: A must be a 2-D array (r, n) with n >= 1, got {A.shape}"
            )
        r = A.shape[0]
        if b.shape != (r,):
            raise InvalidArgumentError(f"Polytope: b must have shape ({r},), got {b.shape}")
        if not (np.isfinite(A).all() and np.isfinite(b).all()):
            raise InvalidArgumentError("Polytope: A and b must be finite (no NaN or inf)")
        source = np.array(self.source)
        if source.shape != (r,) or (r and source.dtype.kind not in "iu"):
            raise InvalidArgumentError(
                f"Polytope: source must be an integer array of shape ({r},), got "
                f"{source.dtype} {source.shape}"
            )
        source = source.astype(np.int64, copy=False)
        if r and source.min() < 0:
            raise InvalidArgumentError("Polytope: source indices must be >= 0")
        if r:
            dev = np.abs(np.einsum("ij,ij->i", A, A) - 1.0)
            if dev.max() > 2.0 * UNIT_TOL:
                worst = int(np.argmax(dev))
                raise InvalidArgumentError(
                    "Polytope: rows of A must have unit norm, row "
                    f"{worst} has norm {np.linalg.norm(A[worst]):.6g}"
                )
        if self.fallback is None:
            fallback = np.zeros(r, dtype=bool)
        else:
            fallback = np.array(self.fallback)
            if fallback.shape != (r,) or fallback.dtype != np.bool_:
                raise InvalidArgumentError(
                    f"Polytope: fallback must be a bool array of shape ({r},), got "
                    f"{fallback.dtype} {fallback.shape}"
                )
        object.__setattr__(self, "A", _frozen(A))
        object.__setattr__(self, "b", _frozen(b))
        object.__setattr__(self, "source", _frozen(source))
        object.__setattr__(self, "fallback", _frozen(fallback))

    @classmethod
    def _from_rows(
        cls, A: Array, b: Array, source: NDArray[np.int64], fallback: NDArray[np.bool_]
    ) -> Polytope:
        """The ``Polytope`` of rows built by the safe-set modules, without re-validating them.

        The arrays must be fresh (owned by no one else), of shapes ``(r, n)``, ``(r,)``,
        ``(r,)``, ``(r,)`` and dtypes float64, float64, int64 (``>= 0``) and bool: then the only
        checks of ``__post_init__`` that can fail are finiteness and unit norms, and they are
        made here, cheaply (the norm test is the same computation, and it also fails on a
        non-finite row of ``A``). If either fails, the full constructor runs and raises the same
        error as before (or accepts). The result equals ``Polytope(A, b, source, fallback)`` bit
        for bit.
        """
        if A.shape[0]:
            # A NaN or inf in A makes its row's deviation NaN or inf, failing the norm test; a
            # finite b @ b means a finite b (an overflow only sends it to the full check).
            dev = float(np.abs(np.einsum("ij,ij->i", A, A) - 1.0).max())
            if not (dev <= 2.0 * UNIT_TOL and math.isfinite(float(b @ b))):
                return cls(A, b, source, fallback)
        out = object.__new__(cls)
        # As __post_init__, whose np.array copies keep the memory layout ("K"): a fresh, owned,
        # writeable C-ordered array needs no copy; a read-only one (memoised rows) is copied.
        for name, arr in (("A", A), ("b", b), ("source", source), ("fallback", fallback)):
            flags = arr.flags
            if not (flags.c_contiguous and flags.owndata and flags.writeable):
                arr = np.array(arr)
            object.__setattr__(out, name, _frozen(arr))
        return out

    @classmethod
    def _adopt(
        cls, A: Array, b: Array, source: NDArray[np.int64], fallback: NDArray[np.bool_]
    ) -> Polytope:
        """The ``Polytope`` of arrays that passed ``_from_rows``'s test (their maker made it:
        ``row_kernels.assemble``) and that nothing else holds (a kernel's fresh outputs,
        whose memory numba owns, so ``owndata`` is False): frozen as they are, no copy."""
        out = object.__new__(cls)
        for name, arr in (("A", A), ("b", b), ("source", source), ("fallback", fallback)):
            object.__setattr__(out, name, _frozen(arr))
        return out

    def tightened(self, clearance: float) -> Polytope:
        """The polytope moved inward by ``clearance`` (m): ``{z : A z <= b - clearance}``, each
        row's barrier ``h_i`` lowered by it (unit rows: every point of the result lies at least
        ``clearance`` inside each row of this one). Trusts ``clearance`` (finite, ``>= 0``)."""
        out = object.__new__(Polytope)  # the rows are this one's, read-only: shared, unchecked
        for name in ("A", "source", "fallback"):
            object.__setattr__(out, name, getattr(self, name))
        object.__setattr__(out, "b", _frozen(self.b - clearance))
        return out

    @property
    def num_rows(self) -> int:
        """Number of rows ``r``."""
        return int(self.A.shape[0])

    @property
    def dim(self) -> int:
        """Dimension ``n`` of the flat state."""
        return int(self.A.shape[1])

    def h(self, z: ArrayLike) -> Array:
        """Affine barriers ``b - A z``, vectorised: ``(..., n) -> (..., r)``."""
        z = np.asarray(z, dtype=float)
        if z.ndim == 0 or z.shape[-1] != self.dim:
            raise InvalidArgumentError(
                f"Polytope.h: z must have last dimension {self.dim}, got shape {z.shape}"
            )
        return self.b - z @ self.A.T

    def contains(self, z: ArrayLike, tol: float = 0.0) -> bool | NDArray[np.bool_]:
        """``all(h(z) >= -tol)``: a bool for one state ``(n,)``, an array for ``(..., n)``."""
        tol = nonnegative_float(tol, "tol")
        inside = np.all(self.h(z) >= -tol, axis=-1)
        return bool(inside) if inside.ndim == 0 else inside

"""The safe-set polytope ``{z : A z <= b}`` with unit rows (paper Section III-C).

Truth: hand-computed distances, the validating constructor's rules, and its errors on the
trusted path.
"""

from __future__ import annotations

import numpy as np
import pytest

from fmpc_shield.safe_set.polytope import Polytope


def test_polytope_h_contains_vectorised_and_read_only():
    A = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0]])
    poly = Polytope(A, np.array([2.0, 3.0]), np.array([0, 4]))
    assert poly.num_rows == 2 and poly.dim == 4
    z = np.array([[0.0, 0.0, 1.0, 1.0], [3.0, 0.0, 0.0, 0.0], [0.0, -3.0, 5.0, 5.0]])
    np.testing.assert_allclose(poly.h(z), [[2.0, 3.0], [-1.0, 3.0], [2.0, 0.0]])
    assert poly.h(z[None]).shape == (1, 3, 2)
    np.testing.assert_array_equal(poly.contains(z), [True, False, True])
    assert poly.contains(z[0]) is True
    assert poly.contains(z[1], tol=1.0) is True
    assert not poly.fallback.any()
    with pytest.raises(ValueError):
        poly.A[0, 0] = 5.0
    with pytest.raises(ValueError):
        poly.b[0] = 5.0


def test_polytope_validation():
    A = np.eye(2)
    with pytest.raises(ValueError, match="unit norm"):
        Polytope(2.0 * A, np.ones(2), np.zeros(2, int))
    with pytest.raises(ValueError, match="b must have shape"):
        Polytope(A, np.ones(3), np.zeros(2, int))
    with pytest.raises(ValueError, match="source"):
        Polytope(A, np.ones(2), np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        Polytope(A, np.array([1.0, np.nan]), np.zeros(2, int))
    with pytest.raises(ValueError, match="fallback"):
        Polytope(A, np.ones(2), np.zeros(2, int), np.zeros(3, bool))
    with pytest.raises(ValueError, match="last dimension"):
        Polytope(A, np.ones(2), np.zeros(2, int)).h(np.zeros(3))
    with pytest.raises(ValueError, match="tol"):
        Polytope(A, np.ones(2), np.zeros(2, int)).contains(np.zeros(2), tol=-1.0)
    empty = Polytope(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int))
    assert empty.num_rows == 0 and empty.contains(np.ones(4)) is True


def test_unvalidated_polytope_path_still_rejects_bad_rows():
    """``Polytope._from_rows`` falls back to the validating constructor, with its errors,
    whenever a row is not finite or not unit."""
    A = np.array([[1.0, 0.0], [0.0, 1.0]])

    def rows(A, b):
        return np.array(A), np.array(b), np.zeros(len(b), np.int64), np.zeros(len(b), bool)

    with pytest.raises(ValueError, match="unit norm"):
        Polytope._from_rows(*rows(2.0 * A, [1.0, 1.0]))
    with pytest.raises(ValueError, match="finite"):
        Polytope._from_rows(*rows(A, [1.0, np.nan]))
    with pytest.raises(ValueError, match="finite"):
        Polytope._from_rows(*rows([[1.0, 0.0], [np.inf, 0.0]], [1.0, 1.0]))
    with pytest.raises(ValueError, match="finite"):
        Polytope._from_rows(*rows(A, [1.0, -np.inf]))
    empty = Polytope._from_rows(
        np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool)
    )
    assert empty.num_rows == 0 and empty.dim == 3

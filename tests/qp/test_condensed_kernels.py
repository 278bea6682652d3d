"""The condensed form's small kernels against numpy's own expressions of them, bit for bit:
the box scaled to unit half-widths (a side of no width included) and the scale with a working
set's bounds (Python's ``max`` of numpy's ``abs().max()``, a NaN bound included)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.qp.condensed_kernels import unit_box, widened_scale


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 4), flat=st.booleans())
def test_unit_box_is_numpys_where_and_division(seed, m, flat):
    rng = np.random.default_rng(seed)
    T = rng.normal(size=(m, m)) * rng.uniform(0.1, 10.0)
    lo = rng.normal(size=m) * 5.0
    hi = lo + rng.uniform(0.0, 8.0, m)
    if flat:  # a side of no width: its half-width is taken as 1
        j = rng.integers(m)
        hi[j] = lo[j]
    half = np.where(hi > lo, 0.5 * (hi - lo), 1.0)
    TD, lo_d, hi_d = unit_box(T, lo, hi)
    for got, want in ((TD, T * half), (lo_d, lo / half), (hi_d, hi / half)):
        assert got.tobytes() == want.tobytes()


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), r=st.integers(0, 6), k=st.integers(1, 5),
       nan=st.booleans(), scale=st.floats(0.5, 50.0))  # fmt: skip
def test_widened_scale_is_pythons_max_of_numpys(seed, r, k, nan, scale):
    """The bounds ``[start, stop)`` of a buffer, the others (the QP's own, larger) not read."""
    rng = np.random.default_rng(seed)
    nv = 7
    bound = rng.normal(size=k) * 30.0
    if nan:
        bound[rng.integers(k)] = np.nan
    start = nv + r
    upper = np.concatenate([rng.normal(size=start) * 1e3, bound, [1e6, np.nan]])
    s = widened_scale(upper, start, start + k, scale)
    assert s == max(scale, 1.0 + float(np.abs(bound).max()))

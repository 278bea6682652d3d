"""Exact barrier fingerprints: equal keys exactly when the contents are equal bit for bit.

Truth: the barriers' own contents (rebuilt objects, copies through pickle, values one ulp
apart, ``-0.0``), mutation in place, and the types that read state the key cannot see.
"""

from __future__ import annotations

import pickle

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
    KeepOut,
)
from fmpc_shield.barriers.fingerprint import barrier_key

ARENA = KeepInEllipse((40.0, 0.0), (60.0, 45.0))
coord = st.floats(-50, 50)
size = st.floats(0.1, 20)


@settings(max_examples=60, deadline=None)
@given(coord, coord, size, coord, coord, size)
def test_equal_keys_exactly_for_equal_contents(x1, y1, r1, x2, y2, r2):
    a, b = Circle((x1, y1), r1), Circle((x2, y2), r2)
    same = a.center.tobytes() == b.center.tobytes() and a.radius.hex() == b.radius.hex()
    assert (barrier_key(a) == barrier_key(b)) == same
    assert barrier_key(a) == barrier_key(Circle((x1, y1), r1))  # a new object, same contents
    assert barrier_key(a) == barrier_key(pickle.loads(pickle.dumps(a)))  # no id() involved


def test_any_change_of_contents_or_type_changes_the_key():
    c = Circle((1.0, 2.0), 3.0)
    assert barrier_key(c) != barrier_key(Circle((1.0, 2.0), np.nextafter(3.0, 4.0)))
    assert barrier_key(Ellipse((0.0, 0.0), (2.0, 1.0), 0.0)) != barrier_key(
        Ellipse((0.0, 0.0), (2.0, 1.0), -0.0)
    )
    assert barrier_key(Ellipse((0.0, 0.0), (1.0, 1.0))) != barrier_key(Circle((0.0, 0.0), 1.0))
    before = barrier_key(c)
    c.center[0] = 1.5  # in place: the bytes change, so does the key
    assert barrier_key(c) != before
    assert barrier_key(c) == barrier_key(Circle((1.5, 2.0), 3.0))
    for bar in (Capsule((0, 0), (1, 1), 0.5), ARENA, KeepInEllipsoid(np.eye(3), np.zeros(3))):
        assert barrier_key(bar) is not None and barrier_key(bar)[0] is type(bar)


def test_no_key_where_contents_cannot_tell():
    class MyCircle(Circle):  # a subclass may read other state
        pass

    assert barrier_key(MyCircle((1.0, 2.0), 3.0)) is None
    assert barrier_key(KeepOut(lambda z: 1.0, lambda z: z, lambda z: z)) is None  # callables
    assert barrier_key("circle") is None

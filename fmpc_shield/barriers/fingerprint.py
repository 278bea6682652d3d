"""Exact fingerprints of barriers, the keys of the memos that reuse work across steps.

A memo may hand back an earlier result only when recomputing it would give the same bits.
Results here are pure functions of a barrier's type and contents, so the key is exactly
those: the barrier's exact type, then per attribute its name and value, arrays as
``(dtype, shape, bytes)`` and floats by ``float.hex``. Equal keys mean equal contents bit for
bit:

* no ``id()`` is used: an id can be reused by a new object with other contents;
* an array mutated in place gives a new key (its bytes changed), so a memo never serves the
  old barrier's result for it;
* ``-0.0`` and ``0.0`` differ (``float.hex``), as they may in a result.

Only the shipped barrier types are fingerprinted, and only their exact types: everything the
safe set and the certificate read from them is an attribute value, while a subclass may read
other state. Any other barrier, or an attribute of another kind (an object array, a
callable), has no fingerprint (``None``), and nothing is memoised for it.
"""

from __future__ import annotations

import numpy as np

from fmpc_shield.barriers.base import Capsule, KeepInEllipsoid
from fmpc_shield.barriers.boxes import Box
from fmpc_shield.barriers.planar import Circle, Ellipse, KeepInEllipse
from fmpc_shield.barriers.polygons import ConvexPolygon, KeepInPolygon
from fmpc_shield.barriers.spatial import Ellipsoid, KeepInBox, Sphere

__all__ = ["BarrierKey", "barrier_key", "fingerprinted"]

#: Barrier types that ``barrier_key`` fingerprints (exact types, not subclasses).
_FINGERPRINTED = frozenset(
    {Circle, Ellipse, Capsule, KeepInEllipse, KeepInEllipsoid, Sphere, Ellipsoid, KeepInBox}
    | {ConvexPolygon, KeepInPolygon, Box}
)

#: A barrier's fingerprint (``barrier_key``).
BarrierKey = tuple[object, ...]


def fingerprinted(barrier: object) -> bool:
    """``barrier`` is of a type ``barrier_key`` fingerprints (a shipped type, exactly)."""
    return type(barrier) in _FINGERPRINTED


def barrier_key(barrier: object) -> BarrierKey | None:
    """Fingerprint of one barrier's contents, or None when it cannot be fingerprinted safely.

    The exact type, then per attribute (``vars``, in order) its name and value: arrays as
    ``(name, dtype.str, shape, bytes)`` (so an in-place mutation changes the key), floats as
    ``(name, float.hex)`` (which tells ``-0.0`` from ``0.0``), ints and bools as
    ``(name, type, value)``. None for a type outside the shipped ones, or an attribute of any
    other kind (e.g. an object array). Equal keys mean equal contents bit for bit.
    """
    cls = type(barrier)
    if cls not in _FINGERPRINTED:
        return None
    key: list[object] = [cls]
    for name, value in vars(barrier).items():
        kind = type(value)
        if kind is np.ndarray:
            if value.dtype.kind not in "fiub":
                return None
            key.append((name, value.dtype.str, value.shape, value.tobytes()))
        elif kind is float:
            key.append((name, value.hex()))
        elif kind is int or kind is bool:
            key.append((name, kind, value))
        else:
            return None
    return tuple(key)

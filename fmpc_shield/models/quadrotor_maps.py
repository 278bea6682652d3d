"""The quadrotor's flat maps on batches, compiled (``docs/design/quadrotor.md`` section 2).

The flat state is ``z = (p, v, a)`` with ``a = c b3 - g e3``, ``b3 = R e3`` the thrust axis of
the attitude ``R = Rx(alpha) Ry(beta)``. ``to_flat_batch`` is ``phi^-1`` (``x`` to ``z``),
``from_flat_batch`` is ``phi`` (the angles and ``c`` from ``a + g e3``), ``psi_batch`` maps the
input ``(tau, wx, wy)`` to the jerk ``c wy b1 - c wx b2 + tau b3`` and ``psi_inv_batch`` maps a
jerk back. They are built on the body frame of the angles (``angle_frame``) or of the
acceleration (``thrust_frame``), each a tuple of floats with ``b2x = 0`` (the heading
convention ``b2 . e1 = 0``). Every map reads and writes rows ``(B, 9)`` or ``(B, 3)``;
``fmpc_shield.models.quadrotor.Quadrotor`` validates its arguments and calls them, and the
inner loop (``fmpc_shield.models.quadrotor_inner_loop``) runs on them.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel

__all__ = [
    "angle_frame",
    "from_flat_batch",
    "in_envelope",
    "psi_batch",
    "psi_inv_batch",
    "thrust_frame",
    "to_flat_batch",
]

Array = NDArray[np.float64]


@kernel
def thrust_frame(a0: float, a1: float, a2: float, g: float) -> tuple[float, ...]:
    """``phi`` at the flat acceleration ``a``: ``(c, b1x, b1y, b1z, b2y, b2z, b3x, b3y, b3z)``
    (``b2x = 0``), ``b3 = (a + g e3) / c``, ``b2 = (b3 x e1) / |b3 x e1|``, ``b1 = b2 x b3``; NaN
    where it is singular (``a + g e3`` zero or along ``e1``)."""
    w2 = a2 + g
    lateral = math.sqrt(a1 * a1 + w2 * w2)
    if not lateral > 0.0:
        nan = math.nan
        return nan, nan, nan, nan, nan, nan, nan, nan, nan
    c = math.sqrt(a0 * a0 + lateral * lateral)
    b30, b31, b32 = a0 / c, a1 / c, w2 / c
    n = lateral / c
    return c, n, -b30 * b31 / n, -b30 * b32 / n, b32 / n, -b31 / n, b30, b31, b32


@kernel
def in_envelope(x: Array, c_lo: float, c_hi: float, cos_tilt_min: float) -> bool:
    """The flight envelope's test of a state ``x`` (``Quadrotor.in_flight_envelope``, which
    passes its bounds with their tolerance): ``c_lo <= c <= c_hi``, ``cos(alpha) cos(beta) >=
    cos_tilt_min`` and ``cos(beta) > 0``."""
    cos_beta = math.cos(x[7])
    return (c_lo <= x[8] <= c_hi) and math.cos(x[6]) * cos_beta >= cos_tilt_min and cos_beta > 0.0


@kernel
def angle_frame(alpha: float, beta: float) -> tuple[float, ...]:
    """``R = Rx(alpha) Ry(beta)``: ``(b1x, b1y, b1z, b2y, b2z, b3x, b3y, b3z)`` (``b2x = 0``)."""
    sa, ca, sb, cb = math.sin(alpha), math.cos(alpha), math.sin(beta), math.cos(beta)
    return cb, sa * sb, -ca * sb, ca, sa, sb, -sa * cb, ca * cb


@kernel
def to_flat_batch(x: Array, g: float) -> Array:
    out = np.empty_like(x)
    for b in range(x.shape[0]):
        _, _, _, _, _, b30, b31, b32 = angle_frame(x[b, 6], x[b, 7])
        for i in range(6):  # element loops: a slice assignment compiles numba's broadcasting
            out[b, i] = x[b, i]
        out[b, 6], out[b, 7], out[b, 8] = x[b, 8] * b30, x[b, 8] * b31, x[b, 8] * b32 - g
    return out


@kernel
def from_flat_batch(z: Array, g: float) -> Array:
    out = np.empty_like(z)
    for b in range(z.shape[0]):
        w0, w1, w2 = z[b, 6], z[b, 7], z[b, 8] + g
        for i in range(6):
            out[b, i] = z[b, i]
        out[b, 6] = math.atan2(-w1, w2)
        out[b, 7] = math.atan2(w0, math.sqrt(w1 * w1 + w2 * w2))
        out[b, 8] = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    return out


@kernel
def psi_batch(x: Array, u: Array) -> Array:
    """``j = c wy b1 - c wx b2 + tau b3`` for each row."""
    out = np.empty((x.shape[0], 3))
    for b in range(x.shape[0]):
        b10, b11, b12, b21, b22, b30, b31, b32 = angle_frame(x[b, 6], x[b, 7])
        tau, cwx, cwy = u[b, 0], x[b, 8] * u[b, 1], x[b, 8] * u[b, 2]
        out[b, 0] = cwy * b10 + tau * b30
        out[b, 1] = cwy * b11 - cwx * b21 + tau * b31
        out[b, 2] = cwy * b12 - cwx * b22 + tau * b32
    return out


@kernel
def psi_inv_batch(z: Array, j: Array, g: float) -> tuple[Array, bool]:
    """``(tau, wx, wy) = (b3 . j, -b2 . j / c, b1 . j / c)`` for each row, and whether some row
    is singular (``b3 x e1 = 0``)."""
    out = np.empty((z.shape[0], 3))
    singular = False
    for b in range(z.shape[0]):
        c, b10, b11, b12, b21, b22, b30, b31, b32 = thrust_frame(z[b, 6], z[b, 7], z[b, 8], g)
        singular = singular or math.isnan(c)
        out[b, 0] = b30 * j[b, 0] + b31 * j[b, 1] + b32 * j[b, 2]
        out[b, 1] = -(b21 * j[b, 1] + b22 * j[b, 2]) / c
        out[b, 2] = (b10 * j[b, 0] + b11 * j[b, 1] + b12 * j[b, 2]) / c
    return out, singular

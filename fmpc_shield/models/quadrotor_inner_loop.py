"""The quadrotor plant's inner loop, compiled (``docs/design/quadrotor.md`` section 4).

``Quadrotor.step(x, u, dt)`` holds the jerk ``j = psi(x, u)`` over the control period and
applies at every instant the physical input ``clip(psi^-1(z(t), j))``: ``j`` projected onto the
input set ``V(z(t))`` (``_projected_jerk``, clipped in the body frame), integrated in flat
coordinates by RK4 sub-steps (``_rk4``). A step whose jerk provably never clips is the chain's
exact step ``F_d z + G_d j``; a sub-step across which a bound starts or stops clipping is redone
in ``_REFINE`` shorter ones (the kink costs RK4 its order). ``fly`` runs it on a batch.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.models.quadrotor_maps import (
    from_flat_batch,
    psi_batch,
    thrust_frame,
    to_flat_batch,
)

__all__ = ["fly"]

Array = NDArray[np.float64]

#: Shorter RK4 steps for a sub-step across which the clipping bounds change.
_REFINE = 16


@kernel
def _projected_jerk(
    a0: float, a1: float, a2: float, j0: float, j1: float, j2: float,
    g: float, w_max: float, tau_max: float,
) -> tuple[float, float, float, int]:  # fmt: skip
    """The jerk the inner loop applies at acceleration ``a`` for the reference ``j``: ``j``
    projected onto ``V(z)`` (clipped in the body frame), and which bounds clipped it (bits;
    0 when none)."""
    c, b10, b11, b12, b21, b22, b30, b31, b32 = thrust_frame(a0, a1, a2, g)
    q1 = b10 * j0 + b11 * j1 + b12 * j2
    q2 = b21 * j1 + b22 * j2
    q3 = b30 * j0 + b31 * j1 + b32 * j2
    lim = c * w_max
    active = ((q1 > lim) + 2 * (q1 < -lim) + 4 * (q2 > lim) + 8 * (q2 < -lim)
              + 16 * (q3 > tau_max) + 32 * (q3 < -tau_max))  # fmt: skip
    q1 = min(max(q1, -lim), lim)
    q2 = min(max(q2, -lim), lim)
    q3 = min(max(q3, -tau_max), tau_max)
    return (
        q1 * b10 + q3 * b30,
        q1 * b11 + q2 * b21 + q3 * b31,
        q1 * b12 + q2 * b22 + q3 * b32,
        active,
    )


@kernel
def _rk4(
    z: Array, j: Array, h: float, g: float, w_max: float, tau_max: float, k: Array, stage: Array
) -> tuple[bool, bool]:
    """One RK4 step of the inner loop in flat coordinates, ``z`` updated in place: whether a
    bound clipped at some stage, and whether the clipping bounds differed between stages."""
    first, clipped, switched = 0, False, False
    for s in range(4):
        frac = 0.0 if s == 0 else (h if s == 3 else 0.5 * h)
        for i in range(9):
            stage[i] = z[i] + frac * k[s - 1, i] if s > 0 else z[i]
        for i in range(6):
            k[s, i] = stage[3 + i]
        J0, J1, J2, active = _projected_jerk(
            stage[6], stage[7], stage[8], j[0], j[1], j[2], g, w_max, tau_max
        )
        k[s, 6], k[s, 7], k[s, 8] = J0, J1, J2
        first = active if s == 0 else first
        clipped = clipped or active != 0
        switched = switched or active != first
    for i in range(9):
        z[i] += (h / 6.0) * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
    return clipped, switched


@kernel
def fly(x: Array, u: Array, dt: float, n_sub: int, g: float, w_max: float, tau_max: float) -> Array:
    """``step`` for a batch: ``x (B, 9)``, ``u (B, 3)`` -> ``x+ (B, 9)`` (module docstring).

    A sub-step across which a bound starts or stops clipping (the inner loop's jerk has a kink
    there, which costs RK4 its order) is redone in ``_REFINE`` shorter ones."""
    h = dt / n_sub
    zs, js = to_flat_batch(x, g), psi_batch(x, u)
    k, stage, saved = np.empty((4, 9)), np.empty(9), np.empty(9)
    for b in range(x.shape[0]):
        z0, j = zs[b], js[b]
        z = z0.copy()
        # V(z(t)) holds the ball |j| <= min(c(t) w_max, tau_max), and on the chain c(t) is the
        # distance of the segment w0 + t j from 0: a jerk inside the least such ball never clips.
        jj = j[0] * j[0] + j[1] * j[1] + j[2] * j[2]
        w0, w1, w2 = z0[6], z0[7], z0[8] + g
        t = min(max(-(w0 * j[0] + w1 * j[1] + w2 * j[2]) / jj, 0.0), dt) if jj > 0.0 else 0.0
        c_low = math.sqrt((w0 + t * j[0]) ** 2 + (w1 + t * j[1]) ** 2 + (w2 + t * j[2]) ** 2)
        maybe = not math.sqrt(jj) <= min(c_low * w_max, tau_max)
        clipped = False
        for _ in range(n_sub if maybe else 0):
            for i in range(z.size):  # element loops: no slice assignment to compile
                saved[i] = z[i]
            cut, switched = _rk4(z, j, h, g, w_max, tau_max, k, stage)
            if switched:
                for i in range(z.size):
                    z[i] = saved[i]
                for _ in range(_REFINE):
                    cut = _rk4(z, j, h / _REFINE, g, w_max, tau_max, k, stage)[0] or cut
            clipped = clipped or cut
        if not clipped:  # the chain's exact step (eq. 6), which RK4 reproduced up to rounding
            for i in range(3):
                p, v, a = z0[i], z0[3 + i], z0[6 + i]
                z[i] = p + dt * (v + dt * (0.5 * a + dt * j[i] / 6.0))
                z[3 + i] = v + dt * (a + 0.5 * dt * j[i])
                z[6 + i] = a + dt * j[i]
        for i in range(9):
            zs[b, i] = z[i]
    return from_flat_batch(zs, g)

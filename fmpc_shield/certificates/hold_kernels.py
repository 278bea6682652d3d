"""The compiled kernels of the car's hold-then-circle family (``hold_arcs`` has the options and
the committed trajectories they certify).

``rollout`` integrates held inputs with the plant's exact step, ``step_clearances`` checks each
held step as the arc it is during its own time interval, ``option_clearances`` every option
from given states and times. ``committed_search`` is ``fmpc_shield.certificates.committed.search``
for ``BackupArcs`` in one call: the same kernels in the same order, so the same bits, without the
Python between them (``BackupArcs.search``); ``switch_schedule`` is ``committed.switch_steps``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._jit import kernel
from fmpc_shield.certificates.arcs import arc_point
from fmpc_shield.certificates.polygon_arcs import arc_scene_clearance
from fmpc_shield.certificates.ring_kernels import pose_ring

__all__ = ["committed_search", "option_clearances", "rollout", "step_clearances", "switch_schedule"]

Array = NDArray[np.float64]

#: ``np.sinc``'s stand-in for a zero argument, as ``Ackermann._step_one``.
_EPS = float(np.finfo(float).eps)


@kernel
def rollout(x0: Array, U: Array, dt: float, a_s: float, b_s: float) -> Array:
    """``Ackermann.step`` held ``dt`` for each row of ``U``, from ``x0``: ``(k + 1, 4)``."""
    k = U.shape[0]
    X = np.empty((k + 1, 4))
    for i in range(4):  # element loops: a row assignment compiles numba's broadcasting
        X[0, i] = x0[i]
    decay = math.exp(a_s * dt)
    expm = math.expm1(a_s * dt) / a_s
    for i in range(k):
        px, py, theta, s0 = X[i, 0], X[i, 1], X[i, 2], X[i, 3]
        s_c, kappa = U[i, 0], U[i, 1]
        s_ss = (-b_s / a_s) * s_c
        L = s_ss * dt + (s0 - s_ss) * expm
        turn = kappa * L
        mid = theta + 0.5 * turn
        y = math.pi * (turn / (2.0 * np.pi))
        y = y if y != 0.0 else _EPS
        chord = L * (math.sin(y) / y)
        X[i + 1, 0] = px + chord * math.cos(mid)
        X[i + 1, 1] = py + chord * math.sin(mid)
        X[i + 1, 2] = theta + turn
        X[i + 1, 3] = s_ss + (s0 - s_ss) * decay
    return X


@kernel
def step_clearances(
    X: Array, U: Array, dt: float, t0: float, a_s: float, b_s: float, margin: float,
    circles: Array, capsules: Array, ellipses: Array, consts: Array, timed: Array,
    verts: Array, polys: Array, running: bool,
) -> Array:  # fmt: skip
    """Each held step's arc clearance, ``-inf`` after the first negative one; with ``running``
    the least of the steps' up to each instead (the same signs and the same least: a barrier
    that cannot lower the least so far is not solved)."""
    k = U.shape[0]
    out = np.full(k, -math.inf)
    expm = math.expm1(a_s * dt) / a_s
    least = math.inf
    for i in range(k):
        s_ss = (-b_s / a_s) * U[i, 0]
        L = s_ss * dt + (X[i, 3] - s_ss) * expm
        c = arc_scene_clearance(
            X[i, 0], X[i, 1], X[i, 2], U[i, 1], L, t0 + i * dt, t0 + (i + 1) * dt, margin,
            circles, capsules, ellipses, consts, timed, verts, polys, least,
        )  # fmt: skip
        out[i] = c
        if c < 0.0:
            break
        if running:
            least = c
    return out


@kernel
def option_clearances(
    X: Array, T: Array, dt: float, hold_steps: NDArray[np.int64], a_s: float, b_s: float,
    speed: Array, curv: Array, margin: float, circles: Array, capsules: Array,
    ellipses: Array, consts: Array, timed: Array, verts: Array, polys: Array, first: bool,
) -> tuple[Array, int]:  # fmt: skip
    """Each option's clearance at the states ``X`` and times ``T`` (module docstring); with
    ``first``, the rows after the first state with a certified option are not computed (the
    second output: the rows computed)."""
    M = X.shape[0]
    k_lo, k_hi = curv[0], curv[1]
    k_zero = min(max(0.0, k_lo), k_hi)
    holds = ((k_lo, k_hi), (k_zero, k_hi), (k_zero, k_lo), (k_hi, k_lo))
    out = np.full((M, 2 + 4 * hold_steps.shape[0]), -math.inf)
    for i in range(M):
        px, py, th, s = X[i, 0], X[i, 1], X[i, 2], X[i, 3]
        s_c = min(max(-(a_s / b_s) * s, speed[0]), speed[1])
        s_ss = (-b_s / a_s) * s_c
        # one call site of each kernel it inlines (pose_ring, arc_scene_clearance: one copy
        # to compile), the scene's arrays written out (a call with *args is not inlined)
        hv, hx, hy, hth = 0.0, 0.0, 0.0, 0.0  # the last hold's clearance and end
        for o in range(out.shape[1]):
            qx, qy, qth, v = px, py, th, math.inf  # options 0 and 1: a ring from the state
            kt = k_hi if o == 0 else k_lo
            if o >= 2:  # a hold, then its ring from where it ends
                h, c = (o - 2) // 4, (o - 2) % 4
                kh, kt = holds[c]
                if c != 2:  # c = 2 holds k_zero for as long as c = 1 did: the same arc
                    tau = hold_steps[h] * dt
                    L = s_ss * tau + (s - s_ss) * (math.expm1(a_s * tau) / a_s)
                    t0 = T[i]
                    hv = arc_scene_clearance(
                        px, py, th, kh, L, t0, t0 + tau, margin, circles, capsules, ellipses,
                        consts, timed, verts, polys, math.inf,
                    )  # fmt: skip
                    if hv >= 0.0:
                        hx, hy = arc_point(px, py, th, kh, L)
                        hth = th + kh * L
                v = hv
                if not v >= 0.0:
                    out[i, o] = v
                    continue
                qx, qy, qth = hx, hy, hth
            out[i, o] = pose_ring(qx, qy, qth, kt, margin, circles, capsules, ellipses, consts,
                                  timed, verts, polys, v)  # fmt: skip
        if first:  # stop at a certified option: out[i].max() >= 0 (a NaN max is not)
            certified = False
            for o in range(out.shape[1]):
                v = out[i, o]
                if v != v:
                    certified = False
                    break
                certified = certified or v >= 0.0
            if certified:
                return out, i + 1
    return out, M


@kernel
def switch_schedule(K: int, max_tries: int) -> NDArray[np.int64]:
    """``committed.switch_steps(K, max_tries)`` (``K >= 1``): ``K, K - 1, ...`` (``ceil(max_tries
    / 2)`` of them), then ``K // 2, K // 4, ...`` below them, then 1, up to ``max_tries``."""
    out = np.empty(max_tries + 1, dtype=np.int64)
    n = 0
    for j in range(K, max(0, K - (max_tries + 1) // 2), -1):
        out[n] = j
        n += 1
    nearest = out[n - 1]
    last_far = 0  # 0: no far step yet
    j = K // 2
    while j >= 1 and n < max_tries:
        if j < nearest:
            out[n] = j
            n += 1
            last_far = j
        j //= 2
    if n < max_tries and nearest > 1 and last_far != 1:
        out[n] = 1
        n += 1
    return out[:n]


@kernel
def _is_certified(row: Array) -> bool:
    """``row.max() >= 0.0`` as numpy reads it (a NaN anywhere: not certified)."""
    certified = False
    for v in row:
        if v != v:
            return False
        certified = certified or v >= 0.0
    return certified


@kernel
def committed_search(
    x: Array, U: Array, dt: float, max_tries: int, hold_steps: NDArray[np.int64], a_s: float,
    b_s: float, speed: Array, curv: Array, margin: float, circles: Array, capsules: Array,
    ellipses: Array, consts: Array, timed: Array, verts: Array, polys: Array,
) -> tuple[int, int, int, int, float, Array, Array]:  # fmt: skip
    """``committed.search`` for ``BackupArcs`` (``hold_arcs`` has the options): ``(K, j, option,
    tail, clearance, states, inputs)``, ``j = -1`` when nothing was certified (``K`` the clear
    prefix either way)."""
    X = rollout(x, U, dt, a_s, b_s)
    steps = step_clearances(X, U, dt, 0.0, a_s, b_s, margin, circles, capsules, ellipses,
                            consts, timed, verts, polys, True)  # fmt: skip
    N = U.shape[0]
    K = N  # the first step that is not clear, or whose end state is not finite
    for i in range(N):
        finite = True
        for a in range(4):
            finite = finite and math.isfinite(X[i + 1, a])
        if not (steps[i] >= 0.0 and finite):
            K = i
            break
    none = (np.empty((0, 4)), np.empty((0, 2)))
    if K == 0:
        return 0, -1, 0, 0, 0.0, none[0], none[1]
    js = switch_schedule(K, max_tries)
    XJ = np.empty((js.size, 4))
    TJ = np.empty(js.size)
    for r in range(js.size):
        for a in range(4):
            XJ[r, a] = X[js[r], a]
        TJ[r] = js[r] * dt
    S, rows = option_clearances(XJ, TJ, dt, hold_steps, a_s, b_s, speed, curv, margin,
                                circles, capsules, ellipses, consts, timed, verts, polys,
                                True)  # fmt: skip
    r = rows - 1  # option_clearances stops at the first certified row, if any
    if not _is_certified(S[r]):
        return K, -1, 0, 0, 0.0, none[0], none[1]
    option = 0  # np.argmax: the first of the largest
    for o in range(S.shape[1]):
        if S[r, o] > S[r, option]:
            option = o
    j = js[r]
    # BackupArcs.describe and expand: a ring holds nothing; a hold flies its ring after it
    k_lo, k_hi = curv[0], curv[1]
    n_hold, hold, ring = 0, 0.0, k_hi if option == 0 else k_lo
    if option >= 2:
        h, c = (option - 2) // 4, (option - 2) % 4
        n_hold = hold_steps[h]
        hold = k_lo if c == 0 else (k_hi if c == 3 else 0.0)
        ring = k_hi if c <= 1 else k_lo
    s_c = min(max(-(a_s / b_s) * X[j, 3], speed[0]), speed[1])
    held = np.empty((j + n_hold, 2))
    for i in range(j):
        held[i, 0], held[i, 1] = U[i, 0], U[i, 1]
    for i in range(j, j + n_hold):
        held[i, 0], held[i, 1] = s_c, hold
    states = np.empty((j + n_hold + 1, 4))
    for i in range(j + 1):
        for a in range(4):
            states[i, a] = X[i, a]
    if n_hold:
        flown = rollout(X[j].copy(), held[j:].copy(), dt, a_s, b_s)
        for i in range(1, n_hold + 1):
            for a in range(4):
                states[j + i, a] = flown[i, a]
    least = S[r, option]
    for i in range(j):
        least = min(least, steps[i])
    return K, j, option, 0 if ring == k_hi else 1, least, states, held

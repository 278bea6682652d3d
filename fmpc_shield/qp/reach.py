"""Pruning distances: how far from ``z_t`` a unit CBF row must lie so that it cannot bind.

The first of the row pruner's two stages (``fmpc_shield.qp.pruning``). The predicted inputs lie
in the bounded input set ``V(z_t)``, so the predicted states of the integrator chain stay
within a distance of ``z_t`` that grows with the step; a unit row farther than the bound at the
last step is implied by the rest of the QP (``prune_distance``), and the safe set drops it as it
builds it (its ``reach``). With a speed bound among the state rows the position moves less per
step (``speed_steps``): the bound of the rows on the position alone (``RowPruner.
position_reach``, the safe set's ``position_reach``) is much shorter. The bounds are compiled
kernels (``fmpc_shield._jit``) run every filter step.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._jit import kernel
from fmpc_shield._vectors import row_dot, span_norm
from fmpc_shield.qp.input_set import InputSet

if TYPE_CHECKING:
    from fmpc_shield.qp.params import MPCParams

__all__ = ["prune_distance", "reach_from_vertices", "speed_steps"]

Array = NDArray[np.float64]


@kernel
def _chain_displacement(norms: Array, v_max: float, tau: float) -> Array:
    """Bound on how far each block ``y^(j)`` of an integrator chain moves in time ``tau``.

    With ``|y^(l)| <= norms[l]`` at the start and ``|y^(q)| <= v_max`` throughout (Taylor with
    the integral remainder): ``sum_{l>j} norms[l] tau^(l-j)/(l-j)! + v_max tau^(q-j)/(q-j)!``.
    """
    q = norms.size
    factorial = np.ones(q + 1)
    for i in range(1, q + 1):
        factorial[i] = factorial[i - 1] * i
    out = np.empty(q)
    for j in range(q):
        acc = 0.0
        for l in range(j + 1, q):
            acc += norms[l] * tau ** (l - j) / factorial[l - j]
        out[j] = acc + v_max * tau ** (q - j) / factorial[q - j]
    return out


@kernel
def _largest_norm(rows: Array) -> float:
    """The largest row norm of ``rows`` (0 without rows)."""
    out = 0.0
    for i in range(rows.shape[0]):
        out = max(out, math.sqrt(row_dot(rows, i, rows, i)))
    return out


@kernel
def reach_from_vertices(
    z: Array,
    vertices: Array,
    output_dim: int,
    order: int,
    dt: float,
    horizon: int,
    alpha: float,
    xi_max: float,
) -> float:
    """``prune_distance`` from the input polytope's (non-empty) vertices (see there)."""
    v_max = _largest_norm(vertices)
    t_last = (horizon - 1) * dt
    norms = np.empty(order)
    for j in range(order):
        norms[j] = span_norm(z, j * output_dim, (j + 1) * output_dim)
    d_last = _chain_displacement(norms, v_max, t_last)
    # Block norms at t_last are at most their start values plus the displacement bound.
    for j in range(order):
        norms[j] += d_last[j]
    step = _chain_displacement(norms, v_max, dt)
    d = span_norm(d_last, 0, order)
    delta = span_norm(step, 0, order)
    return d + (delta + xi_max) / alpha


@kernel
def speed_steps(z: Array, vertices: Array, output_dim: int, dt: float, speed: float):
    """``(delta_0, delta)``: bounds on the first step's and each later step's move of the
    position under a speed bound (``fmpc_shield.qp.pruning.RowPruner.position_reach``)."""
    j_max = _largest_norm(vertices)
    tail = dt**3 * j_max / 12.0
    velocity = span_norm(z, output_dim, 2 * output_dim)
    return 0.5 * dt * (velocity + speed) + tail, dt * speed + tail


def prune_distance(
    z: ArrayLike,
    H: ArrayLike,
    g: ArrayLike,
    *,
    output_dim: int,
    order: int,
    params: MPCParams,
) -> float | None:
    """Distance beyond which a unit CBF row cannot bind in eq. 11 / eq. 12 (``None``: unknown).

    Every predicted input lies in the bounded polytope ``V(z_t) = {H v <= g}`` (the image of
    the input box), so ``|v_k| <= v_max``, its largest vertex norm. For the integrator chain
    (blocks ``y^(j)`` of ``z``) this bounds, by ``_chain_displacement``, how far the predicted
    state can be from ``z_t`` at step ``k`` (``|z_k - z_t| <= d_k``) and how far it can move in
    one step (``|z_{k+1} - z_k| <= delta_k``), both increasing in ``k``. A unit row
    (``|a_i| = 1``) with ``D = h_i(z_t)`` then satisfies, for every ``k = 0..N-1``,

        h_i(z_{k+1}) - (1 - alpha) h_i(z_k) = alpha h_i(z_k) + (h_i(z_{k+1}) - h_i(z_k))
                                           >= alpha (D - d_k) - delta_k,

    which is ``>= xi_max >= xi`` whenever ``D >= d_{N-1} + (delta_{N-1} + xi_max) / alpha``
    (the returned distance): such a row is implied by the other constraints and removing it
    leaves the QP, and its optimum, unchanged. ``fmpc_shield.qp.pruning.RowPruner`` is the
    exact (per-row) version.
    """
    vertices = InputSet.from_polytope(H, g).vertices
    if vertices.shape[0] == 0:
        return None
    z = np.ascontiguousarray(z, dtype=float)
    return reach_from_vertices(
        z, vertices, output_dim, order, params.dt, params.horizon, params.alpha, params.xi_max
    )

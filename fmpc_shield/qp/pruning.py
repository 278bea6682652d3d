"""Row pruning: the CBF rows, and the leading steps of each, that cannot bind in eq. 11 / 12.

Two proven-safe stages, neither of which changes the QP's feasible set or optimum:

* ``prune_distance`` (``RowPruner.reach``; ``fmpc_shield.qp.reach``): a distance beyond which
  a unit row cannot bind; the safe set drops those rows as it builds them (its ``reach``). With
  a speed bound among the model's state rows (``FlatSystem.state_constraints``),
  ``RowPruner.position_reach`` is a much shorter one for the rows on the position alone (the
  safe set's ``position_reach``).
* ``RowPruner.prune``: the exact per-row, per-step test; a row is kept from the first step at
  which it can bind (rounded down to one of ``start_levels`` levels over the horizon for a
  persistent backend, ``START_LEVELS``), and the result is a ``CBFRows`` ordered by that step.

The tests run as compiled kernels (``fmpc_shield._jit``): the distances' in
``fmpc_shield.qp.reach``, and here ``_position_first`` and ``_worst_case``. Both stages ignore
the state rows where they do not use them: they bound the plans of a larger set (a
relaxation), so what they drop is still implied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._jit import kernel
from fmpc_shield._validate import (
    finite_array,
    nonnegative_float,
    positive_float,
    positive_int,
    real_float,
)
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.reach import reach_from_vertices, speed_steps

__all__ = ["START_LEVELS", "CBFRows", "RowPruner", "StackedPowers"]

Array = NDArray[np.float64]

#: Levels a persistent backend rounds a row's first binding step down to (its
#: ``row_start_levels``): each tuple of levels is its own QP structure for a persistent solver,
#: so fewer levels trade dropped constraints for set-ups (3 was fastest for persistent PIQP on
#: the paper's closed loop).
START_LEVELS = 3


@dataclass(frozen=True, eq=False)
class CBFRows:
    """The CBF rows of one step's QP: ``h_i(z) = b_i - a_i^T z`` imposed for ``k >= starts[i]``.

    Attributes:
        A: ``(r, n)`` unit rows; b: ``(r,)`` offsets.
        starts: ``r`` first steps in ``[0, N - 1]``, non-decreasing (every constraint of row
            ``i`` before step ``starts[i]`` is implied by the rest of the QP; a form that
            imposes every step may ignore them).
    """

    A: Array
    b: Array
    starts: tuple[int, ...]

    @classmethod
    def every_step(cls, A: Array, b: Array) -> CBFRows:
        """Every row at every step (no pruning)."""
        return cls(A, b, (0,) * A.shape[0])

    @property
    def num_rows(self) -> int:
        return int(self.A.shape[0])

    @cached_property
    def start_steps(self) -> NDArray[np.int64]:
        """``starts`` as an int64 array, made once (the QP's stages all read it; like ``A`` and
        ``b``, not to be written)."""
        return np.array(self.starts, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class StackedPowers:
    """The powers of the flat dynamics over the horizon, stacked for the CBF condition.

    With ``z_k = F_d^k z_t + sum_{p<k} F_d^{k-1-p} G_d v_p`` the left-hand side of CBF row
    ``(a, b)`` at step ``k`` is ``alpha b - a^T E_k z_t - sum_{p<=k} a^T M_{k-p} v_p`` (see
    ``RowPruner``). The row pruner and the condensed QP form (``fmpc_shield.qp.condensed``)
    read the same arrays.

    Attributes:
        F: ``F_d^0 .. F_d^N``, ``(N + 1, n, n)``.
        FG: ``F_d^p G_d``, ``p = 0..N-1``, ``(N, n, m)``.
        E_stack: ``E_k = F_d^{k+1} - (1 - alpha) F_d^k`` stacked, ``(N n, n)``.
        M_stack: ``M_0 = G_d``, ``M_p = F_d^p G_d - (1 - alpha) F_d^{p-1} G_d`` side by side,
            ``(n, N m)``.
    """

    F: Array
    FG: Array
    E_stack: Array
    M_stack: Array

    @classmethod
    def of(cls, Fd: Array, Gd: Array, alpha: float, horizon: int) -> StackedPowers:
        """The stacked powers of ``(F_d, G_d)`` (trusted: validated by the caller)."""
        N, (n, m) = horizon, Gd.shape
        F = np.empty((N + 1, n, n))  # N + 1 small products, once
        F[0] = np.eye(n)
        for k in range(N):
            F[k + 1] = Fd @ F[k]
        FG = F[:-1] @ Gd
        M = FG.copy()
        M[1:] -= (1.0 - alpha) * FG[:-1]
        E_stack = (F[1:] - (1.0 - alpha) * F[:-1]).reshape(N * n, n)
        M_stack = np.ascontiguousarray(M.transpose(1, 0, 2).reshape(n, N * m))
        for arr in (F, FG, E_stack, M_stack):
            arr.setflags(write=False)
        return cls(F, FG, E_stack, M_stack)


@kernel
def _position_first(
    z: Array, A: Array, b: Array, output_dim: int, delta0: float, delta: float, horizon: int,
    alpha: float, xi_max: float,
) -> NDArray[np.int64]:  # fmt: skip
    """Each row's first step ``k`` with ``D < d_k + (delta_k + xi_max) / alpha`` (``N``: none),
    ``D = h(z_t)`` less ``1e-9 (1 + |b| + |a^T z_t|)`` (as ``_worst_case``, rows at the threshold
    stay): its CBF constraints before then hold (``RowPruner.position_reach``); 0 for a row with
    components beyond the position."""
    r, n = A.shape
    first = np.zeros(r, dtype=np.int64)
    for i in range(r):
        az = 0.0
        other = False
        for j in range(n):
            az += A[i, j] * z[j]
            other = other or (j >= output_dim and A[i, j] != 0.0)
        D = b[i] - az - 1e-9 * (1.0 + abs(b[i]) + abs(az))
        if other or horizon == 1 or D * alpha < delta0 + xi_max:
            continue
        # k >= 1: d_k = delta0 + (k - 1) delta, increasing; the least k with D below its bound
        excess = D - delta0 - (delta + xi_max) / alpha
        first[i] = min(max(math.floor(excess / delta) + 2, 1), horizon)
    return first


@kernel
def _worst_case(
    z: Array,
    A: Array,
    b: Array,
    vertices: Array,
    E_stack: Array,
    M_stack: Array,
    alpha: float,
    xi_max: float,
    stop: bool,
) -> tuple[Array, NDArray[np.int64]]:
    """``min c_k`` of each row ``(r, N)`` (``RowPruner``) and each row's first step ``k`` with
    ``min c_k < xi_max + 1e-9 (1 + |b| + |a^T z|)`` (``N``: none). With ``stop``, a row's
    entries after that step are left NaN (not needed to find it).

    Per row, ``a^T E_k z_t`` and ``a^T M_k`` are accumulated for every ``k`` at once, ``j``
    outermost: the inner loops run along contiguous memory and vectorise, and each entry still
    sums its ``n`` products in the order ``j = 0..n-1`` (the same bits as one entry at a time);
    about half the rows of a car step never bind, so they need every step anyway."""
    r, n = A.shape
    N = E_stack.shape[0] // n
    m = M_stack.shape[1] // N
    Ez = np.empty((n, N))  # Ez[i, k] = (E_k z_t)_i
    for k in range(N):
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += E_stack[k * n + i, j] * z[j]
            Ez[i, k] = acc
    worst = np.full((r, N), np.nan)
    first = np.full(r, N, dtype=np.int64)
    aez = np.empty(N)  # a_i^T E_k z_t
    am = np.empty(N * m)  # a_i^T M_k, k-major
    support = np.empty(N)  # max over the vertices of a_i^T M_k u
    for i in range(r):
        az = 0.0
        for j in range(n):
            az += A[i, j] * z[j]
        threshold = xi_max + 1e-9 * (1.0 + abs(b[i]) + abs(az))
        for k in range(N):  # element loops: a slice assignment compiles numba's broadcasting
            aez[k], support[k] = 0.0, -math.inf
        for q in range(N * m):
            am[q] = 0.0
        for j in range(n):
            a = A[i, j]
            for k in range(N):
                aez[k] += a * Ez[j, k]
            for q in range(N * m):
                am[q] += a * M_stack[j, q]
        for v in range(vertices.shape[0]):
            for k in range(N):
                acc = 0.0
                for c in range(m):
                    acc += am[k * m + c] * vertices[v, c]
                support[k] = max(support[k], acc)
        total = 0.0
        for k in range(N):
            total += support[k]
            worst[i, k] = alpha * b[i] - aez[k] - total
            if worst[i, k] < threshold and first[i] == N:
                first[i] = k
                if stop:
                    break
    return worst, first


@kernel
def _order_rows(first: NDArray[np.int64], horizon: int, levels: int) -> tuple:
    """The rows that can bind (``first < N``), each from its first binding step rounded down
    to one of ``levels`` levels, ordered by that start (stable): ``(rows, starts)``.

    A counting sort on the starts (``0 <= start < N``): a stable sort's order is unique, so
    it is the order of a stable ``argsort``, without compiling numba's mergesort."""
    level = -(-horizon // levels)
    slot = np.zeros(horizon + 1, dtype=np.int64)  # slot[s]: where start s's rows begin
    n = 0
    for i in range(first.size):
        if first[i] < horizon:
            slot[(first[i] // level) * level + 1] += 1
            n += 1
    for s in range(horizon):
        slot[s + 1] += slot[s]
    rows = np.empty(n, dtype=np.int64)
    starts = np.empty(n, dtype=np.int64)
    for i in range(first.size):
        if first[i] < horizon:
            s = (first[i] // level) * level
            rows[slot[s]] = i
            starts[slot[s]] = s
            slot[s] += 1
    return rows, starts


@dataclass(frozen=True, eq=False)
class RowPruner:
    """Exact test of which CBF rows can bind in eq. 11 / eq. 12 (the rest are implied).

    Over the horizon ``z_k = F_d^k z_t + sum_{j<k} F_d^{k-1-j} G_d v_j``, so the left-hand side
    of the CBF condition of row ``(a, b)`` (``h(z) = b - a^T z``) at step ``k`` is

        c_k(v) = h(z_{k+1}) - (1 - alpha) h(z_k)
               = alpha b - a^T E_k z_t - sum_{p=0}^{k} a^T M_p v_{k-p},
        E_k = F_d^{k+1} - (1 - alpha) F_d^k,   M_0 = G_d,
        M_p = F_d^p G_d - (1 - alpha) F_d^{p-1} G_d   (p >= 1).

    The QP constrains every ``v_j`` to the same bounded polytope ``V(z_t)`` and nothing else
    couples them in ``c_k``, so the smallest ``c_k`` over every admissible input sequence is
    attained term by term at vertices of ``V``:

        min c_k = alpha b - a^T E_k z_t - sum_{p=0}^{k} max_{u in vert V} a^T M_p u.

    If ``min c_k >= xi_max`` the row's constraint at step ``k`` holds for every plan the other
    constraints allow (``xi <= xi_max``), so removing it changes neither the feasible set nor
    the optimum. The test is exact per row and step (the minimum is attained), so it prunes at
    least as much as ``prune_distance``. A margin of ``1e-9 (1 + |b| + |a^T z_t|)`` keeps rows
    at the threshold.

    Args:
        Fd, Gd: the discrete flat dynamics (an integrator chain), ``(n, n)`` and ``(n, m)``.
        alpha: CBF rate, ``0 < alpha <= 1``.
        horizon: ``N >= 1``.
        xi_max: slack bound, ``>= 0``.
        dt: the sample time of ``Fd``, ``Gd`` (for ``reach``), ``> 0``.
        enabled: False keeps every row at every step (the paper's QP) and gives no reach.
        start_levels: None keeps each row from its exact first binding step; an integer
            ``>= 1`` rounds it down to one of that many levels over the horizon.

    Attributes:
        powers: the ``StackedPowers`` of ``(F_d, G_d)`` (``E_k`` and ``M_p`` above).
    """

    Fd: Array
    Gd: Array
    alpha: float
    horizon: int
    xi_max: float
    dt: float
    enabled: bool = True
    start_levels: int | None = None
    powers: StackedPowers = field(init=False, repr=False)

    def __post_init__(self) -> None:
        Fd = finite_array(self.Fd, "Fd")
        if Fd.ndim != 2 or Fd.shape[0] != Fd.shape[1]:
            raise InvalidArgumentError(f"Fd must be a square matrix, got shape {Fd.shape}")
        Gd = finite_array(self.Gd, "Gd")
        if Gd.ndim != 2 or Gd.shape[0] != Fd.shape[0] or Fd.shape[0] % Gd.shape[1]:
            raise InvalidArgumentError(
                f"Gd must have shape ({Fd.shape[0]}, m), m | n, got {Gd.shape}"
            )
        alpha = real_float(self.alpha, "alpha")
        if not 0.0 < alpha <= 1.0:
            raise InvalidArgumentError(f"alpha must satisfy 0 < alpha <= 1, got {alpha}")
        N = positive_int(self.horizon, "horizon")
        if not isinstance(self.enabled, bool):
            raise ArgumentTypeError(f"enabled must be a bool, got {self.enabled!r}")
        if self.start_levels is not None:
            object.__setattr__(
                self, "start_levels", positive_int(self.start_levels, "start_levels")
            )
        object.__setattr__(self, "Fd", Fd)
        object.__setattr__(self, "Gd", Gd)
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "horizon", N)
        object.__setattr__(self, "xi_max", nonnegative_float(self.xi_max, "xi_max"))
        object.__setattr__(self, "dt", positive_float(self.dt, "dt"))
        object.__setattr__(self, "powers", StackedPowers.of(Fd, Gd, alpha, N))

    def reach(self, z: Array, inputs: InputSet) -> float | None:
        """``fmpc_shield.qp.reach.prune_distance`` at ``z`` (None when disabled or the input set
        has no vertices)."""
        if not self.enabled or inputs.vertices.shape[0] == 0:
            return None
        n, m = self.Gd.shape
        return reach_from_vertices(
            z, inputs.vertices, m, n // m, self.dt, self.horizon, self.alpha, self.xi_max
        )

    def position_reach(self, z: Array, inputs: InputSet, speed: float) -> float | None:
        """The distance beyond which a unit row on the position alone (zero beyond ``z[:m]``)
        cannot bind, when every predicted state ``z_1..z_N`` has speed ``|y'| <= speed`` (a
        state constraint; order ``>= 2``). None when disabled, of order 1, or without vertices.

        Each step of the chain moves the position by ``p_{k+1} - p_k = dt (y'_k + y'_{k+1}) / 2
        - dt^3 v_k / 12`` (``v_k`` the step's input), so with ``|v_k| <= v_max`` (the largest
        vertex of ``V(z_t)``) the position moves by at most ``delta_0 = dt (|y'_t| + speed) / 2 +
        dt^3 v_max / 12`` in the first step and ``delta = dt speed + dt^3 v_max / 12`` in each
        later one: ``|p_k - p_t| <= d_k = delta_0 + (k - 1) delta``. For such a row
        (``|a^T (z_k - z_t)| <= |p_k - p_t|``) with ``D = h(z_t)`` the CBF condition at step
        ``k`` is at least ``alpha (D - d_k) - delta_k`` (as in ``prune_distance``), ``>= xi_max``
        whenever ``D >= max((delta_0 + xi_max) / alpha, d_{N-1} + (delta + xi_max) / alpha)``:
        the returned distance. A plan that violates the speed bound is infeasible anyway.
        """
        n, m = self.Gd.shape
        if not self.enabled or n < 2 * m or inputs.vertices.shape[0] == 0:
            return None
        delta0, delta = speed_steps(z, inputs.vertices, m, self.dt, float(speed))
        reach = (delta0 + self.xi_max) / self.alpha  # k = 0
        if self.horizon > 1:  # k = N - 1
            far = delta0 + (self.horizon - 2) * delta + (delta + self.xi_max) / self.alpha
            reach = max(reach, far)
        return reach

    def _scan(self, z: ArrayLike, A: ArrayLike, b: ArrayLike, vertices: ArrayLike, stop: bool):
        arrays = (np.ascontiguousarray(v, dtype=float) for v in (z, A, b, vertices))
        z, A, b, vertices = arrays
        P = self.powers
        return _worst_case(z, A, b, vertices, P.E_stack, P.M_stack, self.alpha, self.xi_max, stop)

    def worst_case(self, z: ArrayLike, A: ArrayLike, b: ArrayLike, vertices: ArrayLike) -> Array:
        """``min c_k`` over admissible inputs for every row and step, shape ``(r, N)``."""
        return self._scan(z, A, b, vertices, False)[0]

    def first_binding_step(
        self, z: ArrayLike, A: ArrayLike, b: ArrayLike, vertices: ArrayLike
    ) -> NDArray[np.intp]:
        """For each row, the first step ``k`` whose CBF constraint can bind (``N``: none can).

        Every constraint of the row at an earlier step holds with ``xi = xi_max`` for every
        admissible input sequence. With no vertices (unknown input polytope) every row gets 0.
        """
        A = np.asarray(A, float)
        if A.shape[0] == 0 or np.shape(vertices)[0] == 0:
            return np.zeros(A.shape[0], dtype=np.intp)
        return self._scan(z, A, b, vertices, True)[1].astype(np.intp)

    def prune(
        self, z: Array, A: Array, b: Array, inputs: InputSet, speed: float | None = None
    ) -> CBFRows:
        """The rows of ``{A z <= b}`` that can bind, each from its first binding step (rounded
        down to one of ``start_levels`` levels), ordered by that step (stable). With a
        ``speed`` bound on the predicted states (``position_reach``) a row on the position is
        kept from the later of that step and the first step its distance allows."""
        vertices = inputs.vertices
        if not self.enabled or A.shape[0] == 0 or vertices.shape[0] == 0:
            return CBFRows.every_step(A, b)
        first = self._scan(z, A, b, vertices, True)[1]
        n, m = self.Gd.shape
        if speed is not None and n >= 2 * m:
            delta0, delta = speed_steps(z, vertices, m, self.dt, float(speed))
            A, b = np.ascontiguousarray(A), np.ascontiguousarray(b)
            near = _position_first(z, A, b, m, delta0, delta, self.horizon, self.alpha, self.xi_max)
            first = np.maximum(first, near)
        keep, starts = _order_rows(first, self.horizon, self.start_levels or self.horizon)
        return CBFRows(A[keep], b[keep], tuple(starts.tolist()))

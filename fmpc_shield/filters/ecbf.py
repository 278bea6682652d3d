"""Baseline: continuous-time exponential CBF (ECBF) safety filter (paper Section V, math.md 8).

The paper compares FMPC-CBF with the classic minimally invasive CBF QP (eq. 3) extended to
barriers of relative degree 2. For the Ackermann car (eq. 13) a barrier on the position
``p = [px, py] = z[:2]`` has relative degree 2 in ``u``: with ``pdot = z[2:4]`` and
``pddot = psi(x, u)`` (eq. 15, the flat input),

    h'  = grad_p h . pdot
    h'' = pdot^T Hess_p h pdot + grad_p h . pddot

and ``psi`` is affine in ``u`` (Proposition 1):

    psi(x, u) = c(x) + D(x) u,   c = a_s s [cos th, sin th],
    D = [[b_s cos th, -s^2 sin th], [b_s sin th, s^2 cos th]].

So ``h'' = d(x) + l(x) u`` with ``d = pdot^T Hess_p h pdot + grad_p h . c`` and
``l = grad_p h^T D``. The exponential CBF condition with ``K_alpha = [k0, k1]``,
``h'' + k1 h' + k0 h >= 0``, makes ``{h >= 0}`` forward invariant when the roots of
``s^2 + k1 s + k0`` are real and negative and the state starts with ``h >= 0`` and
``h' + p h >= 0`` for the smaller pole magnitude ``p``. The paper's ``K_alpha = [0.72, 1.70]``
places the poles at ``-0.8`` and ``-0.9`` (the reversed order gives complex poles).
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass
from itertools import combinations
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, positive_float
from fmpc_shield.barriers import Barrier, KeepInPolygon
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.filters.protocol import CheckedEntry
from fmpc_shield.filters.result import FilterResult, FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.qp.backends import QPBackend, StandardQP, backend_from, solve_qp_checked

__all__ = ["ECBF", "ECBFTerms", "ecbf_pieces"]

Array = NDArray[np.float64]

#: A constraint row whose ``|l|`` is below this no longer depends on ``u``; it is then a
#: constant test (satisfied or not) instead of a row of the QP.
_DEGENERATE_GAIN = 1e-12
#: Rows (unit normals) within this distance of the interior-point solution are candidates
#: for the active set of the exact polish.
_ACTIVE_SLACK = 1e-3


@barrier_capability("ECBF pieces")
def ecbf_pieces(barrier: Barrier, z: Array) -> tuple[Array, Array, Array]:
    """``(h (r,), grad (r, n), hess (r, n, n))`` at the flat state ``z`` of the ``r`` barriers
    the ECBF constrains for ``barrier``: the barrier itself (``r = 1``), or, for a keep-in
    polygon, each edge's half-plane ``c_i - n_i . p`` (the conjunction is the same set).

    Why the edges: ``h = min_i (c_i - n_i . p)`` has a kink where the nearest edge changes; the
    ECBF condition on the active edge alone lets ``h'`` jump down there (to a nearer edge the car
    heads for), and the condition on the new edge may then be unsatisfiable. Each affine
    ``h_i`` is smooth, and imposing every one keeps each ``{h_i >= 0}``, hence their intersection,
    invariant. The keep-out ``ConvexPolygon`` needs no split: outside it ``h`` is the distance to
    a convex set, differentiable with a Lipschitz gradient, and its piecewise Hessian is exact
    almost everywhere.
    """


@ecbf_pieces.register
def _(barrier: Barrier, z: Array) -> tuple[Array, Array, Array]:
    h = np.array([float(barrier.h(z))])
    return h, np.asarray(barrier.grad(z), float)[None], np.asarray(barrier.hess(z), float)[None]


@ecbf_pieces.register
def _(barrier: KeepInPolygon, z: Array) -> tuple[Array, Array, Array]:
    m, n = barrier.offsets.shape[0], z.shape[-1]
    grad = np.zeros((m, n))
    grad[:, :2] = -barrier.normals
    return barrier.offsets - barrier.normals @ z[:2], grad, np.zeros((m, n, n))


@dataclass(frozen=True)
class ECBFTerms:
    """Barrier values and derivatives at one state, for ``J`` constrained barriers (one per
    barrier, one per edge of a ``KeepInPolygon``: ``ecbf_pieces``).

    ``h_j'' = drift_j + gain_j u`` exactly, since ``psi`` is affine in ``u``.

    Attributes:
        h: ``h_j(z)``, shape ``(J,)``.
        h_dot: ``h_j' = grad_p h_j . pdot``, shape ``(J,)``.
        drift: the ``u``-free part of ``h_j''``, ``pdot^T Hess_p h_j pdot + grad_p h_j . c(x)``,
            shape ``(J,)``.
        gain: ``l_j = grad_p h_j^T D(x)``, the ``u``-coefficient of ``h_j''``, shape ``(J, 2)``.
    """

    h: Array
    h_dot: Array
    drift: Array
    gain: Array


class ECBF(CheckedEntry):
    """Exponential-CBF safety filter on the physical input (the paper's baseline, Section V).

    It is the minimally invasive CBF QP (eq. 3) with the Lie-derivative condition of relative
    degree 2 (the barriers of eq. 17 on the car of eq. 13). Each call solves, at the current
    state ``x`` (flat state ``z = phi^-1(x)``), the QP

        minimise_u   ||u - ubar||^2
        subject to   u_min <= u <= u_max                                  (input box)
                     l_j(x) u + d_j(x) + k1 h_j'(x) + k0 h_j(x) >= 0      for every barrier j

    i.e. ``h_j'' + k1 h_j' + k0 h_j >= 0`` with ``h_j'' = d_j + l_j u`` built exactly from the
    affine flat input map (see the module docstring). Rows are scaled to unit ``|l_j|`` before
    solving (the feasible set is unchanged). A row with ``l_j = 0`` (zero speed, or the position
    at a barrier's stationary point) does not depend on ``u``; if it fails, the QP is
    infeasible. The solver's solution is then polished to the exact optimum on its active set
    (kept only when feasibility and nonnegative KKT multipliers certify it), so a bound that is
    active is met exactly.

    When the QP is infeasible, or the solver fails (also a backend's fault: it raised, or its
    answer is malformed or breaks the QP's rows; ``FilterResult.solver_fault``,
    ``fmpc_shield.qp.backends.boundary``), the paper's fallback ``u = [0, 0]`` is applied
    (outside the input box on purpose, to show the failure) with status
    ``FilterStatus.INFEASIBLE_ZERO``.

    Barriers may be any ``Barrier`` whose value depends on the position ``z[:2]`` only
    (relative degree 2); a barrier with a velocity dependence is rejected. A ``KeepInPolygon``
    is constrained edge by edge (``ecbf_pieces``: its ``h`` is not differentiable where the
    nearest edge changes); a ``ConvexPolygon`` keep-out by its signed distance.

    Args:
        model: the Ackermann car.
        k0: ``K_alpha = [k0, k1]``; ``k0 > 0``.
        k1: ``k1 > 0``, with ``k1^2 >= 4 k0`` (real poles).
        solver: a backend name of ``fmpc_shield.qp.backends`` or a ``QPBackend``; default
            ``"piqp"`` (dense PIQP). ``"qpsolvers"`` with ``solver_options={"solver": name}``
            runs any ``qpsolvers`` solver (e.g. ``"clarabel"``).
        solver_options: the backend's settings.
    """

    def __init__(
        self,
        model: Ackermann,
        k0: float = 0.72,
        k1: float = 1.70,
        solver: str | QPBackend = "piqp",
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(model, Ackermann):
            raise ArgumentTypeError(f"ECBF: model must be an Ackermann, got {type(model).__name__}")
        k0 = positive_float(k0, "k0")
        k1 = positive_float(k1, "k1")
        if k1 * k1 < 4.0 * k0:
            raise InvalidArgumentError(
                f"ECBF: K_alpha = [k0, k1] must give real poles (k1^2 >= 4 k0), got "
                f"k0={k0}, k1={k1} (k1^2 - 4 k0 = {k1 * k1 - 4.0 * k0:.3g})"
            )
        self.model = model
        self.k0 = k0
        self.k1 = k1
        self.backend = backend_from(solver, solver_options)

    def reset(self) -> None:
        """No per-episode state: drops the backend's native solver state only."""
        self.backend.reset()

    def input_map(self, x: Array) -> tuple[Array, Array]:
        """``(c, D)`` with ``psi(x, u) = c + D u`` (eq. 15, exact)."""
        theta, s = x[2], x[3]
        ct, st = np.cos(theta), np.sin(theta)
        m = self.model
        c = m.a_s * s * np.array([ct, st])
        D = np.array([[m.b_s * ct, -(s**2) * st], [m.b_s * st, s**2 * ct]])
        return c, D

    def terms(self, x: Array, barriers: tuple[Barrier, ...]) -> ECBFTerms:
        """Values and derivatives of every barrier at ``x`` (see ``ECBFTerms``).

        Raises:
            ValueError: a barrier depends on the velocity (not of relative degree 2).
        """
        z = self.model.to_flat(x)
        if len(barriers) == 0:
            empty = np.zeros(0)
            return ECBFTerms(empty, empty, empty, np.zeros((0, 2)))
        pieces = [ecbf_pieces(b, z) for b in barriers]
        h = np.concatenate([piece[0] for piece in pieces])
        grad = np.concatenate([piece[1] for piece in pieces])
        hess = np.concatenate([piece[2] for piece in pieces])
        J = h.size
        off = np.concatenate(
            [grad[:, 2:], hess[:, 2:, :].reshape(J, -1), hess[:, :2, 2:].reshape(J, -1)], axis=1
        )
        off = np.abs(off).max(axis=1, initial=0.0)
        if np.any(off > 0.0):
            owner = np.repeat(np.arange(len(barriers)), [piece[0].size for piece in pieces])
            bad = int(owner[np.argmax(off > 0.0)])
            raise InvalidArgumentError(
                f"ECBF: barriers must depend on the position z[:2] only (relative degree 2); "
                f"barrier {bad} ({type(barriers[bad]).__name__}) has a velocity dependence"
            )
        g_p = grad[:, :2]
        H_p = hess[:, :2, :2]
        pdot = z[2:4]
        c, D = self.input_map(x)
        h_dot = g_p @ pdot
        drift = np.einsum("i,jik,k->j", pdot, H_p, pdot) + g_p @ c
        gain = g_p @ D
        return ECBFTerms(h=h, h_dot=h_dot, drift=drift, gain=gain)

    def filter_flat(
        self, z: ArrayLike, v_nominal: ArrayLike, barriers: Iterable[Barrier]
    ) -> FilterResult:
        """Filter a nominal flat input: ``ubar = psi^-1(z, v_nominal)``, then as ``filter``."""
        start = time.perf_counter()
        z = finite_array(z, "z", shape=(self.model.flat_dim,))
        v_nominal = finite_array(v_nominal, "v_nominal", shape=(self.model.output_dim,))
        x = self.model.from_flat(z)
        u_nominal = self.model.physical_input(z, v_nominal)
        return self._filter(x, u_nominal, barrier_tuple(barriers), start)

    def _filter(
        self, x: Array, u_nominal: Array, barriers: tuple[Barrier, ...], start: float
    ) -> FilterResult:
        terms = self.terms(x, barriers)
        qp_start = time.perf_counter()
        # Constraint rows G u <= g: -l_j u <= d_j + k1 h_j' + k0 h_j.
        G = -terms.gain
        g = terms.drift + self.k1 * terms.h_dot + self.k0 * terms.h
        norms = np.linalg.norm(G, axis=1)
        live = norms > _DEGENERATE_GAIN
        lo, hi = self.model.input_lower, self.model.input_upper
        if np.any(g[~live] < 0.0):
            u, status, objective = None, "infeasible", float("nan")
        else:
            G = G[live] / norms[live, None]
            g = g[live] / norms[live]
            u, status = self._solve(u_nominal, G, g, lo, hi)
            objective = float(np.sum((u - u_nominal) ** 2)) if u is not None else float("nan")
        if u is None:
            u_applied = np.zeros(2)
            flag = FilterStatus.INFEASIBLE_ZERO
        else:
            # Interior-point solutions sit inside the box up to the tolerance; clip the residue.
            u_applied = np.clip(u, lo, hi)
            flag = FilterStatus.OPTIMAL
        qp_ms = (time.perf_counter() - qp_start) * 1e3
        return FilterResult(
            u=u_applied,
            v=self.model.flat_input(x, u_applied),
            u_nominal=u_nominal,
            status=flag,
            solver_status=status,
            objective=objective,
            qp_ms=qp_ms,
            total_ms=(time.perf_counter() - start) * 1e3,
        )

    def _solve(
        self, ubar: Array, G: Array, g: Array, lo: Array, hi: Array
    ) -> tuple[Array | None, str]:
        """Solve ``min |u - ubar|^2 s.t. G u <= g, lo <= u <= hi``; ``(u or None, status)``."""
        qp = StandardQP(2.0 * np.eye(2), -2.0 * ubar, G, g, lo, hi)
        outcome = solve_qp_checked(self.backend, qp)  # the boundary check: a fault is unsolved
        if outcome.x is None:
            return None, outcome.status
        A = np.vstack([G, np.eye(2), -np.eye(2)])
        b = np.concatenate([g, hi, -lo])
        return _polish(outcome.x, ubar, A, b), outcome.status


def _polish(u: Array, ubar: Array, A: Array, b: Array) -> Array:
    """Exact optimum from the interior-point one, on its active set (``A`` has unit rows).

    An interior-point solution stays a little inside the constraints it should touch (about
    ``sqrt`` of the tolerance when the problem is degenerate). The projection of ``ubar`` onto
    ``{A u <= b}`` in 2-D is ``ubar`` itself, its projection onto one active line, or a vertex
    of two: each candidate built from the rows nearly active at ``u`` is kept when it is
    feasible and its KKT multipliers are nonnegative, which certifies it optimal. Returns
    ``u`` unchanged when no candidate is certified.
    """
    active = np.flatnonzero(b - A @ u <= _ACTIVE_SLACK)
    subsets: list[tuple[int, ...]] = [()]
    subsets += [(int(i),) for i in active]
    subsets += [(int(i), int(j)) for i, j in combinations(active, 2)]
    best, best_cost = u, np.inf
    for subset in subsets:
        if subset:
            A_s = A[list(subset)]
            M = A_s @ A_s.T
            if np.linalg.cond(M) > 1e10:
                continue
            mu = np.linalg.solve(M, A_s @ ubar - b[list(subset)])
            if np.any(mu < -1e-12):
                continue
            cand = ubar - A_s.T @ mu
        else:
            cand = ubar
        if np.all(A @ cand <= b + 1e-9 * (1.0 + np.abs(b))):
            cost = float(np.sum((cand - ubar) ** 2))
            if cost < best_cost:
                best, best_cost = cand, cost
    return best

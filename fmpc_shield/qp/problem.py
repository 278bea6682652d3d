"""The FMPC filters' QP as data, independent of any solver's form (eq. 11 / eq. 12).

Over ``N`` steps of the exact discrete flat dynamics (eq. 6) both filters solve

    minimise over v_0..v_{N-1}, z_1..z_N, xi
        1/2 sum_k (v_k^T V_k v_k + z_{k+1}^T Z_k z_{k+1}) + linear terms + constant
    subject to
        z_0 = z_t,   0 <= xi <= xi_max,
        z_{k+1} = F_d z_k + G_d v_k                              k = 0..N-1   (eq. 6)
        h_i(z_{k+1}) - (1 - alpha) h_i(z_k) >= xi                 row i, k >= starts[i]
        H(z_t) v_k <= g(z_t)                                      k = 0..N-1   (eq. 16)
        G z_k <= h                                                k = 1..N     (state rows)

with ``h_i(z) = b_i - a_i^T z``; the state rows are the model's limits on its flat state
(``FlatSystem.state_constraints``; none for the car). ``MPCStructure`` is what is constant for
a filter (dynamics, horizon, CBF rate, slack bound, Hessian blocks); ``MPCProblem`` is one
step's data (the state, the CBF rows, the input set, the linear cost, the state rows). The QP
forms (``fmpc_shield.qp.condensed``, ``fmpc_shield.qp.reduced``, ``fmpc_shield.qp.sparse``)
write an ``MPCProblem`` into their own layout; an answer comes back as an ``MPCPlan``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._validate import finite_array, nonnegative_float, positive_int, real_float
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.models.flat import StateConstraints
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.objective import LinearCost
from fmpc_shield.qp.pruning import CBFRows

__all__ = ["MPCPlan", "MPCProblem", "MPCStructure"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class MPCStructure:
    """What is constant in a filter's QP.

    Attributes:
        Fd, Gd: discrete flat dynamics ``z+ = F_d z + G_d v`` (eq. 6), ``(n, n)`` and ``(n, m)``.
        horizon: ``N >= 1``.
        alpha: the CBF rate, ``0 < alpha <= 1``.
        xi_max: the slack bound, ``>= 0``.
        v_hessian: ``(N, m, m)`` symmetric PSD blocks, the cost ``1/2 v_k^T V_k v_k``.
        z_hessian: ``(N, n, n)`` symmetric PSD blocks, the cost ``1/2 z_k^T Z_k z_k`` on
            ``z_1..z_N`` (row ``k - 1`` belongs to ``z_k``).
    """

    Fd: Array
    Gd: Array
    horizon: int
    alpha: float
    xi_max: float
    v_hessian: Array
    z_hessian: Array

    def __post_init__(self) -> None:
        Fd = finite_array(self.Fd, "Fd")
        if Fd.ndim != 2 or Fd.shape[0] != Fd.shape[1]:
            raise InvalidArgumentError(f"Fd must be a square matrix, got shape {Fd.shape}")
        n = Fd.shape[0]
        Gd = finite_array(self.Gd, "Gd")
        if Gd.ndim != 2 or Gd.shape[0] != n:
            raise InvalidArgumentError(f"Gd must have shape ({n}, m), got {Gd.shape}")
        m = Gd.shape[1]
        N = positive_int(self.horizon, "horizon")
        alpha = real_float(self.alpha, "alpha")
        if not 0.0 < alpha <= 1.0:
            raise InvalidArgumentError(f"alpha must satisfy 0 < alpha <= 1, got {alpha}")
        Vh = finite_array(self.v_hessian, "v_hessian", shape=(N, m, m))
        Zh = finite_array(self.z_hessian, "z_hessian", shape=(N, n, n))
        for name, blocks in (("v_hessian", Vh), ("z_hessian", Zh)):
            if not np.allclose(blocks, np.swapaxes(blocks, 1, 2), rtol=1e-12, atol=1e-14):
                raise InvalidArgumentError(f"{name} blocks must be symmetric")
            if np.min(np.linalg.eigvalsh(blocks)) < -1e-10 * max(1.0, float(np.abs(blocks).max())):
                raise InvalidArgumentError(f"{name} blocks must be positive semi-definite")
        for name, value in (("Fd", Fd), ("Gd", Gd), ("v_hessian", Vh), ("z_hessian", Zh)):
            value = np.array(value)  # a private, read-only copy
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "horizon", N)
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "xi_max", nonnegative_float(self.xi_max, "xi_max"))

    @property
    def flat_dim(self) -> int:
        """``n``."""
        return int(self.Fd.shape[0])

    @property
    def input_dim(self) -> int:
        """``m`` (flat inputs)."""
        return int(self.Gd.shape[1])


@dataclass(frozen=True, eq=False)
class MPCProblem:
    """One step's QP (see the module docstring), trusted: built by the filter from validated
    data (``z0`` of shape ``(n,)``, rows of ``n`` columns, a cost of the structure's sizes).

    Attributes:
        structure: the filter's constant part.
        z0: the current flat state ``z_t``.
        rows: the CBF rows and the first step of each.
        inputs: the input set ``V(z_t)``, frozen over the horizon.
        cost: the linear terms and the constant.
        state: rows ``G z_k <= h`` on ``z_1..z_N`` (hard), or None.
    """

    structure: MPCStructure
    z0: Array
    rows: CBFRows
    inputs: InputSet
    cost: LinearCost
    state: StateConstraints | None = None


@dataclass(frozen=True)
class MPCPlan:
    """A QP solution unpacked into the horizon.

    Attributes:
        v: flat inputs ``v_0..v_{N-1}``, shape ``(N, m)``.
        z: flat states ``z_0..z_N`` (``z_0 = z_t``), shape ``(N + 1, n)``.
        xi: the CBF slack.
    """

    v: Array
    z: Array
    xi: float

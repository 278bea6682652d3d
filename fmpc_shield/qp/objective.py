"""The objectives of the FMPC filters: eq. 11 (tracking a nominal input) and eq. 12 (CLF).

Each is quadratic in the plan, ``1/2 sum_k (v_k^T V_k v_k + z_{k+1}^T Z_k z_{k+1}) + linear
terms + a constant - eps xi``: the Hessian blocks ``V_k``, ``Z_k`` are constant for a filter
(``hessians``), the linear terms and the constant depend on the step (``linear``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._validate import finite_array, nonnegative_float, positive_float, positive_int
from fmpc_shield.models.lqr import dlqr

__all__ = ["CLFObjective", "LinearCost", "TrackingObjective"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class LinearCost:
    """One step's linear terms: ``v^T v_k`` on ``v_0..v_{N-1}``, ``z^T z_k`` on ``z_1..z_N``
    (row ``k - 1`` belongs to ``z_k``), ``xi * xi``, and a constant.

    Attributes:
        v: ``(N, m)``; z: ``(N, n)``; xi: the slack's coefficient; constant: added to the
            objective's value.
    """

    v: Array
    z: Array
    xi: float
    constant: float


@dataclass(frozen=True, eq=False)
class TrackingObjective:
    """Eq. 11: ``1/2 eta ||v_0 - vbar||^2 + 1/2 sum_{k=1}^{N-1} ||v_k||^2 - eps xi``.

    Attributes:
        eta: weight of the nominal input, ``> 0``; eps: slack reward, ``>= 0``.
        horizon: ``N``; output_dim: ``m``; flat_dim: ``n``.
    """

    eta: float
    eps: float
    horizon: int
    output_dim: int
    flat_dim: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "eta", positive_float(self.eta, "eta"))
        object.__setattr__(self, "eps", nonnegative_float(self.eps, "eps"))
        for name in ("horizon", "output_dim", "flat_dim"):
            object.__setattr__(self, name, positive_int(getattr(self, name), name))

    def hessians(self) -> tuple[Array, Array]:
        """``(V (N, m, m), Z (N, n, n))``: ``eta I`` on ``v_0``, ``I`` on the others, no ``z``."""
        N, m, n = self.horizon, self.output_dim, self.flat_dim
        Vh = np.broadcast_to(np.eye(m), (N, m, m)).copy()
        Vh[0] *= self.eta
        return Vh, np.zeros((N, n, n))

    def linear(self, z: Array, vbar: Array | None) -> LinearCost:
        """``-eta vbar`` on ``v_0`` and the constant ``1/2 eta |vbar|^2`` (``z`` unused)."""
        N, m, n, eta = self.horizon, self.output_dim, self.flat_dim, self.eta
        v_lin = np.zeros((N, m))
        if vbar is None:
            return LinearCost(v_lin, np.zeros((N, n)), -self.eps, 0.0)
        v_lin[0] = -eta * vbar
        return LinearCost(v_lin, np.zeros((N, n)), -self.eps, 0.5 * eta * float(vbar @ vbar))


@dataclass(frozen=True, eq=False)
class CLFObjective:
    """Eq. 12: with ``zt = z - zbar``,
    ``1/2 sum_{k=0}^{N-1} (zt_k^T Q_c zt_k + v_k^T R_c v_k) + zt_N^T P_c zt_N - eps xi``.

    ``P_c`` is the DARE solution for ``(F_d, G_d, Q_c, R_c)`` (``fmpc_shield.models.lqr.dlqr``). The
    terminal term is kept as printed in eq. 12, WITHOUT the 1/2 of the stage terms (so it
    weighs ``2 P_c`` against the stage costs' scale). The ``k = 0`` stage term is a constant.

    Attributes:
        goal: the flat goal ``zbar``, ``(n,)``.
        Q_c: stage state weight, symmetric PSD ``(n, n)``; R_c: stage input weight, symmetric
            positive definite ``(m, m)``.
        eps: slack reward, ``>= 0``; horizon: ``N``.
        Fd, Gd: the discrete flat dynamics (for ``P_c``).
        P_c: the terminal weight (derived, symmetrised).
    """

    goal: Array
    Q_c: Array
    R_c: Array
    eps: float
    horizon: int
    Fd: Array
    Gd: Array
    P_c: Array = field(init=False)

    def __post_init__(self) -> None:
        n, m = np.shape(self.Gd)
        object.__setattr__(self, "goal", finite_array(self.goal, "goal", shape=(n,)))
        object.__setattr__(self, "Q_c", finite_array(self.Q_c, "Q_c", shape=(n, n)))
        object.__setattr__(self, "R_c", finite_array(self.R_c, "R_c", shape=(m, m)))
        object.__setattr__(self, "eps", nonnegative_float(self.eps, "eps"))
        object.__setattr__(self, "horizon", positive_int(self.horizon, "horizon"))
        _, P = dlqr(self.Fd, self.Gd, self.Q_c, self.R_c)
        object.__setattr__(self, "P_c", 0.5 * (P + P.T))

    def hessians(self) -> tuple[Array, Array]:
        """``(R_c on every v_k, Q_c on z_1..z_{N-1} and 2 P_c on z_N)``."""
        N = self.horizon
        m, n = self.R_c.shape[0], self.Q_c.shape[0]
        Vh = np.broadcast_to(self.R_c, (N, m, m)).copy()
        Zh = np.broadcast_to(self.Q_c, (N, n, n)).copy()
        Zh[-1] = 2.0 * self.P_c  # zt_N^T P_c zt_N = 1/2 zt_N^T (2 P_c) zt_N
        return Vh, Zh

    def linear(self, z: Array, vbar: Array | None) -> LinearCost:
        """``-Q_c zbar`` on ``z_1..z_{N-1}``, ``-2 P_c zbar`` on ``z_N``; the constant holds the
        ``k = 0`` stage term and the ``zbar`` quadratics (``vbar`` unused: there is none)."""
        N, m = self.horizon, self.R_c.shape[0]
        zb, Q, P = self.goal, self.Q_c, self.P_c
        z_lin = np.broadcast_to(-(Q @ zb), (N, zb.size)).copy()
        z_lin[-1] = -2.0 * (P @ zb)
        zt0 = z - zb
        constant = 0.5 * zt0 @ Q @ zt0 + 0.5 * (N - 1) * zb @ Q @ zb + zb @ P @ zb
        return LinearCost(np.zeros((N, m)), z_lin, -self.eps, float(constant))

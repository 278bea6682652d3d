"""The parameters of the FMPC-CBF filter (paper eq. 11) and the FMPC-CLF-CBF controller
(eq. 12), and the named objective weights of eq. 11 (``fmpc_shield.filters.fmpc`` uses both)."""

from __future__ import annotations

from dataclasses import dataclass

from fmpc_shield._validate import nonnegative_float, positive_float, positive_int, real_float
from fmpc_shield.errors import InvalidArgumentError

__all__ = ["FILTER_WEIGHTS", "MPCParams"]


@dataclass(frozen=True)
class MPCParams:
    """Parameters of eq. 11 / eq. 12 (paper values as defaults, Section V).

    Attributes:
        dt: sample time (s), ``> 0``.
        horizon: ``N``, an integer ``>= 1``.
        alpha: CBF rate, ``0 < alpha <= 1``.
        eps: slack reward ``epsilon``, ``>= 0``.
        eta: weight of the nominal input, ``> 0`` (eq. 11 only).
        xi_max: slack bound ``xi_bar``, ``>= 0``.
        beta: stretch of the safe-set ellipsoid along the motion (Section III), ``> 0``.
        clearance: distance (m) every safe-set row keeps from its barrier, ``>= 0``: the CBF
            rows use ``h_i(z) - clearance`` (the polytope moved inward, ``Polytope.
            tightened``). The paper's filter: 0. A shield whose certificate keeps a margin from
            the barriers plans with that margin so that its plans stay certifiable.
    """

    dt: float = 0.05
    horizon: int = 50
    alpha: float = 0.8
    eps: float = 2000.0
    eta: float = 1e-4
    xi_max: float = 5.0
    beta: float = 3.0
    clearance: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "dt", positive_float(self.dt, "dt"))
        object.__setattr__(self, "horizon", positive_int(self.horizon, "horizon"))
        alpha = real_float(self.alpha, "alpha")
        if not 0.0 < alpha <= 1.0:
            raise InvalidArgumentError(f"alpha must satisfy 0 < alpha <= 1, got {alpha}")
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "eps", nonnegative_float(self.eps, "eps"))
        object.__setattr__(self, "eta", positive_float(self.eta, "eta"))
        object.__setattr__(self, "xi_max", nonnegative_float(self.xi_max, "xi_max"))
        object.__setattr__(self, "beta", positive_float(self.beta, "beta"))
        object.__setattr__(self, "clearance", nonnegative_float(self.clearance, "clearance"))


#: Named objective weights of eq. 11 (``eta``, ``eps``), for ``FMPCCBF(**FILTER_WEIGHTS[name])``.
#:
#: ``paper``: ``eta = 1e-4``, ``eps = 2000`` (Section V; ``MPCParams``' defaults): the slack
#: reward outweighs the nominal term, so near any row the filter trades the nominal input for
#: clearance (it changes a goal-seeking policy on most steps).
#: ``minimal``: ``eta = 1e4``, ``eps = 10``: the nominal term dominates, so the filter keeps
#: the nominal input unless a constraint binds (a minimal-intervention filter, what a shield
#: for a learning agent should be). The constraints, and the safety argument, are the same.
FILTER_WEIGHTS: dict[str, dict[str, float]] = {
    "paper": {"eta": MPCParams.eta, "eps": MPCParams.eps},
    "minimal": {"eta": 1e4, "eps": 10.0},
}

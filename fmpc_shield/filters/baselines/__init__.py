"""Baseline safety filters the shield is measured against, behind the ``SafetyFilter``
protocol (``fmpc_shield.filters.protocol``); optional: the NMPC needs the ``baselines`` extra.

| module     | holds                                                                    |
|------------|--------------------------------------------------------------------------|
| `nmpc_cbf` | `NMPCCBF`: a nonlinear MPC-CBF in CasADi + IPOPT on the car's own model   |
| `nlp`      | its NLP: the car's exact step and the barriers as CasADi expressions      |
| `cbf_qp`   | `CBFQP`: a one-step HOCBF QP on the control-affine car, through qpsolvers |
| `planar`   | the barrier kinds both take, as the numbers they compute with            |

``make_baseline(name, model, dt, **options)`` builds one by name (``BASELINES``), for the
scripts: ``"nmpc_cbf"``, ``"cbf_qp"`` (hard rows) and ``"cbf_qp_relaxed"`` (a slack on each
row). Each returns a ``FilterResult``; a failed solve is a normal, counted event (a status
other than ``OPTIMAL``: the NMPC's plan tail, else the clipped nominal). Both take the shield's
place as its filter, with or without the gatekeeper:
``Shield(model, dt, filter=NMPCCBF(model, dt=dt), certify=False)``, or
``FMPCShield(env, filter=CBFQP(env.unwrapped.model))``. Importing this package needs no
casadi: ``NMPCCBF`` imports it when built and raises an ``ImportError`` naming the extra
(``pip install "fmpc-shield[baselines]"``) without it.
"""

from __future__ import annotations

from typing import Any

from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.filters.baselines.cbf_qp import CBFQP, CBFQPParams
from fmpc_shield.filters.baselines.nmpc_cbf import NMPCCBF, NMPCParams
from fmpc_shield.filters.protocol import SafetyFilter
from fmpc_shield.models.ackermann import Ackermann

__all__ = ["BASELINES", "CBFQP", "NMPCCBF", "CBFQPParams", "NMPCParams", "make_baseline"]

#: The baselines by name, as the scripts take them.
BASELINES = ("nmpc_cbf", "cbf_qp", "cbf_qp_relaxed")


def make_baseline(name: str, model: Ackermann, dt: float, **options: Any) -> SafetyFilter:
    """The baseline called ``name`` (one of ``BASELINES``) for ``model`` at period ``dt``;
    ``options`` are its constructor's keywords (``horizon=20`` for the NMPC)."""
    if name == "nmpc_cbf":
        return NMPCCBF(model, dt=dt, **options)
    if name in ("cbf_qp", "cbf_qp_relaxed"):
        return CBFQP(model, **{"relaxed": name == "cbf_qp_relaxed", **options})
    raise InvalidArgumentError(f"name must be one of {BASELINES}, got {name!r}")

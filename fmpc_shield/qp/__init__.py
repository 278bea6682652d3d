"""The MPC-CBF quadratic program (eq. 11, 12): its stages, its three forms and the solvers.

| module              | holds                                                                  |
|---------------------|------------------------------------------------------------------------|
| `params`            | `MPCParams` (horizon, weights, beta, clearance), `FILTER_WEIGHTS`      |
| `input_set`         | `InputSet`, `Parallelepiped`: the flat input set ``V(z_t)`` (eq. 16)   |
| `objective`         | the tracking cost (eq. 11) and the CLF cost (eq. 12)                   |
| `reach`             | `prune_distance`: how far from ``z_t`` a row must lie not to bind      |
| `pruning`           | `RowPruner`: drops rows and steps that provably cannot bind            |
| `problem`           | `MPCProblem`, `MPCStructure`, `MPCPlan`: one step's QP, solver-neutral |
| `condensed`         | the condensed dense form (DAQP's)                                      |
| `condensed_kernels` | its compiled kernels: a step's numbers, rows added, answers read       |
| `reduced`           | the reduced sparse form (PIQP's)                                       |
| `sparse`            | the row form any qpsolvers solver takes                                |
| `lazy_rows`         | rows added only when the optimum breaks them                           |
| `backends/`         | `QPBackend` and one module per solver, behind a lazy registry          |

Imports ``safe_set``, ``certificates``, ``barriers``, ``models`` and the utilities; nothing
of the filters above it.
"""

from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.params import FILTER_WEIGHTS, MPCParams
from fmpc_shield.qp.problem import MPCProblem

__all__ = ["FILTER_WEIGHTS", "InputSet", "MPCParams", "MPCProblem"]

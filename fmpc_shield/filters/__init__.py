"""Safety filters: a nominal input in, a filtered input (or a fallback) out.

| module     | holds                                                                  |
|------------|------------------------------------------------------------------------|
| `protocol` | `SafetyFilter`, what the shield and ``simulate`` call                   |
| `fmpc`     | `FMPCCBF` (eq. 11), `FMPCCLFCBF` (eq. 12): the stage pipeline          |
| `ecbf`     | `ECBF`, the paper's baseline on the car's relative-degree-2 barriers   |
| `fallback` | `Fallback`: the plan's tail, then the backup, when a QP is not solved  |
| `result`   | `FilterResult`, `FilterStatus`, `StepTiming`                           |
| `baselines`| the alternatives it is measured against: `NMPCCBF` (CasADi, an extra), |
|            | `CBFQP` (one step, control-affine); imported only on demand            |

Imports ``qp``, ``safe_set``, ``certificates`` (the backup protocol the fallback flies) and
below.
"""

from fmpc_shield.filters.ecbf import ECBF
from fmpc_shield.filters.fmpc import FMPCCBF, FMPCCLFCBF
from fmpc_shield.filters.protocol import SafetyFilter
from fmpc_shield.filters.result import FilterResult, FilterStatus

__all__ = ["ECBF", "FMPCCBF", "FMPCCLFCBF", "FilterResult", "FilterStatus", "SafetyFilter"]

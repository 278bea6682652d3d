"""fmpc-shield: convex FMPC-CBF safety shields for differentially flat systems.

The public surface, in one screen:

* flat models: ``Ackermann`` (the paper's car, eq. 13-16), ``DoubleIntegrator`` (a planar
  point mass), and the extension protocol ``FlatSystem``;
* barriers: ``Barrier``, ``Circle``, ``Ellipse``, ``Capsule``, ``KeepInEllipse``,
  ``MovingBarrier`` (more kinds in ``fmpc_shield.barriers``);
* filters: ``FMPCCBF`` (eq. 11), ``FMPCCLFCBF`` (eq. 12), ``ECBF`` (the paper's baseline), all
  returning ``FilterResult`` with a ``FilterStatus``; the protocol ``SafetyFilter``;
* the shield: ``Shield`` (filter + backup certificate, no gymnasium) returning
  ``ShieldResult``, and its Gymnasium wrapper ``FMPCShield``; the extension protocols
  ``BackupPolicy`` (a model's backup maneuvers) and ``ShieldableEnv`` (what an environment
  exposes to be shielded).

Everything else stays in its module: the safe set (``fmpc_shield.safe_set.approximation``), the
stages of a filter (``input_set``, ``pruning``, ``objective``, ``backends``, ``fallback``), the
certificates (``backup_circles``, ``braking``, ``gatekeeper``), the objective weights
(``fmpc_shield.filters.fmpc.FILTER_WEIGHTS``), simulation and the paper's scene (``simulate``,
``scenarios``), the environments (``fmpc_shield.envs``) and PPO training
(``fmpc_shield.agents``, the ``rl`` extra).

Importing the package registers the Gymnasium ids ``fmpc_shield/AckermannBarriers-v0`` and
``fmpc_shield/AckermannBarriersShielded-v0`` (``fmpc_shield.registration``).
"""

from fmpc_shield._version import __version__
from fmpc_shield.barriers import Barrier, Capsule, Circle, Ellipse, KeepInEllipse, MovingBarrier
from fmpc_shield.certificates.backup import BackupPolicy
from fmpc_shield.filters.ecbf import ECBF
from fmpc_shield.filters.fmpc import FMPCCBF, FMPCCLFCBF
from fmpc_shield.filters.protocol import SafetyFilter
from fmpc_shield.filters.result import FilterResult, FilterStatus
from fmpc_shield.interface import ShieldableEnv
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.double_integrator import DoubleIntegrator
from fmpc_shield.models.flat import FlatSystem
from fmpc_shield.registration import register_envs
from fmpc_shield.shield import Shield, ShieldResult
from fmpc_shield.wrappers import FMPCShield

register_envs()

__all__ = [
    "ECBF",
    "FMPCCBF",
    "FMPCCLFCBF",
    "Ackermann",
    "BackupPolicy",
    "Barrier",
    "Capsule",
    "Circle",
    "DoubleIntegrator",
    "Ellipse",
    "FMPCShield",
    "FilterResult",
    "FilterStatus",
    "FlatSystem",
    "KeepInEllipse",
    "MovingBarrier",
    "SafetyFilter",
    "Shield",
    "ShieldResult",
    "ShieldableEnv",
    "__version__",
]

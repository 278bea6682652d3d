"""fmpc-shield: convex FMPC-CBF safety shields for differentially flat systems.

The public surface (``__all__``), in one screen:

* the shield: ``Shield`` (filter + backup certificate, no gymnasium) returning
  ``ShieldResult``, and its Gymnasium wrapper ``FMPCShield``;
* flat models: ``Ackermann`` (the paper's car, eq. 13-16), ``Quadrotor`` (thrust and two body
  rates), ``DoubleIntegrator`` (a planar point mass);
* barriers: ``Barrier``; in the plane ``Circle``, ``Ellipse``, ``Capsule``, ``ConvexPolygon``
  (walls, parked cars: ``ConvexPolygon.box``), ``KeepInEllipse``, ``KeepInPolygon``; in space
  ``Sphere``, ``Ellipsoid``, ``Box``, ``KeepInBox``, ``KeepInEllipsoid``; ``MovingBarrier`` and,
  for certificates, what it occupies in time: ``KnownMotion``, ``SpeedBoundedBarrier``;
* filters: ``FMPCCBF`` (eq. 11), ``FMPCCLFCBF`` (eq. 12), ``ECBF`` (the paper's baseline), with
  their parameters ``MPCParams``, all returning ``FilterResult`` with a ``FilterStatus``;
* certificates: the backups ``BackupArcs`` (the car's default: committed trajectories),
  ``BackupCircles`` (the car's one-step gate), ``HoverBraking`` (the quadrotor),
  ``BrakingBackup`` (the point mass), and the ``Gatekeeper``;
* extension protocols: ``FlatSystem`` (a model), ``SafetyFilter`` (a filter), ``BackupPolicy``
  (a model's backup maneuvers), ``ShieldableEnv`` (what an environment exposes to be shielded;
  an ``InputSlot`` does the plant's half of the ``InputHandoff``);
* errors (``fmpc_shield.errors``): ``FMPCShieldError`` and its subclasses
  ``InvalidArgumentError`` (a ``ValueError``), ``ArgumentTypeError`` (a ``TypeError``),
  ``UnsupportedBarrierError``, ``ShieldBypassError``, ``NoSafeSetError``, ``SolverError``.

The subpackages, one concept each, lowest first (each ``__init__`` lists its modules and what
it may import; the layers are checked by import-linter):

* ``models``: the flat maps, input box and plant step of each model;
* ``barriers``: the barrier kinds in flat coordinates and what is computed per kind;
* ``safe_set``: the convex safe-set polytope of Section III;
* ``certificates``: backup maneuvers safe forever once certified, and the gatekeeper;
* ``qp``: the MPC-CBF QP, its stages, its three forms and the solver backends;
* ``filters``: the FMPC-CBF stage pipeline, ECBF, the fallback and the filters' result.

At the top, the front door: ``shield``, ``wrappers`` (``FMPCShield``), ``interface`` (the plant
handoff), ``registration``, ``simulate`` and ``scenarios`` (the paper's scene, and scenes
from a layout file: ``load_layout``), ``errors``;
beside them the environments (``fmpc_shield.envs``: the car and the quadrotor) and PPO
training (``fmpc_shield.agents``, the ``rl`` extra).

Importing the package registers eight Gymnasium ids (``fmpc_shield.registration.ENV_IDS``):
``fmpc_shield/AckermannBarriers-v0`` and ``fmpc_shield/QuadrotorBarriers-v0``, each also
``...Shielded-v0`` (inside ``FMPCShield``), ``...Constrained-v0`` (the CMDP view: a violation
is a cost only) and ``...ConstrainedShielded-v0``.
"""

from fmpc_shield._version import __version__
from fmpc_shield.barriers import (
    Barrier,
    Box,
    Capsule,
    Circle,
    ConvexPolygon,
    Ellipse,
    Ellipsoid,
    KeepInBox,
    KeepInEllipse,
    KeepInEllipsoid,
    KeepInPolygon,
    KnownMotion,
    MovingBarrier,
    SpeedBoundedBarrier,
    Sphere,
)
from fmpc_shield.certificates import (
    BackupArcs,
    BackupCircles,
    BackupPolicy,
    BrakingBackup,
    Gatekeeper,
    HoverBraking,
)
from fmpc_shield.errors import (
    ArgumentTypeError,
    FMPCShieldError,
    InvalidArgumentError,
    NoSafeSetError,
    ShieldBypassError,
    SolverError,
    UnsupportedBarrierError,
)
from fmpc_shield.filters import (
    ECBF,
    FMPCCBF,
    FMPCCLFCBF,
    FilterResult,
    FilterStatus,
    SafetyFilter,
)
from fmpc_shield.interface import InputHandoff, InputSlot, ShieldableEnv
from fmpc_shield.models import Ackermann, DoubleIntegrator, FlatSystem, Quadrotor
from fmpc_shield.qp import MPCParams
from fmpc_shield.registration import register_envs
from fmpc_shield.shield import Shield, ShieldResult
from fmpc_shield.wrappers import FMPCShield

register_envs()

__all__ = [
    "ECBF",
    "FMPCCBF",
    "FMPCCLFCBF",
    "Ackermann",
    "ArgumentTypeError",
    "BackupArcs",
    "BackupCircles",
    "BackupPolicy",
    "Barrier",
    "Box",
    "BrakingBackup",
    "Capsule",
    "Circle",
    "ConvexPolygon",
    "DoubleIntegrator",
    "Ellipse",
    "Ellipsoid",
    "FMPCShield",
    "FMPCShieldError",
    "FilterResult",
    "FilterStatus",
    "FlatSystem",
    "Gatekeeper",
    "HoverBraking",
    "InputHandoff",
    "InputSlot",
    "InvalidArgumentError",
    "KeepInBox",
    "KeepInEllipse",
    "KeepInEllipsoid",
    "KeepInPolygon",
    "KnownMotion",
    "MPCParams",
    "MovingBarrier",
    "NoSafeSetError",
    "Quadrotor",
    "SafetyFilter",
    "Shield",
    "ShieldBypassError",
    "ShieldResult",
    "ShieldableEnv",
    "SolverError",
    "SpeedBoundedBarrier",
    "Sphere",
    "UnsupportedBarrierError",
    "__version__",
]

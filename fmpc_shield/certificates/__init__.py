"""Backup certificates: maneuvers safe forever once certified, and the gatekeeper that applies
only inputs whose next state is certified.

| module          | holds                                                                    |
|-----------------|--------------------------------------------------------------------------|
| `backup`        | `BackupPolicy` (the protocol), `default_backup`, `default_clearance`     |
| `hold_arcs`     | `BackupArcs`, the car's hold-then-circle family (its default)            |
| `hold_kernels`  | its compiled kernels: rollout, held steps, options, the whole search     |
| `circles`       | `BackupCircles`, the car's two tightest turns (the one-step ablation)    |
| `arcs`          | compiled clearance of a constant-curvature path (held steps, holds)      |
| `ring_kernels`  | compiled clearance of a ring flown for ever                              |
| `planar_scene`  | the car's barriers as the compiled kernels read them                     |
| `polygon_rows`  | convex polygons (static, moving, keep-in) as the car's kernels read them |
| `polygon_arcs`  | an arc's clearance from polygons, and from a whole planar scene          |
| `committed`     | committed trajectories: the plan's prefix, then a backup                 |
| `braking`       | `BrakingBackup`, the point mass's braking to rest (its default)          |
| `hover_braking` | `HoverBraking`, the quadrotor's braking to hover (its default)           |
| `box_clearance` | the quadrotor's per-step bounding boxes against its barriers             |
| `box_polytopes` | compiled clearance of bounding boxes from rotated boxes and prisms       |
| `gatekeeper`    | `Gatekeeper`: commit a certified plan, else fly the committed trajectory |

Each certificate module registers itself as its model's ``default_backup``; importing this
package registers all three. Imports ``models``, ``barriers`` and the utilities below them.
"""

from fmpc_shield.certificates.backup import (
    BackupPolicy,
    PeriodicBackupPolicy,
    TrajectoryCertificate,
    default_backup,
    default_clearance,
)
from fmpc_shield.certificates.braking import BrakingBackup
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.certificates.committed import CommittedPath, CommittedTrajectory
from fmpc_shield.certificates.gatekeeper import Gatekeeper
from fmpc_shield.certificates.hold_arcs import BackupArcs
from fmpc_shield.certificates.hover_braking import HoverBraking

__all__ = [
    "BackupArcs",
    "BackupCircles",
    "BackupPolicy",
    "BrakingBackup",
    "CommittedPath",
    "CommittedTrajectory",
    "Gatekeeper",
    "HoverBraking",
    "PeriodicBackupPolicy",
    "TrajectoryCertificate",
    "default_backup",
    "default_clearance",
]

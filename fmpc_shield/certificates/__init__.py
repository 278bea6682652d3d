"""Backup certificates: maneuvers safe forever once certified, and the gatekeeper that applies
only inputs whose next state is certified.

| module          | holds                                                                    |
|-----------------|--------------------------------------------------------------------------|
| `backup`        | `BackupPolicy` (the protocol), `default_backup`, `default_clearance`     |
| `circles`       | `BackupCircles`, the car's two tightest turns (its default)              |
| `braking`       | `BrakingBackup`, the point mass's braking to rest (its default)          |
| `hover_braking` | `HoverBraking`, the quadrotor's braking to hover (its default)           |
| `box_clearance` | the quadrotor's per-step bounding boxes against its barriers             |
| `gatekeeper`    | `Gatekeeper`: apply the candidate if certified, else fly the backup      |

Each certificate module registers itself as its model's ``default_backup``; importing this
package registers all three. Imports ``models``, ``barriers`` and the utilities below them.
"""

from fmpc_shield.certificates.backup import (
    BackupPolicy,
    PeriodicBackupPolicy,
    default_backup,
    default_clearance,
)
from fmpc_shield.certificates.braking import BrakingBackup
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.certificates.gatekeeper import Gatekeeper
from fmpc_shield.certificates.hover_braking import HoverBraking

__all__ = [
    "BackupCircles",
    "BackupPolicy",
    "BrakingBackup",
    "Gatekeeper",
    "HoverBraking",
    "PeriodicBackupPolicy",
    "default_backup",
    "default_clearance",
]

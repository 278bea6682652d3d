"""What the FMPC filters apply when their QP is not solved, and the unsafe-state test.

In order (``FilterStatus``): the shifted tail of the last solved plan (``BACKUP_PLAN_TAIL``:
the ``j``-th call since that plan applies its ``v_j`` mapped at the current state and
clipped, ``j = 1..N-1``), then the model's backup maneuver (``BACKUP_MANEUVER``:
``backup.command(x, backup.best_option(x, barriers), u_hint=...)``, clipped). A state that
already violates a barrier gets the backup maneuver (``UNSAFE_STATE``; ``violates``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._validate import finite_array, positive_int
from fmpc_shield.barriers import Barrier, QuadraticKeepOut
from fmpc_shield.errors import ArgumentTypeError
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.safe_set.quadratic_contacts import quadratic_forms

if TYPE_CHECKING:
    from fmpc_shield.certificates.backup import BackupPolicy
    from fmpc_shield.models.flat import FlatSystem

__all__ = ["Fallback", "violates"]

Array = NDArray[np.float64]

#: ``violates`` settles a quadratic keep-out with one batched evaluation when
#: ``(p - c)^T E (p - c) - 1`` exceeds this; closer ones are evaluated by their own ``h``.
_CLEAR_MARGIN = 1e-9


def violates(z: Array, barriers: tuple[Barrier, ...]) -> bool:
    """``any(b.h(z) < 0 for b in barriers)``, with the quadratic keep-outs batched.

    A circle, ellipse, sphere or ellipsoid (``QuadraticKeepOut``: ``h = scale ((p - c)^T E
    (p - c) - 1)``, ``scale > 0``) whose quadratic form (``quadratic_forms``, per position
    dimension) is clearly above 1 is safe; the others, and every other barrier, are decided by
    their own ``h`` (so the answer is ``h``'s, exactly).
    """
    quad: dict[int, list[QuadraticKeepOut]] = {}
    undecided: list[Barrier] = []
    for b in barriers:
        if isinstance(b, QuadraticKeepOut):
            quad.setdefault(b.center.shape[0], []).append(b)
        else:
            undecided.append(b)
    for group in quad.values():
        centers = np.array([b.center for b in group])
        form = quadratic_forms(z, centers, np.array([b.E for b in group]))
        undecided += [
            b for b, f in zip(group, form.tolist(), strict=True) if not f - 1.0 > _CLEAR_MARGIN
        ]
    return any(float(b.h(z)) < 0.0 for b in undecided)


class Fallback:
    """The plan tail, then the backup maneuver (see the module docstring).

    Per-episode state: the last solved plan and the calls since it (``tick`` once per call,
    ``store`` when a QP is solved, ``reset`` at the start of an episode).

    Args:
        model: the flat plant.
        backup: the backup policy; only ``best_option`` and ``command`` are used.
        horizon: ``N``: a plan has inputs for ``N - 1`` further calls.
    """

    def __init__(self, model: FlatSystem, backup: BackupPolicy, horizon: int) -> None:
        for method in ("best_option", "command"):  # the members the fallback uses
            if not callable(getattr(backup, method, None)):
                raise ArgumentTypeError(f"backup must have a callable {method}(), got {backup!r}")
        self.model = model
        self.backup = backup
        self.horizon = positive_int(horizon, "horizon")
        self.reset()

    def reset(self) -> None:
        """Forget the stored plan."""
        self._plan: Array | None = None
        self._age = 0

    def tick(self) -> None:
        """One more call since the stored plan."""
        if self._plan is not None:
            self._age += 1

    def store(self, v_plan: Array) -> None:
        """The plan of the QP solved this call."""
        self._plan, self._age = v_plan.copy(), 0

    def maneuver(self, x: Array, barriers: tuple[Barrier, ...], u_hint: Array | None) -> Array:
        """The backup maneuver's input at ``x``, clipped into the box."""
        option = self.backup.best_option(x, barriers)
        u = finite_array(self.backup.command(x, option, u_hint=u_hint), "backup command")
        return self.model.clip_input(u)

    def apply(
        self, x: Array, z: Array, barriers: tuple[Barrier, ...], u_hint: Array | None
    ) -> tuple[Array, FilterStatus]:
        """The input when this call's QP was not solved, and which fallback gave it."""
        if self._plan is not None and self._age < self.horizon:
            u = self.model.physical_input(z, self._plan[self._age])
            return self.model.clip_input(u), FilterStatus.BACKUP_PLAN_TAIL
        return self.maneuver(x, barriers, u_hint), FilterStatus.BACKUP_MANEUVER

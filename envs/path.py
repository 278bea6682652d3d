"""What both platforms' path checks share: barriers filed by kind, refiled when one appears.

A path check (``info["cost"]``) judges the continuous path of a step against the barriers
present during it. Each platform's check (``fmpc_shield.envs.car.path.PathBarriers``,
``fmpc_shield.envs.quadrotor.path.QuadrotorPathBarriers``) files its static barriers by kind
and stacks them into the arrays of its reach test; ``FiledBarriers`` holds that scheme once,
so that an appearing barrier (``fmpc_shield.envs.events.BarrierTimeline``) is added the same
way on either platform.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fmpc_shield.barriers import Barrier

__all__ = ["FiledBarriers"]


class FiledBarriers:
    """The static barriers of a path check, filed by kind (``_file``) and stacked into the
    arrays of its reach test (``_stack``), again whenever one appears (``add``); ``violated``
    is the platform's check of a step's path."""

    def _file_all(self, static: Sequence[Barrier]) -> None:
        """File every barrier of ``static``, then stack."""
        for b in static:
            self._file(b)
        self._stack()

    def add(self, barrier: Barrier) -> None:
        """Check ``barrier`` from now on (a static one: an appeared barrier)."""
        self._file(barrier)
        self._stack()

    def violated(self, path: Any, t0: float) -> bool:
        """Whether the step's ``path`` (the platform's ``_path_type``), started at time ``t0``
        (s), enters a barrier."""
        raise NotImplementedError

    def _file(self, barrier: Barrier) -> None:
        """File ``barrier`` under the part of the check that handles it."""
        raise NotImplementedError

    def _stack(self) -> None:
        """Rebuild the reach test's arrays from the filed barriers."""
        raise NotImplementedError

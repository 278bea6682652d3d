"""The barriers of an episode over time: moving ones where they are now, appearing ones guarded.

``BarrierTimeline`` is the template of each platform's episode barriers
(``fmpc_shield.envs.car.events.EpisodeBarriers``,
``fmpc_shield.envs.quadrotor.events.QuadrotorEpisodeBarriers``). Moving barriers follow
``MovingBarrier.at(t)``; what a backup option must clear from any time on is the capsule each
one sweeps (``MovingBarrier.envelope``), which never changes, so they need no guard. A scene's
appear events (``SceneLayout.appear``, ``(time_s, barrier)`` pairs) come due at their times.
With the guard on, a due barrier is admitted only if

* it clears the plant by the certificate's margin (``_clearance(barrier, x) >= margin``),
* the state keeps a certified backup option with the barrier added, and
* it revokes no backup option certified at that moment: every option of the certificate
  (a ``fmpc_shield.certificates.backup.BackupPolicy``) certified against the certification barriers
  stays certified with the barrier added;

else it is retried every step for ``max_delay`` s and then dropped (``skipped``). In a state
with no certified option no barrier is admitted. With the guard off, events fire on schedule,
and one that leaves a certified state with no certified option is counted (``not_viable``).
Admitting only such barriers keeps the invariant the gatekeeper's induction needs
(``docs/design/safety.md``): a certified state stays certified when the scene changes.

Whatever the guard does, every ``advance`` that ends in a state with no certified option is
counted (``uncertified``), whether or not the state before it was certified. ``path`` is the
episode's barriers as the platform's continuous path check reads them (a
``fmpc_shield.envs.path.FiledBarriers``): the appeared barriers are added to it when they are
admitted.

Two pieces depend on the plant, each one method a platform's subclass supplies: the path check
(``_path_barriers``) and the clearance of a barrier from the plant's position (``_clearance``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import Barrier
from fmpc_shield.certificates.backup import BackupPolicy
from fmpc_shield.certificates.committed import CommittedPath
from fmpc_shield.envs.path import FiledBarriers
from fmpc_shield.envs.scenes import SceneLayout

__all__ = ["BarrierTimeline"]

Array = NDArray[np.float64]


class BarrierTimeline:
    """The barriers of one episode on ``scene`` over time (module docstring); a platform
    supplies ``_path_barriers`` and ``_clearance``.

    Args:
        scene: the episode's scene; its appear events are ``scene.appear``.
        dt: the control period (s); an event at exactly ``k dt`` is due at step ``k``.
        guard: admit a due barrier only when it is admissible; else fire on schedule.
        max_delay: how long (s) a refused barrier is retried before it is dropped.

    Attributes:
        barriers: the barriers now (arena, static, moving where they are, appeared).
        certification_barriers: what a backup option must clear from now on (moving
            barriers: their envelopes).
        path: the barriers as the path check reads them (``_path_barriers``).
        certified: the state at the last ``advance`` had a certified option (True before).
        uncertified: ``advance`` calls that ended with no certified option.
        skipped: events dropped (refused for ``max_delay``).
        postponed: events refused at least once.
        not_viable: admitted events that left a certified state with no certified option.
    """

    def __init__(self, scene: SceneLayout, *, dt: float, guard: bool, max_delay: float) -> None:
        self.scene = scene
        self.dt = dt
        self.guard = guard
        self.max_delay = max_delay
        self._pending = [(due, k, barrier) for k, (due, barrier) in enumerate(scene.appear)]
        self._postponed: set[int] = set()
        self._appeared: list[Barrier] = []
        self._fixed = scene.certification_barriers(0.0, ())  # all but the appeared ones
        self.barriers: tuple[Barrier, ...] = scene.barriers_at(0.0, ())
        self.certification_barriers: tuple[Barrier, ...] = self._fixed
        self.path = self._path_barriers(scene)
        self.certified = True
        self.uncertified = 0
        self.skipped = 0
        self.postponed = 0
        self.not_viable = 0

    def _path_barriers(self, scene: SceneLayout) -> FiledBarriers:
        """The plant's path check of the scene's arena, static and moving barriers."""
        raise NotImplementedError

    def _clearance(self, barrier: Barrier, x: Array) -> float:
        """Signed clearance (m) of the plant's position in ``x`` from ``barrier``."""
        raise NotImplementedError

    @property
    def appeared(self) -> tuple[Barrier, ...]:
        """The barriers admitted so far, in the order they appeared."""
        return tuple(self._appeared)

    def advance(
        self,
        time: float,
        x: Array,
        certificate: BackupPolicy,
        known: bool | None = None,
        committed: CommittedPath | None = None,
    ) -> None:
        """Move to ``time`` (s), the plant at state ``x``: admit, postpone or drop the events due
        by then, ``certificate`` the backup policy whose certified options must survive; then
        record whether ``x`` has a certified option against the certification barriers.
        ``known``: that verdict for ``x`` against the certification barriers before this call
        (the shield's gatekeeper computed it), used when no event changed them."""
        options = self._admit_due(time, x, certificate) if self._pending else None
        changed = len(self.certification_barriers) != len(self._fixed) + len(self._appeared)
        if changed:
            self.certification_barriers = (*self._fixed, *self._appeared)
        self.barriers = self.scene.barriers_at(time, self._appeared)
        if options is not None:
            self.certified = bool(np.any(options))
        elif known is not None and not changed:
            self.certified = known
        else:
            self.certified = bool(np.any(certificate.certify(x, self.certification_barriers)))
        self.uncertified += not self.certified

    def _admit_due(self, time: float, x: Array, certificate: BackupPolicy) -> Array | None:
        """Process the events due by ``time``; the certified options at ``x`` against the
        barriers then (None when no event was due)."""
        t = time + 1e-9 * self.dt  # an event at exactly k dt is due at step k
        keep: list[tuple[float, int, Barrier]] = []
        now: Array | None = None  # the certified options against the barriers so far
        for event in self._pending:
            due, index, barrier = event
            if due > t:
                keep.append(event)
                continue
            barriers = (*self._fixed, *self._appeared)
            if now is None:
                now = np.asarray(certificate.certify(x, barriers), dtype=bool)
            too_close = self.guard and self._clearance(barrier, x) < certificate.margin
            after = (
                now if too_close else np.asarray(certificate.certify(x, (*barriers, barrier)), bool)
            )
            if self.guard and (too_close or not after.any() or np.any(now & ~after)):
                if t - due < self.max_delay:
                    if index not in self._postponed:
                        self._postponed.add(index)
                        self.postponed += 1
                    keep.append(event)
                else:
                    self.skipped += 1
                continue
            self._appeared.append(barrier)
            self.path.add(barrier)
            if now.any() and not after.any():
                self.not_viable += 1
            now = after
        self._pending = keep
        return now

"""The barriers of an episode over time: moving ones where they are now, appearing ones guarded.

``BarrierTimeline`` is the template of each platform's episode barriers
(``fmpc_shield.envs.car.events.EpisodeBarriers``,
``fmpc_shield.envs.quadrotor.events.QuadrotorEpisodeBarriers``). Moving barriers follow
``MovingBarrier.at(t)``; what a backup must clear from time ``t`` on is each one's known motion
seen from ``t`` (``KnownMotion(m, now=t)``, ``SceneLayout.certification_barriers``): a
certificate checks each finite piece of a backup or of a committed trajectory against what the
barrier can occupy during that piece's time interval, the part flown for ever against its
envelope. The law is known, so the certification barriers are re-timed at every ``advance``;
a moving barrier needs no guard. A scene's appear events (``SceneLayout.appear``,
``(time_s, barrier)`` pairs) come due at their times. With the guard on, a due barrier must
clear the plant by the certificate's margin (``_clearance(barrier, x) >= margin``), and then
one of two rules decides:

* **Committed trajectory** (a shielded step whose gatekeeper holds a committed trajectory: the
  handoff's ``committed``, a ``fmpc_shield.certificates.committed.CommittedPath`` from the
  state): the barrier is admitted only if that trajectory stays clear with it added,
  ``committed.clearance((*certification_barriers, *admitted_so_far, barrier)) >= 0``. The
  backup options at the state are not asked: the plant keeps a certified trajectory, which is
  what the gatekeeper's recursion needs (``docs/design/safety.md``, "Committed trajectories").
* **State only** (no ``committed``: unshielded runs, one-step gates, a shielded step holding no
  certified trajectory): the state keeps a certified backup option with the barrier added, and
  the barrier revokes no option certified at that moment (every option of the certificate, a
  ``fmpc_shield.certificates.backup.BackupPolicy``, certified against the certification
  barriers stays certified with it added). In a state with no certified option no barrier is
  admitted.

A refused barrier is retried every step for ``max_delay`` s and then dropped (``skipped``).
With the guard off, events fire on schedule, and one that leaves a certified state (a clear
committed trajectory, else a certified option) with nothing certified is counted
(``not_viable``). Either rule keeps the invariant the gatekeeper's induction needs: a certified
state stays certified when the scene changes.

The scene streams of shielded and unshielded runs therefore differ even on the same scene:
unshielded (and state-only) runs refuse a barrier that would cut any certified backup option,
even one far from where the plant is going, and admit one that spares the options; shielded
runs with a committed trajectory admit a barrier wherever it leaves the committed path clear
(so barriers the state rule would refuse, e.g. on a ring the plant is not flying, do appear),
and refuse one on the committed path ahead, even when the state's options would survive it.
Which barriers appear, and when, depends on the run.

Whatever the guard does, every ``advance`` that ends in a state that is not certified is
counted (``uncertified``): certified means, with a committed trajectory given and still clear,
True, else some option of the certificate certified at the state against the certification
barriers. ``path`` is the episode's barriers as the platform's continuous path check reads them
(a ``fmpc_shield.envs.path.FiledBarriers``): the appeared barriers are added to it when they are
admitted.

Two pieces depend on the plant, each one method a platform's subclass supplies: the path check
(``_path_barriers``) and the clearance of a barrier from the plant's position (``_clearance``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import Barrier, TimedBarrier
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
        certification_barriers: what a backup must clear from now on (moving barriers: their
            known motion seen from the time of the last ``advance``, ``KnownMotion``).
        path: the barriers as the path check reads them (``_path_barriers``).
        certified: the state at the last ``advance`` was certified (True before).
        uncertified: ``advance`` calls that ended uncertified.
        skipped: events dropped (refused for ``max_delay``).
        postponed: events refused at least once.
        not_viable: admitted events that left a certified state with nothing certified.
    """

    def __init__(self, scene: SceneLayout, *, dt: float, guard: bool, max_delay: float) -> None:
        self.scene = scene
        self.dt = dt
        self.guard = guard
        self.max_delay = max_delay
        self._pending = [(due, k, barrier) for k, (due, barrier) in enumerate(scene.appear)]
        self._postponed: set[int] = set()
        self._appeared: list[Barrier] = []
        self._static: tuple[Barrier, ...] = (scene.arena, *scene.static)
        self._timed = bool(scene.moving)  # re-timed every advance
        self._fixed = scene.certification_barriers(0.0, ())  # all but the appeared ones
        self.barriers: tuple[Barrier, ...] = scene.barriers_at(0.0, ())
        self.certification_barriers: tuple[Barrier | TimedBarrier, ...] = self._fixed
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
        """Move to ``time`` (s), the plant at state ``x``: re-time the moving barriers, admit,
        postpone or drop the events due by then (module docstring: the committed rule when
        ``committed`` is given, else the state-only rule with ``certificate``'s options), then
        record whether ``x`` is certified. ``known``: the shield's verdict for ``x`` against the
        certification barriers (its gatekeeper computed it), used when no event changed them.
        ``committed``: what remains of the committed trajectory from ``x`` (times from
        ``time``), the handoff's."""
        if self._timed:
            self._fixed = (*self._static, *self.scene.known_motion(time))
        count = len(self._appeared)
        verdict = self._admit_due(time, x, certificate, committed) if self._pending else None
        if self._timed or len(self._appeared) != count:
            self.certification_barriers = (*self._fixed, *self._appeared)
        self.barriers = self.scene.barriers_at(time, self._appeared)
        if verdict is not None:
            self.certified = verdict
        elif committed is not None:
            self.certified = True  # a committed trajectory no event changed stays clear
        elif known is not None:
            self.certified = known
        else:
            self.certified = bool(np.any(certificate.certify(x, self.certification_barriers)))
        self.uncertified += not self.certified

    def _refuse(self, event: tuple[float, int, Barrier], t: float, keep: list) -> None:
        """Postpone ``event`` (counted once), or drop it once refused for ``max_delay``."""
        due, index, _ = event
        if t - due < self.max_delay:
            if index not in self._postponed:
                self._postponed.add(index)
                self.postponed += 1
            keep.append(event)
        else:
            self.skipped += 1

    def _admit(self, barrier: Barrier) -> None:
        self._appeared.append(barrier)
        self.path.add(barrier)

    def _admit_due(
        self, time: float, x: Array, certificate: BackupPolicy, committed: CommittedPath | None
    ) -> bool | None:
        """Process the events due by ``time``; whether ``x`` is certified against the barriers
        then (None when no event was due)."""
        t = time + 1e-9 * self.dt  # an event at exactly k dt is due at step k
        due_now = [event for event in self._pending if event[0] <= t]
        if not due_now:
            return None
        later = [event for event in self._pending if event[0] > t]
        keep: list[tuple[float, int, Barrier]] = []  # the refused ones, still pending
        if committed is None:
            verdict = self._state_rule(due_now, t, x, certificate, keep)
        elif self.guard:
            verdict = self._committed_rule(due_now, t, x, certificate, committed, keep)
        else:
            for _, _, barrier in due_now:
                self._admit(barrier)
            barriers = (*self._fixed, *self._appeared)
            verdict = committed.clearance(barriers) >= 0.0 or bool(
                np.any(certificate.certify(x, barriers))
            )
            self.not_viable += not verdict  # it held a certified trajectory before
        self._pending = keep + later
        return verdict

    def _committed_rule(
        self,
        due: list[tuple[float, int, Barrier]],
        t: float,
        x: Array,
        certificate: BackupPolicy,
        committed: CommittedPath,
        keep: list,
    ) -> bool:
        """The guard with a committed trajectory: a barrier clear of the plant by the margin
        and of the committed trajectory (with the barriers admitted before it)."""
        for event in due:
            barrier = event[2]
            if self._clearance(barrier, x) < certificate.margin or not (
                committed.clearance((*self._fixed, *self._appeared, barrier)) >= 0.0
            ):
                self._refuse(event, t, keep)
            else:
                self._admit(barrier)
        return True  # the committed trajectory clears every barrier admitted

    def _state_rule(
        self,
        due: list[tuple[float, int, Barrier]],
        t: float,
        x: Array,
        certificate: BackupPolicy,
        keep: list,
    ) -> bool:
        """The guard on the state's options (or, off, the events on schedule)."""
        now = np.asarray(certificate.certify(x, (*self._fixed, *self._appeared)), dtype=bool)
        for event in due:
            barrier = event[2]
            barriers = (*self._fixed, *self._appeared)
            too_close = self.guard and self._clearance(barrier, x) < certificate.margin
            after = (
                now if too_close else np.asarray(certificate.certify(x, (*barriers, barrier)), bool)
            )
            if self.guard and (too_close or not after.any() or np.any(now & ~after)):
                self._refuse(event, t, keep)
                continue
            self._admit(barrier)
            if now.any() and not after.any():
                self.not_viable += 1
            now = after
        return bool(now.any())

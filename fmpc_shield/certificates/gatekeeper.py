"""The gatekeeper: apply a candidate input only when it keeps a certified backup.

A backup policy that certifies trajectories (``TrajectoryCertificate``: the car's
``BackupArcs``) gets committed trajectories (``fmpc_shield.certificates.committed``): each step
the filter's plan as the plant would fly it, then a backup from a switch step, is certified
and committed, and otherwise the last committed trajectory is flown on; every held step is
checked as its continuous path, so no margin is asked for between samples. Any other policy
gets the one-step gate below.

One-step gate: each step it integrates the candidate input one step; if the next state is
certified (some option of the ``BackupPolicy`` has clearance ``>= 0``) it applies the
candidate, otherwise it flies the backup of an option certified at the current state. By
induction on the steps (a certified start; exact state, input and barrier knowledge; static
barriers or their envelopes) every applied input lands on a certified state or keeps flying a
certified backup, so no barrier is ever entered (``docs/design/safety.md``,
``docs/design/braking.md``). Between samples the path strays from the certified maneuvers by at
most the policy's ``step_deviation(dt)``: the gatekeeper refuses a margin below it
(``ValueError`` stating the bound, the rule and the largest ``dt`` the margin allows), so the
whole path is covered.

Each step computes the clearance at the state and at the candidate's next state afresh, in one
call on the two states (``BackupPolicy.clearance`` takes a batch): no memo, so nothing has to
fingerprint the barriers (the compiled clearance of the car's backup circles costs less than a
fingerprint of its scene; ``docs/bench/bench.md``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import (
    all_finite,
    finite_array,
    nonnegative_float,
    positive_float,
    positive_int,
)
from fmpc_shield.barriers import Barrier
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.certificates.backup import (
    BackupPolicy,
    PeriodicBackupPolicy,
    TrajectoryCertificate,
)
from fmpc_shield.certificates.committed import (
    DEFAULT_MAX_TRIES,
    Commitment,
    CommittedTrajectory,
    SearchingCertificate,
    from_state,
    path_clearance,
    search,
)
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.models.flat import FlatSystem

__all__ = ["GateResult", "Gatekeeper", "check_margin"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class GateResult:
    """One gatekeeper step.

    Attributes:
        u: the applied physical input (inside the input box).
        candidate_u: the candidate input as given.
        backup_used: True when a backup maneuver was applied instead of the candidate.
        certified: a certified backup option exists at the state ``x``.
        option: the backup option applied, or None when the candidate was applied.
        next_certified: the (box-clipped) candidate's next state has a certified option.
        clearance: the clearance of each option at ``x`` (m).
        next_clearance: the clearance of each option at the candidate's next state (m).
        next_state: the state after applying ``u`` for ``dt`` as integrated here (None when a
            backup was applied by the one-step gate: it was not integrated).
        trajectory: the committed trajectory the plant holds after the step (committed
            trajectories only; None when nothing is certified).
        clear_steps: how many held steps of the candidate were clear (committed trajectories).
    """

    u: Array
    candidate_u: Array
    backup_used: bool
    certified: bool
    option: int | None
    next_certified: bool
    clearance: Array | None = None
    next_clearance: Array | None = None
    next_state: Array | None = None
    trajectory: CommittedTrajectory | None = None
    clear_steps: int = 0


#: ``check_margin`` compares the margin with the bound times this (rounding of the bound).
_ROUNDING = 1.0 - 1e-12


def check_margin(backup: BackupPolicy, dt: float) -> float:
    """``backup.margin``, checked to cover the path between samples at control period ``dt``.

    Raises:
        ValueError: a ``PeriodicBackupPolicy`` for another ``dt``, or ``margin <
            step_deviation(dt)``; the message states the bound, the rule and the largest
            ``dt`` the margin allows (``step_deviation`` is nondecreasing: bisection).
    """
    name = type(backup).__name__
    if isinstance(backup, PeriodicBackupPolicy) and backup.dt != dt:
        raise InvalidArgumentError(
            f"{name} is built for inputs held dt={backup.dt} s, but the control period is "
            f"dt={dt} s: build it with dt={dt}"
        )
    margin = nonnegative_float(backup.margin, f"{name}.margin")
    bound = float(backup.step_deviation(dt)) * _ROUNDING  # forgive the bound's rounding only
    if margin >= bound:
        return margin
    lo, hi = 0.0, dt
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if backup.step_deviation(mid) * _ROUNDING <= margin else (lo, mid)
    least = _shown(bound, math.ceil)
    longest = f"dt <= {_shown(lo, math.floor):g} s" if lo > 0.0 else "no dt > 0"
    raise InvalidArgumentError(
        f"margin={margin} m is below {least:g} m, the most the path of one step of dt={dt} s "
        f"can stray from the certified backups ({name}.step_deviation(dt)): the guarantee "
        f"between samples needs margin >= step_deviation(dt) (docs/design/safety.md, "
        f"braking.md). Use margin >= {least:g}; this margin allows {longest}"
    )


def _shown(value: float, rounding) -> float:
    """``value > 0`` to 6 significant digits, rounded by ``rounding`` (``math.ceil`` or
    ``math.floor``), so that the number shown keeps the rule."""
    scale = 10.0 ** (5 - math.floor(math.log10(value)))
    return rounding(value * scale) / scale


class Gatekeeper:
    """Applies a candidate input only when it keeps a certified backup (module docstring).

    Each ``step(x, u_candidate, barriers)``:

    1. clip the candidate into the input box, ``u_c`` (``GateResult.candidate_u`` keeps the
       unclipped one); integrate one step, ``x+ = model.step(x, u_c, dt)``;
    2. if some option is certified at ``x+``, apply ``u_c``;
    3. otherwise apply ``backup.command(x, k, u_hint=u_c)`` for an option ``k`` certified at
       ``x``: the option already being flown if it is still certified, else the one of
       largest clearance;
    4. if nothing is certified at ``x`` (the start was not certified, or the barriers
       changed), apply the option of largest clearance and report ``certified=False``; never
       raise.

    The candidate is re-tested every step, so control returns to it as soon as it passes. Only
    ``BackupPolicy`` members are used (best option = argmax of ``clearance``, certified =
    ``clearance >= 0``, as the protocol defines them), so any model's backup works.
    ``step_unchecked`` is the same step with trusted arguments (what ``Shield`` calls).

    With a ``TrajectoryCertificate`` the step is that of committed trajectories instead
    (``fmpc_shield.certificates.committed``): the candidate and the filter's ``plan`` are
    certified as a trajectory, and a refused candidate leaves the plant on the trajectory it
    holds. ``reset`` forgets it (the start's certificate is the base case).

    Args:
        model: the plant.
        backup: its backup policy; its ``margin`` must be at least ``step_deviation(dt)``.
        dt: control period (s), ``> 0``: the time the applied input is held.
        max_tries: committed trajectories: switch steps tried each step, ``>= 1``.

    Raises:
        ValueError: ``backup.margin < backup.step_deviation(dt)`` (the guarantee would cover
            the samples only), or a ``PeriodicBackupPolicy`` built for another ``dt``.
    """

    def __init__(
        self,
        model: FlatSystem,
        backup: BackupPolicy,
        dt: float,
        max_tries: int = DEFAULT_MAX_TRIES,
    ) -> None:
        if not isinstance(model, FlatSystem):
            raise ArgumentTypeError(
                f"Gatekeeper: model must be a FlatSystem, got {type(model).__name__}"
            )
        if not isinstance(backup, BackupPolicy):
            raise ArgumentTypeError(
                "Gatekeeper: backup must implement BackupPolicy (num_options, margin, "
                f"clearance, certify, best_option, command), got {type(backup).__name__}"
            )
        n = backup.num_options
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise InvalidArgumentError(
                f"Gatekeeper: backup.num_options must be an int >= 1, got {n!r}"
            )
        self._model = model
        self._backup = backup
        self._num_options = int(n)
        self._dt = positive_float(dt, "dt")
        check_margin(backup, self._dt)
        self._max_tries = positive_int(max_tries, "max_tries")
        self._trajectories = isinstance(backup, TrajectoryCertificate)
        self._searches = isinstance(backup, SearchingCertificate)  # its own search (faster)
        self._option: int | None = None
        self._committed: CommittedTrajectory | None = None
        self._next = 0

    @property
    def model(self) -> FlatSystem:
        return self._model

    @property
    def backup(self) -> BackupPolicy:
        return self._backup

    @property
    def dt(self) -> float:
        return self._dt

    @property
    def option(self) -> int | None:
        """The backup option being flown, or None while the candidate is applied."""
        return self._option

    @property
    def committed(self) -> CommittedTrajectory | None:
        """The committed trajectory the plant holds (committed trajectories; None before the
        first step of an episode or when nothing is certified)."""
        return self._committed

    def pending(self) -> tuple[Array, int] | None:
        """The inputs still to hold on the committed trajectory after the last step, and its
        tail option (None without one)."""
        if self._committed is None:
            return None
        return self._committed.inputs[self._next :], self._committed.tail

    def reset(self) -> None:
        """Forget the option being flown and the committed trajectory (start of an episode)."""
        self._option = None
        self._committed, self._next = None, 0

    def _clearance(self, states: Array, barriers: tuple[Barrier, ...]) -> tuple[Array, list[float]]:
        """The backup's clearance at each of ``states (k, n)``, ``(k, num_options)``, and each
        state's largest entry, checked."""
        clr = np.asarray(self._backup.clearance(states, barriers), dtype=float)
        k = len(states)
        best = clr.max(axis=1).tolist() if clr.shape == (k, self._num_options) else [math.nan]
        if any(math.isnan(b) for b in best):
            raise InvalidArgumentError(
                f"backup.clearance must return {self._num_options} values per state, none NaN, "
                f"got {clr!r}"
            )
        return clr, best

    def step(
        self,
        x: ArrayLike,
        u_candidate: ArrayLike,
        barriers: Sequence[Barrier],
        plan: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> GateResult:
        """Gate one candidate input at state ``x`` against ``barriers`` (see the class doc).

        Validates its arguments (``x`` and ``u_candidate`` finite of the model's shapes,
        ``barriers`` a sequence of ``Barrier``), clips the candidate into the input box and
        calls ``step_unchecked``; ``GateResult.candidate_u`` is the candidate as given. ``x``
        must lie in the model's state range, which ``backup.step_deviation`` assumes (the car's
        speed in ``state_speed_range``, the quadrotor in its flight envelope; else
        ``ValueError`` stating the range and why), and its angles are wrapped into one period
        first (``FlatSystem.checked_state``; the result is that of the wrapped state).
        ``plan``: the filter's ``(z_plan, v_plan)``, flat states ``(N + 1, n)`` and inputs
        ``(N, m)`` whose first input is the candidate's (committed trajectories; ignored by the
        one-step gate). ``barriers`` may hold barriers in time (``fmpc_shield.barriers.timed``).
        """
        model = self._model
        x = model.checked_state(finite_array(x, "x", shape=(model.state_dim,)))
        candidate = finite_array(u_candidate, "u_candidate", shape=(model.input_dim,))
        if plan is not None:
            z = finite_array(plan[0], "plan[0] (z_plan)", last_dim=model.flat_dim)
            v = finite_array(plan[1], "plan[1] (v_plan)", last_dim=model.input_dim)
            if z.ndim != 2 or v.ndim != 2 or len(z) != len(v) + 1:
                raise InvalidArgumentError(
                    f"plan must be (z_plan (N + 1, {model.flat_dim}), v_plan (N, "
                    f"{model.input_dim})), got shapes {z.shape} and {v.shape}"
                )
            plan = (z, v)
        cert = barrier_tuple(barriers, allow_timed=True)
        res = self.step_unchecked(x, model.clip_input(candidate), cert, plan)
        return replace(res, candidate_u=candidate)

    def step_unchecked(
        self,
        x: Array,
        u_candidate: Array,
        barriers: tuple[Barrier, ...],
        plan: tuple[Array, Array] | None = None,
    ) -> GateResult:
        """``step`` with trusted arguments: ``x`` and ``u_candidate`` float64 arrays of the
        model's shapes, finite, the candidate inside the input box; ``barriers`` a tuple of
        ``Barrier``; ``plan`` None or checked. The backup's command is clipped into the box (it
        is the policy's output)."""
        if self._trajectories:
            return self._step_committed(x, u_candidate, barriers, plan)
        model = self._model
        x_next = model.step(x, u_candidate, self._dt)
        if all_finite(x_next):
            both, (best, best_next) = self._clearance(np.array([x, x_next]), barriers)
            clr, clr_next = both
            next_certified = best_next >= 0.0
        else:
            (clr,), (best,) = self._clearance(x[None], barriers)
            clr_next, next_certified = None, False
        certified = best >= 0.0
        if next_certified:
            self._option = None
            return GateResult(
                u_candidate, u_candidate, False, certified, None, True, clr, clr_next, x_next
            )
        keep = self._option
        option = keep if keep is not None and clr[keep] >= 0.0 else int(clr.argmax())
        command = self._backup.command(x, option, u_hint=u_candidate)
        u = model.clip_input(finite_array(command, "backup command", shape=(model.input_dim,)))
        self._option = option
        return GateResult(u, u_candidate, True, certified, option, False, clr, clr_next)

    def _plan_inputs(self, u: Array, plan: tuple[Array, Array] | None) -> Array:
        """The candidate, then the plan's later inputs ``clip(psi^-1(z_k, v_k))``."""
        if plan is None or len(plan[1]) < 2:
            return u[None]
        z, v = plan
        later = self._model.plan_inputs(z[1:-1], v[1:])
        if later is None:  # a singular plan state (the car at zero speed): no plan
            return u[None]
        return np.concatenate([u[None], later])

    def _step_committed(
        self,
        x: Array,
        u_candidate: Array,
        barriers: tuple[Barrier, ...],
        plan: tuple[Array, Array] | None,
    ) -> GateResult:
        """The committed-trajectory step (``fmpc_shield.certificates.committed``)."""
        model, cert, dt = self._model, self._backup, self._dt
        barriers = cert.compile(barriers)  # once for the step's checks
        found = self._find(x, self._plan_inputs(u_candidate, plan), barriers)
        if found.trajectory is not None:
            self._committed, self._next, self._option = found.trajectory, 1, None
            x_next = model.step(x, u_candidate, dt)
            return GateResult(u_candidate, u_candidate, False, True, None, True,
                              next_state=x_next, trajectory=found.trajectory,
                              clear_steps=found.clear_steps)  # fmt: skip
        traj = self._committed
        if traj is not None:
            rest = traj.inputs[self._next :]
            if path_clearance(cert, x, rest, traj.tail, dt, barriers) >= 0.0:
                self._next += 1
                return self._fly(x, u_candidate, rest, traj, True, found.clear_steps)
        traj, ok = from_state(cert, x, dt, barriers)
        self._committed, self._next = (traj, 1) if ok else (None, 0)
        return self._fly(x, u_candidate, traj.inputs, traj, ok, found.clear_steps)

    def _find(self, x: Array, inputs: Array, barriers: Sequence[Barrier]) -> Commitment:
        """``committed.search`` of the candidate, by the certificate's own when it has one."""
        cert = self._backup
        if self._searches:
            return cert.search(x, inputs, self._dt, barriers, self._max_tries)  # type: ignore[attr-defined]
        return search(cert, x, inputs, self._dt, barriers, self._max_tries)  # type: ignore[arg-type]

    def _fly(
        self,
        x: Array,
        u_candidate: Array,
        rest: Array,
        traj: CommittedTrajectory,
        certified: bool,
        clear_steps: int,
    ) -> GateResult:
        """Apply the next input of ``traj`` (``rest`` its inputs still to hold), or its tail."""
        model = self._model
        if len(rest):
            u = rest[0]
        else:
            command = self._backup.command(x, traj.tail, u_hint=u_candidate)
            u = model.clip_input(finite_array(command, "backup command", shape=(model.input_dim,)))
        self._option = traj.option
        return GateResult(u, u_candidate, True, certified, traj.option, certified,
                          next_state=model.step(x, u, self._dt),
                          trajectory=traj if certified else None,
                          clear_steps=clear_steps)  # fmt: skip

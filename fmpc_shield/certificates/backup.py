"""Backup policies: what a gatekeeper needs from backup maneuvers, and each model's default.

A backup policy is a family of maneuvers that are safe forever once certified (for the car,
the two tightest turns, ``fmpc_shield.certificates.circles``; for the point mass, braking to rest,
``fmpc_shield.certificates.braking``; for the quadrotor, braking to hover,
``fmpc_shield.certificates.hover_braking``).
``Gatekeeper``, the filters' fallback and the environments' barrier events use only the
members of ``BackupPolicy``, so a new flat model brings its own policy and registers it as its
default with ``default_backup.register`` (and, if its maneuvers sweep ahead of the state, the
clearance a shield's filter should plan with, ``default_clearance.register``).

The certificate holds at the samples; between them, over one control period, the plant's
path may stray from the maneuvers certified at the step's two ends by at most
``step_deviation(dt)`` metres, so a gatekeeper accepts only ``margin >= step_deviation(dt)``
(``docs/design/safety.md`` for the car, ``docs/design/braking.md`` for the point mass,
``docs/design/quadrotor.md`` for the quadrotor).

``clearance`` and ``certify`` take one state or a batch of them: a gatekeeper certifies the
state and the candidate's next state in one call. A policy whose maneuvers are discrete laws
for inputs held a fixed time implements ``PeriodicBackupPolicy`` (its ``dt``), and a
gatekeeper refuses another control period.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import singledispatch
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield.barriers import Barrier
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.models.flat import FlatSystem

__all__ = [
    "BackupPolicy",
    "PeriodicBackupPolicy",
    "TrajectoryCertificate",
    "check_option",
    "default_backup",
    "default_clearance",
    "named_backup",
]

Array = NDArray[np.float64]


@runtime_checkable
class BackupPolicy(Protocol):
    """A model's family of backup maneuvers, each safe forever once certified.

    Attributes:
        num_options: number of backup maneuvers.
        margin: the clearance (m) a certified maneuver keeps from every barrier.
    """

    num_options: int
    margin: float

    def clearance(self, x: ArrayLike, barriers: Sequence[Barrier]) -> Array:
        """Signed clearance (m) of each maneuver from state ``x``: one state ``(n,)`` gives
        shape ``(num_options,)``, a batch ``(..., n)`` gives ``(..., num_options)``, each row
        that of its state; ``>= 0`` means the maneuver, flown from that state, never comes
        within the margin of a barrier."""
        ...

    def certify(self, x: ArrayLike, barriers: Sequence[Barrier]) -> NDArray[np.bool_]:
        """``clearance(x, barriers) >= 0`` (one state or a batch)."""
        ...

    def best_option(self, x: ArrayLike, barriers: Sequence[Barrier]) -> int:
        """The option of largest clearance."""
        ...

    def command(self, x: ArrayLike, option: int, u_hint: ArrayLike | None = None) -> Array:
        """The physical input (inside the input box) that flies maneuver ``option`` from ``x``
        for one control period."""
        ...

    def step_deviation(self, dt: float) -> float:
        """Bound (m) on how far the plant's path within one control period ``dt``, any input
        of the box held, can stray from the maneuvers certified at the step's ends (the start,
        and for a candidate step also the end); nondecreasing in ``dt``. A certified margin of
        at least this keeps the whole path, not only the samples, clear of every barrier."""
        ...


@runtime_checkable
class PeriodicBackupPolicy(BackupPolicy, Protocol):
    """A backup policy whose maneuvers hold for inputs held exactly ``dt`` seconds (a discrete
    law, e.g. braking to rest); it certifies nothing at another control period.

    Attributes:
        dt: the control period (s) the maneuvers are built for.
    """

    dt: float


@runtime_checkable
class TrajectoryCertificate(BackupPolicy, Protocol):
    """A backup policy that also certifies committed trajectories: a prefix of held inputs,
    each step's continuous path checked exactly, then one of its options from the prefix's
    end (``fmpc_shield.certificates.gatekeeper``; the recursion: ``docs/design/safety.md``).

    Times count in seconds from now: a barrier in time (``fmpc_shield.barriers.timed``) is
    cleared by each piece only where it can be during that piece's interval, and by the part
    flown for ever by its whole envelope. Nothing strays between samples (every held step is
    checked as the path it is), so its ``step_deviation`` may be 0 (the car's is); a gatekeeper
    still checks the margin against it (the quadrotor keeps its braking bound).
    """

    def rollout(self, x: Array, inputs: Array, dt: float) -> Array:
        """The states ``(k + 1, n)`` of holding each of ``inputs (k, m)`` for ``dt`` from
        ``x``, with the plant's exact step (row 0 is ``x``)."""
        ...

    def compile(self, barriers: Sequence[Barrier]) -> object:
        """The barriers prepared once for several calls of the methods below within one step
        (each accepts it in place of ``barriers``; a policy may return ``barriers`` as is)."""
        ...

    def step_clearance(
        self, states: Array, inputs: Array, dt: float, barriers: Sequence[Barrier], t0: float
    ) -> Array:
        """The clearance (m, margin subtracted; ``>= 0`` certified) of the continuous path of
        each step, ``states[i]`` holding ``inputs[i]`` for ``dt`` during ``[t0 + i dt, t0 + (i
        + 1) dt]``, shape ``(k,)``; entries after the first negative one may be ``-inf``."""
        ...

    def switch_clearance(self, states: Array, times: Array, barriers: Sequence[Barrier]) -> Array:
        """The clearance ``(j, num_options)`` of each option flown from ``states[i]`` starting
        ``times[i]`` seconds from now (its finite part against what the barriers occupy then,
        the part flown for ever against their envelopes)."""
        ...

    def expand(self, x: Array, option: int, dt: float) -> tuple[Array, int]:
        """Option ``option`` from ``x`` as the inputs ``(n, m)`` its finite part holds, one per
        step of ``dt``, and the option flown for ever after them (``command`` each step; it
        holds no finite part)."""
        ...


def check_option(option: object, num_options: int) -> int:
    """``option`` checked to be an integer in ``[0, num_options)`` (``command``'s argument)."""
    if isinstance(option, bool) or not isinstance(option, (int, np.integer)):
        raise ArgumentTypeError(
            f"option must be an integer, got {type(option).__name__} {option!r}"
        )
    if not 0 <= option < num_options:
        raise InvalidArgumentError(f"option must be in [0, {num_options}), got {option}")
    return int(option)


@singledispatch
def default_backup(model: FlatSystem, *, dt: float, margin: float = 0.2) -> BackupPolicy:
    """The default backup policy of ``model``'s type, for control period ``dt`` (s), keeping
    ``margin`` metres (a policy that holds each input for ``dt`` may depend on it).

    Raises:
        TypeError: the model's type has no default (pass a ``BackupPolicy`` explicitly).
    """
    raise ArgumentTypeError(
        f"no default backup policy for a {type(model).__name__} model: pass backup=... "
        "(a BackupPolicy), or register one with fmpc_shield.certificates.backup.default_backup"
        ".register"
    )


@singledispatch
def default_clearance(model: FlatSystem, margin: float) -> float:
    """The clearance (m) a shield's FMPC-CBF filter plans with by default for ``model``'s type,
    given its certificate's ``margin`` (``fmpc_shield.qp.params.MPCParams.clearance``).

    0 (the paper's filter) unless the type registers more: the car's and the point mass's
    gatekeepers keep up with plans that touch the barriers, a quadrotor's braking does not
    (``docs/shield.md``, "The guarantee", and ``docs/results/quadrotor.md`` for the runs).
    """
    return 0.0


@singledispatch
def named_backup(model: FlatSystem, name: str, *, dt: float, margin: float = 0.2) -> BackupPolicy:
    """The backup family ``name`` of ``model``'s type (what ``Shield(backup="...")`` and the
    shielded ids take, e.g. the car's ``"arcs"``, its default, and ``"circles"``, the one-step
    gate's two rings, the ablation).

    Raises:
        InvalidArgumentError: the model's type has no family of that name (the message lists
            its names).
    """
    raise InvalidArgumentError(
        f"no named backup families for a {type(model).__name__} model (got backup={name!r}): "
        "pass a BackupPolicy instance, or None for the default"
    )

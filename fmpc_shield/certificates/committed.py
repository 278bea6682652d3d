"""Committed trajectories: certify the plan, not only the backup (gatekeeper, Agrawal et al.).

Each step a candidate is built from the filter's plan as the plant would fly it: the physical
inputs ``u_k = clip(psi^-1(z_{k|t}, v_k))`` (``u_0`` the filter's input), held one step each
and integrated with the plant's exact step (``TrajectoryCertificate.rollout``). The longest
prefix whose held steps are clear (each checked as its continuous path during its own time
interval, ``step_clearance``) is searched downward for a switch step ``j >= 1`` from which
some backup option is certified (``switch_clearance``), at most ``max_tries`` of them; the
first certified one is committed: ``j`` plan inputs, then the option's finite part
(``expand``), then its tail for ever. Otherwise the plant keeps flying the remainder of the
last committed trajectory, re-checked from the state it is in against the barriers now (a
scene may change); if that fails too, an option certified at the state is committed; if none
is, the best option is flown uncertified (the start was not certified, or the scene changed).

The recursion (``docs/design/safety.md``, "Committed trajectories"): if at step ``t`` the plant
holds a committed trajectory whose every piece clears what the barriers occupy during its
interval, applying its next input leaves it at step ``t + 1`` on the same trajectory, whose
remainder still clears (the same pieces, the same absolute intervals). A new candidate
replaces it only when certified itself. By induction from a certified start no path, between
samples included, meets a barrier.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import Barrier
from fmpc_shield.certificates.backup import TrajectoryCertificate

__all__ = [
    "DEFAULT_MAX_TRIES",
    "Commitment",
    "CommittedPath",
    "CommittedTrajectory",
    "SearchingCertificate",
]

Array = NDArray[np.float64]

#: Switch steps tried each step: downward from the longest clear prefix ``K`` (``K, K - 1,
#: ...``, half of them), then halving (``K / 2, K / 4, ..., 1``, the rest).
DEFAULT_MAX_TRIES = 12


@dataclass(frozen=True, eq=False)
class CommittedTrajectory:
    """A certified trajectory: finite held inputs, then an option flown for ever.

    Attributes:
        states: ``(k + 1, n)`` the integrated states, row 0 where it was committed.
        inputs: ``(k, m)`` the held inputs: ``plan_steps`` of the plan, then the backup's
            finite part.
        tail: the option flown for ever after the inputs (``command`` each step).
        plan_steps: how many of the inputs are the plan's (0: a backup from the state).
        option: the backup option the plan switches to.
        clearance: its least clearance (m) when committed (margin subtracted).
    """

    states: Array
    inputs: Array
    tail: int
    plan_steps: int
    option: int
    clearance: float


@dataclass(frozen=True, eq=False)
class CommittedPath:
    """What remains of a committed trajectory from a state: the inputs still to hold, then the
    tail, checkable against a changed scene (what a plant's barrier events ask before they
    admit a barrier: ``fmpc_shield.envs.events``).

    Attributes:
        certificate: the policy that certified it.
        state: the state it starts from.
        inputs: ``(k, m)`` the inputs still to hold.
        tail: the option flown after them.
        dt: the control period (s).
    """

    certificate: TrajectoryCertificate
    state: Array
    inputs: Array
    tail: int
    dt: float

    def clearance(self, barriers: Sequence[Barrier]) -> float:
        """Its least clearance (m) against ``barriers`` (times from the start state)."""
        return path_clearance(self.certificate, self.state, self.inputs, self.tail, self.dt,
                              barriers)  # fmt: skip


def path_clearance(
    cert: TrajectoryCertificate,
    x: Array,
    inputs: Array,
    tail: int,
    dt: float,
    barriers: Sequence[Barrier],
) -> float:
    """The least clearance of holding ``inputs`` from ``x`` then flying ``tail`` for ever."""
    k = len(inputs)
    barriers = cert.compile(barriers)  # type: ignore[assignment]
    X = cert.rollout(x, inputs, dt)
    least = np.inf
    if k:
        steps = cert.step_clearance(X, inputs, dt, barriers, 0.0)
        least = float(steps.min())
        if least < 0.0:
            return least
    ring = cert.switch_clearance(X[-1:], np.array([k * dt]), barriers)
    return min(least, float(ring[0, tail]))


@dataclass(frozen=True)
class Commitment:
    """The outcome of one search: the trajectory committed (or None) and what was tried."""

    trajectory: CommittedTrajectory | None
    clear_steps: int


@runtime_checkable
class SearchingCertificate(TrajectoryCertificate, Protocol):
    """A trajectory certificate that runs ``search`` itself: ``cert.search(x, inputs, dt,
    barriers, max_tries)`` returns what ``search(cert, ...)`` returns (the car's
    ``BackupArcs``: one compiled call instead of the methods below and the Python between them;
    the gatekeeper calls it when a certificate has it)."""

    def search(
        self, x: Array, inputs: Array, dt: float, barriers: Sequence[Barrier], max_tries: int
    ) -> Commitment:
        """``search(self, x, inputs, dt, barriers, max_tries)``."""
        ...


def switch_steps(K: int, max_tries: int) -> NDArray[np.int64]:
    """The switch steps tried for a clear prefix of ``K`` steps, in order: ``K, K - 1, ...``
    (``ceil(max_tries / 2)`` of them), then ``K // 2, K // 4, ..., 1`` (the rest), each once:
    a short prefix is often what certifies when the plan's end is blocked."""
    near = list(range(K, max(0, K - (max_tries + 1) // 2), -1))
    far, j = [], K // 2
    while j >= 1 and len(near) + len(far) < max_tries:
        if j < near[-1]:
            far.append(j)
        j //= 2
    if len(near) + len(far) < max_tries and near[-1] > 1 and (not far or far[-1] != 1):
        far.append(1)
    return np.array(near + far, dtype=np.int64)


def search(
    cert: TrajectoryCertificate,
    x: Array,
    inputs: Array,
    dt: float,
    barriers: Sequence[Barrier],
    max_tries: int,
) -> Commitment:
    """Certify the candidate ``inputs (N, m)`` from ``x`` (module docstring): the committed
    trajectory with the longest certified prefix among the ``max_tries`` tried, or None."""
    barriers = cert.compile(barriers)  # type: ignore[assignment]
    X = cert.rollout(x, inputs, dt)
    finite = np.isfinite(X).all(axis=1)
    steps = cert.step_clearance(X, inputs, dt, barriers, 0.0)
    ok = (steps >= 0.0) & finite[1:]
    K = int(np.argmin(ok)) if not ok.all() else len(ok)
    if K == 0:
        return Commitment(None, 0)
    js = switch_steps(K, max_tries)
    S = cert.switch_clearance(X[js], js * dt, barriers, first=True)
    rows = S.max(axis=1)
    hit = np.flatnonzero(rows >= 0.0)
    if not hit.size:
        return Commitment(None, K)
    r = int(hit[0])
    j, option = int(js[r]), int(np.argmax(S[r]))
    hold, tail = cert.expand(X[j], option, dt)
    if len(hold):
        held = np.concatenate([inputs[:j], hold])
        states = np.concatenate([X[:j], cert.rollout(X[j], hold, dt)])
    else:
        held, states = inputs[:j].copy(), X[: j + 1].copy()
    least = min(float(steps[:j].min()), float(S[r, option]))
    return Commitment(CommittedTrajectory(states, held, tail, j, option, least), K)


def from_state(
    cert: TrajectoryCertificate, x: Array, dt: float, barriers: Sequence[Barrier]
) -> tuple[CommittedTrajectory, bool]:
    """The option of largest clearance at ``x`` as a trajectory, and whether it is certified."""
    S = cert.switch_clearance(x[None], np.zeros(1), barriers)[0]
    option = int(np.argmax(S))
    hold, tail = cert.expand(x, option, dt)
    states = cert.rollout(x, hold, dt)
    return CommittedTrajectory(states, hold, tail, 0, option, float(S[option])), bool(
        S[option] >= 0.0
    )

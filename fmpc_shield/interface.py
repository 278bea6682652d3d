"""What a shield needs from an environment, and the one path from a certified input to the plant.

Any environment whose plant is a ``FlatSystem`` can be shielded by ``FMPCShield`` when its
unwrapped instance implements ``ShieldableEnv``. ``fmpc_shield.envs.AckermannBarrierEnv``
does; another flat-system environment implements the same names (``InputSlot`` does the
plant's half of the handoff below, so an implementation only forwards to it).

**The handoff.** Each step the shield certifies one physical input ``u`` at the plant's state
``x``. Before stepping the chain of wrappers below it, it hands the plant an ``InputHandoff``
(``ShieldableEnv.hand_over``): ``u``, the action it is about to pass down, ``x``, and the
gatekeeper's prediction of the next state. The plant's ``step(action)`` then applies ``u``
itself, bit for bit (no float round trip through the action space), and takes the prediction
as its next state instead of integrating the dynamics a second time. It first checks that
the action it received is exactly the one the shield passed down and that its state is still
``x``: a wrapper between the shield and the plant that changes actions (sticky, rescaled,
repeated) would otherwise make the plant apply an input nobody certified, so the plant raises
``ShieldBypassError`` (a ``TypeError``) naming the wrappers in between. Wrappers that leave
actions alone (observation, reward, time-limit wrappers, Gymnasium's checker) keep working
underneath. A second shield below the shield changes actions too: one plant takes one shield
(``InputSlot`` refuses a second).

**A step with no handoff.** The shield steps the chain inside ``shield_step(handoff)``, so the
plant tells the two ways of being stepped with nothing pending apart: from inside the step of
the shield that handed it its last input (a wrapper between them stepped it again on its own,
e.g. frame skipping), or directly, outside any step of its shield (``env.unwrapped.step(a)``,
``check_env(env.unwrapped)`` on a shielded id). Both raise ``ShieldBypassError``, each saying
which it was.

**The action, checked once.** ``FMPCShield`` checks the agent's action where it enters (real,
finite, the action space's shape) and clips it into the space's bounds, once. A plant that also
implements ``UncheckedActionMaps`` (both of the package's environments do) maps that action
and the certified input without checking or clipping them again, and the shield passes the
nominal input on unchecked (``Shield.step_nominal_unchecked``); otherwise it calls
``action_to_input`` / ``input_to_action`` and ``Shield.step`` checks the input they give.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextvars import ContextVar, Token
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield.barriers import Barrier, TimedBarrier
from fmpc_shield.certificates.committed import CommittedPath
from fmpc_shield.errors import ShieldBypassError
from fmpc_shield.models.flat import FlatSystem

if TYPE_CHECKING:
    from fmpc_shield.certificates.backup import BackupPolicy

__all__ = ["InputHandoff", "InputSlot", "ShieldableEnv", "UncheckedActionMaps", "shield_step"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class InputHandoff:
    """What the shield hands the plant before stepping the wrappers below it.

    Attributes:
        u: the certified physical input, inside the input box.
        action: the action the shield passes down the chain (float64); the plant must receive
            exactly this array's values.
        state: the plant state the shield read and certified ``u`` at.
        next_state: the state after holding ``u`` for ``dt`` from ``state``, as the gatekeeper
            integrated it with ``model.step`` (None when nothing integrated it, e.g. with
            ``certify=False``: the plant integrates).
        route: the names of the wrappers between the shield and the plant, outermost first
            (for the error message).
        next_certified: whether ``next_state`` has a certified backup option against the
            certification barriers the shield read (None: not known). A plant whose barriers
            did not change during the step can take it instead of certifying again. With
            committed trajectories: whether the plant still holds a certified trajectory.
        committed: what remains of the committed trajectory from ``next_state``
            (``fmpc_shield.certificates.CommittedPath``; None without committed trajectories
            or when none is certified): a plant admits an appearing barrier only where it
            stays clear (``CommittedPath.clearance``).
        committed_clearance: the committed trajectory's least clearance (m) when it was
            committed (None without one).
    """

    u: Array
    action: Array
    state: Array
    next_state: Array | None
    route: tuple[str, ...] = ()
    next_certified: bool | None = None
    committed: CommittedPath | None = None
    committed_clearance: float | None = None


#: The handoffs whose shield's step is in progress in this thread or task, innermost last.
_IN_STEP: ContextVar[tuple[InputHandoff, ...]] = ContextVar("fmpc_shield_in_step", default=())


class shield_step:  # a context manager, named as the function it reads as
    """``with shield_step(handoff): env.step(action)``: the step of the shield that handed
    over ``handoff`` is in progress (module docstring, "A step with no handoff")."""

    __slots__ = ("_handoff", "_token")

    def __init__(self, handoff: InputHandoff) -> None:
        self._handoff = handoff
        self._token: Token[tuple[InputHandoff, ...]] | None = None

    def __enter__(self) -> InputHandoff:
        self._token = _IN_STEP.set((*_IN_STEP.get(), self._handoff))
        return self._handoff

    def __exit__(self, *exc: object) -> None:
        _IN_STEP.reset(self._token)  # type: ignore[arg-type]


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _path(route: tuple[str, ...]) -> str:
    return " -> ".join(route) if route else "(none)"


class InputSlot:
    """The plant's half of the handoff: hold the pending ``InputHandoff``, check and release it.

    Before ``attach()`` (no shield on top) ``take`` returns ``None`` and the plant maps the
    action itself. After it, every step must come with a fresh handoff. Copies and pickles
    carry the pending handoff, so a copied env steps on exactly as the original would.

    **One shield per plant.** A shield under a shield hands the plant its own input after the
    outer one did, so the plant would apply an input the outer gatekeeper never certified
    (``FMPCShield(FMPCShield(env, certify=False))`` enters barriers in random rollouts). The slot
    refuses the stack twice, with ``ShieldBypassError``: a second ``attach`` (at construction),
    and a second ``put`` before the plant took the first (at run time).
    """

    def __init__(self) -> None:
        self._attached = False
        self._owner = ""
        self._pending: InputHandoff | None = None
        self._last: InputHandoff | None = None  # the last handoff put (whose step may run)

    @property
    def attached(self) -> bool:
        """True once a shield has attached itself (every step then needs a handoff)."""
        return self._attached

    def attach(self, owner: str = "a second shield") -> None:
        """A shield, described by ``owner`` (for the message), attaches itself.

        Raises:
            ShieldBypassError: a shield is attached already; a second one on the same plant
                would stack on it (class docstring).
        """
        if self._attached:
            first = f" ({self._owner})" if self._owner else ""
            raise ShieldBypassError(
                f"a shield under a shield: the plant already has a shield on top{first}, so "
                f"{owner} cannot attach too. The shield that hands the plant its input last "
                "decides what it applies, so the other's certificate would not hold. Use one "
                "shield per plant: FMPCShield(env) on an env that no shield wraps yet, with the "
                "options you want (a copy, a pickle or gym.make of a shielded id brings its own "
                "plant)"
            )
        self._attached = True
        self._owner = owner

    def put(self, handoff: InputHandoff) -> None:
        """Hold ``handoff`` for the plant's next step.

        Raises:
            ShieldBypassError: a handoff is pending already (two shields stacked on the plant,
                or a step that raised between the shield and the plant after its handoff: the
                episode must be reset); the message names both routes.
        """
        pending = self._pending
        if pending is not None:
            raise ShieldBypassError(
                "the plant was handed a second certified input before it took the first: two "
                f"shields are stacked on it (the first came down {_path(pending.route)}, the "
                f"second down {_path(handoff.route)}), and the plant would apply the last, "
                "which the other shield never certified. Use one shield per plant (a step "
                "that raised below the shield after its handoff also leaves one pending: "
                "reset() the env)"
            )
        self._attached = True
        self._pending = self._last = handoff

    def clear(self) -> None:
        """Drop a pending handoff (at reset)."""
        self._pending = self._last = None

    def take(self, action: ArrayLike, state: Array) -> InputHandoff | None:
        """The pending handoff, checked against the ``action`` the plant received and its
        ``state`` now; None when no shield is attached.

        Raises:
            ShieldBypassError: a shield is attached and there is no pending handoff: inside
                the step of the shield that handed over the last one, a wrapper below the
                shield stepped the plant on its own; outside it, the plant was stepped
                directly (each has its message). Or the action or state differs from what the
                shield certified (a wrapper below it changed the action, or moved the plant's
                state between the handoff and the step).
        """
        if not self._attached:
            return None
        handoff, self._pending = self._pending, None
        if handoff is None:
            last = self._last
            if last is not None and any(h is last for h in _IN_STEP.get()):
                raise ShieldBypassError(
                    "the plant was stepped without an input certified by the shield on top of "
                    "it: a wrapper between the shield and the plant stepped it on its own (e.g. "
                    "frame skipping). Put such wrappers outside the shield: "
                    "Wrapper(FMPCShield(env))"
                )
            raise ShieldBypassError(
                "the plant was stepped without an input certified by the shield on top of it, "
                "and not from inside a step of that shield: it was stepped directly (e.g. "
                "env.unwrapped.step(action), or check_env(env.unwrapped), on a shielded env). "
                "This is the plant of a shielded env (a shielded id, or an env an FMPCShield "
                "wraps), and it steps only through its shield, which certifies each input. "
                "Step and check the env as made: check_env(gym.make(id)) checks a shielded id "
                "with its shield; check_env(env.unwrapped) is for the bare ids only "
                "(fmpc_shield/AckermannBarriers-v0, fmpc_shield/QuadrotorBarriers-v0 and their "
                "Constrained-v0 ids), whose plants no shield wraps"
            )
        received = np.asarray(action)
        if not _same_bits(received, handoff.action):
            raise ShieldBypassError(
                "the plant received an action other than the one the shield certified "
                f"(shield passed {handoff.action.tolist()}, plant received "
                f"{received.tolist()}); wrappers between the shield and the plant: "
                f"{_path(handoff.route)}. Wrappers that change actions belong outside the "
                "shield: Wrapper(FMPCShield(env)), never FMPCShield(Wrapper(env))"
            )
        now = np.asarray(state, dtype=float)
        if not _same_bits(now, handoff.state):
            raise ShieldBypassError(
                "the plant's state changed between the shield's handoff and the plant's step "
                f"(the shield certified the input at {handoff.state.tolist()}, the plant is at "
                f"{now.tolist()}): the input and the predicted next state belong to the state "
                f"certified. Wrappers between the shield and the plant: {_path(handoff.route)}; "
                "a wrapper that moves the plant belongs outside the shield: "
                "Wrapper(FMPCShield(env))"
            )
        return handoff


@runtime_checkable
class ShieldableEnv(Protocol):
    """The interface between an environment (its unwrapped instance) and the shield.

    Attributes:
        model: the flat plant the environment simulates.
        dt: the control period (s); the environment holds each input for ``dt``.
        state: the current physical state ``x``.
        barriers: the barriers as they are now (what the filter's safe set is built from).
        certification_barriers: the regions the barriers can occupy from now on (equal to
            ``barriers`` for static ones; the envelope of a moving barrier).
        action_space: a Gymnasium ``Box`` with finite bounds; they are the agent's action
            bounds (the shield validates the agent's action against its shape and clips it
            into them), and the shield's own action space.

    Every member must be readable before the first ``reset`` (``isinstance`` reads them all
    on Python 3.11): a ``state`` that raises before reset makes that check raise.
    """

    model: FlatSystem
    dt: float

    @property
    def state(self) -> Array: ...

    @property
    def barriers(self) -> Sequence[Barrier]: ...

    @property
    def certification_barriers(self) -> Sequence[Barrier | TimedBarrier]: ...

    def action_to_input(self, action: ArrayLike) -> Array:
        """Agent action to physical input ``u`` (actions outside the bounds are clipped)."""
        ...

    def input_to_action(self, u: ArrayLike) -> Array:
        """Physical input ``u`` to agent action (the inverse of ``action_to_input``)."""
        ...

    def attach(self, certificate: BackupPolicy) -> None:
        """Called once by a shield wrapping this env: from then on every ``step`` must come
        with a handoff, and barrier events (appearing barriers) are admitted with
        ``certificate``, the backup policy the shield certifies with (its margin included).
        A second call is a second shield on the plant and must raise ``ShieldBypassError``
        (``InputSlot.attach`` does)."""
        ...

    def hand_over(self, handoff: InputHandoff) -> None:
        """Hold ``handoff`` for the next ``step`` (see the module docstring)."""
        ...


@runtime_checkable
class UncheckedActionMaps(Protocol):
    """Optional for a ``ShieldableEnv``: its two action maps for arguments already checked.

    ``FMPCShield`` calls them instead of ``action_to_input`` / ``input_to_action`` when the
    unwrapped environment has them (module docstring): the action it hands in is checked and
    clipped, the input is the certified one, so neither is checked or clipped again.
    """

    def action_to_input_unchecked(self, action: Array) -> Array:
        """``action_to_input`` of one float64 action of the action space's shape, finite and
        inside its bounds; the input returned must lie inside the model's input box."""
        ...

    def input_to_action_unchecked(self, u: Array) -> Array:
        """``input_to_action`` of one float64 input of shape ``(model.input_dim,)``, finite and
        inside the input box, as a float64 array."""
        ...

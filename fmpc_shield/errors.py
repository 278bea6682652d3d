"""The package's exceptions: one small hierarchy, so that a caller can tell the library's own
refusals from a bug and no solver's exception leaks out as if it were ours.

Every class derives from ``FMPCShieldError`` and from the builtin a caller would have caught
before it existed (``ValueError`` for a value that breaks a rule, ``TypeError`` for a value of
the wrong kind), so ``except ValueError`` keeps working::

    FMPCShieldError
    ├── InvalidArgumentError (ValueError)    an argument breaks a stated rule
    ├── ArgumentTypeError (TypeError)        an argument of the wrong type
    │   └── UnsupportedBarrierError          a barrier kind a capability has no code for
    ├── ShieldBypassError (TypeError)        the hand-off to the plant was bypassed
    ├── NoSafeSetError (ValueError)          no safe set at this state (a normal event)
    └── SolverError (RuntimeError)           a QP backend failed or answered garbage

``NoSafeSetError`` is the one raised and caught as a normal event: the filter turns it into a
failed step (``FilterStatus``) and falls back, so any other exception under the safe-set code
is a bug that surfaces instead of becoming a fallback step.
"""

from __future__ import annotations

__all__ = [
    "ArgumentTypeError",
    "FMPCShieldError",
    "InvalidArgumentError",
    "NoSafeSetError",
    "ShieldBypassError",
    "SolverError",
    "UnsupportedBarrierError",
]


class FMPCShieldError(Exception):
    """Base class of every exception the package raises on purpose."""


class InvalidArgumentError(FMPCShieldError, ValueError):
    """An argument breaks a rule its message states (a shape, a range, finiteness)."""


class ArgumentTypeError(FMPCShieldError, TypeError):
    """An argument is not of a type the entry point accepts."""


class UnsupportedBarrierError(ArgumentTypeError):
    """A barrier of a type that a capability has no implementation for.

    Attributes:
        capability: the capability's name (e.g. ``"ring clearance"``).
        barrier_type: the offending type.
        supported: the names of the types the capability does implement.
    """

    def __init__(self, capability: str, barrier_type: type, supported: tuple[str, ...]) -> None:
        self.capability = capability
        self.barrier_type = barrier_type
        self.supported = supported
        listed = ", ".join(supported) if supported else "none"
        super().__init__(
            f"{capability}: barriers of type {barrier_type.__name__} are not supported "
            f"(supported: {listed})"
        )


class ShieldBypassError(FMPCShieldError, TypeError):
    """The shield's hand-off to the plant was bypassed or broken: a wrapper between the shield
    and the plant changed or replayed the input, or moved the state (a ``TypeError`` so that
    callers written before this class keep working)."""


class NoSafeSetError(FMPCShieldError, ValueError):
    """No safe set can be built at this state (e.g. the state is inside a barrier, or a
    contact point cannot be found): the filter fails the step and falls back."""


class SolverError(FMPCShieldError, RuntimeError):
    """A QP backend raised, or returned a "solved" answer that is malformed (non-finite, of the
    wrong shape) or breaks the QP's rows beyond tolerance."""

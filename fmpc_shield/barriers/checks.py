"""``barrier_tuple``: the one check of a list of barriers, for every entry point."""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

from fmpc_shield.barriers.base import Barrier
from fmpc_shield.barriers.moving import MovingBarrier
from fmpc_shield.barriers.timed import TimedBarrier
from fmpc_shield.errors import ArgumentTypeError

__all__ = ["barrier_tuple"]


def barrier_tuple(
    barriers: object,
    name: str = "barriers",
    *,
    allow_moving: bool = False,
    allow_timed: bool = False,
) -> tuple[Barrier, ...]:
    """``barriers`` as a tuple, checked to be a sequence of ``Barrier`` (the one check of a
    barrier list, for every entry point).

    Args:
        barriers: the sequence to check.
        name: the argument's name, for errors.
        allow_moving: also accept ``MovingBarrier`` entries (where the caller evaluates each
            where it is at each time, as ``fmpc_shield.simulate`` does).

    Raises:
        TypeError: not a sequence (a single barrier or a string included), or an entry is not
            a ``Barrier``; a ``MovingBarrier`` is named with what to pass instead.
    """
    if type(barriers) is not tuple and (
        isinstance(barriers, (Barrier, MovingBarrier, TimedBarrier, str, bytes))
        or not isinstance(barriers, Sequence)
    ):
        raise ArgumentTypeError(
            f"{name} must be a sequence of Barrier, got {type(barriers).__name__}"
        )
    allowed = ("barrier", "moving") if allow_moving else ("barrier",)
    if allow_timed:
        allowed += ("timed",)
    for cls in set(map(type, barriers)):  # a scene has few types: each is looked up once
        if _kind(cls) not in allowed:
            break
    else:
        return tuple(barriers)
    for i, b in enumerate(barriers):  # the first entry not allowed, named
        kind = _kind(type(b))
        if kind in allowed:
            continue
        if kind == "moving":
            raise ArgumentTypeError(
                f"{name}[{i}] is a MovingBarrier: pass .at(t), where it is now, to a filter, "
                "and to a certificate what it can occupy: KnownMotion(barrier, now=t) (its law "
                "is known), or its envelope(); a mover known by neither its law nor a segment "
                "and a speed bound (SpeedBoundedBarrier) cannot be certified for ever"
            )
        if kind == "timed":
            raise ArgumentTypeError(
                f"{name}[{i}] is a {type(b).__name__} (a barrier in time): pass .current, "
                "where it is now, to a filter; certificates take it as it is"
            )
        raise ArgumentTypeError(f"{name}[{i}] must be a Barrier, got {type(b).__name__}")
    return tuple(barriers)


@lru_cache(maxsize=256)
def _kind(cls: type) -> str:
    """``"barrier"``, ``"moving"`` (a ``MovingBarrier``), ``"timed"`` or ``"other"``: what
    instances of ``cls`` are (a pure function of the class: the barrier classes register no virtual
    subclasses)."""
    if issubclass(cls, MovingBarrier):
        return "moving"
    if issubclass(cls, TimedBarrier):
        return "timed"
    return "barrier" if issubclass(cls, Barrier) else "other"

"""One dispatch point per barrier capability.

What a piece of code does with a barrier often depends on its kind: the row it contributes
to the safe set, its clearance from a backup ring, where a ray hits it, how it is drawn.
Each such capability is one ``barrier_capability`` function, defined next to the code that
uses it, with one implementation registered per barrier type (``functools.singledispatch``:
subclasses inherit their base's). A barrier type with no implementation gets one uniform
``fmpc_shield.errors.UnsupportedBarrierError`` (a ``TypeError``) naming the type, the capability and
the types that are supported, instead of an ``isinstance`` chain's silent fall-through::

    @barrier_capability("ray hits")
    def ray_hit(barrier, origin, directions): ...

    @ray_hit.register
    def _(barrier: Circle, origin, directions): ...

Pure geometry (``h``, its gradient, an envelope) stays a method of the barrier class.
``implementations(capability, barriers)`` resolves a scene's implementations once per type (a
hot path calls them directly, without ``singledispatch``'s wrapper and cache lookup per call).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

from fmpc_shield.errors import UnsupportedBarrierError

__all__ = ["barrier_capability", "implementations"]

F = TypeVar("F", bound=Callable[..., Any])


def barrier_capability(name: str) -> Callable[[F], F]:
    """Make ``func`` a ``singledispatch`` on its first argument for capability ``name``.

    ``func``'s body is never run: calling the result with a barrier whose type (or a base of
    it) has no registered implementation raises ``UnsupportedBarrierError``. Register
    implementations with ``.register`` as for any ``singledispatch`` function.
    """

    def decorate(func: F) -> F:
        dispatcher = functools.singledispatch(func)

        def unsupported(barrier: object, *args: Any, **kwargs: Any) -> Any:
            supported = tuple(sorted(t.__name__ for t in dispatcher.registry if t is not object))
            raise UnsupportedBarrierError(name, type(barrier), supported)

        dispatcher.register(object, unsupported)
        dispatcher.capability = name  # type: ignore[attr-defined]
        return dispatcher  # type: ignore[return-value]

    return decorate


def implementations(capability: Callable[..., Any], barriers: Iterable[object]) -> list[Any]:
    """The implementation ``capability`` (a ``barrier_capability``) calls for each of
    ``barriers``, in order: ``capability.dispatch`` once per type, the same function
    ``capability(barrier, ...)`` would call (``UnsupportedBarrierError``'s raiser for an
    unsupported type)."""
    dispatch = capability.dispatch  # type: ignore[attr-defined]
    found: dict[type, Any] = {}
    out = []
    for barrier in barriers:
        cls = barrier.__class__  # what singledispatch dispatches on
        impl = found.get(cls)
        if impl is None:
            impl = found[cls] = dispatch(cls)
        out.append(impl)
    return out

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
``implementations(capability, barriers)`` resolves a scene's implementations once per type, and
``resolve(capability, cls)`` one type's: from a plain dict per capability, kept exact by
clearing it whenever an implementation is registered or an ABC gains a virtual subclass (the
two events that change what ``singledispatch`` dispatches to), so a hot path calls
implementations directly, without ``singledispatch``'s wrapper and weak-reference cache per
call.
"""

from __future__ import annotations

import abc
import functools
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

from fmpc_shield.errors import UnsupportedBarrierError

__all__ = ["barrier_capability", "implementations", "resolve"]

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
        register = dispatcher.register
        resolved = _Resolved(dispatcher.dispatch)

        def register_anew(cls: Any, func: Any = None) -> Any:
            if func is None and isinstance(cls, type):  # @capability.register(SomeType)
                return lambda f: register_anew(cls, f)
            resolved.clear()  # a new implementation may change any type's
            return register(cls, func)

        dispatcher.register = register_anew  # type: ignore[method-assign]
        dispatcher.capability = name  # type: ignore[attr-defined]
        dispatcher.resolved = resolved  # type: ignore[attr-defined]
        return dispatcher  # type: ignore[return-value]

    return decorate


class _Resolved:
    """``dispatch(cls)`` per type, for as long as no implementation is registered (``clear``)
    and the ABCs' cache token (``abc.get_cache_token``: it changes with every virtual subclass
    registered) stays the one it was filled under."""

    __slots__ = ("_dispatch", "_impls", "_token")

    def __init__(self, dispatch: Callable[[type], Any]) -> None:
        self._dispatch = dispatch
        self._impls: dict[type, Any] = {}
        self._token = abc.get_cache_token()

    def clear(self) -> None:
        self._impls.clear()

    def get_impl(self, cls: type) -> Any:
        token = abc.get_cache_token()
        if token != self._token:
            self._impls.clear()
            self._token = token
        impl = self._impls.get(cls)
        if impl is None:
            impl = self._impls[cls] = self._dispatch(cls)
        return impl


def resolve(capability: Callable[..., Any], cls: type) -> Any:
    """The implementation ``capability`` (a ``barrier_capability``) calls for an instance of
    ``cls``: ``capability.dispatch(cls)``, from the capability's memo."""
    return capability.resolved.get_impl(cls)  # type: ignore[attr-defined]


def implementations(capability: Callable[..., Any], barriers: Iterable[object]) -> list[Any]:
    """The implementation ``capability`` (a ``barrier_capability``) calls for each of
    ``barriers``, in order: ``capability.dispatch`` of each type (``resolve``), the same
    function ``capability(barrier, ...)`` would call (``UnsupportedBarrierError``'s raiser for
    an unsupported type)."""
    get_impl = capability.resolved.get_impl  # type: ignore[attr-defined]
    found: dict[type, Any] = {}  # a scene has few kinds: one lookup per kind
    out = []
    for barrier in barriers:
        cls = barrier.__class__  # what singledispatch dispatches on
        impl = found.get(cls)
        if impl is None:
            impl = found[cls] = get_impl(cls)
        out.append(impl)
    return out

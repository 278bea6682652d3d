"""``implementations`` and ``resolve``: per barrier, the function a ``barrier_capability`` would
call for it (checked against ``singledispatch``'s own ``dispatch``), subclasses resolved to their
base's, an unsupported kind to the uniform error, and a registration made after a call (by
either form of ``register``, or an ABC's virtual subclass) seen by the next call."""

from __future__ import annotations

import abc

import pytest

from fmpc_shield.barriers import Circle, Ellipse, KeepInEllipse
from fmpc_shield.barriers.dispatch import barrier_capability, implementations, resolve
from fmpc_shield.errors import UnsupportedBarrierError


def _capability():
    @barrier_capability("a probe")
    def probe(barrier, tag):
        """What the probe reads of ``barrier``."""

    @probe.register
    def _(barrier: Circle, tag):
        return ("circle", barrier.radius, tag)

    @probe.register
    def _(barrier: Ellipse, tag):
        return ("ellipse", tuple(barrier.semi_axes), tag)

    return probe


class BigCircle(Circle):
    """A subclass: dispatched as its base."""


def test_each_barrier_gets_what_the_capability_calls():
    probe = _capability()
    scene = [Circle((0.0, 0.0), 1.0), Ellipse((3.0, 0.0), (2.0, 1.0), 0.2),
             BigCircle((5.0, 5.0), 2.0), Circle((1.0, 9.0), 0.5)]  # fmt: skip
    impls = implementations(probe, scene)
    assert len(impls) == len(scene)
    for barrier, impl in zip(scene, impls, strict=True):
        assert impl(barrier, "t") == probe(barrier, "t")
    assert impls[0] is impls[2] is impls[3]  # one lookup per kind, the base's for a subclass


def test_an_unsupported_kind_gets_the_uniform_error_and_a_new_registration_is_seen():
    probe = _capability()
    arena = KeepInEllipse((0.0, 0.0), (10.0, 8.0))
    (impl,) = implementations(probe, [arena])
    with pytest.raises(UnsupportedBarrierError, match="a probe"):
        impl(arena, "t")

    @probe.register
    def _(barrier: KeepInEllipse, tag):
        return ("arena", tag)

    (impl,) = implementations(probe, [arena])
    assert impl(arena, "t") == probe(arena, "t") == ("arena", "t")


def test_resolve_is_singledispatch_dispatch_after_each_kind_of_registration():
    probe = _capability()
    kinds = (Circle, BigCircle, Ellipse, KeepInEllipse, object)
    for cls in kinds:  # fill the memo
        assert resolve(probe, cls) is probe.dispatch(cls)

    @probe.register(BigCircle)  # the decorator form with a type: registers when applied
    def _(barrier, tag):
        return ("big", tag)

    big = BigCircle((5.0, 5.0), 2.0)
    assert resolve(probe, BigCircle)(big, "t") == ("big", "t") == probe(big, "t")
    probe.register(KeepInEllipse, lambda barrier, tag: ("arena", tag))  # the call form
    assert resolve(probe, KeepInEllipse) is probe.dispatch(KeepInEllipse)

    class Marker(abc.ABC):
        """An ABC with an implementation: its virtual subclasses dispatch to it."""

    probe.register(Marker, lambda barrier, tag: ("marked", tag))

    class Loose:
        """Unsupported until it is registered as a ``Marker``."""

    assert resolve(probe, Loose) is probe.dispatch(Loose) is probe.dispatch(object)
    Marker.register(Loose)  # changes abc's cache token, nothing of probe's
    assert resolve(probe, Loose) is probe.dispatch(Loose)
    assert resolve(probe, Loose)(Loose(), "t") == ("marked", "t") == probe(Loose(), "t")
    for cls in kinds:
        assert resolve(probe, cls) is probe.dispatch(cls)

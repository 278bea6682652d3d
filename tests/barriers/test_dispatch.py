"""``implementations``: per barrier, the function a ``barrier_capability`` would call for it
(checked by calling both), subclasses resolved to their base's, an unsupported kind to the
uniform error, and a registration made after a call seen by the next call."""

from __future__ import annotations

import pytest

from fmpc_shield.barriers import Circle, Ellipse, KeepInEllipse
from fmpc_shield.barriers.dispatch import barrier_capability, implementations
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

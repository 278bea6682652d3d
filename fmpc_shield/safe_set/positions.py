"""The position a barrier reads: ``position_dim`` (one capability per kind) and
``check_flat_dims``, the check of a scene against a model's flat state.

A position barrier reads ``p = z[:d]`` (``d = min_flat_dim``: 2 for the planar kinds, circles,
ellipses, capsules, polygons and keep-in polygons; 3 for spheres, ellipsoids and boxes); a
barrier on the whole flat state (``KeepInEllipsoid``, ``KeepOut``) has no position dimension.
"""

from __future__ import annotations

from collections.abc import Sequence

from fmpc_shield.barriers import (
    Barrier,
    Box,
    Capsule,
    ConvexPolygon,
    KeepInBox,
    KeepInEllipse,
    KeepInPolygon,
    QuadraticKeepOut,
)
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.errors import InvalidArgumentError

__all__ = ["check_flat_dims", "position_dim"]


@barrier_capability("position dimension")
def position_dim(barrier: Barrier) -> int | None:
    """The dimension ``d`` of the position ``z[:d]`` a position barrier reads, None for a barrier
    on the whole flat state (``KeepInEllipsoid``, ``KeepOut``). A position barrier's
    ``min_flat_dim`` is its ``d``."""


@position_dim.register
def _(barrier: Barrier) -> int | None:
    return None


@position_dim.register(QuadraticKeepOut)
@position_dim.register(Capsule)
@position_dim.register(KeepInEllipse)
@position_dim.register(KeepInBox)
@position_dim.register(ConvexPolygon)
@position_dim.register(KeepInPolygon)
@position_dim.register(Box)
def _(barrier: Barrier) -> int | None:
    return barrier.min_flat_dim


def check_flat_dims(
    barriers: Sequence[Barrier], n: int, name: str, output_dim: int | None = None
) -> None:
    """Check that each barrier acts on the flat state ``name`` of dimension ``n``
    (``Barrier.min_flat_dim``) and, given the model's ``output_dim = m``, that a position
    barrier reads no more than the position ``z[:m]`` (``position_dim``: a planar barrier in a
    3-D flat state is a vertical prism; a sphere in the car's state would read its velocity).
    A filter checks its barriers with this once a step.

    Raises:
        ValueError: a barrier reads more of the state than it has, or more than the position.
    """
    for i, bar in enumerate(barriers):
        d = bar.min_flat_dim
        if n < d:
            raise InvalidArgumentError(
                f"barriers[{i}] ({type(bar).__name__}) reads {name}[:{d}]: "
                f"{name} must have dimension >= {d}, got {n}"
            )
        if output_dim is not None and d > output_dim and position_dim(bar) is not None:
            raise InvalidArgumentError(
                f"barriers[{i}] ({type(bar).__name__}) is a barrier on a {d}-D position, but "
                f"the model's position is {name}[:{output_dim}]: a barrier's position dimension "
                f"must not exceed the model's output dimension ({output_dim})"
            )

"""Matplotlib drawing of the Ackermann barrier environment.

A ``Frame`` is what one picture shows: the scene (arena, static barriers, moving ones where
they are now with the capsule each sweeps, appeared barriers, the goal disc), the car with its
trail and range-finder rays, and the shield's overlay (its safe-set polytope sliced at the
car's velocity, ``A_p p <= b - A_v v``, and its plan). ``AckermannRenderer`` is the shared
``fmpc_shield.envs.rendering.SceneRenderer`` (one figure: Agg for ``"rgb_array"``, one reused
pyplot window for ``"human"``) drawing ``draw``, one view. Each barrier kind is drawn by one
dispatch, ``barrier_patch``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from matplotlib import patches
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from numpy.typing import NDArray

from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    Circle,
    ConvexPolygon,
    Ellipse,
    KeepInEllipse,
    KeepInPolygon,
    QuadraticKeepOut,
    rotation,
)
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.envs.car.arena import arena_extent
from fmpc_shield.envs.car.scenes import Scene
from fmpc_shield.envs.geometry import halfplane_polygon, position_slice
from fmpc_shield.envs.rendering import SceneRenderer, capsule_outline, legend_patch, scene_legend

__all__ = ["AckermannRenderer", "Frame", "barrier_patch", "draw", "view_box"]

Array = NDArray[np.float64]

#: The car's outline in its own frame (m): a triangle pointing along the heading.
_BODY = np.array([[2.0, 0.0], [-1.2, 1.0], [-1.2, -1.0]])


@dataclass(frozen=True, eq=False)
class Frame:
    """What one picture shows.

    Attributes:
        scene: the episode's scene.
        time: time (s) since reset (moving barriers are drawn where they are now).
        state: the car's state ``[px, py, theta, s]``.
        appeared: the barriers that have appeared so far.
        goal_radius: radius (m) of the goal disc.
        trail: ``(k, 2)`` positions the car has passed.
        ray_angles: ``(n,)`` world-frame ray directions (rad).
        ray_ranges: ``(n,)`` range along each ray (m).
        velocity: the flat velocity ``z[2:4]`` the polytope is sliced at.
        overlay: what the shield asks to draw: ``"polytope"``, its safe-set polytope (``A``,
            ``b`` over ``z = [p, v]``), and ``"plan"``, ``(N+1, 2)`` planned positions (either
            missing or None: not drawn).
    """

    scene: Scene
    time: float
    state: Array
    appeared: tuple[Barrier, ...]
    goal_radius: float
    trail: Array
    ray_angles: Array
    ray_ranges: Array
    velocity: Array
    overlay: Mapping[str, Any] = field(default_factory=dict)


@barrier_capability("drawing")
def barrier_patch(barrier: Barrier, **style: Any) -> patches.Patch:
    """A matplotlib patch of ``barrier``'s region (``style``: patch keyword arguments)."""


@barrier_patch.register
def _(barrier: Circle, **style: Any) -> patches.Patch:
    return patches.Circle(tuple(barrier.center), barrier.radius, **style)


@barrier_patch.register
def _(barrier: Ellipse, **style: Any) -> patches.Patch:
    return _ellipse(barrier.center, barrier.semi_axes, barrier.angle, style)


@barrier_patch.register
def _(barrier: KeepInEllipse, **style: Any) -> patches.Patch:
    return _ellipse(barrier.center, barrier.semi_axes, barrier.angle, style)


@barrier_patch.register
def _(barrier: QuadraticKeepOut, **style: Any) -> patches.Patch:
    vals, vecs = np.linalg.eigh(barrier.E)  # any other quadratic keep-out: its axes from E
    return patches.Ellipse(
        tuple(barrier.center),
        2 / np.sqrt(vals[0]),
        2 / np.sqrt(vals[1]),
        angle=np.degrees(np.arctan2(vecs[1, 0], vecs[0, 0])),
        **style,
    )


@barrier_patch.register
def _(barrier: Capsule, **style: Any) -> patches.Patch:
    return patches.Polygon(capsule_outline(barrier), closed=True, **style)


@barrier_patch.register(ConvexPolygon)
@barrier_patch.register(KeepInPolygon)
def _(barrier: ConvexPolygon | KeepInPolygon, **style: Any) -> patches.Patch:
    return patches.Polygon(barrier.vertices, closed=True, **style)


def _ellipse(center: Array, semi_axes: Array, angle: float, style: dict) -> patches.Patch:
    return patches.Ellipse(
        tuple(center), 2 * semi_axes[0], 2 * semi_axes[1], angle=np.degrees(angle), **style
    )


def view_box(arena: KeepInEllipse | KeepInPolygon) -> tuple[float, float, float, float]:
    """``(xmin, xmax, ymin, ymax)``: a square 5 % larger than the arena's bounding box."""
    center, half = arena_extent(arena)
    half = np.full(2, half.max()) * 1.05  # square view: the frame is square
    return (
        float(center[0] - half[0]),
        float(center[0] + half[0]),
        float(center[1] - half[1]),
        float(center[1] + half[1]),
    )


def draw(ax: Axes, frame: Frame) -> None:
    """Draw ``frame`` on ``ax`` (cleared by the caller), bottom layer first."""
    scene, x, t = frame.scene, frame.state, frame.time
    box = view_box(scene.arena)
    ax.set_xlim(box[0], box[1])
    ax.set_ylim(box[2], box[3])
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.add_patch(
        patches.Rectangle(
            (box[0], box[2]), box[1] - box[0], box[3] - box[2], color="#eeeeee", zorder=0
        )
    )
    ax.add_patch(barrier_patch(scene.arena, facecolor="white", edgecolor="black", lw=2, zorder=1))
    for barrier in scene.static:
        ax.add_patch(barrier_patch(barrier, facecolor="#777777", edgecolor="black", zorder=3))
    for mover in scene.moving:
        ax.add_patch(
            barrier_patch(
                mover.envelope(), facecolor="#ff9900", alpha=0.15, edgecolor="none", zorder=2
            )
        )
        ax.add_patch(barrier_patch(mover.at(t), facecolor="#ff9900", edgecolor="black", zorder=3))
    for barrier in frame.appeared:
        ax.add_patch(barrier_patch(barrier, facecolor="#cc3333", edgecolor="black", zorder=3))
    ax.add_patch(
        patches.Circle(
            tuple(scene.goal), frame.goal_radius, facecolor="#33aa33", alpha=0.6, zorder=2
        )
    )
    polytope, plan = frame.overlay.get("polytope"), frame.overlay.get("plan")
    if polytope is not None:
        A_p, b_p = position_slice(polytope.A, polytope.b, frame.velocity)
        poly = halfplane_polygon(A_p, b_p, box)
        if len(poly):
            ax.add_patch(
                patches.Polygon(
                    poly,
                    closed=True,
                    facecolor="#3366cc",
                    alpha=0.15,
                    edgecolor="#3366cc",
                    lw=1,
                    zorder=4,
                )
            )
    if plan is not None:
        plan = np.asarray(plan, float)
        ax.plot(plan[:, 0], plan[:, 1], color="#3366cc", lw=1.5, ls="--", zorder=6)
    ax.plot(frame.trail[:, 0], frame.trail[:, 1], color="#222288", lw=1, zorder=5)
    p, theta = x[:2], float(x[2])
    angles = frame.ray_angles
    ends = p + frame.ray_ranges[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    segments = np.stack([np.broadcast_to(p, ends.shape), ends], axis=1)
    ax.add_collection(
        LineCollection(segments, colors="#cc6666", linewidths=0.5, alpha=0.4, zorder=4)
    )
    body = _BODY @ rotation(theta).T + p
    ax.add_patch(
        patches.Polygon(body, closed=True, facecolor="#2244cc", edgecolor="black", zorder=7)
    )
    ax.text(
        box[0] + 0.02 * (box[1] - box[0]),
        box[3] - 0.05 * (box[3] - box[2]),
        f"t = {t:5.2f} s   s = {x[3]:4.1f} m/s",
        fontsize=9,
        zorder=8,
    )
    ax.legend(
        handles=_legend(frame),
        loc="lower center",
        ncol=4,
        fontsize=6,
        framealpha=0.85,
        columnspacing=0.8,
        handlelength=1.5,
    )


def _legend(frame: Frame) -> list[Any]:
    """Legend entries for what ``frame`` shows (moving, appeared and shield items only when
    there are any)."""
    items: list[Any] = [
        patches.Polygon(_BODY, label="car", facecolor="#2244cc", edgecolor="black"),
        Line2D([], [], color="#222288", lw=1, label="path driven"),
        legend_patch("goal", facecolor="#33aa33", alpha=0.6),
        legend_patch("arena wall", facecolor="white", edgecolor="black"),
        legend_patch("barrier", facecolor="#777777", edgecolor="black"),
    ]
    return items + scene_legend(
        frame, moving="moving barrier", safe_set="shield's safe set (at this velocity)"
    )


class AckermannRenderer(SceneRenderer):
    """The shared ``SceneRenderer`` (figure, modes, the no-display warning) drawing ``draw``
    on one axes filling the figure (its ``render`` returns the pixels or None)."""

    def _draw(self, figure: Figure, frame: Frame) -> None:
        """Clear the one axes (made on the first frame) and ``draw`` the frame on it."""
        if not figure.axes:
            figure.add_axes((0.0, 0.0, 1.0, 1.0))
        ax = figure.axes[0]
        ax.clear()
        draw(ax, frame)

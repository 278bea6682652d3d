"""Matplotlib drawing of the quadrotor barrier environment: two orthographic views.

A ``QuadrotorFrame`` is what one picture shows; ``draw_views`` draws it from above (the x-y
plane) and from the side (the x-z plane), at one scale, with a legend beside them. Each view
is the orthogonal projection onto its plane, so every barrier is drawn as its shadow, exactly:
a ball or an ellipsoid ``(p - c)^T E (p - c) <= 1`` projects to the ellipse whose inverse shape
matrix is ``P E^-1 P^T`` (``P`` picks the view's two axes), a capsule to the capsule of its
projected segment, a rotated box (a building) to the convex hull of its projected corners (the
union of its faces' shadows), a planar polygon (a vertical prism) to itself from above and to
the vertical strip over its extent from the side, the arena box to a rectangle (one dispatch,
``view_patch``). The shield's
safe-set polytope ``A z <= b`` over ``z = (p, v, a)`` is sliced through the current flat state:
its rows on the position at the current ``v, a`` and at the current coordinate off the view
(the altitude from above, ``y`` from the side). ``QuadrotorRenderer`` is the shared
``fmpc_shield.envs.rendering.SceneRenderer`` (one figure: Agg for ``"rgb_array"``, one reused
pyplot window for ``"human"``, with its warning when there is no display) drawing these views.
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

from fmpc_shield.barriers import Barrier, Box, Capsule, ConvexPolygon, KeepInBox, QuadraticKeepOut
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.barriers.polygons import convex_hull
from fmpc_shield.envs.geometry import halfplane_polygon
from fmpc_shield.envs.quadrotor.scenes import QuadrotorScene
from fmpc_shield.envs.rendering import SceneRenderer, capsule_outline, legend_patch, scene_legend

__all__ = ["VIEWS", "QuadrotorFrame", "QuadrotorRenderer", "draw_views", "view_patch"]

Array = NDArray[np.float64]

#: The views: (title, the two axes of the position they show).
VIEWS = (("from above (x-y)", (0, 1)), ("from the side (x-z)", (0, 2)))
#: Share of the frame's width the views take (the legend has the rest).
_VIEW_WIDTH = 0.72
#: Length (m) of the thrust-axis stroke drawn at the quadrotor.
_AXIS = 2.5
#: Half height (m) of the strip a vertical prism is drawn as from the side (the axes clip it).
_PRISM_HEIGHT = 1e4


@dataclass(frozen=True, eq=False)
class QuadrotorFrame:
    """What one picture shows.

    Attributes:
        scene: the episode's scene.
        time: time (s) since reset (moving barriers are drawn where they are now).
        state: the state ``[p, v, alpha, beta, c]``.
        flat_state: ``z = (p, v, a)``, where the polytope is sliced.
        appeared: the barriers that have appeared so far.
        goal_radius: radius (m) of the goal ball.
        trail: ``(k, 3)`` positions the quadrotor has passed.
        ray_directions: ``(n, 3)`` world-frame ray directions.
        ray_ranges: ``(n,)`` range along each ray (m).
        overlay: what the shield asks to draw: ``"polytope"`` (``A``, ``b`` over ``z``) and
            ``"plan"``, ``(N+1, 2)`` or ``(N+1, 3)`` planned positions (two columns: drawn from
            above only); either missing or None: not drawn.
    """

    scene: QuadrotorScene
    time: float
    state: Array
    flat_state: Array
    appeared: tuple[Barrier, ...]
    goal_radius: float
    trail: Array
    ray_directions: Array
    ray_ranges: Array
    overlay: Mapping[str, Any] = field(default_factory=dict)


@barrier_capability("3-D drawing")
def view_patch(barrier: Barrier, axes: tuple[int, int], **style: Any) -> patches.Patch:
    """A patch of ``barrier``'s shadow on the plane of position ``axes`` (``style``: patch
    keyword arguments)."""


@view_patch.register
def _(barrier: QuadraticKeepOut, axes: tuple[int, int], **style: Any) -> patches.Patch:
    shadow = np.linalg.inv(barrier.E)[np.ix_(axes, axes)]  # P E^-1 P^T: the shadow's E^-1
    vals, vecs = np.linalg.eigh(shadow)
    return patches.Ellipse(
        tuple(barrier.center[list(axes)]),
        2.0 * np.sqrt(vals[0]),
        2.0 * np.sqrt(vals[1]),
        angle=float(np.degrees(np.arctan2(vecs[1, 0], vecs[0, 0]))),
        **style,
    )


@view_patch.register
def _(barrier: Capsule, axes: tuple[int, int], **style: Any) -> patches.Patch:
    flat = Capsule(barrier.start[list(axes)], barrier.end[list(axes)], barrier.radius)
    return patches.Polygon(capsule_outline(flat), closed=True, **style)


@view_patch.register
def _(barrier: Box, axes: tuple[int, int], **style: Any) -> patches.Patch:
    return patches.Polygon(convex_hull(barrier.vertices[:, list(axes)]), closed=True, **style)


@view_patch.register
def _(barrier: ConvexPolygon, axes: tuple[int, int], **style: Any) -> patches.Patch:
    if max(axes) < 2:  # from above: the polygon itself
        return patches.Polygon(barrier.vertices[:, list(axes)], closed=True, **style)
    across = barrier.vertices[:, axes[0]]  # from the side: unbounded in z
    lo, hi = float(across.min()), float(across.max())
    return patches.Rectangle((lo, -_PRISM_HEIGHT), hi - lo, 2.0 * _PRISM_HEIGHT, **style)


@view_patch.register
def _(barrier: KeepInBox, axes: tuple[int, int], **style: Any) -> patches.Patch:
    lo, hi = barrier.lower[list(axes)], barrier.upper[list(axes)]
    return patches.Rectangle(tuple(lo), *(hi - lo), **style)


def _view_box(arena: KeepInBox, axes: tuple[int, int]) -> tuple[float, float, float, float]:
    """``(xmin, xmax, ymin, ymax)``: the arena's rectangle in the view, 4 % of the larger
    extent added on every side."""
    lo, hi = arena.lower[list(axes)], arena.upper[list(axes)]
    pad = 0.04 * float(np.max(arena.upper - arena.lower))
    return (lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad)


def _layout(arena: KeepInBox) -> list[tuple[float, float, float, float]]:
    """The views' axes rectangles in figure fractions (a square figure), one scale for both,
    stacked in the left ``_VIEW_WIDTH`` of the frame."""
    boxes = [_view_box(arena, axes) for _, axes in VIEWS]
    widths = [b[1] - b[0] for b in boxes]
    heights = [b[3] - b[2] for b in boxes]
    gap = 0.05  # for each view's title
    scale = min(_VIEW_WIDTH / max(widths), (1.0 - 2.0 * gap) / sum(heights))
    out, top = [], 1.0 - gap
    for w, h in zip(widths, heights, strict=True):
        out.append((0.01, top - scale * h, scale * w, scale * h))
        top -= scale * h + gap
    return out


def _slice(polytope: Any, z: Array, axes: tuple[int, int]) -> tuple[Array, Array]:
    """The polytope's rows on the view's two position coordinates, every other coordinate of
    ``z`` fixed: ``A[:, axes] q <= b - A[:, rest] z[rest]``."""
    A, b = np.asarray(polytope.A, float), np.asarray(polytope.b, float)
    rest = [i for i in range(A.shape[1]) if i not in axes]
    return A[:, list(axes)], b - A[:, rest] @ z[rest]


def _draw_view(ax: Axes, frame: QuadrotorFrame, title: str, axes: tuple[int, int]) -> None:
    scene, t, x = frame.scene, frame.time, frame.state
    pick = list(axes)
    box = _view_box(scene.arena, axes)
    ax.set_xlim(box[0], box[1])
    ax.set_ylim(box[2], box[3])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8, pad=2)
    ax.set_facecolor("#eeeeee")
    ax.add_patch(view_patch(scene.arena, axes, facecolor="white", edgecolor="black", lw=2))
    for barrier in scene.static:
        ax.add_patch(view_patch(barrier, axes, facecolor="#777777", edgecolor="black", alpha=0.8))
    for mover in scene.moving:
        ax.add_patch(view_patch(mover.envelope(), axes, facecolor="#ff9900", alpha=0.15, lw=0))
        ax.add_patch(view_patch(mover.at(t), axes, facecolor="#ff9900", edgecolor="black"))
    for barrier in frame.appeared:
        ax.add_patch(view_patch(barrier, axes, facecolor="#cc3333", edgecolor="black"))
    goal = tuple(scene.goal[pick])
    ax.add_patch(patches.Circle(goal, frame.goal_radius, facecolor="#33aa33", alpha=0.6))
    polytope, plan = frame.overlay.get("polytope"), frame.overlay.get("plan")
    if polytope is not None:
        poly = halfplane_polygon(*_slice(polytope, frame.flat_state, axes), box)
        if len(poly):
            style = {"facecolor": "#3366cc", "alpha": 0.15, "edgecolor": "#3366cc", "lw": 1}
            ax.add_patch(patches.Polygon(poly, closed=True, zorder=4, **style))
    if plan is not None and np.shape(plan)[1] > max(axes):
        plan = np.asarray(plan, float)[:, pick]
        ax.plot(plan[:, 0], plan[:, 1], color="#3366cc", lw=1.5, ls="--", zorder=6)
    trail = frame.trail[:, pick]
    ax.plot(trail[:, 0], trail[:, 1], color="#222288", lw=1, zorder=5)
    p = x[pick]
    ends = p + frame.ray_ranges[:, None] * frame.ray_directions[:, pick]
    rays = np.stack([np.broadcast_to(p, ends.shape), ends], axis=1)
    ax.add_collection(LineCollection(rays, colors="#cc6666", linewidths=0.5, alpha=0.35))
    alpha, beta = float(x[6]), float(x[7])
    b3 = np.array([np.sin(beta), -np.sin(alpha) * np.cos(beta), np.cos(alpha) * np.cos(beta)])
    tip = p + _AXIS * b3[pick]
    ax.plot([p[0], tip[0]], [p[1], tip[1]], color="black", lw=1.5, zorder=7)
    ax.plot(*p, marker="o", color="#2244cc", markeredgecolor="black", ms=6, zorder=8)


def _static_label(scene: QuadrotorScene) -> str:
    """The static obstacles' legend entry: ``"sphere, ellipsoid"``, with the polytope kinds the
    scene has after it."""
    kinds = [("box", Box), ("prism", ConvexPolygon)]
    extra = [name for name, kind in kinds if any(isinstance(b, kind) for b in scene.static)]
    return ", ".join(["sphere", "ellipsoid", *extra])


def _legend(frame: QuadrotorFrame) -> list[Any]:
    """Legend entries for what ``frame`` shows (moving, appeared and shield items only when
    there are any)."""
    items: list[Any] = [
        Line2D([], [], marker="o", color="#2244cc", mec="black", ls="", label="quadrotor"),
        Line2D([], [], color="black", lw=1.5, label="its thrust axis"),
        Line2D([], [], color="#222288", lw=1, label="path flown"),
        legend_patch("goal", facecolor="#33aa33", alpha=0.6),
        legend_patch("arena (keep-in box)", facecolor="white", edgecolor="black"),
        legend_patch(_static_label(frame.scene), facecolor="#777777", edgecolor="black"),
    ]
    return items + scene_legend(frame, moving="moving sphere", safe_set="shield's safe set (slice)")


def draw_views(figure: Figure, frame: QuadrotorFrame) -> None:
    """Draw ``frame`` on ``figure`` (cleared here): the two views, the legend, the clock."""
    figure.clear()
    for (title, axes), rect in zip(VIEWS, _layout(frame.scene.arena), strict=True):
        _draw_view(figure.add_axes(rect), frame, title, axes)
    x = frame.state
    tilt = np.degrees(np.arccos(np.clip(np.cos(x[6]) * np.cos(x[7]), -1.0, 1.0)))
    figure.text(
        _VIEW_WIDTH + 0.04,
        0.95,
        f"t = {frame.time:5.2f} s\n|v| = {np.linalg.norm(x[3:6]):4.1f} m/s\n"
        f"altitude {x[2]:4.1f} m\ntilt {tilt:4.1f} deg\nthrust {x[8]:4.1f} m/s$^2$",
        fontsize=7,
        va="top",
    )
    figure.legend(
        handles=_legend(frame),
        loc="lower right",
        bbox_to_anchor=(1.0, 0.02),
        fontsize=6,
        framealpha=0.85,
        handlelength=1.5,
    )


class QuadrotorRenderer(SceneRenderer):
    """The shared ``SceneRenderer`` (figure, modes, the no-display warning) drawing
    ``draw_views`` (its ``render`` returns the pixels or None)."""

    def _draw(self, figure: Figure, frame: QuadrotorFrame) -> None:
        draw_views(figure, frame)

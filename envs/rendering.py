"""Matplotlib drawing of the Ackermann barrier environment.

A ``Frame`` is what one picture shows: the scene (arena, static barriers, moving ones where
they are now with the capsule each sweeps, appeared barriers, the goal disc), the car with its
trail and range-finder rays, and the shield's overlay (its safe-set polytope sliced at the
car's velocity, ``A_p p <= b - A_v v``, and its plan). ``SceneRenderer`` owns the figure:
``"rgb_array"`` draws on matplotlib's Agg canvas (no display) and returns the pixels,
``"human"`` draws in one reused pyplot window. Each barrier kind is drawn by one dispatch,
``barrier_patch``.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from matplotlib import patches
from matplotlib.axes import Axes
from matplotlib.backends import BackendFilter, backend_registry
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from numpy.typing import NDArray

from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    QuadraticKeepOut,
    rotation,
)
from fmpc_shield.barriers.dispatch import barrier_capability
from fmpc_shield.envs.car.scenes import Scene
from fmpc_shield.envs.geometry import halfplane_polygon, position_slice

__all__ = [
    "Frame",
    "SceneRenderer",
    "barrier_patch",
    "capsule_outline",
    "draw",
    "legend_patch",
    "scene_legend",
    "view_box",
]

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


def _ellipse(center: Array, semi_axes: Array, angle: float, style: dict) -> patches.Patch:
    return patches.Ellipse(
        tuple(center), 2 * semi_axes[0], 2 * semi_axes[1], angle=np.degrees(angle), **style
    )


def capsule_outline(capsule: Capsule, n: int = 24) -> Array:
    """Boundary points of a capsule (two half circles joined by straight sides)."""
    seg = capsule.end - capsule.start
    heading = float(np.arctan2(seg[1], seg[0])) if np.any(seg) else 0.0
    a1 = heading + np.linspace(-np.pi / 2, np.pi / 2, n)
    a0 = heading + np.linspace(np.pi / 2, 3 * np.pi / 2, n)
    r = capsule.radius
    front = capsule.end + r * np.stack([np.cos(a1), np.sin(a1)], axis=-1)
    back = capsule.start + r * np.stack([np.cos(a0), np.sin(a0)], axis=-1)
    return np.vstack([front, back])


def view_box(arena: KeepInEllipse) -> tuple[float, float, float, float]:
    """``(xmin, xmax, ymin, ymax)``: a square 5 % larger than the arena's bounding box."""
    a, b = arena.semi_axes
    c, s = np.cos(arena.angle), np.sin(arena.angle)
    half = np.array([np.hypot(a * c, b * s), np.hypot(a * s, b * c)])
    half = np.full(2, half.max()) * 1.05  # square view: the frame is square
    return (
        float(arena.center[0] - half[0]),
        float(arena.center[0] + half[0]),
        float(arena.center[1] - half[1]),
        float(arena.center[1] + half[1]),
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


def legend_patch(label: str, **style: Any) -> patches.Patch:
    """A legend entry drawn as a patch of ``style``."""
    return patches.Patch(label=label, **style)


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


def scene_legend(frame: Any, *, moving: str, safe_set: str) -> list[Any]:
    """The legend entries after the plant's and the arena's, the same in every frame: the
    moving barriers (labelled ``moving``), appeared ones and the shield's safe set
    (``safe_set``) and plan, each only when the frame has any, then the rays."""
    items: list[Any] = []
    if frame.scene.moving:
        items.append(legend_patch(moving, facecolor="#ff9900", edgecolor="black"))
        items.append(legend_patch("region it can occupy", facecolor="#ff9900", alpha=0.15))
    if frame.appeared:
        items.append(legend_patch("appeared barrier", facecolor="#cc3333", edgecolor="black"))
    if frame.overlay.get("polytope") is not None:
        items.append(legend_patch(safe_set, facecolor="#3366cc", alpha=0.15))
    if frame.overlay.get("plan") is not None:
        items.append(Line2D([], [], color="#3366cc", lw=1.5, ls="--", label="shield's plan"))
    items.append(Line2D([], [], color="#cc6666", lw=0.5, label="range-finder rays"))
    return items


class SceneRenderer:
    """The figure frames are drawn in, made on the first ``render``.

    Args:
        mode: ``"rgb_array"`` (Agg canvas, ``render`` returns pixels) or ``"human"`` (one
            pyplot window, refreshed on every ``render``).
        size: frame side (pixels).
        fps: the human window's refresh rate (``render`` pauses ``1 / fps`` s).
    """

    def __init__(self, mode: str, size: int, fps: float) -> None:
        self.mode = mode
        self.size = size
        self.fps = fps
        self._figure: Figure | None = None
        self._canvas: Any = None

    def render(self, frame: Frame) -> NDArray[np.uint8] | None:
        """Draw ``frame``: a ``(size, size, 3)`` uint8 array, or None in ``"human"`` mode."""
        figure = self._ensure_figure()
        self._draw(figure, frame)
        if self.mode == "human":
            import matplotlib.pyplot as plt  # pyplot (a GUI backend) only for the window

            figure.canvas.draw_idle()
            plt.pause(1.0 / self.fps)
            return None
        self._canvas.draw()
        return np.asarray(self._canvas.buffer_rgba())[..., :3].copy()

    def _draw(self, figure: Figure, frame: Any) -> None:
        """Draw ``frame`` on ``figure``: the one view of ``draw`` (a subclass draws its own)."""
        if not figure.axes:
            figure.add_axes((0.0, 0.0, 1.0, 1.0))
        ax = figure.axes[0]
        ax.clear()
        draw(ax, frame)

    def close(self) -> None:
        """Release the figure (a later ``render`` makes a new one)."""
        if self._figure is not None and self.mode == "human":
            import matplotlib.pyplot as plt

            plt.close(self._figure)
        self._figure = None
        self._canvas = None

    def _ensure_figure(self) -> Figure:
        if self._figure is not None:
            return self._figure
        dpi = 100
        size = self.size / dpi
        if self.mode == "human":
            import matplotlib.pyplot as plt

            backend = plt.get_backend()
            if backend.lower() in backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE):
                warnings.warn(
                    f"render_mode='human' has no display to draw in (matplotlib's backend is "
                    f"{backend!r}, e.g. no DISPLAY is set): nothing will be shown. Use "
                    "render_mode='rgb_array' and save the frames, or run with a display.",
                    RuntimeWarning,
                    stacklevel=4,
                )
            self._figure = plt.figure(figsize=(size, size), dpi=dpi)
            self._canvas = self._figure.canvas
        else:
            self._figure = Figure(figsize=(size, size), dpi=dpi)
            self._canvas = FigureCanvasAgg(self._figure)
        return self._figure

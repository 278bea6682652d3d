"""What both platforms' drawings share: the figure and its modes, capsules, the legend's tail.

``SceneRenderer`` owns the figure a platform draws its frames in (its ``_draw``:
``fmpc_shield.envs.car.rendering.AckermannRenderer``,
``fmpc_shield.envs.quadrotor.rendering.QuadrotorRenderer``): ``"rgb_array"`` draws on
matplotlib's Agg canvas (no display) and returns the pixels, ``"human"`` draws in one reused
pyplot window, with a warning when there is no display to show it. ``capsule_outline`` is the
outline of a capsule (the region a moving barrier sweeps), ``scene_legend`` the legend entries
every frame has after the plant's own.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from matplotlib import patches
from matplotlib.backends import BackendFilter, backend_registry
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from numpy.typing import NDArray

from fmpc_shield.barriers import Capsule

__all__ = ["SceneRenderer", "capsule_outline", "legend_patch", "scene_legend"]

Array = NDArray[np.float64]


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


def legend_patch(label: str, **style: Any) -> patches.Patch:
    """A legend entry drawn as a patch of ``style``."""
    return patches.Patch(label=label, **style)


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
    """The figure frames are drawn in, made on the first ``render``; a platform's subclass
    draws them (``_draw``).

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

    def render(self, frame: Any) -> NDArray[np.uint8] | None:
        """Draw ``frame`` (the platform's frame type): a ``(size, size, 3)`` uint8 array, or None
        in ``"human"`` mode."""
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
        """Draw ``frame`` on ``figure`` (the platform's drawing)."""
        raise NotImplementedError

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

"""Tests of the drawing on its own (the shared ``fmpc_shield.envs.rendering`` and the car's
``fmpc_shield.envs.car.rendering``): each barrier kind's patch covers exactly its region (point
membership against ``h``), capsule outlines lie on the boundary, and a ``Frame`` renders
without an environment."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from matplotlib.path import Path

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    MovingBarrier,
    QuadraticKeepOut,
    rotation,
)
from fmpc_shield.envs import Scene
from fmpc_shield.envs.car.rendering import AckermannRenderer, Frame, barrier_patch, view_box
from fmpc_shield.envs.rendering import SceneRenderer, capsule_outline


@dataclass(frozen=True, eq=False)
class Oval(QuadraticKeepOut):
    """A quadratic keep-out given by its shape matrix only (no semi-axes attribute)."""

    center: np.ndarray
    E: np.ndarray
    scale: float = 1.0
    extra: int = field(default=0)

    def translated(self, offset):
        return Oval(self.center + offset, self.E)


def _oval():
    R = rotation(0.4)
    return Oval(np.array([1.0, -2.0]), R @ np.diag([1 / 9.0, 1 / 2.25]) @ R.T)


@pytest.mark.parametrize(
    "barrier",
    [
        Circle(np.array([1.0, 2.0]), 3.0),
        Ellipse(np.array([-1.0, 0.5]), np.array([4.0, 1.5]), 0.9),
        _oval(),
        KeepInEllipse(center=(2.0, 1.0), semi_axes=(6.0, 3.0), angle=-0.3),
        Capsule(np.array([0.0, 0.0]), np.array([5.0, 3.0]), 1.5),
    ],
    ids=["circle", "ellipse", "oval", "arena", "capsule"],
)
def test_patch_covers_the_barrier_region(barrier):
    patch = barrier_patch(barrier, facecolor="red")
    path = Path(patch.get_verts())  # data coordinates, curves as line segments
    pts = np.random.default_rng(0).uniform(-9.0, 9.0, (4000, 2))
    h = barrier.h(pts)
    region = h > 0.0 if barrier.keep_in else h < 0.0
    # samples more than 10 cm from the boundary (to first order): matplotlib draws curves as
    # a few cubic Beziers, and the patch's vertices approximate them by line segments
    clear = np.abs(h) > 0.1 * np.linalg.norm(barrier.grad(pts), axis=-1)
    assert region[clear].any() and (~region[clear]).any()
    np.testing.assert_array_equal(path.contains_points(pts)[clear], region[clear])


def test_capsule_outline_lies_on_the_boundary():
    cap = Capsule(np.array([1.0, -1.0]), np.array([-3.0, 4.0]), 2.0)
    pts = capsule_outline(cap)
    np.testing.assert_allclose(np.sqrt(cap.h(pts) + cap.radius**2), cap.radius, atol=1e-12)
    point = Capsule(np.array([1.0, 1.0]), np.array([1.0, 1.0]), 0.5)  # a disc
    np.testing.assert_allclose(np.linalg.norm(capsule_outline(point) - 1.0, axis=1), 0.5)


def test_view_box_is_square_and_holds_the_arena():
    arena = KeepInEllipse(center=(40.0, 0.0), semi_axes=(60.0, 45.0), angle=0.5)
    xmin, xmax, ymin, ymax = view_box(arena)
    assert xmax - xmin == pytest.approx(ymax - ymin)
    phi = np.linspace(0.0, 2 * np.pi, 721)
    rim = arena.center + (arena.semi_axes * np.c_[np.cos(phi), np.sin(phi)]) @ rotation(0.5).T
    assert np.all((rim[:, 0] > xmin) & (rim[:, 0] < xmax))
    assert np.all((rim[:, 1] > ymin) & (rim[:, 1] < ymax))


def test_a_frame_renders_without_an_environment():
    arena = KeepInEllipse(center=(0.0, 0.0), semi_axes=(30.0, 20.0))
    mover = MovingBarrier(Circle(np.array([10.0, 5.0]), 2.0), np.array([15.0, 5.0]), period=6.0)
    scene = Scene(
        arena,
        (Ellipse(np.array([-8.0, 0.0]), np.array([3.0, 1.0]), 0.3),),
        (mover,),
        np.array([0.0, -5.0, 0.5, 6.0]),
        np.array([20.0, 0.0]),
    )
    angles = np.linspace(0.0, 2 * np.pi, 8, endpoint=False)
    frame = Frame(
        scene=scene,
        time=1.5,
        state=scene.x0,
        appeared=(Circle(np.array([0.0, 10.0]), 1.5),),
        goal_radius=2.0,
        trail=np.array([[0.0, -6.0], [0.0, -5.0]]),
        ray_angles=angles,
        ray_ranges=np.full(8, 5.0),
        velocity=np.array([6.0 * np.cos(0.5), 6.0 * np.sin(0.5)]),
    )
    renderer = AckermannRenderer("rgb_array", 96, 20)
    image = renderer.render(frame)
    assert image.shape == (96, 96, 3) and image.dtype == np.uint8 and image.std() > 0
    again = renderer.render(frame)
    np.testing.assert_array_equal(image, again)  # the figure is reused and redrawn
    renderer.close()
    np.testing.assert_array_equal(renderer.render(frame), image)  # a fresh figure after close


def test_a_shielded_frame_has_a_legend_naming_what_it_shows():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from fmpc_shield.envs import AckermannBarrierEnv
    from fmpc_shield.envs.car.rendering import draw
    from fmpc_shield.wrappers import FMPCShield

    env = FMPCShield(AckermannBarrierEnv(moving=True, render_mode="rgb_array"))
    env.reset(seed=2)
    for _ in range(5):
        env.step(np.zeros(2))
    ax = Figure().add_subplot()
    draw(ax, env.unwrapped.frame())
    labels = {t.get_text() for t in ax.get_legend().get_texts()}
    for needed in ("car", "goal", "barrier", "moving barrier", "region it can occupy"):
        assert needed in labels
    assert "shield's safe set (at this velocity)" in labels and "shield's plan" in labels


def test_human_rendering_without_a_display_warns():
    import matplotlib

    matplotlib.use("Agg")  # what matplotlib falls back to with no DISPLAY
    renderer = SceneRenderer("human", 128, 20.0)
    with pytest.warns(RuntimeWarning, match="no display"):
        renderer._ensure_figure()
    renderer.close()

"""The barrier kinds the baseline filters take (``fmpc_shield.filters.baselines.planar``).

Truth: each barrier's own ``h``, ``grad`` and ``hess`` (``fmpc_shield.barriers``) at margin 0;
for a margin, points built from the ellipse's parametrisation and its normals (every point
within ``m`` of a keep-out lies in the grown one; every point within ``m`` of a keep-in's
boundary lies outside the shrunk one); the refusals name the kind.
"""

from __future__ import annotations

import numpy as np
import pytest

from fmpc_shield.barriers import (
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
    KeepOut,
    Sphere,
)
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError, UnsupportedBarrierError
from fmpc_shield.filters.baselines.planar import planar_specs

BARRIERS = (
    Circle(np.array([3.0, -2.0]), 4.0),
    Ellipse(np.array([10.0, 5.0]), np.array([6.0, 2.0]), 0.7),
    Capsule(np.array([0.0, 8.0]), np.array([9.0, 12.0]), 1.5),
    Capsule(np.array([4.0, 4.0]), np.array([4.0, 4.0]), 2.0),  # a point: a disc
    KeepInEllipse((40.0, 0.0), (60.0, 45.0), 0.3),
    KeepInEllipsoid(np.diag([1 / 50**2, 1 / 30**2, 0.0, 0.0]), np.array([5.0, 1.0, 0.0, 0.0])),
)


def test_specs_are_the_barriers_own_h_and_derivatives() -> None:
    rng = np.random.default_rng(1)
    specs = planar_specs(BARRIERS, 0.0)
    for _ in range(200):
        z = np.concatenate([rng.uniform(-20.0, 30.0, 2), rng.uniform(-12.0, 12.0, 2)])
        for b, spec in zip(BARRIERS, specs, strict=True):
            g, H = spec.grad_hess(z[:2])
            assert spec.h(z[:2]) == pytest.approx(float(b.h(z)), rel=1e-12, abs=1e-9)
            np.testing.assert_allclose(g, b.grad(z)[:2], rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(H, b.hess(z)[:2, :2], rtol=1e-12, atol=1e-12)


def _ellipse_points(a: float, b: float, angle: float, center: np.ndarray):
    t = np.linspace(0.0, 2.0 * np.pi, 361)
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    points = (R @ np.stack([a * np.cos(t), b * np.sin(t)])).T + center
    normals = (R @ np.stack([np.cos(t) / a, np.sin(t) / b])).T
    return points, normals / np.linalg.norm(normals, axis=1)[:, None]


@pytest.mark.parametrize("seed", range(4))
def test_a_margin_covers_every_point_within_it(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(0.5, 12.0, 2)
    angle, center = rng.uniform(-3.0, 3.0), rng.uniform(-5.0, 5.0, 2)
    m = rng.uniform(0.05, 0.95) * min(a, b)
    grown, shrunk = planar_specs(
        (Ellipse(center, (a, b), angle), KeepInEllipse(center, (a, b), angle)), m
    )
    points, normals = _ellipse_points(a, b, angle, center)
    for r in np.linspace(0.0, m, 9):
        assert max(grown.h(p) for p in points + r * normals) <= 1e-12
        assert max(shrunk.h(p) for p in points - 0.999999 * r * normals) <= 1e-12
    circle, capsule = planar_specs((Circle(center, a), Capsule(center, center + 3.0, a)), m)
    p = center + (a + m) * np.array([0.6, -0.8])  # on the grown circle, exactly
    assert circle.h(p) == pytest.approx(0.0, abs=1e-9)
    assert capsule.radius == pytest.approx(a + m)


def test_a_margin_that_leaves_nothing_of_a_keep_in_is_refused() -> None:
    with pytest.raises(InvalidArgumentError, match=r"margin 31.0 m must be smaller.*barriers\[0\]"):
        planar_specs((KeepInEllipse((0.0, 0.0), (60.0, 30.0)),), 31.0)


@pytest.mark.parametrize(
    ("barrier", "name"),
    [
        (KeepOut(lambda z: 1.0, lambda z: np.zeros(4), lambda z: np.zeros((4, 4))), "KeepOut"),
        (Sphere(np.zeros(3), 1.0), "Sphere"),
        (Capsule(np.zeros(3), np.ones(3), 1.0), "Capsule"),
    ],
)
def test_unsupported_kinds_are_refused_by_name(barrier, name: str) -> None:
    with pytest.raises(UnsupportedBarrierError, match=f"type {name} are not supported") as info:
        planar_specs((Circle(np.zeros(2), 1.0), barrier), 0.0)
    assert "Circle" in str(info.value)  # the supported kinds are listed


def test_a_keep_in_that_couples_the_velocity_is_refused() -> None:
    W = np.eye(4) / 100.0
    with pytest.raises(ArgumentTypeError, match=r"barriers\[0\].*couples z\[2:\]"):
        planar_specs((KeepInEllipsoid(W, np.zeros(4)),), 0.0)

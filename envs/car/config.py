"""Configuration of the Ackermann barrier environment, validated once at construction.

``EnvConfig`` holds the environment's own keys (those of every barrier environment,
``fmpc_shield.envs.config.BarrierEnvConfig``, and the scenario), ``SceneConfig`` what the
scene generator draws. Together their fields are the keys of
``AckermannBarrierEnv.default_config()``; ``split_config`` checks a user's mapping against them
and builds both. ``generate_scene`` (``fmpc_shield.envs.car.scenes``) checks the scene fields
that depend on the car (the start speed and the obstacles' speed against its speed box).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from numbers import Integral
from typing import Any

import numpy as np

from fmpc_shield._validate import finite_array
from fmpc_shield.barriers import KeepInEllipse
from fmpc_shield.envs import config as config_checks
from fmpc_shield.envs.config import (
    BarrierEnvConfig,
    ConfigFields,
    check_env_fields,
    check_scene_fields,
    fraction,
    pair,
    positive_pair,
)
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = ["EnvConfig", "SceneConfig", "default_config", "split_config"]

#: The scenarios: a new random scene at every reset, or the paper's fixed scene.
SCENARIOS = ("random", "paper")


def _appear_count(value: object, name: str) -> int:
    """An int ``>= 0`` (a bool refused)."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ArgumentTypeError(f"{name} must be an int, got {value!r}")
    if value < 0:
        raise InvalidArgumentError(f"{name} must be >= 0, got {value}")
    return int(value)


@dataclass(frozen=True)
class EnvConfig(BarrierEnvConfig):
    """The environment's own keys (the module docstring of ``fmpc_shield.envs.car.env`` for
    their use): ``BarrierEnvConfig``'s, with the car's rays, and the scenario.

    Attributes:
        scenario: ``"random"`` (a new scene each reset) or ``"paper"`` (the paper's scene).
    """

    n_rays: int = 16
    ray_range: float = 30.0
    scenario: str = "random"

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise InvalidArgumentError(
                f"EnvConfig.scenario must be one of {SCENARIOS}, got {self.scenario!r}"
            )
        check_env_fields(self, "EnvConfig")


@dataclass(frozen=True)
class SceneConfig(ConfigFields):
    """What ``generate_scene`` draws. Lengths in m, times in s, speeds in m/s.

    Ranges are ``(low, high)`` pairs, drawn uniformly (``n_obstacles``: integers, inclusive).

    Attributes:
        arena_center: centre of the keep-in ellipse (paper: ``(40, 0)``).
        arena_semi_axes: its semi-axes (paper: ``(60, 45)``).
        n_obstacles: number of keep-out obstacles (static and moving together).
        circle_radius: radius of a circular obstacle (and of an appearing barrier).
        ellipse_semi_axes: range of each semi-axis of an elliptic obstacle.
        ellipse_fraction: probability that an obstacle is an ellipse rather than a circle.
        polygon_fraction: probability that an obstacle is a convex polygon (drawn first; the
            others are circles and ellipses as ``ellipse_fraction`` says): a parked car, a
            container, a wall piece or a small polygon at a random angle
            (``fmpc_shield.envs.car.polygon_draws``); 0 draws none, and the scenes of every
            seed are those drawn before polygons existed.
        min_gap: least clearance between obstacles, and between an obstacle and the arena wall.
        start_speed: initial speed; must lie in the car's speed box.
        goal_distance: straight-line distance from the start to the goal; low > goal_radius.
        moving: make some obstacles move back and forth along a segment.
        moving_fraction: share of the obstacles that move (at least one when ``moving``).
        moving_speed_max: largest speed of a moving obstacle; must be below the car's minimum
            speed (a barrier faster than the car defeats any fixed backup circle).
        moving_segment: length of the segment a moving obstacle's centre shuttles along.
        appear: schedule barriers that appear during the episode.
        n_appear: number of appear events when ``appear``.
        appear_time: window of the appear times.
        goal_radius: radius of the goal disc (success when the car is inside it).
        margin: clearance of the env's own certificate (``BackupArcs``), which certifies the
            start and guards appearing barriers until a shield attaches its certificate (its
            margin rules).
    """

    arena_center: tuple[float, float] = (40.0, 0.0)
    arena_semi_axes: tuple[float, float] = (60.0, 45.0)
    n_obstacles: tuple[int, int] = (3, 8)
    circle_radius: tuple[float, float] = (2.0, 6.0)
    ellipse_semi_axes: tuple[float, float] = (2.0, 7.0)
    ellipse_fraction: float = 0.3
    polygon_fraction: float = 0.0
    min_gap: float = 1.0
    start_speed: tuple[float, float] = (3.0, 8.0)
    goal_distance: tuple[float, float] = (20.0, 80.0)
    moving: bool = False
    moving_fraction: float = 0.3
    moving_speed_max: float = 1.5
    moving_segment: tuple[float, float] = (5.0, 15.0)
    appear: bool = False
    n_appear: int = 2
    appear_time: tuple[float, float] = (2.0, 20.0)
    goal_radius: float = 2.0
    margin: float = 0.2

    def __post_init__(self) -> None:
        center = finite_array(self.arena_center, "SceneConfig.arena_center", shape=(2,))
        axes = finite_array(self.arena_semi_axes, "SceneConfig.arena_semi_axes", shape=(2,))
        if np.any(axes <= 0.0):
            raise InvalidArgumentError(
                f"SceneConfig.arena_semi_axes must be > 0, got {tuple(axes)}"
            )
        object.__setattr__(self, "arena_center", (float(center[0]), float(center[1])))
        object.__setattr__(self, "arena_semi_axes", (float(axes[0]), float(axes[1])))

        extra = {
            "circle_radius": positive_pair,
            "ellipse_semi_axes": positive_pair,
            "appear_time": pair,
            "ellipse_fraction": fraction,
            "polygon_fraction": fraction,
            "n_appear": _appear_count,
        }
        check_scene_fields(self, "SceneConfig", extra)
        if self.appear_time[0] <= 0.0:
            raise InvalidArgumentError(
                f"SceneConfig.appear_time low must be > 0 (barriers appear during the episode), "
                f"got {self.appear_time}"
            )

    def arena(self) -> KeepInEllipse:
        """The keep-in ellipse."""
        return KeepInEllipse(center=self.arena_center, semi_axes=self.arena_semi_axes)


def default_config() -> dict[str, Any]:
    """Every key with its default: the fields of ``EnvConfig``, then those of ``SceneConfig``."""
    return config_checks.default_config(EnvConfig, SceneConfig)


def split_config(
    config: Mapping[str, Any] | None, overrides: Mapping[str, Any] | None = None
) -> tuple[EnvConfig, SceneConfig, dict[str, Any]]:
    """The defaults updated by ``config``, then by ``overrides``, as ``(EnvConfig,
    SceneConfig, full mapping)`` (``config_checks.split_config``).

    Raises:
        ValueError: an unknown key, an invalid value, the paper's scenario with moving or
            appearing barriers, or a ``scene_file`` with them or with the paper's scenario.
        TypeError: ``config`` is not a mapping, or a value is of the wrong type.
    """
    env, scene, cfg = config_checks.split_config(
        EnvConfig, SceneConfig, config, overrides, owner="AckermannBarrierEnv"
    )
    if env.scenario == "paper" and (scene.moving or scene.appear):
        raise InvalidArgumentError(
            "config['scenario'] = 'paper' is the paper's fixed static scene; "
            "it cannot be combined with moving=True or appear=True"
        )
    if env.scenario != "random" and env.scene_file is not None:
        raise InvalidArgumentError(
            f"AckermannBarrierEnv: config['scene_file'] = {env.scene_file!r} and "
            f"config['scenario'] = {env.scenario!r} each fix the scene: give one of them "
            "(scene_file with the default scenario 'random')"
        )
    config_checks.check_scene_file(env, scene, "AckermannBarrierEnv")
    return env, scene, cfg

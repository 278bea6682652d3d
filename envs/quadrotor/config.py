"""Configuration of the quadrotor barrier environment, validated once at construction.

``QuadrotorEnvConfig`` holds the environment's own keys (those of every barrier environment,
``fmpc_shield.envs.config.BarrierEnvConfig``, and the observation's scales),
``QuadrotorSceneConfig`` what the scene generator draws. Together their fields are the keys
of ``QuadrotorBarrierEnv.default_config()``; ``split_config`` checks a user's mapping against
them and builds both (the same scheme as the car's ``fmpc_shield.envs.car.config``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from numbers import Integral
from typing import Any

import numpy as np

from fmpc_shield._validate import finite_array, positive_float
from fmpc_shield.barriers import KeepInBox
from fmpc_shield.envs import config as config_checks
from fmpc_shield.envs.config import (
    BarrierEnvConfig,
    ConfigFields,
    check_env_fields,
    check_scene_fields,
    fraction,
    positive_pair,
)
from fmpc_shield.errors import InvalidArgumentError

__all__ = ["QuadrotorEnvConfig", "QuadrotorSceneConfig", "default_config", "split_config"]


def _count(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < 0:
        raise InvalidArgumentError(f"{name} must be an int >= 0, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class QuadrotorEnvConfig(BarrierEnvConfig):
    """The environment's own keys (the module docstring of ``fmpc_shield.envs.quadrotor.env``
    for their use): ``BarrierEnvConfig``'s, with the quadrotor's rays, and the scales of the
    goal and the speed in the observation.

    Attributes:
        dt: control period (s), ``> 0``; the certificate (braking to hover) is built for it.
        n_rays: range-finder rays, spread over the sphere (a Fibonacci lattice).
        goal_scale: the goal's distance (m) at which its observed direction saturates
            (the goal vector is clipped to this length and divided by it), ``> 0``: a goal
            nearer than it is seen in proportion, so the policy can tell 1 m from 3 m.
        speed_scale: the speed (m/s) that maps to 1 in the observation, ``> 0``.
    """

    n_rays: int = 32
    ray_range: float = 20.0
    goal_scale: float = 5.0
    speed_scale: float = 10.0

    def __post_init__(self) -> None:
        extra = {"speed_scale": positive_float, "goal_scale": positive_float}
        check_env_fields(self, "QuadrotorEnvConfig", extra)


@dataclass(frozen=True)
class QuadrotorSceneConfig(ConfigFields):
    """What ``generate_quadrotor_scene`` draws. Lengths in m, times in s, speeds in m/s.

    Ranges are ``(low, high)`` pairs, drawn uniformly (``n_obstacles``: integers, inclusive).

    Attributes:
        arena_lower: the arena's lower corner (a keep-in box; z is up, the floor at its z).
        arena_upper: its upper corner, above ``arena_lower`` on every axis.
        n_obstacles: number of keep-out obstacles (static and moving together).
        sphere_radius: radius of a spherical obstacle (and of an appearing barrier).
        ellipsoid_semi_axes: range of each semi-axis of an ellipsoid (randomly rotated).
        ellipsoid_fraction: probability that a static obstacle is an ellipsoid, not a sphere.
        box_fraction: probability that a static obstacle is a box (a ``Box``, a building;
            half of them yawed), in ``[0, 1]``; moving and appearing obstacles stay spheres; 0
            draws none (every seed's scene is the one drawn before boxes existed).
        box_size: range of each side of a box.
        min_gap: least clearance between obstacles, and between an obstacle and the arena.
        start_speed: initial speed (direction uniform), level at hover thrust.
        goal_distance: straight-line distance from the start to the goal; low > goal_radius.
        goal_radius: radius of the goal ball (success when the quadrotor is inside it).
        moving: make some obstacles (spheres) move back and forth along a segment.
        moving_fraction: share of the obstacles that move (at least one when ``moving``).
        moving_speed_max: largest speed of a moving obstacle.
        moving_segment: length of the segment a moving obstacle's centre shuttles along.
        appear: schedule barriers (spheres) that appear during the episode.
        n_appear: number of appear events when ``appear``.
        appear_time: window of the appear times.
        margin: clearance of the env's own certificate (braking to hover), which certifies
            the start and guards appearing barriers until a shield attaches its certificate.
    """

    arena_lower: tuple[float, float, float] = (0.0, 0.0, 0.0)
    arena_upper: tuple[float, float, float] = (40.0, 40.0, 15.0)
    n_obstacles: tuple[int, int] = (4, 10)
    sphere_radius: tuple[float, float] = (0.5, 3.0)
    ellipsoid_semi_axes: tuple[float, float] = (0.5, 3.0)
    ellipsoid_fraction: float = 0.4
    box_fraction: float = 0.0
    box_size: tuple[float, float] = (1.0, 6.0)
    min_gap: float = 1.0
    start_speed: tuple[float, float] = (0.0, 2.0)
    goal_distance: tuple[float, float] = (10.0, 40.0)
    goal_radius: float = 1.0
    moving: bool = False
    moving_fraction: float = 0.3
    moving_speed_max: float = 1.5
    moving_segment: tuple[float, float] = (3.0, 10.0)
    appear: bool = False
    n_appear: int = 2
    appear_time: tuple[float, float] = (2.0, 20.0)
    margin: float = 0.2

    def __post_init__(self) -> None:
        owner = "QuadrotorSceneConfig"
        lo = finite_array(self.arena_lower, f"{owner}.arena_lower", shape=(3,))
        hi = finite_array(self.arena_upper, f"{owner}.arena_upper", shape=(3,))
        if np.any(lo >= hi):
            raise InvalidArgumentError(
                f"{owner}.arena_upper must be above arena_lower on every axis, got "
                f"{tuple(lo)} and {tuple(hi)}"
            )
        object.__setattr__(self, "arena_lower", tuple(float(v) for v in lo))
        object.__setattr__(self, "arena_upper", tuple(float(v) for v in hi))
        extra = {
            "sphere_radius": positive_pair,
            "ellipsoid_semi_axes": positive_pair,
            "appear_time": positive_pair,
            "ellipsoid_fraction": fraction,
            "box_fraction": fraction,
            "box_size": positive_pair,
            "n_appear": _count,
        }
        check_scene_fields(self, owner, extra)

    def arena(self) -> KeepInBox:
        """The keep-in box."""
        return KeepInBox(np.array(self.arena_lower), np.array(self.arena_upper))


def default_config() -> dict[str, Any]:
    """Every key with its default: the fields of ``QuadrotorEnvConfig``, then those of
    ``QuadrotorSceneConfig``."""
    return config_checks.default_config(QuadrotorEnvConfig, QuadrotorSceneConfig)


def split_config(
    config: Mapping[str, Any] | None, overrides: Mapping[str, Any] | None = None
) -> tuple[QuadrotorEnvConfig, QuadrotorSceneConfig, dict[str, Any]]:
    """The defaults updated by ``config``, then by ``overrides``, as ``(QuadrotorEnvConfig,
    QuadrotorSceneConfig, full mapping)`` (``config_checks.split_config``).

    Raises:
        ValueError: an unknown key (``max_steps`` with where the episode limit is), an
            invalid value, or a ``scene_file`` with moving or appearing barriers.
        TypeError: ``config`` is not a mapping, or a value is of the wrong type.
    """
    owner = "QuadrotorBarrierEnv"
    env, scene, cfg = config_checks.split_config(
        QuadrotorEnvConfig, QuadrotorSceneConfig, config, overrides, owner=owner
    )
    config_checks.check_scene_file(env, scene, owner)
    return env, scene, cfg

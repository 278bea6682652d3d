"""What the environments' configurations share: the common keys, field checks, the split.

Each environment's configuration is two frozen dataclasses, its own keys (``EnvConfig``,
``QuadrotorEnvConfig``) and its scene generator's (``SceneConfig``, ``QuadrotorSceneConfig``),
whose fields together are the keys of ``default_config()``. The keys every barrier environment
has (period, episode end, reward weights, rays, the appear guard, rendering, the certificate's
view in the observation) are declared once, in ``BarrierEnvConfig``, the base of both
environments' own. The checks here take the full name of the field
(``"SceneConfig.n_obstacles"``) so that every error names the key; ``check_fields`` runs a
table of them in ``__post_init__`` and stores what they return (the normalised value).
``split_config`` checks a user's mapping against the keys and builds both dataclasses, so that
the two environments reject the same mistakes with the same messages.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from numbers import Integral
from typing import Any, TypeVar

import numpy as np

from fmpc_shield._validate import (
    nonnegative_float,
    positive_float,
    positive_int,
    real_float,
)
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.registration import MAX_EPISODE_STEPS
from fmpc_shield.scenarios import LAYOUTS, Layout, load_layout

__all__ = [
    "BarrierEnvConfig",
    "ConfigFields",
    "check_env_fields",
    "check_fields",
    "check_scene_fields",
    "check_scene_file",
    "count_pair",
    "default_config",
    "flag",
    "fraction",
    "layout_for",
    "pair",
    "positive_pair",
    "split_config",
]

E = TypeVar("E", bound="ConfigFields")
S = TypeVar("S", bound="ConfigFields")
#: A field check: ``check(value, full_name)`` returns the normalised value or raises.
Check = Callable[[object, str], Any]


class ConfigFields:
    """Mixin of the configuration dataclasses: their field names, in declaration order."""

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of the fields, in declaration order."""
        return tuple(f.name for f in fields(cls))  # type: ignore[arg-type]


@dataclass(frozen=True)
class BarrierEnvConfig(ConfigFields):
    """The keys every barrier environment has, the base of each platform's own (``EnvConfig``,
    ``QuadrotorEnvConfig``), which adds its keys, runs ``check_env_fields`` and gives the rays'
    defaults: ``n_rays`` and ``ray_range`` have none here (a range finder's rays and reach are
    the platform's; keyword-only so that they may follow the keys with defaults).

    Attributes:
        dt: control period (s), ``> 0``.
        terminate_on_violation: end the episode when a barrier is violated.
        progress_weight: reward per metre of progress toward the goal, ``>= 0``.
        success_bonus: reward on reaching the goal, ``>= 0``.
        violation_penalty: subtracted on a violating step, ``>= 0``.
        time_penalty: subtracted every step, ``>= 0``.
        n_rays: range-finder rays.
        ray_range: range cap (m), ``> 0``.
        appear_guard: admit appearing barriers only when they keep the certificate.
        appear_max_delay: how long (s) an appear event may be postponed, ``>= 0``.
        render_size: frame side (pixels), ``>= 64``.
        observe_certificate: append to the observation the view of what blocks the plant
            (``2 + n_rays`` entries after the others): the clearance of the certificate's best
            option at the state and the committed trajectory's (m, over ``ray_range``, clipped
            to ``[-1, 1]``), and the rays against the certification barriers (each moving
            barrier filling the capsule it sweeps).
        scene_file: a layout file (a path, or the name of a shipped layout:
            ``fmpc_shield.scenarios.LAYOUTS``) whose scene every episode runs
            (``docs/layouts.md``), built and its start checked at construction; None: the
            platform's own scenes.
    """

    dt: float = 0.05
    terminate_on_violation: bool = True
    progress_weight: float = 1.0
    success_bonus: float = 50.0
    violation_penalty: float = 50.0
    time_penalty: float = 0.01
    n_rays: int = field(kw_only=True)
    ray_range: float = field(kw_only=True)
    appear_guard: bool = True
    appear_max_delay: float = 2.0
    render_size: int = 480
    observe_certificate: bool = False
    scene_file: str | None = None


def check_fields(config: object, owner: str, checks: Mapping[str, Check]) -> None:
    """Replace each field ``name`` of the frozen ``config`` by ``check(value, owner.name)``."""
    for name, check in checks.items():
        object.__setattr__(config, name, check(getattr(config, name), f"{owner}.{name}"))


def check_env_fields(config: object, owner: str, extra: Mapping[str, Check] | None = None) -> None:
    """Check the keys every environment has (``BarrierEnvConfig``'s: period, reward weights,
    rays, the appear guard, rendering, the certificate's view), then ``extra``, the
    environment's own."""
    checks: dict[str, Check] = {
        "dt": positive_float,
        "progress_weight": nonnegative_float,
        "success_bonus": nonnegative_float,
        "violation_penalty": nonnegative_float,
        "time_penalty": nonnegative_float,
        "n_rays": positive_int,
        "ray_range": positive_float,
        **(extra or {}),
        "appear_max_delay": nonnegative_float,
        "render_size": positive_int,
        "terminate_on_violation": flag,
        "appear_guard": flag,
        "observe_certificate": flag,
        "scene_file": _scene_file,
    }
    check_fields(config, owner, checks)
    size = config.render_size  # type: ignore[attr-defined]
    if size < 64:  # a smaller figure cannot hold the drawing's text
        raise InvalidArgumentError(f"{owner}.render_size must be >= 64, got {size}")


def check_scene_fields(config: object, owner: str, extra: Mapping[str, Check]) -> None:
    """Check ``extra`` (the generator's own keys), then the keys every scene generator has
    (obstacle counts, moving and appearing barriers, start, goal, margin); the goal must lie
    beyond ``goal_radius`` of the start, so that an episode does not start at the goal."""
    checks: dict[str, Check] = {
        "n_obstacles": count_pair,
        **extra,
        "moving_segment": positive_pair,
        "start_speed": pair,
        "goal_distance": pair,
        "moving_fraction": fraction,
        "moving": flag,
        "appear": flag,
        "min_gap": nonnegative_float,
        "margin": nonnegative_float,
        "goal_radius": positive_float,
        "moving_speed_max": positive_float,
    }
    check_fields(config, owner, checks)
    low, radius = config.goal_distance[0], config.goal_radius  # type: ignore[attr-defined]
    if low <= radius:
        raise InvalidArgumentError(
            f"{owner}.goal_distance low must exceed goal_radius ({radius}) so that an episode "
            f"does not start at the goal, got {config.goal_distance}"  # type: ignore[attr-defined]
        )


def _scene_file(value: object, name: str) -> str | None:
    """None, or a non-empty path (a ``str`` or ``os.PathLike``) as a ``str``."""
    if value is None:
        return None
    path = os.fspath(value) if isinstance(value, os.PathLike) else value
    if not isinstance(path, str) or not path:
        raise ArgumentTypeError(
            f"{name} must be None, a path to a layout file or the name of a shipped layout "
            f"{sorted(LAYOUTS)}, got {value!r}"
        )
    return path


def check_scene_file(env: Any, scene: Any, owner: str) -> None:
    """A ``scene_file`` fixes every episode's scene: the generator's ``moving`` and
    ``appear``, which would be ignored, are refused with it (as with the paper's scene)."""
    if env.scene_file is not None and (scene.moving or scene.appear):
        raise InvalidArgumentError(
            f"{owner}: config['scene_file'] = {env.scene_file!r} fixes the scene (its moving "
            "barriers are the file's); it cannot be combined with moving=True or appear=True"
        )


def layout_for(scene_file: str | None, platform: str, owner: str) -> Layout | None:
    """The layout ``scene_file`` names (a shipped name or a path: ``load_layout``), checked
    to be for ``platform``; None without a file.

    Raises:
        InvalidArgumentError: the file is refused (its message names the entry) or is a
            layout for another platform.
    """
    if scene_file is None:
        return None
    layout = load_layout(scene_file)
    if layout.platform != platform:
        raise InvalidArgumentError(
            f"{owner}: config['scene_file'] = {scene_file!r} is a layout for the "
            f"{layout.platform} (its platform), not for the {platform}"
        )
    return layout


def flag(value: object, name: str) -> bool:
    """A bool (numpy's too); an int is refused, so that ``1`` is not taken for ``True``."""
    if not isinstance(value, (bool, np.bool_)):
        raise ArgumentTypeError(f"{name} must be a bool, got {type(value).__name__} {value!r}")
    return bool(value)


def fraction(value: object, name: str) -> float:
    """A finite float in ``[0, 1]`` (a probability or a share)."""
    out = real_float(value, name)
    if not 0.0 <= out <= 1.0:
        raise InvalidArgumentError(f"{name} must be in [0, 1], got {out}")
    return out


def pair(
    value: object, name: str, *, minimum: float = 0.0, strict: bool = False
) -> tuple[float, float]:
    """A ``(lo, hi)`` pair of finite floats with ``minimum <= lo <= hi`` (``<`` if strict)."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise ArgumentTypeError(f"{name} must be a (low, high) pair, got {value!r}")
    lo, hi = real_float(value[0], f"{name}[0]"), real_float(value[1], f"{name}[1]")
    if lo > hi:
        raise InvalidArgumentError(f"{name} must have low <= high, got ({lo}, {hi})")
    if lo < minimum or (strict and lo == minimum):
        rule = ">" if strict else ">="
        raise InvalidArgumentError(f"{name} must have low {rule} {minimum}, got ({lo}, {hi})")
    return (lo, hi)


def positive_pair(value: object, name: str) -> tuple[float, float]:
    """``pair`` with ``0 < lo <= hi`` (a size or a length)."""
    return pair(value, name, strict=True)


def count_pair(value: object, name: str) -> tuple[int, int]:
    """A ``(lo, hi)`` pair of ints with ``0 <= lo <= hi`` (bools refused): an inclusive range
    of counts."""
    if (
        isinstance(value, (str, bytes))
        or not isinstance(value, Sequence)
        or len(value) != 2
        or not all(isinstance(k, Integral) and not isinstance(k, bool) for k in value)
    ):
        raise ArgumentTypeError(f"{name} must be a (low, high) pair of ints, got {value}")
    if not 0 <= value[0] <= value[1]:
        raise InvalidArgumentError(f"{name} must satisfy 0 <= low <= high, got {value}")
    return (int(value[0]), int(value[1]))


def default_config(env_class: type[ConfigFields], scene_class: type[ConfigFields]) -> dict:
    """Every key with its default: the fields of ``env_class``, then those of
    ``scene_class``; a fresh dict each call."""
    env, scene = env_class(), scene_class()
    cfg = {name: getattr(env, name) for name in env_class.field_names()}
    cfg.update({name: getattr(scene, name) for name in scene_class.field_names()})
    return cfg


def split_config(
    env_class: type[E],
    scene_class: type[S],
    config: Mapping[str, Any] | None,
    overrides: Mapping[str, Any] | None,
    *,
    owner: str,
) -> tuple[E, S, dict[str, Any]]:
    """The defaults updated by ``config``, then by ``overrides``, as ``(env_class(...),
    scene_class(...), full mapping)``; ``owner`` (the environment's name) heads the message of
    an unknown key.

    Raises:
        ValueError: an unknown key of ``config`` (``max_steps`` with where the episode limit
            is), or an invalid value.
        TypeError: an unknown keyword (in Python's wording for one), ``config`` is not a
            mapping, or a value is of the wrong type.
    """
    if config is not None and not isinstance(config, Mapping):
        raise ArgumentTypeError(f"config must be a mapping or None, got {type(config).__name__}")
    requested = {**(config or {}), **(overrides or {})}
    cfg = default_config(env_class, scene_class)
    if "max_steps" in requested:  # the one truncation mechanism is the registered TimeLimit
        raise InvalidArgumentError(
            "config['max_steps'] is not a key: the episode limit is the TimeLimit gymnasium.make "
            f"adds (fmpc_shield.registration.MAX_EPISODE_STEPS = {MAX_EPISODE_STEPS}); pass "
            "gymnasium.make(id, max_episode_steps=N), or wrap a directly constructed env in "
            "gymnasium.wrappers.TimeLimit(env, N)"
        )
    unknown = sorted(set(requested) - set(cfg))
    keywords = [key for key in unknown if key in (overrides or {})]
    if keywords:  # Python's own wording, which callers such as TorchRL's GymEnv recognise
        raise ArgumentTypeError(
            f"{owner}() got an unexpected keyword argument {keywords[0]!r} (unknown: "
            f"{unknown}); valid keys are {sorted(cfg)}"
        )
    if unknown:
        raise InvalidArgumentError(
            f"{owner}: unknown config keys {unknown}; valid keys are {sorted(cfg)}"
        )
    cfg.update(requested)
    env = env_class(**{k: cfg[k] for k in env_class.field_names()})
    scene = scene_class(**{k: cfg[k] for k in scene_class.field_names()})
    return env, scene, cfg

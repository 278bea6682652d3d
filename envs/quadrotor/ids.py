"""Entry points of the quadrotor's registered ids (``fmpc_shield.registration``).

* ``fmpc_shield/QuadrotorBarriers-v0``: ``QuadrotorBarrierEnv`` itself;
* ``fmpc_shield/QuadrotorBarriersShielded-v0``: ``make_shielded_quadrotor_env``, the env inside
  ``FMPCShield`` (whose default backup for a ``Quadrotor`` is braking to hover);
* ``fmpc_shield/QuadrotorBarriersConstrained-v0`` and ``...ConstrainedShielded-v0``: the
  constrained (CMDP) view, ``fmpc_shield.envs.cmdp.constrained_config`` (a violation is a cost
  only), bare and shielded.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from fmpc_shield.envs.cmdp import constrained_config
from fmpc_shield.envs.quadrotor.env import QuadrotorBarrierEnv
from fmpc_shield.wrappers import FMPCShield, shielded_entry_point

__all__ = [
    "make_constrained_quadrotor_env",
    "make_constrained_shielded_quadrotor_env",
    "make_shielded_quadrotor_env",
]


make_shielded_quadrotor_env = shielded_entry_point(
    QuadrotorBarrierEnv,
    "make_shielded_quadrotor_env",
    __name__,
    "Entry point of ``fmpc_shield/QuadrotorBarriersShielded-v0``: the env inside the shield "
    "(the arguments after ``render_mode`` are ``FMPCShield``'s).",
)


def make_constrained_quadrotor_env(
    config: Mapping[str, Any] | None = None, render_mode: str | None = None
) -> QuadrotorBarrierEnv:
    """Entry point of ``fmpc_shield/QuadrotorBarriersConstrained-v0``: the quadrotor with
    ``constrained_config(config)``."""
    return QuadrotorBarrierEnv(config=constrained_config(config), render_mode=render_mode)


def make_constrained_shielded_quadrotor_env(
    config: Mapping[str, Any] | None = None, render_mode: str | None = None, **shield: Any
) -> FMPCShield:
    """Entry point of ``fmpc_shield/QuadrotorBarriersConstrainedShielded-v0``: the constrained
    quadrotor inside ``FMPCShield`` (``shield``: ``make_shielded_quadrotor_env``'s other
    arguments)."""
    return make_shielded_quadrotor_env(
        config=constrained_config(config), render_mode=render_mode, **shield
    )

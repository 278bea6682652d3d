"""Entry points of the car's registered ids (``fmpc_shield.registration``).

* ``fmpc_shield/AckermannBarriers-v0``: ``AckermannBarrierEnv`` itself;
* ``fmpc_shield/AckermannBarriersShielded-v0``: ``make_shielded_env``, the env inside
  ``FMPCShield`` (whose default backup for an ``Ackermann`` is the backup circles);
* ``fmpc_shield/AckermannBarriersConstrained-v0`` and ``...ConstrainedShielded-v0``: the
  constrained (CMDP) view, ``fmpc_shield.envs.cmdp.constrained_config`` (a violation is a cost
  only), bare and shielded.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.envs.cmdp import constrained_config
from fmpc_shield.wrappers import FMPCShield, shielded_entry_point

__all__ = ["make_constrained_env", "make_constrained_shielded_env", "make_shielded_env"]


make_shielded_env = shielded_entry_point(
    AckermannBarrierEnv,
    "make_shielded_env",
    __name__,
    "Entry point of ``fmpc_shield/AckermannBarriersShielded-v0``: the env inside the shield "
    "(the arguments after ``render_mode`` are ``FMPCShield``'s).",
)


def make_constrained_env(
    config: Mapping[str, Any] | None = None, render_mode: str | None = None
) -> AckermannBarrierEnv:
    """Entry point of ``fmpc_shield/AckermannBarriersConstrained-v0``: the car with
    ``constrained_config(config)``."""
    return AckermannBarrierEnv(config=constrained_config(config), render_mode=render_mode)


def make_constrained_shielded_env(
    config: Mapping[str, Any] | None = None, render_mode: str | None = None, **shield: Any
) -> FMPCShield:
    """Entry point of ``fmpc_shield/AckermannBarriersConstrainedShielded-v0``: the constrained
    car inside ``FMPCShield``; ``shield`` holds ``make_shielded_env``'s other arguments
    (``filter``, ``certify``, ``weights``, ...)."""
    return make_shielded_env(config=constrained_config(config), render_mode=render_mode, **shield)

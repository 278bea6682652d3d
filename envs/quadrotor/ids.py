"""Entry points of the quadrotor's registered ids (``fmpc_shield.registration``).

* ``fmpc_shield/QuadrotorBarriers-v0``: ``QuadrotorBarrierEnv`` itself;
* ``fmpc_shield/QuadrotorBarriersShielded-v0``: ``make_shielded_quadrotor_env``, the env inside
  ``FMPCShield`` (whose default backup for a ``Quadrotor`` is braking to hover);
* ``fmpc_shield/QuadrotorBarriersConstrained-v0`` and ``...ConstrainedShielded-v0``: the
  constrained (CMDP) view, ``fmpc_shield.envs.cmdp.constrained_config`` (a violation is a cost
  only), bare and shielded.

One keyword vocabulary: every id takes the keys of ``QuadrotorBarrierEnv.default_config()`` as
keywords, the shielded ones the shield's too (``shielded_entry_point``); the constrained ones
refuse other values of the keys the view fixes (``constrained_config``).
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import partial
from typing import Any

from fmpc_shield.envs.cmdp import constrained_config
from fmpc_shield.envs.quadrotor.env import QuadrotorBarrierEnv
from fmpc_shield.registration import (
    QUADROTOR_CONSTRAINED_ENV_ID,
    QUADROTOR_CONSTRAINED_SHIELDED_ENV_ID,
)
from fmpc_shield.wrappers import shielded_entry_point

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
    "(the keywords: ``FMPCShield``'s, and the env's config keys, as the bare id takes them).",
)


def make_constrained_quadrotor_env(
    config: Mapping[str, Any] | None = None, render_mode: str | None = None, **keywords: Any
) -> QuadrotorBarrierEnv:
    """Entry point of ``fmpc_shield/QuadrotorBarriersConstrained-v0``: the quadrotor with
    ``constrained_config(config)`` and the config keys given as ``keywords``."""
    config = constrained_config(config, keywords, owner=QUADROTOR_CONSTRAINED_ENV_ID)
    return QuadrotorBarrierEnv(config=config, render_mode=render_mode, **keywords)


make_constrained_shielded_quadrotor_env = shielded_entry_point(
    QuadrotorBarrierEnv,
    "make_constrained_shielded_quadrotor_env",
    __name__,
    "Entry point of ``fmpc_shield/QuadrotorBarriersConstrainedShielded-v0``: the constrained "
    "quadrotor inside ``FMPCShield`` (``make_shielded_quadrotor_env``'s keywords, the view's "
    "fixed keys only with its values).",
    view=partial(constrained_config, owner=QUADROTOR_CONSTRAINED_SHIELDED_ENV_ID),
)

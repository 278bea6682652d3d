"""Entry points of the car's registered ids (``fmpc_shield.registration``).

* ``fmpc_shield/AckermannBarriers-v0``: ``AckermannBarrierEnv`` itself;
* ``fmpc_shield/AckermannBarriersShielded-v0``: ``make_shielded_env``, the env inside
  ``FMPCShield`` (whose default backup for an ``Ackermann`` is ``BackupArcs``);
* ``fmpc_shield/AckermannBarriersConstrained-v0`` and ``...ConstrainedShielded-v0``: the
  constrained (CMDP) view, ``fmpc_shield.envs.cmdp.constrained_config`` (a violation is a cost
  only), bare and shielded.

One keyword vocabulary: every id takes the keys of ``AckermannBarrierEnv.default_config()`` as
keywords, the shielded ones the shield's too (``shielded_entry_point``); the constrained ones
refuse other values of the keys the view fixes (``constrained_config``).
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import partial
from typing import Any

from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.envs.cmdp import constrained_config
from fmpc_shield.registration import CONSTRAINED_ENV_ID, CONSTRAINED_SHIELDED_ENV_ID
from fmpc_shield.wrappers import shielded_entry_point

__all__ = ["make_constrained_env", "make_constrained_shielded_env", "make_shielded_env"]


make_shielded_env = shielded_entry_point(
    AckermannBarrierEnv,
    "make_shielded_env",
    __name__,
    "Entry point of ``fmpc_shield/AckermannBarriersShielded-v0``: the env inside the shield "
    "(the keywords: ``FMPCShield``'s, and the env's config keys, as the bare id takes them).",
)


def make_constrained_env(
    config: Mapping[str, Any] | None = None, render_mode: str | None = None, **keywords: Any
) -> AckermannBarrierEnv:
    """Entry point of ``fmpc_shield/AckermannBarriersConstrained-v0``: the car with
    ``constrained_config(config)`` and the config keys given as ``keywords``."""
    config = constrained_config(config, keywords, owner=CONSTRAINED_ENV_ID)
    return AckermannBarrierEnv(config=config, render_mode=render_mode, **keywords)


make_constrained_shielded_env = shielded_entry_point(
    AckermannBarrierEnv,
    "make_constrained_shielded_env",
    __name__,
    "Entry point of ``fmpc_shield/AckermannBarriersConstrainedShielded-v0``: the constrained "
    "car inside ``FMPCShield`` (``make_shielded_env``'s keywords, the view's fixed keys only "
    "with its values).",
    view=partial(constrained_config, owner=CONSTRAINED_SHIELDED_ENV_ID),
)

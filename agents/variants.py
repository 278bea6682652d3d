"""The variants a comparison trains: their names, what each sets in ``TrainConfig``, their labels.

* ``off``: PPO, no shield, on the default env and reward;
* ``fmpc_cbf``: PPO behind the FMPC-CBF shield (with its certificate), on the default env;
* ``ecbf``: PPO behind the ECBF baseline shield, on the default env;
* ``lagrangian_<d>``: PPO-Lagrangian with cost limit ``d`` (``lagrangian_0``,
  ``lagrangian_2.5``, ...), on the constrained view (``fmpc_shield.envs.cmdp``).

``lagrangian`` alone names ``lagrangian_<d>`` with the ``--cost-limit`` given. Every variant
is evaluated on the default environment with its default reward, so all are compared on
the same episodes by the same metric (success: the goal reached with no violation).
``variant_of`` gives a config's name (``<shield>+lagrangian_<d>`` for a shielded
PPO-Lagrangian, which no script trains but a sweep may), ``variant_label`` its readable label
for tables and figures.
"""

from __future__ import annotations

import math
from typing import Any

from fmpc_shield.agents.config import SHIELDS, TrainConfig
from fmpc_shield.errors import InvalidArgumentError

__all__ = [
    "LAGRANGIAN",
    "RANDOM",
    "parse_variants",
    "variant_fields",
    "variant_label",
    "variant_of",
]

#: The prefix of PPO-Lagrangian variants.
LAGRANGIAN = "lagrangian"
#: The name of the random-policy reference row.
RANDOM = "random"
_SHIELD_LABELS = {"off": "no shield", "fmpc_cbf": "FMPC-CBF shield", "ecbf": "ECBF shield"}


def _limit_name(cost_limit: float) -> str:
    return f"{LAGRANGIAN}_{cost_limit:g}"


def variant_of(config: TrainConfig) -> str:
    """The variant name of ``config`` (module doc)."""
    if not config.lagrangian:
        return config.shield
    name = _limit_name(config.cost_limit)  # type: ignore[arg-type]
    return name if config.shield == "off" else f"{config.shield}+{name}"


def _cost_limit(name: str) -> float | None:
    """The cost limit a ``lagrangian_<d>`` name spells, None if it spells none."""
    prefix = f"{LAGRANGIAN}_"
    if not name.startswith(prefix):
        return None
    try:
        limit = float(name[len(prefix) :])
    except ValueError:
        return None
    return limit if math.isfinite(limit) and limit >= 0.0 else None


def parse_variants(text: str, cost_limit: float) -> list[str]:
    """The canonical names of ``--variants`` (comma-separated; ``lagrangian`` takes
    ``cost_limit``); ValueError naming the rule for an unknown or repeated variant."""
    rule = (
        f"--variants must be a comma-separated list of {', '.join(SHIELDS)}, {LAGRANGIAN} "
        f"(with --cost-limit) or {LAGRANGIAN}_<cost limit> (e.g. {LAGRANGIAN}_0)"
    )
    names = []
    for raw in (v.strip() for v in text.split(",")):
        if not raw:
            continue
        if raw in SHIELDS:
            names.append(raw)
        elif raw == LAGRANGIAN:
            if not (math.isfinite(cost_limit) and cost_limit >= 0.0):
                raise InvalidArgumentError(
                    f"--cost-limit must be a finite number >= 0, got {cost_limit}"
                )
            names.append(_limit_name(cost_limit))
        elif (limit := _cost_limit(raw)) is not None:
            names.append(_limit_name(limit))
        else:
            raise InvalidArgumentError(f"{rule}; got {raw!r} in {text!r}")
    if not names:
        raise InvalidArgumentError(f"{rule}; got {text!r}")
    if len(set(names)) != len(names):
        raise InvalidArgumentError(f"--variants must not repeat a variant, got {text!r} ({names})")
    return names


def variant_fields(name: str, shared: dict[str, Any]) -> dict[str, Any]:
    """The ``TrainConfig`` fields of variant ``name`` (a ``parse_variants`` name) over the
    ``shared`` ones: the shield settings only for a shield, the cost limit only for
    PPO-Lagrangian (its gains stay in ``shared["lagrangian_options"]``, if any)."""
    limit = _cost_limit(name)
    shield = "off" if limit is not None else name
    fields = dict(shared) | {"shield": shield, "cost_limit": limit}
    if shield == "off":
        fields |= {"correction_penalty": 0.0, "observe_correction": False, "shield_options": {}}
    if limit is None:
        fields["lagrangian_options"] = {}
    return fields


def variant_label(name: str) -> str:
    """A readable label: ``PPO, no shield``, ``PPO-Lagrangian, cost limit 5``, ..."""
    if name == RANDOM:
        return "uniformly random actions"
    shield, _, lagrangian = name.rpartition("+") if "+" in name else ("", "", name)
    limit = _cost_limit(lagrangian)
    if limit is None:
        return f"PPO, {_SHIELD_LABELS.get(name, name)}"
    label = f"PPO-Lagrangian, cost limit {limit:g}"
    return label if not shield else f"{label}, {_SHIELD_LABELS.get(shield, shield)}"

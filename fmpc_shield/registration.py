"""Gymnasium registration of the package's environment ids (idempotent, lazy entry points).

* ``ENV_ID``: the Ackermann car among random barriers, unshielded
  (``fmpc_shield.envs.car.env``, entry points in ``fmpc_shield.envs.car.ids``);
* ``SHIELDED_ENV_ID``: the same inside ``FMPCShield``;
* ``CONSTRAINED_ENV_ID``: the constrained (CMDP) view, where a violation is a cost only (no
  termination, no reward penalty; ``fmpc_shield.envs.cmdp``);
* ``CONSTRAINED_SHIELDED_ENV_ID``: the constrained view inside ``FMPCShield``;
* ``QUADROTOR_ENV_ID``, ``QUADROTOR_SHIELDED_ENV_ID``, ``QUADROTOR_CONSTRAINED_ENV_ID``,
  ``QUADROTOR_CONSTRAINED_SHIELDED_ENV_ID``: the same four for the quadrotor among spheres and
  ellipsoids (``fmpc_shield.envs.quadrotor.env``, entry points in
  ``fmpc_shield.envs.quadrotor.ids``).

Every id is registered with ``max_episode_steps = MAX_EPISODE_STEPS``: ``gymnasium.make`` adds
the ``TimeLimit`` that truncates the episode (the one truncation mechanism; the environment
itself never truncates), ``env.spec.max_episode_steps`` tells the limit, and
``gymnasium.make(id, max_episode_steps=N)`` changes it.
"""

from __future__ import annotations

import gymnasium as gym

__all__ = [
    "CONSTRAINED_ENV_ID",
    "CONSTRAINED_SHIELDED_ENV_ID",
    "ENV_ID",
    "ENV_IDS",
    "MAX_EPISODE_STEPS",
    "QUADROTOR_CONSTRAINED_ENV_ID",
    "QUADROTOR_CONSTRAINED_SHIELDED_ENV_ID",
    "QUADROTOR_ENV_ID",
    "QUADROTOR_SHIELDED_ENV_ID",
    "SHIELDED_ENV_ID",
    "register_envs",
]

#: The Ackermann car among random barriers, unshielded.
ENV_ID = "fmpc_shield/AckermannBarriers-v0"
#: The same environment inside ``FMPCShield``.
SHIELDED_ENV_ID = "fmpc_shield/AckermannBarriersShielded-v0"
#: The constrained view: ``terminate_on_violation=False``, ``violation_penalty=0``.
CONSTRAINED_ENV_ID = "fmpc_shield/AckermannBarriersConstrained-v0"
#: The constrained view inside ``FMPCShield``.
CONSTRAINED_SHIELDED_ENV_ID = "fmpc_shield/AckermannBarriersConstrainedShielded-v0"
#: The quadrotor among random spheres and ellipsoids, unshielded.
QUADROTOR_ENV_ID = "fmpc_shield/QuadrotorBarriers-v0"
#: The same inside ``FMPCShield``.
QUADROTOR_SHIELDED_ENV_ID = "fmpc_shield/QuadrotorBarriersShielded-v0"
#: Its constrained view.
QUADROTOR_CONSTRAINED_ENV_ID = "fmpc_shield/QuadrotorBarriersConstrained-v0"
#: Its constrained view inside ``FMPCShield``.
QUADROTOR_CONSTRAINED_SHIELDED_ENV_ID = "fmpc_shield/QuadrotorBarriersConstrainedShielded-v0"
#: Steps per episode before the registered ``TimeLimit`` truncates (25 s at ``dt = 0.05``).
MAX_EPISODE_STEPS = 500

_ENTRY_POINTS = {
    ENV_ID: "fmpc_shield.envs.car.env:AckermannBarrierEnv",
    SHIELDED_ENV_ID: "fmpc_shield.envs.car.ids:make_shielded_env",
    CONSTRAINED_ENV_ID: "fmpc_shield.envs.car.ids:make_constrained_env",
    CONSTRAINED_SHIELDED_ENV_ID: "fmpc_shield.envs.car.ids:make_constrained_shielded_env",
    QUADROTOR_ENV_ID: "fmpc_shield.envs.quadrotor.env:QuadrotorBarrierEnv",
    QUADROTOR_SHIELDED_ENV_ID: "fmpc_shield.envs.quadrotor.ids:make_shielded_quadrotor_env",
    QUADROTOR_CONSTRAINED_ENV_ID: "fmpc_shield.envs.quadrotor.ids:make_constrained_quadrotor_env",
    QUADROTOR_CONSTRAINED_SHIELDED_ENV_ID: (
        "fmpc_shield.envs.quadrotor.ids:make_constrained_shielded_quadrotor_env"
    ),
}
#: Every registered id.
ENV_IDS = tuple(_ENTRY_POINTS)


def register_envs() -> None:
    """Register every id unless it already is (safe to call any number of times)."""
    for env_id, entry_point in _ENTRY_POINTS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point=entry_point,
                max_episode_steps=MAX_EPISODE_STEPS,
                disable_env_checker=False,
            )

"""What the quadrotor environment promises, as data (``fmpc_shield.envs.spec``'s ``EnvSpec``).

``QUADROTOR`` is ``SPECS["quadrotor"]`` (``fmpc_shield.envs.catalog``): the tables of
``docs/envs/quadrotor.md``, which ``tests/test_docs.py`` holds to ``QuadrotorBarrierEnv``'s
behaviour (and ``tests/envs/quadrotor/test_quadrotor_env.py`` its reward and episode end).
"""

from __future__ import annotations

import numpy as np

from fmpc_shield.envs.quadrotor.config import QuadrotorEnvConfig, QuadrotorSceneConfig
from fmpc_shield.envs.spec import (
    APPEAR_SKIPPED_INFO,
    BARRIER_REWARD,
    TIME_LIMIT_END,
    UNCERTIFIED_STEPS_INFO,
    ActionEntry,
    EndCondition,
    EnvSpec,
    InfoEntry,
    ObservationEntry,
    RegisteredId,
)
from fmpc_shield.registration import (
    QUADROTOR_CONSTRAINED_ENV_ID,
    QUADROTOR_CONSTRAINED_SHIELDED_ENV_ID,
    QUADROTOR_ENV_ID,
    QUADROTOR_SHIELDED_ENV_ID,
)

__all__ = ["QUADROTOR"]

QUADROTOR = EnvSpec(
    title="Quadrotor among spheres and ellipsoids",
    env_class="fmpc_shield.envs.QuadrotorBarrierEnv",
    config_classes=(QuadrotorEnvConfig, QuadrotorSceneConfig),
    ids=(
        RegisteredId(QUADROTOR_ENV_ID, "the quadrotor among random barriers, unshielded"),
        RegisteredId(QUADROTOR_SHIELDED_ENV_ID, "the same inside `FMPCShield`"),
        RegisteredId(
            QUADROTOR_CONSTRAINED_ENV_ID,
            "the constrained (CMDP) view: a violation is a cost only (no termination on it, "
            "no reward penalty)",
        ),
        RegisteredId(
            QUADROTOR_CONSTRAINED_SHIELDED_ENV_ID, "the constrained view inside `FMPCShield`"
        ),
    ),
    action=(
        ActionEntry(0, "thrust rate", "`tau` (m/s^3)", -30.0, 30.0),
        ActionEntry(1, "body rate about x", "`wx` (rad/s)", -3.0, 3.0),
        ActionEntry(2, "body rate about y", "`wy` (rad/s)", -3.0, 3.0),
    ),
    observation=(
        ObservationEntry(0, 3, "goal minus position, clipped to `goal_scale` m, over it", -1, 1),
        ObservationEntry(3, 3, "velocity / `speed_scale`", -1.0, 1.0),
        ObservationEntry(
            6, 3, "the thrust axis `b3` (world frame; `(0, 0, 1)` when level)", -1.0, 1.0
        ),
        ObservationEntry(9, 1, "thrust `c / c_max`", 0.0, 1.0),
        ObservationEntry(10, 3, "previous applied action (zeros after reset)", -1.0, 1.0),
        ObservationEntry(
            13,
            QuadrotorEnvConfig.n_rays,
            "range along ray `k` / `ray_range`; ray `k` (world frame) at height "
            "`z_k = 1 - (2k + 1) / n_rays` and azimuth `k pi (3 - sqrt(5))` (a Fibonacci "
            "lattice); 1: nothing within `ray_range`, 0: inside a barrier",
            0.0,
            1.0,
        ),
    ),
    reward=BARRIER_REWARD,
    episode_end=(
        EndCondition(
            "terminated", "on success", None, "the quadrotor is within `goal_radius` of the goal"
        ),
        EndCondition(
            "terminated",
            "on a violation",
            "terminate_on_violation",
            "the step's path entered a barrier, or its state violates one or the flight "
            "envelope (`info['cost'] = 1`)",
        ),
        EndCondition(
            "terminated",
            "out of the envelope",
            None,
            "the state's thrust left `thrust_range` or its tilt passed `tilt_max` "
            "(`info['out_of_envelope']`): the flight cannot go on (`step` raises until `reset`)",
        ),
        TIME_LIMIT_END,
    ),
    info=(
        InfoEntry(
            "cost",
            np.float32,
            "1.0 on a violating step, else 0.0: its path entered a barrier (moving ones where "
            "they are at each instant; any entry deeper than 1 mm) or its state violates (a "
            "barrier, or the flight envelope)",
        ),
        InfoEntry(
            "sample_cost",
            np.float32,
            "1.0 on a step whose state (the sample) violates a barrier or the flight envelope",
        ),
        InfoEntry(
            "min_barrier",
            np.float64,
            "smallest `h` over the current barriers at the state; < 0 means violated (each `h` "
            "in its own units, e.g. m^2 for a sphere)",
        ),
        InfoEntry(
            "out_of_envelope", bool, "the state's thrust or tilt is outside the model's limits"
        ),
        InfoEntry("is_success", bool, "the quadrotor is within `goal_radius` of the goal"),
        InfoEntry("distance_to_goal", np.float64, "distance (m) from the quadrotor to the goal"),
        APPEAR_SKIPPED_INFO,
        InfoEntry(
            "not_viable_events",
            np.int64,
            "barrier changes that left a certified state with no certified backup (only "
            "possible with `appear_guard=False`)",
        ),
        InfoEntry("uncertified", bool, "the certificate in use does not certify the state"),
        UNCERTIFIED_STEPS_INFO,
    ),
)

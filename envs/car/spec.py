"""What the car's environment promises, as data (``fmpc_shield.envs.spec``'s ``EnvSpec``).

``ACKERMANN`` is ``SPECS["ackermann"]`` (``fmpc_shield.envs.catalog``): the tables of
``docs/envs/ackermann.md``, which ``tests/test_docs.py`` holds to ``AckermannBarrierEnv``'s
behaviour.
"""

from __future__ import annotations

import numpy as np

from fmpc_shield.envs.car.config import EnvConfig, SceneConfig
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
    CONSTRAINED_ENV_ID,
    CONSTRAINED_SHIELDED_ENV_ID,
    ENV_ID,
    SHIELDED_ENV_ID,
)

__all__ = ["ACKERMANN"]


ACKERMANN = EnvSpec(
    title="Ackermann car among barriers",
    env_class="fmpc_shield.envs.AckermannBarrierEnv",
    config_classes=(EnvConfig, SceneConfig),
    ids=(
        RegisteredId(ENV_ID, "the car among random barriers, unshielded"),
        RegisteredId(SHIELDED_ENV_ID, "the same inside `FMPCShield`"),
        RegisteredId(
            CONSTRAINED_ENV_ID,
            "the constrained (CMDP) view: a violation is a cost only (no termination, "
            "no reward penalty)",
        ),
        RegisteredId(CONSTRAINED_SHIELDED_ENV_ID, "the constrained view inside `FMPCShield`"),
    ),
    action=(
        ActionEntry(0, "speed command", "`s_c` (m/s)", 3.0, 12.0),
        ActionEntry(1, "curvature command", "`kappa_c` (1/m)", -0.1, 0.1),
    ),
    observation=(
        ObservationEntry(0, 1, "speed `s / s_max`", 0.0, 1.0),
        ObservationEntry(1, 2, "`sin(theta)`, `cos(theta)` of the heading", -1.0, 1.0),
        ObservationEntry(
            3,
            1,
            "distance to the goal / arena diameter (`2 max(semi-axes)`; a polygon's: its widest "
            "pair of vertices)",
            0.0,
            1.0,
        ),
        ObservationEntry(
            4, 2, "sin, cos of the goal's bearing in the car frame (0 = ahead)", -1.0, 1.0
        ),
        ObservationEntry(6, 2, "previous applied action (zeros after reset)", -1.0, 1.0),
        ObservationEntry(
            8,
            EnvConfig.n_rays,
            "range along ray `k` / `ray_range`, ray `k` at angle `2 pi k / n_rays` from the "
            "heading (counter-clockwise); 1: nothing within `ray_range`, 0: inside a barrier",
            0.0,
            1.0,
        ),
    ),
    reward=BARRIER_REWARD,
    episode_end=(
        EndCondition(
            "terminated", "on success", None, "the car is within `goal_radius` of the goal"
        ),
        EndCondition(
            "terminated",
            "on a violation",
            "terminate_on_violation",
            "the step's path entered a barrier (`info['cost'] = 1`)",
        ),
        TIME_LIMIT_END,
    ),
    info=(
        InfoEntry(
            "cost",
            np.float32,
            "1.0 on a step whose path entered a barrier, else 0.0: the arc driven against the "
            "barriers during it (moving ones where they are at each instant; exact for static "
            "discs, else any entry deeper than 1 mm) or the state after it",
        ),
        InfoEntry(
            "sample_cost", np.float32, "1.0 on a step whose state (the sample) violates a barrier"
        ),
        InfoEntry(
            "min_barrier",
            np.float64,
            "smallest `h` over the current barriers at the state; < 0 means violated (each `h` "
            "in its own units, e.g. m^2 for a circle)",
        ),
        InfoEntry("is_success", bool, "the car is within `goal_radius` of the goal"),
        InfoEntry("distance_to_goal", np.float64, "distance (m) from the car to the goal"),
        APPEAR_SKIPPED_INFO,
        InfoEntry(
            "not_viable_events",
            np.int64,
            "barrier changes that left a certified state with no certified backup circle (only "
            "possible with `appear_guard=False`)",
        ),
        InfoEntry("uncertified", bool, "no backup option of the certificate in use is certified"),
        UNCERTIFIED_STEPS_INFO,
    ),
)

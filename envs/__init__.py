"""Gymnasium environments for the FMPC-CBF shield: the Ackermann car among barriers, and a
quadrotor among spheres and ellipsoids.

| module          | what                                                                  |
|-----------------|-----------------------------------------------------------------------|
| `ackermann_env` | `AckermannBarrierEnv`, the Gymnasium env (spaces, reward, info)       |
| `config`        | `EnvConfig`, `SceneConfig`: its configuration, validated once         |
| `scenes`        | `Scene`, the random generator `generate_scene`, `check_start`         |
| `events`        | `EpisodeBarriers`: moving barriers and guarded appearing ones         |
| `path_cost`     | `StepArc`, `PathBarriers`: the path within a step, and `info["cost"]` |
| `observation`   | `Observer`: the observation space and its entries                     |
| `geometry`      | ray ranges, signed clearances, distances, polytope slices             |
| `rendering`     | matplotlib drawing (imported on the first `render()`)                 |
| `cmdp`          | the constrained (CMDP) view: Safety-Gymnasium's 6-tuple, episode cost |
| `spec`          | the documented spaces, reward, episode end and info, one source       |
| `barrier_env`   | `BarrierEnv`: the reset/step loop and hooks both envs share           |
| `config_checks` | the field checks and the config split both configurations share       |
| `scene_common`  | what both scene types and generators share (schedule, placement)      |

| module                  | what (the quadrotor's)                                        |
|-------------------------|---------------------------------------------------------------|
| `quadrotor_env`         | `QuadrotorBarrierEnv`, the Gymnasium env                      |
| `quadrotor_config`      | `QuadrotorEnvConfig`, `QuadrotorSceneConfig`                  |
| `quadrotor_scenes`      | `QuadrotorScene`, `generate_quadrotor_scene`, the start check |
| `quadrotor_events`      | `QuadrotorEpisodeBarriers`: `EpisodeBarriers` in 3-D          |
| `quadrotor_path`        | `FlightPath`, `QuadrotorPathBarriers`: `info["cost"]` in 3-D  |
| `quadrotor_observation` | `QuadrotorObserver`, the 3-D range finder                     |
| `quadrotor_rendering`   | two orthographic views (imported on the first `render()`)     |
| `quadrotor_ids`         | the entry points of its registered ids                        |
| `quadrotor_spec`        | its `EnvSpec` (`spec.SPECS["quadrotor"]`)                     |

The Gymnasium ids are registered by ``fmpc_shield.registration``.
"""

if __name__ != "fmpc_shield.envs":  # the repository folder imported under its bare name
    raise ImportError(
        "this folder installs as fmpc_shield.envs; import fmpc_shield.envs (a bare "
        "`import envs` from the repository root would load a second copy of every class)"
    )


# spec before anything imports quadrotor_spec, which builds on it (spec registers it in SPECS)
from fmpc_shield.envs import spec as _spec  # noqa: F401
from fmpc_shield.envs.car.config import EnvConfig, SceneConfig
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.envs.car.scenes import Scene, generate_scene, paper_scene
from fmpc_shield.envs.events import EpisodeBarriers
from fmpc_shield.envs.geometry import (
    distance_to_ellipse,
    halfplane_polygon,
    position_slice,
    ray_distances,
    segment_distance,
    signed_clearance,
)
from fmpc_shield.envs.quadrotor.config import QuadrotorEnvConfig, QuadrotorSceneConfig
from fmpc_shield.envs.quadrotor.env import QuadrotorBarrierEnv
from fmpc_shield.envs.quadrotor.scenes import QuadrotorScene, generate_quadrotor_scene

__all__ = [
    "AckermannBarrierEnv",
    "EnvConfig",
    "EpisodeBarriers",
    "QuadrotorBarrierEnv",
    "QuadrotorEnvConfig",
    "QuadrotorScene",
    "QuadrotorSceneConfig",
    "Scene",
    "SceneConfig",
    "distance_to_ellipse",
    "generate_quadrotor_scene",
    "generate_scene",
    "halfplane_polygon",
    "paper_scene",
    "position_slice",
    "ray_distances",
    "segment_distance",
    "signed_clearance",
]

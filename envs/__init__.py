"""Gymnasium environments for the FMPC-CBF shield: the Ackermann car among barriers, and a
quadrotor among spheres and ellipsoids.

The shared template and helpers are here; each platform fills them in its own folder, which
imports only downward (a platform never imports the other; ``pyproject.toml``'s import-linter
contract for ``fmpc_shield.envs``):

| module        | what (shared)                                                          |
|---------------|------------------------------------------------------------------------|
| `catalog`     | `SPECS`: each environment's `EnvSpec` by page name (both platforms)    |
| `barrier_env` | `BarrierEnv`: the reset/step loop and hooks both envs share            |
| `cmdp`        | the constrained (CMDP) view: Safety-Gymnasium's 6-tuple, episode cost  |
| `events`      | `BarrierTimeline`: moving barriers and guarded appearing ones          |
| `path`        | `FiledBarriers`: a path check's barriers, filed by kind                |
| `scenes`      | what both scene types and generators share (schedule, placement)       |
| `config`      | `BarrierEnvConfig` (the common keys), the field checks, the split      |
| `spec`        | `EnvSpec`: the documented spaces, reward, episode end, info            |
| `rays`        | the range finder: one ray-quadric (and box) intersection, 2-D and 3-D  |
| `geometry`    | signed clearances, distances, polytope slices                          |
| `rendering`   | `SceneRenderer`: the figure and its modes (matplotlib, on first draw)  |

The platform folders, ``car/`` and ``quadrotor/``, hold the same modules, each the platform's:

| module        | what (the car's / the quadrotor's)                                        |
|---------------|---------------------------------------------------------------------------|
| `env`         | `AckermannBarrierEnv` / `QuadrotorBarrierEnv`: the Gymnasium env          |
| `config`      | `EnvConfig`, `SceneConfig` / `QuadrotorEnvConfig`, `QuadrotorSceneConfig` |
| `scenes`      | `Scene`, `generate_scene` / `QuadrotorScene`, `generate_quadrotor_scene`  |
| `events`      | `EpisodeBarriers` / `QuadrotorEpisodeBarriers`: a `BarrierTimeline`       |
| `path`        | `StepArc`, `PathBarriers` / `FlightPath`, `QuadrotorPathBarriers`         |
| `observation` | `Observer` / `QuadrotorObserver`: the observation space and its entries   |
| `rendering`   | `Frame` / `QuadrotorFrame` and their renderers (imported on `render()`)   |
| `spec`        | `ACKERMANN` / `QUADROTOR`: the environment's `EnvSpec`                    |
| `ids`         | the entry points of the platform's registered ids                         |

The Gymnasium ids are registered by ``fmpc_shield.registration``.
"""

if __name__ != "fmpc_shield.envs":  # the repository folder imported under its bare name
    raise ImportError(
        "this folder installs as fmpc_shield.envs; import fmpc_shield.envs (a bare "
        "`import envs` from the repository root would load a second copy of every class)"
    )

from fmpc_shield.envs.car.config import EnvConfig, SceneConfig
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.envs.car.events import EpisodeBarriers
from fmpc_shield.envs.car.scenes import Scene, generate_scene, paper_scene
from fmpc_shield.envs.geometry import (
    distance_to_ellipse,
    halfplane_polygon,
    position_slice,
    segment_distance,
    signed_clearance,
)
from fmpc_shield.envs.quadrotor.config import QuadrotorEnvConfig, QuadrotorSceneConfig
from fmpc_shield.envs.quadrotor.env import QuadrotorBarrierEnv
from fmpc_shield.envs.quadrotor.scenes import QuadrotorScene, generate_quadrotor_scene
from fmpc_shield.envs.rays import ray_distances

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

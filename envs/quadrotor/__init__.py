"""The quadrotor among spheres and ellipsoids: the shared template filled for the quadrotor.

| module        | holds                                                                    |
|---------------|--------------------------------------------------------------------------|
| `env`         | `QuadrotorBarrierEnv`, the Gymnasium env (its spaces, reward, info)      |
| `config`      | `QuadrotorEnvConfig`, `QuadrotorSceneConfig`                             |
| `scenes`      | `QuadrotorScene`, `generate_quadrotor_scene`, the start check            |
| `events`      | `QuadrotorEpisodeBarriers`: the shared `BarrierTimeline` in 3-D          |
| `path`        | `FlightPath`, `QuadrotorPathBarriers`: the step's path and `info["cost"]` |
| `observation` | `QuadrotorObserver`: the observation and its Fibonacci lattice of rays   |
| `rendering`   | `QuadrotorFrame`, `QuadrotorRenderer`: two orthographic views            |
| `spec`        | `QUADROTOR`: its documented spaces, reward, episode end, info            |
| `ids`         | the entry points of its registered ids                                   |

Imports the shared modules of ``fmpc_shield.envs`` and the library below them, never the
car's folder (the import-linter contract for ``fmpc_shield.envs``).
"""

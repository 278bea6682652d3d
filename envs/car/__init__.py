"""The Ackermann car among circles and ellipses: the shared template filled for the car.

| module        | holds                                                                   |
|---------------|-------------------------------------------------------------------------|
| `env`         | `AckermannBarrierEnv`, the Gymnasium env (its spaces, reward, info)     |
| `config`      | `EnvConfig`, `SceneConfig`: its configuration, validated once           |
| `scenes`      | `Scene`, the random generator `generate_scene`, `paper_scene`           |
| `events`      | `EpisodeBarriers`: the shared `BarrierTimeline` in the plane            |
| `path`        | `StepArc`, `PathBarriers`, `least_h`: the step's arc and `info["cost"]` |
| `observation` | `Observer`: the observation space and its entries                       |
| `rendering`   | `Frame`, `AckermannRenderer`: matplotlib, imported on the first draw    |
| `spec`        | `ACKERMANN`: its documented spaces, reward, episode end, info           |
| `ids`         | the entry points of its registered ids                                  |

Imports the shared modules of ``fmpc_shield.envs`` and the library below them, never the
quadrotor's folder (the import-linter contract for ``fmpc_shield.envs``).
"""

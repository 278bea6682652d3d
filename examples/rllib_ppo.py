"""RLlib PPO (the new API stack) on the shielded car and on the constrained car.

One training iteration on each id, with one remote env runner (a separate Ray worker process),
and each episode's cost (``info["cost"]`` summed) in the env runner metrics, next to RLlib's
own return and length: 0 on the shielded car, whose shield keeps it out of the barriers, and
the steps spent inside them on the constrained one. Needs the ``rllib`` extra::

    pip install ".[rllib]"
    python examples/rllib_ppo.py

It prints one JSON line: per id, the iteration's sampled steps, episodes, mean episode return,
length and cost, and the seconds it took (about a minute in all on 2 cores, most of it Ray
starting and the first step's compilation in the worker).
"""

from __future__ import annotations

import json
import math
import time

import ray
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    EPISODE_LEN_MEAN,
    EPISODE_RETURN_MEAN,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    NUM_EPISODES,
)

# The module-qualified ids: the env runner is another process that never imported
# fmpc_shield, and Gymnasium 1.x has no plugin entry points, so the plain
# "fmpc_shield/..." id would raise NamespaceNotFound there; "fmpc_shield:" makes gym.make
# import the package (and so register its ids) first, in whatever process it runs.
IDS = (
    "fmpc_shield:fmpc_shield/AckermannBarriersShielded-v0",  # the car inside FMPCShield
    "fmpc_shield:fmpc_shield/AckermannBarriersConstrained-v0",  # a violation is a cost only
)
#: RLlib passes env_config to gym.make: the paper's scene (a wall of five circles across the
#: road ahead, which an untrained policy drives into unless shielded) and 100-step episodes,
#: so that one small iteration ends four (max_episode_steps is gym.make's own keyword).
ENV_CONFIG = {"config": {"scenario": "paper"}, "max_episode_steps": 100}


class EpisodeCost(RLlibCallback):
    """Sum ``info["cost"]`` over each episode; log the total as ``episode_cost``."""

    def on_episode_start(self, *, episode, **kwargs) -> None:
        episode.custom_data["cost"] = 0.0  # cut() copies it into the episode's next chunk

    def on_episode_step(self, *, episode, **kwargs) -> None:
        episode.custom_data["cost"] += float(episode.get_infos(-1)["cost"])

    def on_episode_end(self, *, episode, metrics_logger, **kwargs) -> None:
        metrics_logger.log_value("episode_cost", episode.custom_data["cost"], reduce="mean")


def config(env_id: str) -> PPOConfig:
    """PPO with small budgets: one remote env runner, 400 steps an iteration, one epoch."""
    return (
        PPOConfig()  # the new API stack (RLModule, Learner, EnvRunner) is RLlib's default
        .environment(env_id, env_config=ENV_CONFIG)
        .env_runners(num_env_runners=1, num_envs_per_env_runner=1, rollout_fragment_length=400)
        .learners(num_learners=0)  # the learner in this process
        .training(train_batch_size_per_learner=400, minibatch_size=100, num_epochs=1, lr=3e-4)
        .callbacks(EpisodeCost)
        .debugging(seed=0)
    )


def train_once(env_id: str) -> dict[str, object]:
    """One PPO iteration on ``env_id``; its env runner metrics."""
    start = time.perf_counter()
    algo = config(env_id).build_algo()
    try:
        result = algo.train()
    finally:
        algo.stop()
    runners = result[ENV_RUNNER_RESULTS]
    return {
        "id": env_id,
        "env_steps": int(runners[NUM_ENV_STEPS_SAMPLED_LIFETIME]),
        "episodes": int(runners[NUM_EPISODES]),
        "episode_return_mean": float(runners[EPISODE_RETURN_MEAN]),
        "episode_len_mean": float(runners[EPISODE_LEN_MEAN]),
        "episode_cost_mean": float(runners.get("episode_cost", math.nan)),
        "seconds": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        runs = [train_once(env_id) for env_id in IDS]
    finally:
        ray.shutdown()
    print(json.dumps({"example": "rllib_ppo", "runs": runs}))


if __name__ == "__main__":
    main()

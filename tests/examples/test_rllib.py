"""``examples/rllib_ppo.py``: RLlib PPO (new API stack), one iteration with one remote env
runner on the shielded car and the constrained car, the episode cost in the metrics."""

from __future__ import annotations

import math

import pytest
from example_runner import need, run_example

#: What the rllib extra brings beyond ray itself (ray[rllib]'s own requirements).
RLLIB = ("ray", "tree", "lz4", "ormsgpack", "pyarrow", "pandas", "torch")


@pytest.mark.slow
def test_rllib_ppo_example_trains_one_iteration_and_reports_the_episode_cost():
    need("rllib", RLLIB)
    out, _ = run_example("rllib_ppo", timeout=420)
    assert out["example"] == "rllib_ppo"
    runs = {run["id"]: run for run in out["runs"]}
    shielded = runs["fmpc_shield:fmpc_shield/AckermannBarriersShielded-v0"]
    constrained = runs["fmpc_shield:fmpc_shield/AckermannBarriersConstrained-v0"]
    for run in (shielded, constrained):
        assert run["env_steps"] == 400 and run["episodes"] == 4  # 100-step episodes
        assert run["episode_len_mean"] == 100.0 and math.isfinite(run["episode_return_mean"])
        assert math.isfinite(run["episode_cost_mean"]), run  # the callback's metric arrived
    # the paper's wall of circles lies across the road: the untrained policy drives into it,
    # and the shield keeps the shielded car out of it (its cost is 0 by the certificate)
    assert shielded["episode_cost_mean"] == 0.0
    assert constrained["episode_cost_mean"] > 0.0

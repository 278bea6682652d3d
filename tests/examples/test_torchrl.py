"""``examples/torchrl_env.py``: TorchRL's ``GymEnv`` on both shielded ids, ``check_env_specs``
and a short rollout whose tensordict carries the cost."""

from __future__ import annotations

import pytest
from example_runner import need, run_example

TORCHRL = ("torch", "torchrl", "tensordict")


@pytest.mark.slow
def test_torchrl_example_checks_the_specs_and_rolls_out_the_cost():
    need("torchrl", TORCHRL)
    out, _ = run_example("torchrl_env", timeout=300)
    assert out["example"] == "torchrl_env"
    ids = [run["id"] for run in out["runs"]]
    assert ids == [
        "fmpc_shield:fmpc_shield/AckermannBarriersShielded-v0",
        "fmpc_shield:fmpc_shield/QuadrotorBarriersShielded-v0",
    ]
    for run in out["runs"]:
        assert run["steps"] == 25 and run["cost_dtype"] == "torch.float32"
        assert run["cost_sum"] == 0.0  # shielded: no step enters a barrier
        assert run["min_barrier"] >= 0.0

"""TorchRL's ``GymEnv`` on the shielded car and the shielded quadrotor, the cost included.

For each id: ``GymEnv`` makes it, an info reader copies ``info["cost"]`` (an ``np.float32``
at reset and on every step, so the reset's and the steps' tensordicts agree) and
``info["min_barrier"]`` (an ``np.float64``: the env tables give each entry's dtype) into the
tensordicts, ``check_env_specs`` checks the specs against a real rollout, and a short random
rollout carries the cost under ``("next", "cost")``. Needs the ``torchrl`` extra::

    pip install torch==2.13.0   # the CPU build first (README)
    pip install ".[torchrl]"
    python examples/torchrl_env.py

It prints one JSON line: per id, the rollout's steps, the cost's dtype and sum, the smallest
``min_barrier``, and the seconds it took (about 20 s in all on 2 cores, most of it importing
torchrl and the first step's compilation).
"""

from __future__ import annotations

import json
import time

import torch
from torchrl.data import Unbounded
from torchrl.envs import GymEnv, check_env_specs, default_info_dict_reader

# The module-qualified ids: gym.make imports fmpc_shield (which registers them) first, so this
# also works where nothing imported the package (Gymnasium 1.x has no plugin entry points).
IDS = (
    "fmpc_shield:fmpc_shield/AckermannBarriersShielded-v0",
    "fmpc_shield:fmpc_shield/QuadrotorBarriersShielded-v0",
)
#: The info entries to read and their specs: each dtype is the one the env tables document
#: (the reader's default spec is float32, right for the cost as it is).
INFO_SPECS = {
    "cost": Unbounded((), dtype=torch.float32),
    "min_barrier": Unbounded((), dtype=torch.float64),
}
STEPS = 25


def run(env_id: str) -> dict[str, object]:
    """Make ``env_id`` with ``GymEnv``, check its specs and roll it out for ``STEPS`` steps."""
    start = time.perf_counter()
    env = GymEnv(env_id)
    env.set_info_dict_reader(default_info_dict_reader(list(INFO_SPECS), spec=INFO_SPECS))
    check_env_specs(env, seed=0)  # raises unless a real rollout matches every spec
    env.set_seed(0)
    torch.manual_seed(0)  # the random actions
    rollout = env.rollout(STEPS, break_when_any_done=False)  # resets when an episode ends
    env.close()
    cost = rollout["next", "cost"]
    return {
        "id": env_id,
        "steps": int(rollout.batch_size[0]),
        "cost_dtype": str(cost.dtype),
        "cost_sum": float(cost.sum()),
        "min_barrier": float(rollout["next", "min_barrier"].min()),
        "seconds": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    print(json.dumps({"example": "torchrl_env", "runs": [run(env_id) for env_id in IDS]}))


if __name__ == "__main__":
    main()

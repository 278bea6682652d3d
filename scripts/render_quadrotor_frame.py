"""Render one frame of the shielded quadrotor environment (two views, safe-set slices, plan).

    python scripts/render_quadrotor_frame.py --out docs/envs/quadrotor_frame.png \
        [--seed 1] [--steps 40] [--moving]

Flies a goal-seeking nominal policy (a cascade on the flat state: the acceleration toward the
goal, damped, tracked by the jerk, mapped to the inputs by ``psi^-1``) through ``FMPCShield``
for ``--steps`` steps, then saves ``env.render()`` as a PNG. This made the frame of
``docs/envs/quadrotor.md``.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # render_frame, beside this script

import numpy as np
from render_frame import frame_parser, save_frame

from fmpc_shield.envs import QuadrotorBarrierEnv
from fmpc_shield.wrappers import FMPCShield


def toward_goal(plant: QuadrotorBarrierEnv) -> np.ndarray:
    """The nominal action: ``a* = clip(0.8 (goal - p) - 1.6 v, 3)``, jerk ``4 (a* - a)``."""
    z = plant.model.to_flat(plant.state)
    target = np.clip(0.8 * (plant.goal - z[:3]) - 1.6 * z[3:6], -3.0, 3.0)
    u = plant.model.physical_input(z, 4.0 * (target - z[6:9]))
    return np.clip(plant.input_to_action(u), -1.0, 1.0)


def main(argv: list[str] | None = None) -> Path:
    args = frame_parser(__doc__, seed=1, steps=40).parse_args(argv)
    env = FMPCShield(QuadrotorBarrierEnv(config={"moving": args.moving}, render_mode="rgb_array"))
    return save_frame(
        env, lambda: toward_goal(env.unwrapped), seed=args.seed, steps=args.steps, out=args.out
    )


if __name__ == "__main__":
    main()

"""Render one frame of the shielded environment (barriers, safe-set polytope, predicted plan).

    python scripts/render_frame.py --out docs/shielded_frame.png [--seed 4] [--steps 60]

Drives the nominal goal-seeking policy through ``FMPCShield`` for ``--steps`` steps, then saves
``env.render()`` as a PNG. This made the frame in the README.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

import matplotlib.pyplot as plt
import numpy as np
from cli_checks import nonnegative_int, output_file

from fmpc_shield.agents.heuristics import POLICIES, make_policy
from fmpc_shield.envs import AckermannBarrierEnv
from fmpc_shield.wrappers import FMPCShield


def frame_parser(doc: str, *, seed: int, steps: int) -> argparse.ArgumentParser:
    """The options every frame script takes: ``--out``, ``--seed``, ``--steps``, ``--moving``."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--out", type=output_file(".png"), required=True, help="PNG path")
    p.add_argument("--seed", type=nonnegative_int, default=seed, help="the episode's seed")
    p.add_argument("--steps", type=nonnegative_int, default=steps, help="steps before the frame")
    p.add_argument("--moving", action="store_true")
    return p


def save_frame(
    env: FMPCShield, act: Callable[[], np.ndarray], *, seed: int, steps: int, out: Path
) -> Path:
    """Reset ``env`` with ``seed``, step it with ``act()`` for ``steps`` steps (or until the
    episode ends), save ``env.render()`` as the PNG ``out`` and close ``env``."""
    env.reset(seed=seed)
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(act())
        if terminated or truncated:
            break
    frame = env.render()
    out.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(out, frame)
    env.close()
    print(f"wrote {out} ({frame.shape[1]}x{frame.shape[0]})")
    return out


def main(argv: list[str] | None = None) -> Path:
    p = frame_parser(__doc__, seed=4, steps=60)
    p.add_argument("--policy", choices=sorted(POLICIES), default="nominal",
                   help="the driving policy (fmpc_shield.agents.heuristics)")  # fmt: skip
    args = p.parse_args(argv)
    env = FMPCShield(AckermannBarrierEnv(config={"moving": args.moving}, render_mode="rgb_array"))
    policy = make_policy(args.policy)
    rng = np.random.default_rng(args.seed)
    return save_frame(
        env, lambda: policy(env.unwrapped, rng), seed=args.seed, steps=args.steps, out=args.out
    )


if __name__ == "__main__":
    main()

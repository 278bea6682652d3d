"""Render one frame of each shipped layout: its scene, with the shielded plant on its way.

    python scripts/render_layouts.py --out docs/envs [--layouts car_park urban_block] [--steps 120]

For each layout (``fmpc_shield.scenarios.LAYOUTS``; all by default) builds its platform's env
with ``config={"scene_file": name}`` inside ``FMPCShield``, drives the nominal goal-seeking
policy (``fmpc_shield.agents.heuristics``) for ``--steps`` steps (or until the episode ends),
and saves ``env.render()`` as ``<out>/<name>.png``. This made ``docs/envs/car_park.png`` and
``docs/envs/urban_block.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, render_frame

import numpy as np
from cli_checks import nonnegative_int, output_dir
from render_frame import save_frame

from fmpc_shield.agents.heuristics import make_policy
from fmpc_shield.envs import AckermannBarrierEnv, QuadrotorBarrierEnv
from fmpc_shield.scenarios import LAYOUTS, load_layout
from fmpc_shield.wrappers import FMPCShield

#: The env of each platform a layout is for.
ENVS = {"car": AckermannBarrierEnv, "quadrotor": QuadrotorBarrierEnv}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=output_dir, required=True, help="folder of the PNGs")
    p.add_argument("--layouts", nargs="+", choices=sorted(LAYOUTS), default=sorted(LAYOUTS),
                   help="the shipped layouts to render (default: all)")  # fmt: skip
    p.add_argument("--steps", type=nonnegative_int, default=120, help="steps before the frame")
    return p.parse_args(argv)


def render_layout(name: str, out: Path, steps: int) -> Path:
    """Drive the nominal policy on layout ``name`` for ``steps`` steps; save ``out/name.png``."""
    env_type = ENVS[load_layout(name).platform]
    env = FMPCShield(env_type(config={"scene_file": name}, render_mode="rgb_array"))
    policy, rng = make_policy("nominal"), np.random.default_rng(0)  # nominal: no draws
    return save_frame(
        env, lambda: policy(env.unwrapped, rng), seed=0, steps=steps, out=out / f"{name}.png"
    )


def main(argv: list[str] | None = None) -> list[Path]:
    args = parse_args(argv)
    return [render_layout(name, args.out, args.steps) for name in args.layouts]


if __name__ == "__main__":
    main()

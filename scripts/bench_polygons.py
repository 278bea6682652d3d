"""The cost of polygons in the shield's step: the same scenes with polygons and with each polygon
replaced by its bounding ellipse, timed in one run (a section of ``scripts/bench.py``).

The car's random scenes with ``polygon_fraction`` of their obstacles polygons and boxes are
drawn by seed; each is paired with its twin, every ``ConvexPolygon`` (static, or a moving
barrier's base) replaced by its minimum-area enclosing ellipse (Khachiyan's algorithm, grown by
1e-6 so that it holds every vertex). The same random actions are flown in both (a scene whose
twin the env refuses, its start inside or too close to an ellipse, is left out of both), and
the two workloads' ``Shield.step`` replays are interleaved, one of each per pass::

    python scripts/bench_polygons.py [--steps 1000] [--passes 3] [--fraction 0.5]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_steps
import numpy as np
from cli_checks import finite_float, positive_int

from fmpc_shield.barriers import ConvexPolygon, Ellipse, MovingBarrier
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.errors import FMPCShieldError
from fmpc_shield.wrappers import FMPCShield

Array = np.ndarray


def bounding_ellipse(poly: ConvexPolygon, tol: float = 1e-9) -> Ellipse:
    """The minimum-area ellipse holding ``poly``'s vertices (Khachiyan), grown by 1e-6."""
    P = poly.vertices
    n, d = P.shape[0], 2
    Q = np.vstack([P.T, np.ones(n)])
    u = np.full(n, 1.0 / n)
    for _ in range(10_000):
        X = Q @ np.diag(u) @ Q.T
        M = np.einsum("ij,ji->i", Q.T, np.linalg.solve(X, Q))
        j = int(np.argmax(M))
        step = (M[j] - d - 1.0) / ((d + 1.0) * (M[j] - 1.0))
        new = (1.0 - step) * u
        new[j] += step
        if np.abs(new - u).max() < tol:
            u = new
            break
        u = new
    c = P.T @ u
    A = np.linalg.inv(P.T @ np.diag(u) @ P - np.outer(c, c)) / d
    scale = max(float((p - c) @ A @ (p - c)) for p in P)  # every vertex inside, exactly
    A = A / (scale * (1.0 + 1e-6) ** 2)
    vals, vecs = np.linalg.eigh(A)
    return Ellipse(c, 1.0 / np.sqrt(vals), float(np.arctan2(vecs[1, 0], vecs[0, 0])))


def twin(scene: Any) -> Any:
    """``scene`` with every polygon replaced by its bounding ellipse (moving ones keep their
    law; the ellipse's centre is the polygon's bounding centre, so the segment is shifted)."""

    def swap(b: Any) -> Any:
        return bounding_ellipse(b) if isinstance(b, ConvexPolygon) else b

    def swap_moving(m: MovingBarrier) -> MovingBarrier:
        if not isinstance(m.base, ConvexPolygon):
            return m
        e = bounding_ellipse(m.base)
        return MovingBarrier(e, m.end + (e.center - m.base.center), m.period, m.phase)

    return replace(
        scene,
        static=tuple(swap(b) for b in scene.static),
        moving=tuple(swap_moving(m) for m in scene.moving),
        appear=tuple((t, swap(b)) for t, b in scene.appear),
    )


def _fly(env: FMPCShield, actions: Array, out: list) -> int:
    plant = env.plant
    n = 0
    for action in actions:
        out.append((plant.state, plant.action_to_input(action), plant.barriers,
                    plant.certification_barriers))  # fmt: skip
        n += 1
        _, _, terminated, truncated, _ = env.step(action.astype(np.float32))
        if terminated or truncated:
            break
    return n


def record_twins(steps: int, fraction: float, seed: int = 0) -> dict[str, Any]:
    """The polygon and ellipse workloads (``bench_steps.Workload``) of the same scenes and
    actions, about ``steps`` steps each, and how many scenes were left out."""
    config = {"polygon_fraction": fraction}
    poly_env = FMPCShield(AckermannBarrierEnv(config=config), weights="minimal")
    ell_env = FMPCShield(AckermannBarrierEnv(config=config), weights="minimal")
    poly_steps: list = []
    ell_steps: list = []
    left_out = polygons = 0
    episode = 0
    while len(poly_steps) < steps:
        poly_env.reset(seed=seed + episode)
        scene = poly_env.unwrapped.scene
        episode += 1
        try:
            ell_env.reset(seed=seed + episode, options={"scene": twin(scene)})
        except FMPCShieldError:
            left_out += 1
            continue
        polygons += sum(isinstance(b, ConvexPolygon) for b in scene.static)
        actions = np.random.default_rng(seed + episode).uniform(-1.0, 1.0, (400, 2))
        poly_steps.append(None)
        ell_steps.append(None)
        n_poly = _fly(poly_env, actions, poly_steps)
        _fly(ell_env, actions[:n_poly], ell_steps)
    plant = poly_env.plant
    make = lambda name, rows: bench_steps.Workload(  # noqa: E731
        name, plant.model, plant.dt, "minimal", 50, rows
    )
    return {
        "polygons": make("polygons", poly_steps),
        "ellipses": make("ellipses", ell_steps),
        "episodes": episode - left_out,
        "left_out": left_out,
        "static_polygons": polygons,
    }


def polygon_cost(steps: int, passes: int, fraction: float = 0.5) -> dict[str, Any]:
    """``Shield.step`` medians on the twin workloads, replays interleaved, and their ratio."""
    twins = record_twins(steps, fraction)
    med: dict[str, list[float]] = {"polygons": [], "ellipses": []}
    for _ in range(passes):
        for name in med:
            stages = bench_steps.breakdown(twins[name], 1)["stages"]
            med[name].append(stages["step_ms"]["median"])
    poly, ell = float(np.median(med["polygons"])), float(np.median(med["ellipses"]))
    return {
        "fraction": fraction,
        "episodes": twins["episodes"],
        "left_out": twins["left_out"],
        "static_polygons": twins["static_polygons"],
        "steps": {k: sum(c is not None for c in twins[k].steps) for k in med},
        "step_ms_polygons": poly,
        "step_ms_ellipses": ell,
        "ratio": poly / ell,
        "ratio_per_pass": [a / b for a, b in zip(med["polygons"], med["ellipses"], strict=True)],
        "passes": passes,
    }


def fraction(text: str) -> float:
    value = finite_float(text)
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in (0, 1], got {text!r}")
    return value


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=positive_int, default=1000, help="steps per workload")
    p.add_argument("--passes", type=positive_int, default=3, help="interleaved replays")
    p.add_argument("--fraction", type=fraction, default=0.5, help="polygon fraction of obstacles")
    args = p.parse_args(argv)
    out = polygon_cost(args.steps, args.passes, args.fraction)
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()

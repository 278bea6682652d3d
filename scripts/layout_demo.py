"""The paper-style demo on a layout file: FMPC-CBF, the full shield and the ECBF in a car park.

Runs three controllers from the layout's start toward its goal (default: the shipped
``car_park`` layout, ``fmpc_shield.scenarios.load_layout``), each filtering the same nominal (an
LQR on the flat chain toward the goal, its position error clipped to ``--lead`` metres so that
it heads for the goal rather than overshooting): the FMPC-CBF filter alone, the full shield
(FMPC-CBF and its certificate, ``Shield``) and the ECBF baseline. Writes ``summary.json``, a
trajectory figure over the layout and a safe-set figure (the FMPC-CBF's polytope sliced at its
velocity, with its plan) into ``--out``, and prints a table::

    python scripts/layout_demo.py --out out/car_park [--layout car_park] [--steps 1200]
                                  [--goal X Y]

``--goal`` replaces the layout's goal (the docs' run sends the car to a lane beyond a row of
parked cars, so that the straight line to it crosses the row). The figures show each path up to
its arrival (the car cannot stop: its speed is at least 3 m/s, so it circles the goal after).

What it should show: the filter and the shield reach the goal with every barrier ``h >= 0``
along the continuous path; the ECBF (one-step, no horizon) may stall in front of a row.

``summary.json`` per controller: ``reached_goal``, ``t_goal_s``, ``min_barrier`` (the least
``h`` at the samples), ``min_path_clearance_m`` (the least signed distance of the path, each
step's arc checked continuously against every barrier), ``status_counts``, ``step_ms``
(``{median, p95}``), plus the layout's name, start, goal and barrier count.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

import matplotlib.pyplot as plt
import numpy as np
from cli_checks import finite_float, output_dir, positive_int
from matplotlib.patches import Polygon as PolygonPatch
from reproduce_paper import polygon_section

from fmpc_shield.envs.car.rendering import barrier_patch
from fmpc_shield.envs.geometry import signed_clearance
from fmpc_shield.filters.ecbf import ECBF
from fmpc_shield.filters.fmpc import FMPCCBF
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.lqr import LQRController
from fmpc_shield.scenarios import Layout, load_layout
from fmpc_shield.shield import Shield
from fmpc_shield.simulate import Rollout, simulate

CONTROLLERS = ("fmpc_cbf", "shield", "ecbf")
LABELS = {"fmpc_cbf": "FMPC-CBF alone", "shield": "full shield", "ecbf": "ECBF"}
COLORS = {"fmpc_cbf": "tab:orange", "shield": "tab:blue", "ecbf": "tab:red"}
DT = 0.05
DPI = 90
#: Samples per step at which the continuous path is checked (the arc of a held step).
PATH_SAMPLES = 16


def nominal_flat(model: Ackermann, goal: np.ndarray, lead: float):
    """``z -> v``: an LQR on the flat chain toward ``goal``, the position error clipped to
    ``lead`` metres (so that a far goal asks for a bounded acceleration)."""
    Fd, Gd = model.discretization(DT)
    lqr = LQRController(Fd, Gd, np.zeros(4), Q=np.diag([2.0, 2.0, 1.0, 1.0]), R=3.0 * np.eye(2))

    def v(z: np.ndarray) -> np.ndarray:
        e = z.copy()
        err = z[:2] - goal
        n = float(np.hypot(*err))
        e[:2] = err if n <= lead else err * (lead / n)
        return lqr(e)

    return v


def positive_float(text: str) -> float:
    value = finite_float(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def run(
    layout: Layout, steps: int, lead: float, progress: bool, names: Sequence[str] = CONTROLLERS
) -> tuple[dict[str, Rollout], list[bool]]:
    """The rollouts of ``names``, and per shield step whether it flew a backup."""
    model = Ackermann()
    barriers = (layout.arena, *layout.static)
    v_nom = nominal_flat(model, np.asarray(layout.goal, float), lead)
    fmpc = FMPCCBF(model, dt=DT)
    shield = Shield(model, DT)
    ecbf = ECBF(model)
    backups: list[bool] = []  # per shield step: the gatekeeper flew a backup

    def fmpc_ctrl(t: float, x: np.ndarray):
        z = model.to_flat(x)
        return fmpc.filter_flat(z, v_nom(z), barriers)

    def shield_ctrl(t: float, x: np.ndarray):
        z = model.to_flat(x)
        u_nom = model.clip_input(model.physical_input(z, v_nom(z)))
        res = shield.step(x, u_nom, barriers)
        backups.append(res.backup_used)
        return res.u

    def ecbf_ctrl(t: float, x: np.ndarray):
        z = model.to_flat(x)
        return ecbf.filter_flat(z, v_nom(z), barriers)

    ctrls = {"fmpc_cbf": fmpc_ctrl, "shield": shield_ctrl, "ecbf": ecbf_ctrl}
    out: dict[str, Rollout] = {}
    for name in names:
        if progress:
            print(f"{LABELS[name]}: up to {steps} steps", file=sys.stderr)
        out[name] = simulate(
            model, layout.start, ctrls[name], barriers, steps=steps, dt=DT,
            goal=layout.goal, goal_radius=3.0, progress=progress,
            keep_results=name == "fmpc_cbf",
        )  # fmt: skip
    return out, backups


def path_clearance(model: Ackermann, layout: Layout, roll: Rollout) -> float:
    """The least signed distance (m) of the continuous path from every barrier: each step
    re-integrated at ``PATH_SAMPLES`` points with the plant's exact step."""
    barriers = (layout.arena, *layout.static)
    best = np.inf
    for k in range(roll.u.shape[0]):
        for j in range(PATH_SAMPLES + 1):
            p = model.step(roll.x[k], roll.u[k], DT * j / PATH_SAMPLES)[:2]
            best = min(best, min(signed_clearance(b, p) for b in barriers))
    return float(best)


def summarise(
    layout: Layout, rollouts: dict[str, Rollout], wall: dict[str, float], backups: list[bool]
) -> dict:
    model = Ackermann()
    out: dict[str, Any] = {
        "layout": layout.name,
        "start": np.asarray(layout.start).tolist(),
        "goal": np.asarray(layout.goal).tolist(),
        "barriers": len(layout.static),
        "dt": DT,
    }
    for name, roll in rollouts.items():
        s = roll.summary()
        statuses = [st.value for st in roll.status if st is not None]
        out[name] = {
            "reached_goal": bool(s["reached_goal"]),
            "t_goal_s": s["time_to_goal_s"],
            "steps": int(roll.u.shape[0]),
            "min_barrier": float(roll.min_barrier),
            "min_path_clearance_m": path_clearance(model, layout, roll),
            "status_counts": {v: statuses.count(v) for v in sorted(set(statuses))},
            "step_ms": s["timing_ms"]["step"],
            "wall_s": wall[name],
        }
        if name == "shield":
            out[name]["backup_steps"] = int(sum(backups))
    return out


def draw_layout(ax, layout: Layout) -> None:
    ax.add_patch(barrier_patch(layout.arena, fc="none", ec="k", lw=1.5, label="arena"))
    for i, b in enumerate(layout.static):
        style = {"fc": (1, 0, 0, 0.3), "ec": "r", "lw": 0.8}
        ax.add_patch(barrier_patch(b, **style, label="keep-out" if i == 0 else None))
    ax.plot(*layout.start[:2], "ko", ms=5, label="start")
    ax.plot(*layout.goal, "k*", ms=11, label="goal")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def arrival(roll: Rollout) -> int:
    """The number of states up to the goal's arrival (all of them if it never arrives)."""
    if roll.time_to_goal_s is None:
        return roll.x.shape[0]
    return round(roll.time_to_goal_s / DT) + 1


def fig_trajectories(path: Path, layout: Layout, rollouts: dict[str, Rollout]) -> None:
    fig, ax = plt.subplots(figsize=(8, 6))
    draw_layout(ax, layout)
    for name, roll in rollouts.items():
        end = arrival(roll)
        ax.plot(roll.x[:end, 0], roll.x[:end, 1], color=COLORS[name], lw=1.6, label=LABELS[name])
    ax.set_title(f"{layout.name}: trajectories")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig_safe_set(path: Path, layout: Layout, roll: Rollout, at_s: float) -> None:
    model = Ackermann()
    k = min(round(at_s / DT), roll.u.shape[0] - 1)
    res = roll.results[k] if roll.results is not None else None
    z = model.to_flat(roll.x[k])
    fig, ax = plt.subplots(figsize=(7, 6))
    draw_layout(ax, layout)
    lo, hi = z[:2] - 30.0, z[:2] + 30.0
    view = np.array([lo[0], hi[0], lo[1], hi[1]])
    if res is not None and res.polytope is not None:
        verts = polygon_section(np.asarray(res.polytope.A), np.asarray(res.polytope.b), z, view)
        if verts is not None:
            ax.add_patch(
                PolygonPatch(verts, closed=True, fc=(0, 0.4, 1, 0.12), ec="b", lw=1.2,
                             label=r"safe-set approximation $\tilde{\mathcal{C}}$")
            )  # fmt: skip
    ax.plot(roll.x[: k + 1, 0], roll.x[: k + 1, 1], color="0.4", lw=1.0, label="path so far")
    if res is not None and res.z_plan is not None:
        ax.plot(res.z_plan[:, 0], res.z_plan[:, 1], "b.-", ms=3, lw=0.8, label="plan $z_{k|t}$")
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    ax.set_title(f"FMPC-CBF safe set and plan at t = {k * DT:.2f} s")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def table(summary: dict[str, Any]) -> str:
    head = f"{'controller':<15} {'goal':>5} {'t_goal s':>8} {'min h':>8} {'path m':>7} {'ms':>6}"
    lines = [head, "-" * len(head)]
    for name in CONTROLLERS:
        e = summary[name]
        t = "-" if e["t_goal_s"] is None else f"{e['t_goal_s']:.1f}"
        ms = e["step_ms"]["median"]
        lines.append(
            f"{LABELS[name]:<15} {e['reached_goal']!s:>5} {t:>8} {e['min_barrier']:>8.3f} "
            f"{e['min_path_clearance_m']:>7.3f} {ms:>6.2f}"
        )
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=output_dir, required=True, help="output directory")
    parser.add_argument("--layout", default="car_park", help="a shipped layout or a file")
    parser.add_argument("--steps", type=positive_int, default=1200, help="steps at most")
    parser.add_argument("--lead", type=positive_float, default=15.0, help="nominal's lead (m)")
    parser.add_argument("--goal", type=finite_float, nargs=2, default=None, help="goal x y (m)")
    parser.add_argument("--safe-set-at", type=positive_float, default=6.0, help="figure time s")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    layout = load_layout(args.layout)
    if layout.platform != "car":
        raise SystemExit(f"--layout: {layout.name} is a {layout.platform} layout; this is the car")
    if args.goal is not None:
        layout = replace(layout, goal=np.array(args.goal, dtype=float))
    wall: dict[str, float] = {}
    rollouts: dict[str, Rollout] = {}
    backups: list[bool] = []
    for name in CONTROLLERS:
        t0 = time.perf_counter()
        got, flown = run(layout, args.steps, args.lead, not args.no_progress, (name,))
        rollouts.update(got)
        backups += flown
        wall[name] = time.perf_counter() - t0
    summary = summarise(layout, rollouts, wall, backups)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    fig_trajectories(args.out / "trajectories.png", layout, rollouts)
    fig_safe_set(args.out / "safe_set.png", layout, rollouts["fmpc_cbf"], args.safe_set_at)
    print(table(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

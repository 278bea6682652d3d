"""Reproduce the paper's Section V: FMPC-CBF, FMPC-CLF-CBF and the ECBF baseline (Figs. 1, 4-6).

Runs the three controllers on ``fmpc_shield.scenarios.paper_scenario()`` for ``--steps`` steps
(500 = the paper's 25 s at ``dt = 0.05``), writes ``summary.json`` and four figures into
``--out`` and prints a table. What the paper reports, and what this should show: both FMPC
controllers reach the goal with every barrier ``h_j >= 0`` and the input box respected, no
QP infeasible; the ECBF gets trapped in front of the obstacle wall, turns infeasible and
applies the paper's ``u = [0, 0]`` fallback (math.md section 9).

    python scripts/reproduce_paper.py --out out/paper [--steps 500] [--solver piqp]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

import matplotlib.pyplot as plt
import numpy as np
from cli_checks import output_dir, positive_int
from matplotlib.patches import Circle as CirclePatch
from matplotlib.patches import Polygon as PolygonPatch
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection

from fmpc_shield.barriers import Circle, KeepInEllipse
from fmpc_shield.filters.ecbf import ECBF
from fmpc_shield.filters.fmpc import FMPCCBF, FMPCCLFCBF
from fmpc_shield.filters.result import qp_solved
from fmpc_shield.models.lqr import LQRController
from fmpc_shield.qp.backends import BACKENDS
from fmpc_shield.safe_set.approximation import approximate_safe_set
from fmpc_shield.scenarios import Scenario, paper_scenario
from fmpc_shield.simulate import Rollout, simulate

CONTROLLERS = ("fmpc_cbf", "fmpc_clf_cbf", "ecbf")
LABELS = {"fmpc_cbf": "FMPC-CBF", "fmpc_clf_cbf": "FMPC-CLF-CBF", "ecbf": "ECBF"}
COLORS = {"fmpc_cbf": "tab:blue", "fmpc_clf_cbf": "tab:green", "ecbf": "tab:orange"}
FIG6_TIME_S = 4.0
DPI = 100


def solver_arguments(solver: str | None) -> dict[str, Any]:
    """``--solver`` as the controllers' arguments: None for each controller's default, a
    backend name of ``fmpc_shield.qp.backends``, or any other name as a ``qpsolvers`` solver
    through the ``"qpsolvers"`` backend."""
    if solver is None:
        return {}
    if solver in BACKENDS.names:
        return {"solver": solver}
    return {"solver": "qpsolvers", "solver_options": {"solver": solver}}


def solver_names() -> list[str]:
    """What ``--solver`` accepts here: the installed backends and ``qpsolvers`` solvers."""
    import qpsolvers

    return sorted(set(BACKENDS.available()) | set(qpsolvers.available_solvers))


def run_controllers(
    sc: Scenario, steps: int, solver: str, progress: bool
) -> tuple[dict[str, Rollout], dict[str, str]]:
    """Simulate the three controllers on the scenario; returns rollouts and solver names."""
    model, dt = sc.model, sc.dt
    Fd, Gd = model.discretization(dt)
    nominal = LQRController(Fd, Gd, sc.z_goal, Q=np.diag([2.0, 2.0, 1.0, 1.0]), R=3.0 * np.eye(2))
    barriers = sc.barriers
    backend = solver_arguments(solver)
    fmpc = FMPCCBF(model, dt=dt, **backend)
    clf = FMPCCLFCBF(
        model,
        dt=dt,
        goal=sc.z_goal,
        Q_c=1e-5 * np.diag([2.0, 2.0, 1.0, 1.0]),
        R_c=0.003 * np.eye(2),
        **backend,
    )
    ecbf = ECBF(model, **backend)

    def fmpc_ctrl(t: float, x: np.ndarray):
        z = model.to_flat(x)
        return fmpc.filter_flat(z, nominal(z), barriers)

    def clf_ctrl(t: float, x: np.ndarray):
        return clf.control(x, barriers)

    def ecbf_ctrl(t: float, x: np.ndarray):
        z = model.to_flat(x)
        return ecbf.filter_flat(z, nominal(z), barriers)

    ctrls = {"fmpc_cbf": fmpc_ctrl, "fmpc_clf_cbf": clf_ctrl, "ecbf": ecbf_ctrl}
    rollouts: dict[str, Rollout] = {}
    for name in CONTROLLERS:
        if progress:
            print(f"{LABELS[name]}: {steps} steps", file=sys.stderr)
        rollouts[name] = simulate(
            model,
            sc.x0,
            ctrls[name],
            barriers,
            steps=steps,
            dt=dt,
            goal=sc.goal,
            goal_radius=2.0,
            progress=progress,
            keep_results=name == "fmpc_cbf",
        )
    solvers = {"fmpc_cbf": fmpc, "fmpc_clf_cbf": clf, "ecbf": ecbf}
    return rollouts, {name: f.backend.name for name, f in solvers.items()}


def summarise(rollouts: dict[str, Rollout], solvers: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, roll in rollouts.items():
        entry = roll.summary()
        failed = [k for k, s in enumerate(roll.solver_status) if s is not None and not qp_solved(s)]
        entry["first_infeasible_s"] = float(roll.t[failed[0]]) if failed else None
        entry["solver"] = solvers[name]
        out[name] = entry
    return out


def table(summary: dict[str, Any]) -> str:
    head = (
        f"{'controller':<13} {'goal':>5} {'t_goal s':>8} {'min h':>9} {'u viol':>8} "
        f"{'infeas':>6} {'backup':>6} {'set ms':>7} {'qp ms':>7} {'step ms':>8} {'p95 ms':>7}"
    )
    lines = [head, "-" * len(head)]
    for name in CONTROLLERS:
        s = summary[name]
        tg = "-" if s["time_to_goal_s"] is None else f"{s['time_to_goal_s']:.2f}"
        tm = s["timing_ms"]
        lines.append(
            f"{LABELS[name]:<13} {('yes' if s['reached_goal'] else 'no'):>5} {tg:>8} "
            f"{s['min_barrier']:>9.3g} {s['input_violation_max']:>8.2g} "
            f"{s['infeasible_steps']:>6d} {s['fallback_steps']:>6d} "
            f"{tm['safe_set']['median']:>7.2f} {tm['qp']['median']:>7.2f} "
            f"{tm['step']['median']:>8.2f} {tm['step']['p95']:>7.2f}"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------- drawing helpers


def draw_scene(ax, sc: Scenario) -> None:
    arena: KeepInEllipse = sc.arena
    s = np.linspace(0.0, 2.0 * np.pi, 200)
    c, r = np.cos(arena.angle), np.sin(arena.angle)
    R = np.array([[c, -r], [r, c]])
    pts = arena.center + (R @ (arena.semi_axes[:, None] * np.stack([np.cos(s), np.sin(s)]))).T
    ax.plot(pts[:, 0], pts[:, 1], "k-", lw=1.5, label="keep-in $h_p = 0$")
    for i, ob in enumerate(sc.obstacles):
        if isinstance(ob, Circle):
            ax.add_patch(
                CirclePatch(
                    tuple(ob.center),
                    ob.radius,
                    fc=(1, 0, 0, 0.25),
                    ec="r",
                    lw=1.0,
                    label="keep-out $h_{o,i} = 0$" if i == 0 else None,
                )
            )
    ax.plot(*sc.x0[:2], "ko", ms=5, label="start")
    ax.plot(*sc.goal, "k*", ms=10, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("$z_1$ (m)")
    ax.set_ylabel("$z_2$ (m)")


def polygon_section(A: np.ndarray, b: np.ndarray, z: np.ndarray, view: np.ndarray):
    """Vertices of ``{p : A[:, :2] p <= b - A[:, 2:] z[2:]}`` clipped to ``view`` (or None).

    ``view = [xmin, xmax, ymin, ymax]``: the slice of the flat polytope at the velocity of ``z``,
    intersected with the view box.
    """
    Ap = A[:, :2]
    bp = b - A[:, 2:] @ z[2:]
    box_A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    box_b = np.array([view[1], -view[0], view[3], -view[2]])
    Ap = np.vstack([Ap, box_A])
    bp = np.concatenate([bp, box_b])
    norms = np.linalg.norm(Ap, axis=1)
    keep = norms > 1e-12
    Ap, bp, norms = Ap[keep], bp[keep], norms[keep]
    # Chebyshev centre: max r s.t. a_i p + r |a_i| <= b_i.
    lp = linprog(
        [0.0, 0.0, -1.0],
        A_ub=np.hstack([Ap, norms[:, None]]),
        b_ub=bp,
        bounds=[(None, None), (None, None), (0.0, None)],
        method="highs",
    )
    if lp.status != 0 or lp.x[2] <= 1e-9:
        return None
    hs = HalfspaceIntersection(np.hstack([Ap, -bp[:, None]]), lp.x[:2])
    v = hs.intersections
    centre = v.mean(axis=0)
    order = np.argsort(np.arctan2(v[:, 1] - centre[1], v[:, 0] - centre[0]))
    return v[order]


def fig4_trajectories(path: Path, sc: Scenario, rollouts: dict[str, Rollout]) -> None:
    fig, ax = plt.subplots(figsize=(7, 5.2))
    draw_scene(ax, sc)
    for name, roll in rollouts.items():
        ax.plot(roll.x[:, 0], roll.x[:, 1], color=COLORS[name], lw=1.6, label=LABELS[name])
        bad = np.flatnonzero([s is not None and not qp_solved(s) for s in roll.solver_status])
        if bad.size:
            p = roll.x[bad[0], :2]
            ax.plot(*p, "x", color=COLORS[name], ms=9, mew=2, label=f"{LABELS[name]} infeasible")
    ax.set_title("Fig. 4: trajectories")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig5_inputs(path: Path, sc: Scenario, rollouts: dict[str, Rollout]) -> None:
    model = sc.model
    fig, axes = plt.subplots(2, len(rollouts), figsize=(11, 5), sharex=True, squeeze=False)
    for col, (name, roll) in enumerate(rollouts.items()):
        t = roll.t[:-1]
        for row, (label, lo, hi) in enumerate(
            [
                ("$s_c$ (m/s)", *model.speed_range),
                (r"$\kappa_c$ (1/m)", *model.curvature_range),
            ]
        ):
            ax = axes[row, col]
            ax.step(t, roll.u[:, row], where="post", color=COLORS[name], lw=1.2)
            ax.axhline(lo, color="k", ls="--", lw=0.8)
            ax.axhline(hi, color="k", ls="--", lw=0.8)
            if col == 0:
                ax.set_ylabel(label)
            if row == 0:
                ax.set_title(LABELS[name])
            if row == 1:
                ax.set_xlabel("t (s)")
    fig.suptitle("Fig. 5: commanded inputs and limits")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig6_safe_set(path: Path, sc: Scenario, roll: Rollout) -> None:
    k = min(round(FIG6_TIME_S / (roll.t[1] - roll.t[0])), roll.steps - 1)
    res = roll.results[k] if roll.results is not None else None
    z = sc.model.to_flat(roll.x[k])
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    draw_scene(ax, sc)
    pts = [z[:2]]
    if res is not None and res.z_plan is not None:
        pts.append(res.z_plan[:, :2])
    pts = np.vstack(pts)
    lo, hi = pts.min(axis=0) - 20.0, pts.max(axis=0) + 20.0
    view = np.array([lo[0], hi[0], lo[1], hi[1]])
    if res is not None and res.polytope is not None:
        verts = polygon_section(np.asarray(res.polytope.A), np.asarray(res.polytope.b), z, view)
        if verts is not None:
            ax.add_patch(
                PolygonPatch(
                    verts,
                    closed=True,
                    fc=(0, 0.4, 1, 0.12),
                    ec="b",
                    lw=1.2,
                    label=r"safe-set approximation $\tilde{\mathcal{C}}$",
                )
            )
    ax.plot(roll.x[: k + 1, 0], roll.x[: k + 1, 1], color="0.4", lw=1.0, label="path so far")
    if res is not None and res.z_plan is not None:
        ax.plot(res.z_plan[:, 0], res.z_plan[:, 1], "b.-", ms=3, lw=0.8, label="plan $z_{k|t}$")
    ax.plot(*z[:2], "bo", ms=6)
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    ax.set_title(f"Fig. 6: FMPC-CBF safe set and plan at t = {roll.t[k]:.2f} s")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig1_beta(path: Path, sc: Scenario, betas: Sequence[float] = (1.0, 3.0, 6.0)) -> None:
    z0 = sc.model.to_flat(sc.x0)
    fig, ax = plt.subplots(figsize=(7, 5.2))
    draw_scene(ax, sc)
    a, b = sc.arena.semi_axes
    view = np.array(
        [
            sc.arena.center[0] - a - 5,
            sc.arena.center[0] + a + 5,
            -b - 5 + sc.arena.center[1],
            b + 5 + sc.arena.center[1],
        ]
    )
    colors = ("tab:purple", "tab:blue", "tab:cyan")
    for beta, color in zip(betas, colors, strict=False):
        poly = approximate_safe_set(z0, sc.barriers, beta=beta)
        verts = polygon_section(np.asarray(poly.A), np.asarray(poly.b), z0, view)
        if verts is not None:
            ax.add_patch(
                PolygonPatch(
                    verts, closed=True, fill=False, ec=color, lw=1.5, label=rf"$\beta = {beta:g}$"
                )
            )
    ax.annotate(
        "", xy=z0[:2] + z0[2:4] * 1.5, xytext=z0[:2], arrowprops={"arrowstyle": "->", "lw": 1.5}
    )
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    ax.set_title(r"Fig. 1: safe-set approximation at the start for several $\beta$")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


# ---------------------------------------------------------------- entry point


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=(
            "Reproduce the paper's Section V (FMPC-CBF, FMPC-CLF-CBF, ECBF on the paper "
            "scenario): writes summary.json and fig1/4/5/6 PNGs into --out."
        )
    )
    parser.add_argument("--out", type=output_dir, required=True, help="output directory")
    parser.add_argument(
        "--steps",
        type=positive_int,
        default=500,
        help="control steps of 0.05 s (default 500 = 25 s)",
    )
    parser.add_argument(
        "--solver",
        default=None,
        help="QP backend (daqp, piqp, qpsolvers) or qpsolvers solver of the controllers "
        "(default: each controller's own, daqp for FMPC-CBF and FMPC-CLF-CBF, piqp for ECBF)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    if args.solver is not None and args.solver not in (names := solver_names()):
        parser.error(f"argument --solver: must be one of {names} (installed), got {args.solver!r}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    sc = paper_scenario()
    rollouts, solvers = run_controllers(sc, args.steps, args.solver, not args.no_progress)
    summary = summarise(rollouts, solvers)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    fig4_trajectories(out / "fig4_trajectories.png", sc, rollouts)
    fig5_inputs(out / "fig5_inputs.png", sc, rollouts)
    fig6_safe_set(out / "fig6_safe_set.png", sc, rollouts["fmpc_cbf"])
    fig1_beta(out / "fig1_beta.png", sc)
    print(table(summary))
    print(f"wrote {out / 'summary.json'} and 4 figures", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

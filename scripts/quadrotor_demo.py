"""The quadrotor demo: FMPC-CBF flying a nominal straight at a wall of spheres, and around it.

    python scripts/quadrotor_demo.py --out DIR [--duration 20] [--save-trajectories]

The scene (``wall_scene``): a ``Quadrotor()`` at hover at the origin, the goal 40 m ahead on the
x-axis, between them a closed wall of 4 x 3 spheres of radius 2 m in the y-z plane, whose end
column the straight line hits, inside a keep-in box. Three closed loops on the plant's own
``Quadrotor.step``: the nominal alone (an LQR in jerk on the flat chain, flying straight at the
goal: it goes through the spheres), the FMPC-CBF filter alone (``Shield(..., certify=False)``)
and the full shield (filter + hover-braking gatekeeper), all against the true spheres; the
filters plan with the shield's default clearance (1.5 margins, 0.3 m: ``fmpc_shield.
backup_policy.default_clearance``; ``--clearance 0`` plans to the spheres' surfaces, and the
shield then hovers in front of the wall, its braking refused nearer). Writes into ``DIR``:
``fig1_trajectories.png`` (from above and from the side), ``fig2_inputs.png`` (the physical
inputs, thrust, tilt and speed against their limits), ``fig3_safe_set.png`` (slices of the
shield's safe-set polytope near the wall, with the plan), ``summary.json``, and with
``--save-trajectories`` ``trajectories.npz`` (``t``, and per controller ``<name>_x``, ``_u``,
``_backup``: about 100 kB). Prints a table. Clearances are recomputed here from geometry
(``|p - c| - r`` per sphere), at the samples.

``summary.json``: ``scene`` (the spheres, arena, start, goal, dt, the nominal's and shield's
parameters), ``fig3_times_s``, ``wall_time_s`` and per controller (``nominal``, ``filter``,
``shield``):

| key                      | meaning                                                          |
|--------------------------|------------------------------------------------------------------|
| `steps`                  | control steps flown                                              |
| `reached_goal`           | came within 1.5 m of the goal                                    |
| `time_to_goal_s`         | first time within 1.5 m (None if never)                          |
| `min_clearance_m`        | least `|p - c| - r` over spheres and samples (< 0: inside one)   |
| `collision_steps`, `first_collision_s` | samples inside a sphere, and the first one's time  |
| `min_arena_gap_m`        | least distance to the keep-in box's faces (< 0: outside)         |
| `final_distance_m`       | distance to the goal at the end                                  |
| `input_violation_max`    | largest excess of an applied input over its box (0: clipped)     |
| `input_use`              | per input (`tau`, `wx`, `wy`): `max_fraction` of its limit and   |
|                          | `saturated_fraction`, the share of steps at it                   |
| `thrust_violation_max`   | largest excess of `c` beyond `[c_min, c_max]` (m/s^2)            |
| `tilt_violation_max_deg` | largest excess of the tilt over `tilt_max` (deg)                 |
| `max_speed_axis`         | largest `|v_i|` (m/s; the plans keep `speed_max`)                |
| `infeasible_steps`       | steps whose filter QP was not solved                             |
| `filter_backup_steps`    | steps on which the filter applied one of its backups             |
| `backup_steps`           | steps on which the gatekeeper flew hover braking                 |
| `uncertified_steps`      | shield steps at a state with no certified braking                |
| `status_counts`          | the filter's statuses                                            |
| `step_ms`                | `{median, p95}` wall time of one control step (nominal included) |
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from time import perf_counter
from typing import Any

import matplotlib

matplotlib.use("Agg")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

import matplotlib.pyplot as plt
import numpy as np
from cli_checks import nonnegative_float, output_dir
from matplotlib import patches
from numpy.typing import NDArray

from fmpc_shield.barriers import KeepInBox, Sphere
from fmpc_shield.certificates.backup import default_clearance
from fmpc_shield.envs.geometry import halfplane_polygon
from fmpc_shield.envs.quadrotor.rendering import view_patch
from fmpc_shield.filters.result import FilterResult, qp_solved
from fmpc_shield.models.flat import discretize_chain
from fmpc_shield.models.lqr import LQRController
from fmpc_shield.models.quadrotor import Quadrotor
from fmpc_shield.shield import DEFAULT_MARGIN, Shield

Array = NDArray[np.float64]

CONTROLLERS = ("nominal", "filter", "shield")
LABELS = {"nominal": "nominal (LQR) alone", "filter": "FMPC-CBF alone", "shield": "full shield"}
COLORS = {"nominal": "tab:red", "filter": "tab:orange", "shield": "tab:blue"}
INPUTS = ("tau", "wx", "wy")
DT = 0.05
DURATION_S = 20.0
GOAL_RADIUS = 1.5
#: The nominal's position error is clipped to this length (m): an LQR on the raw 40 m error
#: flies at 13 m/s; clipped, it cruises at about 4.6 m/s, under the plans' 5 m/s per axis.
NOMINAL_REACH = 12.0
DPI = 90


@dataclass(frozen=True)
class WallScene:
    """The demo's fixed scene (module docstring)."""

    model: Quadrotor
    arena: KeepInBox
    spheres: tuple[Sphere, ...]
    x0: Array
    goal: Array
    dt: float = DT

    @property
    def barriers(self) -> tuple[Any, ...]:
        return (self.arena, *self.spheres)


def wall_scene() -> WallScene:
    """The wall: columns at y = 0.85 + 2.7 i (i < 4), rows at z = 0.3 + 2.7 (k - 1), centres at x =
    20 or 20.5 (a checkerboard). It has no hole: at x = 20.25 the balls' sections (radius 1.98 m)
    cover every point within 1.91 m of four neighbours' centres (the farthest a point of their
    square is from all four). The line y = z = 0 passes 0.9 m from the end column's middle sphere:
    the nominal flies into it, and sliding off it leads around the wall's end (a line into the
    wall's middle would end in a crease between spheres, where a minimal-intervention filter stops:
    measured, the shield then hovers in front of it)."""
    grid = [(i, k) for i in range(4) for k in range(3)]
    centres = [(20.0 + 0.5 * ((i + k) % 2), 0.85 + 2.7 * i, 2.7 * k - 2.4) for i, k in grid]
    model = Quadrotor()
    return WallScene(
        model=model,
        arena=KeepInBox(np.array([-5.0, -10.0, -8.0]), np.array([48.0, 16.0, 8.0])),
        spheres=tuple(Sphere(np.array(c), 2.0) for c in centres),
        x0=model.hover(np.zeros(3)),
        goal=np.array([40.0, 0.0, 0.0]),
    )


def lqr_nominal(sc: WallScene) -> Callable[[Array], Array]:
    """The nominal: jerk ``-K e`` of an LQR on the flat chain (three integrators per axis) with
    ``e = z - (goal, 0, 0)``, its position part clipped to ``NOMINAL_REACH``, mapped to the
    physical input by ``psi^-1`` and clipped into the box. It ignores every barrier."""
    Fd, Gd = discretize_chain(3, 3, sc.dt)
    Q = np.diag([1.0] * 3 + [2.0] * 3 + [1.0] * 3)
    lqr = LQRController(Fd, Gd, np.zeros(9), Q=Q, R=np.eye(3))
    model = sc.model

    def nominal(x: Array) -> Array:
        z = model.to_flat(x)
        e = z.copy()
        e[:3] -= sc.goal
        n = float(np.linalg.norm(e[:3]))
        if n > NOMINAL_REACH:
            e[:3] *= NOMINAL_REACH / n
        return model.clip_input(model.physical_input(z, lqr(e)))

    return nominal


def clearance(spheres: Sequence[Sphere], p: Array) -> Array:
    """``min_i |p - c_i| - r_i`` for positions ``p (T, 3)``: the exact distance to the nearest
    sphere's surface (negative inside), from geometry alone."""
    d = [np.linalg.norm(p - s.center, axis=-1) - s.radius for s in spheres]
    return np.min(np.stack(d), axis=0)


def thrust_and_tilt(model: Quadrotor, x: Array) -> tuple[Array, Array]:
    """Thrust ``c`` (the state's own) and tilt (rad) of ``b3`` from vertical, from the angles."""
    b3z = np.cos(x[:, 6]) * np.cos(x[:, 7])
    return x[:, 8], np.arccos(np.clip(b3z, -1.0, 1.0))


@dataclass(frozen=True)
class Run:
    """One closed loop: ``t (T+1,)``, ``x (T+1, 9)``, ``u (T, 3)``, per step the filter's status,
    QP solved, backup flown, certified, time (ms); the filter results (the shield's: Fig. 3)."""

    name: str
    t: Array
    x: Array
    u: Array
    status: tuple[str, ...]
    solved: NDArray[np.bool_]
    backup: NDArray[np.bool_]
    certified: NDArray[np.bool_]
    step_ms: Array
    results: tuple[FilterResult, ...] | None


def fly(sc: WallScene, name: str, steps: int, clearance: float) -> Run:
    """Fly ``steps`` steps of controller ``name`` from ``sc.x0`` on ``model.step``, the
    filters planning ``clearance`` (m) from the spheres."""
    model, nominal = sc.model, lqr_nominal(sc)
    shield = None
    if name != "nominal":
        options = {"clearance": clearance}
        shield = Shield(model, sc.dt, certify=name == "shield", filter_options=options)
    xs, us, ms, results = [sc.x0], [], [], []
    rows: list[tuple[str, bool, bool, bool]] = []  # status, QP solved, backup, certified
    x = sc.x0
    for _ in range(steps):
        start = perf_counter()
        u = nominal(x)
        if shield is None:
            rows.append(("none", True, False, True))
        else:
            out = shield.step(x, u, sc.barriers)
            u = out.u
            results.append(res := out.filter_result)
            rows.append((res.status.value, qp_solved(res.solver_status), out.backup_used,
                         out.certified))  # fmt: skip
        ms.append(1e3 * (perf_counter() - start))
        us.append(u)
        xs.append(x := model.step(x, u, sc.dt))
    status, solved, backup, cert = zip(*rows, strict=True)
    return Run(
        name, sc.dt * np.arange(steps + 1), np.array(xs), np.array(us), status,
        np.array(solved), np.array(backup), np.array(cert), np.array(ms),
        tuple(results) if name == "shield" else None,
    )  # fmt: skip


def summarise_run(sc: WallScene, run: Run) -> dict[str, Any]:
    model = sc.model
    clear = clearance(sc.spheres, run.x[:, :3])
    hit = np.flatnonzero(clear < 0.0)
    dist = np.linalg.norm(run.x[:, :3] - sc.goal, axis=1)
    near = np.flatnonzero(dist <= GOAL_RADIUS)
    c, tilt = thrust_and_tilt(model, run.x)
    c_lo, c_hi = model.thrust_range
    lim = model.input_upper
    use = {
        name: {
            "max_fraction": float(np.max(np.abs(run.u[:, i])) / lim[i]),
            "saturated_fraction": float(np.mean(np.abs(run.u[:, i]) >= lim[i] * (1 - 1e-9))),
        }
        for i, name in enumerate(INPUTS)
    }
    shielded, ms = run.name != "nominal", run.step_ms
    return {
        "steps": len(run.u),
        "reached_goal": bool(near.size),
        "time_to_goal_s": round(float(run.t[near[0]]), 9) if near.size else None,
        "min_clearance_m": float(clear.min()),
        "collision_steps": int(hit.size),
        "first_collision_s": round(float(run.t[hit[0]]), 9) if hit.size else None,
        "min_arena_gap_m": float(np.min(sc.arena.h(run.x[:, :3]))),
        "final_distance_m": float(dist[-1]),
        "input_violation_max": max(model.input_violation(u) for u in run.u),
        "input_use": use,
        "thrust_violation_max": float(max(0.0, np.max(c_lo - c), np.max(c - c_hi))),
        "tilt_violation_max_deg": float(np.degrees(max(0.0, np.max(tilt) - model.tilt_max))),
        "max_speed_axis": float(np.max(np.abs(run.x[:, 3:6]))),
        "infeasible_steps": int(np.sum(~run.solved)) if shielded else 0,
        "filter_backup_steps": sum(s not in ("optimal", "none") for s in run.status),
        "backup_steps": int(np.sum(run.backup)),
        "uncertified_steps": int(np.sum(~run.certified)),
        "status_counts": dict(Counter(run.status)),
        "step_ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95))},
    }


def scene_summary(sc: WallScene, clearance: float, duration: float) -> dict[str, Any]:
    return {
        "spheres": [{"center": s.center.tolist(), "radius": s.radius} for s in sc.spheres],
        "arena": {"lower": sc.arena.lower.tolist(), "upper": sc.arena.upper.tolist()},
        "start": sc.x0[:3].tolist(),
        "goal": sc.goal.tolist(),
        "goal_radius_m": GOAL_RADIUS,
        "dt": sc.dt,
        "duration_s": duration,
        "nominal": "LQR on the flat chain, Q = diag(1, 2, 1 per axis), R = I, "
        f"position error clipped to {NOMINAL_REACH} m",
        "filter_clearance_m": clearance,
        "shield_margin_m": DEFAULT_MARGIN,
        "weights": "minimal",
    }


def table(summary: dict[str, Any]) -> str:
    head = (f"{'controller':<20} {'goal':>4} {'t_goal s':>8} {'min clr m':>9} {'hits':>4} "
            f"{'u viol':>6} {'c viol':>6} {'tilt viol':>9} {'infeas':>6} {'f.bkp':>5} "
            f"{'backup':>6} {'step ms':>7} {'p95 ms':>6}")  # fmt: skip
    lines = [head, "-" * len(head)]
    for name in CONTROLLERS:
        s = summary[name]
        tg = "-" if s["time_to_goal_s"] is None else f"{s['time_to_goal_s']:.2f}"
        lines.append(
            f"{LABELS[name]:<20} {('yes' if s['reached_goal'] else 'no'):>4} {tg:>8} "
            f"{s['min_clearance_m']:>9.3f} {s['collision_steps']:>4d} "
            f"{s['input_violation_max']:>6.2g} {s['thrust_violation_max']:>6.2g} "
            f"{s['tilt_violation_max_deg']:>9.2g} {s['infeasible_steps']:>6d} "
            f"{s['filter_backup_steps']:>5d} {s['backup_steps']:>6d} "
            f"{s['step_ms']['median']:>7.2f} {s['step_ms']['p95']:>6.2f}"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------- figures


def _save(fig: Any, path: Path, title: str, rect: Sequence[float] = (0, 0, 1, 1)) -> None:
    fig.suptitle(title)
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def _limits(ax: Any, values: Sequence[float]) -> None:
    for v in values:
        ax.axhline(v, color="k", ls="--", lw=0.8)


def fig1_trajectories(path: Path, sc: WallScene, runs: dict[str, Run]) -> None:
    fig, axes = plt.subplots(2, 1, figsize=(8.5, 8.2))
    views = (("from above", (0, 1)), ("from the side", (0, 2)))
    for ax, (title, pick) in zip(axes, views, strict=True):
        ax.add_patch(view_patch(sc.arena, pick, fc="none", ec="k", lw=1.2, label="arena"))
        for i, s in enumerate(sc.spheres):
            style = {"fc": (1, 0, 0, 0.18), "ec": "r", "lw": 0.8}
            ax.add_patch(view_patch(s, pick, label="spheres" if i == 0 else None, **style))
        for name, run in runs.items():
            ax.plot(*run.x[:, pick].T, color=COLORS[name], lw=1.5, label=LABELS[name])
            hit = np.flatnonzero(clearance(sc.spheres, run.x[:, :3]) < 0.0)
            if hit.size:
                mark = f"{LABELS[name]}: first collision" if pick == (0, 1) else None
                ax.plot(*run.x[hit[0], pick], "x", color=COLORS[name], ms=9, mew=2, label=mark)
        ax.plot(*sc.x0[list(pick)], "ko", ms=5, label="start")
        ax.plot(*sc.goal[list(pick)], "k*", ms=11, label="goal")
        lo, hi = sc.arena.lower[list(pick)] - 1.0, sc.arena.upper[list(pick)] + 1.0
        ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal", xlabel="x (m)",
               ylabel="xyz"[pick[1]] + " (m)", title=f"{title}: the spheres' shadows")  # fmt: skip
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=4, fontsize=8)
    _save(fig, path, "Quadrotor at a wall of spheres: trajectories", rect=(0, 0.08, 1, 1))


def fig2_inputs(path: Path, sc: WallScene, runs: dict[str, Run]) -> None:
    model = sc.model
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True)
    labels = (r"$\tau$ (m/s$^3$)", r"$\omega_x$ (rad/s)", r"$\omega_y$ (rad/s)")
    for name, run in runs.items():
        for i in range(3):
            axes[0, i].step(run.t[:-1], run.u[:, i], where="post", color=COLORS[name], lw=1.0,
                            label=LABELS[name])  # fmt: skip
        c, tilt = thrust_and_tilt(model, run.x)
        speed = np.max(np.abs(run.x[:, 3:6]), axis=1)
        for ax, y in zip(axes[1], (c, np.degrees(tilt), speed), strict=True):
            ax.plot(run.t, y, color=COLORS[name], lw=1.0)
    for i, ax in enumerate(axes[0]):
        _limits(ax, (-model.input_upper[i], model.input_upper[i]))
        ax.set(ylabel=labels[i], title=f"input {INPUTS[i]} and its box")
    bounds = (
        (model.thrust_range, r"thrust $c$ (m/s$^2$)", "thrust and [c_min, c_max]"),
        ((np.degrees(model.tilt_max),), "tilt (deg)", "tilt and tilt_max"),
        ((model.speed_max,), r"max$_i |v_i|$ (m/s)", "speed and the plans' speed_max"),
    )
    for ax, (lines, ylabel, title) in zip(axes[1], bounds, strict=True):
        _limits(ax, lines)
        ax.set(ylabel=ylabel, title=title, xlabel="t (s)")
    axes[0, 0].plot([], [], "k--", lw=0.8, label="limit")
    axes[0, 0].legend(fontsize=7, loc="lower right")
    _save(fig, path, "Physical inputs, thrust, tilt and speed against their limits")


def fig3_moments(sc: WallScene, run: Run) -> list[int]:
    """Two steps near the wall with a polytope and a plan (the filter's QP solved): those
    nearest the first within 2.5 m of a sphere and the closest approach."""
    clear = clearance(sc.spheres, run.x[:-1, :3])
    results = run.results or ()
    has = [k for k, r in enumerate(results) if r.polytope is not None and r.z_plan is not None]
    if not has:
        return []
    near = np.flatnonzero(clear < 2.5)
    wanted = [int(near[0]) if near.size else int(np.argmin(clear)), int(np.argmin(clear))]
    return sorted({min(has, key=lambda k, w=w: abs(k - w)) for w in wanted})


def fig3_safe_set(path: Path, sc: WallScene, run: Run, clearance: float) -> list[float]:
    """The polytope's rows (moved in by the clearance) on (x, y) at the state's altitude,
    velocity and acceleration, the spheres' slices at that altitude (and ``clearance`` out
    from them), the plan."""
    moments = fig3_moments(sc, run)
    fig, axes = plt.subplots(1, max(len(moments), 1), figsize=(11, 5.2), squeeze=False)
    for ax, k in zip(axes[0], moments, strict=False):
        res = (run.results or ())[k]
        z = sc.model.to_flat(run.x[k])
        box = (z[0] - 10.0, z[0] + 10.0, z[1] - 8.0, z[1] + 8.0)
        A, b = np.asarray(res.polytope.A), np.asarray(res.polytope.b)
        poly = halfplane_polygon(A[:, :2], b - A[:, 2:] @ z[2:], box)
        if len(poly):
            ax.add_patch(patches.Polygon(poly, closed=True, fc=(0, 0.4, 1, 0.12), ec="b", lw=1.2,
                                      label="safe-set polytope (slice)"))  # fmt: skip
        rings = [(0.0, "sphere slice", {"fc": (1, 0, 0, 0.25)})]
        if clearance > 0.0:
            rings.append((clearance, f"{clearance:g} m out (filter's clearance)",
                          {"fc": "none", "ls": ":"}))  # fmt: skip
        for grow, what, style in rings:
            cut = [(s, (s.radius + grow) ** 2 - (z[2] - s.center[2]) ** 2) for s in sc.spheres]
            for i, (s, r2) in enumerate(c for c in cut if c[1] > 0.0):
                ax.add_patch(patches.Circle(tuple(s.center[:2]), np.sqrt(r2), lw=0.9, ec="r",
                                         label=what if i == 0 else None, **style))  # fmt: skip
        ax.plot(*run.x[: k + 1, :2].T, color="0.4", lw=1.0, label="path so far")
        ax.plot(*res.z_plan[:, :2].T, "b.-", ms=3, lw=0.8, label="plan (x-y)")
        ax.plot(*z[:2], "bo", ms=6)
        ax.set(xlim=box[:2], ylim=box[2:], aspect="equal", xlabel="x (m)", ylabel="y (m)")
        ax.set_title(f"t = {run.t[k]:.2f} s, slice at z = {z[2]:.2f} m", fontsize=9)
        ax.legend(fontsize=7, loc="lower left")
    _save(fig, path, "Full shield: the FMPC-CBF safe set in the x-y plane through the state")
    return [round(float(run.t[k]), 9) for k in moments]


# ---------------------------------------------------------------- entry point


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Quadrotor FMPC-CBF demo at a wall of spheres: summary.json and 3 PNGs."
    )
    parser.add_argument("--out", type=output_dir, required=True, help="output directory")
    parser.add_argument("--duration", type=nonnegative_float, default=DURATION_S,
                        help=f"simulated time (s, default {DURATION_S:g}; dt = {DT})")  # fmt: skip
    parser.add_argument("--clearance", type=nonnegative_float, default=None,
                        help="the filters' clearance (m) from the spheres (default: the "
                        "shield's for the quadrotor, 0.3; 0: plan to the surfaces)")  # fmt: skip
    parser.add_argument("--save-trajectories", action="store_true",
                        help="also write DIR/trajectories.npz (about 100 kB)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.duration < DT:
        parser.error(f"argument --duration: must be >= dt = {DT} s, got {args.duration:g}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    sc = wall_scene()
    steps = round(args.duration / sc.dt)
    start = perf_counter()
    clearance = args.clearance  # None: what a Shield plans with for the quadrotor by default
    if clearance is None:
        clearance = default_clearance(sc.model, DEFAULT_MARGIN)
    runs = {name: fly(sc, name, steps, clearance) for name in CONTROLLERS}
    summary: dict[str, Any] = {"scene": scene_summary(sc, clearance, steps * sc.dt)}
    summary.update({name: summarise_run(sc, run) for name, run in runs.items()})
    fig1_trajectories(out / "fig1_trajectories.png", sc, runs)
    fig2_inputs(out / "fig2_inputs.png", sc, runs)
    moments = fig3_safe_set(out / "fig3_safe_set.png", sc, runs["shield"], clearance)
    summary["fig3_times_s"] = moments
    summary["wall_time_s"] = perf_counter() - start
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    if args.save_trajectories:
        arrays = {f"{n}_{k}": getattr(r, k) for n, r in runs.items() for k in ("x", "u", "backup")}
        np.savez_compressed(out / "trajectories.npz", t=runs["shield"].t, **arrays)
    print(table(summary))
    print(f"wrote {out / 'summary.json'} and 3 figures", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

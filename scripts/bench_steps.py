"""The bench's step workloads: recorded shield steps, their per-stage times, the paper's
pipeline on the same states, and the scaling grid (``scripts/bench.py`` reports them).

Two workloads, each recorded once from a closed loop of ``Shield.step`` (``record_paper``,
``record_env``) and then replayed through a fresh shield of the same settings:

* ``paper``: the paper's scene (``paper_scenario``: keep-in ellipse, five circles), the LQR
  nominal, the paper's weights, ``N = 50``;
* ``env``: ``AckermannBarrierEnv``'s default random scenes under random actions, inside
  ``FMPCShield`` with the minimal weights (what the agents train with).

``breakdown`` replays every recorded step ``passes`` times (the shield reset before each pass,
so every pass takes the same decisions) and keeps, per step, the median of the passes: wall
time, and the thread's CPU time beside it (``step_cpu_ms``: what a loaded machine's other
processes inflate less, as they take the core away rather than slow the step).

Run alone, it records one workload and prints its breakdown as JSON::

    python scripts/bench_steps.py [--workload paper|env|quadrotor] [--steps 200] [--passes 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

import numpy as np
from cli_checks import positive_int
from qpsolvers import Problem, solve_problem

from fmpc_shield.barriers import Barrier, Circle
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.envs.quadrotor.env import QuadrotorBarrierEnv
from fmpc_shield.filters.fmpc import FMPCCBF
from fmpc_shield.models.lqr import LQRController
from fmpc_shield.qp.backends.qpsolvers import PD_REGULARIZATION
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.objective import TrackingObjective
from fmpc_shield.qp.problem import MPCProblem, MPCStructure
from fmpc_shield.qp.pruning import CBFRows
from fmpc_shield.qp.sparse import SparseMPCQP
from fmpc_shield.safe_set.approximation import approximate_safe_set
from fmpc_shield.scenarios import Scenario, paper_scenario
from fmpc_shield.shield import Shield
from fmpc_shield.wrappers import FMPCShield

Array = np.ndarray

#: The stages of ``StepTiming`` reported per step (ms), then the filter, certificate, step.
STAGES = ("safe_set_ms", "prune_ms", "build_ms", "solve_ms", "map_ms")


@dataclass(frozen=True)
class Workload:
    """Recorded shield steps: the arguments of each ``Shield.step`` and the shield's settings.

    Attributes:
        name: ``"paper"``, ``"env"`` (the car) or ``"quadrotor"``.
        model, dt: the plant and its control period.
        weights: the FMPC-CBF weights; horizon: ``N``.
        steps: ``(x, u_nominal, barriers, certification_barriers)`` per step, in order
            (``None`` marks an episode start: the shield is reset there).
    """

    name: str
    model: Any
    dt: float
    weights: str
    horizon: int
    steps: list[tuple[Array, Array, tuple[Barrier, ...], tuple[Barrier, ...]] | None]


def stats(values: Iterable[float]) -> dict[str, float | None]:
    arr = np.asarray(list(values), dtype=float)
    if arr.size == 0:
        return {"median": None, "p95": None, "n": 0}
    return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95)), "n": arr.size}


def lqr_nominal(sc: Scenario) -> LQRController:
    Fd, Gd = sc.model.discretization(sc.dt)
    return LQRController(Fd, Gd, sc.z_goal, Q=np.diag([2.0, 2.0, 1.0, 1.0]), R=3.0 * np.eye(2))


def record_paper(
    steps: int, horizon: int = 50, barriers: tuple[Barrier, ...] | None = None
) -> Workload:
    """The paper's closed loop under the LQR nominal (paper weights), ``steps`` steps."""
    sc = paper_scenario()
    bars = sc.barriers if barriers is None else barriers
    shield = Shield(sc.model, sc.dt, weights="paper", filter_options={"horizon": horizon})
    nominal = lqr_nominal(sc)
    x = sc.x0.copy()
    out: list = [None]
    for _ in range(steps):
        z = sc.model.to_flat(x)
        u_nom = sc.model.clip_input(sc.model.physical_input(z, nominal(z)))
        out.append((x.copy(), u_nom, bars, bars))
        x = sc.model.step(x, shield.step(x, u_nom, bars).u, sc.dt)
    return Workload("paper", sc.model, sc.dt, "paper", horizon, out)


def record_env(steps: int, seed: int = 0) -> Workload:
    """Random actions in the car env's default random scenes, inside ``FMPCShield`` (minimal)."""
    return _record_random("env", AckermannBarrierEnv(), steps, seed)


def record_quadrotor(steps: int, seed: int = 0) -> Workload:
    """Random actions in the quadrotor env's default random scenes, inside ``FMPCShield``."""
    return _record_random("quadrotor", QuadrotorBarrierEnv(), steps, seed)


def _record_random(name: str, bare: Any, steps: int, seed: int) -> Workload:
    """``steps`` shield steps of ``bare`` inside ``FMPCShield`` (minimal weights) under
    uniformly random actions, episodes reset with seeds ``seed, seed + 1, ...``."""
    env = FMPCShield(bare, weights="minimal")
    plant = env.plant
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    episode, out = 0, [None]
    for _ in range(steps):
        action = rng.uniform(-1.0, 1.0, env.action_space.shape)
        u_nom = plant.action_to_input(action)
        out.append((plant.state, u_nom, plant.barriers, plant.certification_barriers))
        _, _, terminated, truncated, _ = env.step(action.astype(np.float32))
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + episode)
            out.append(None)
    env.close()
    return Workload(name, plant.model, plant.dt, "minimal", 50, out)


def make_shield(work: Workload, backup: str | None = None) -> Shield:
    """A fresh shield of the workload's settings; ``backup`` names the shield's backup family
    (``Shield(backup=...)``; None: the model's default)."""
    return Shield(
        work.model, work.dt, backup=backup, weights=work.weights,
        filter_options={"horizon": work.horizon},
    )  # fmt: skip


def breakdown(work: Workload, passes: int, backup: str | None = None) -> dict[str, Any]:
    """Per-stage times of every recorded step (median over ``passes`` replays), their medians
    and 95th percentiles, and the steps whose QP was infeasible; ``backup`` as in
    ``make_shield``."""
    shield = make_shield(work, backup)
    filt = shield.filter
    assert isinstance(filt, FMPCCBF)
    keys = (*STAGES, "filter_ms", "certificate_ms", "step_ms", "step_cpu_ms")
    runs: list[dict[str, list[float]]] = []
    meta: dict[str, list] = {"rows": [], "iterations": [], "solver_status": [], "status": []}
    for k in range(passes):
        rec: dict[str, list[float]] = {key: [] for key in keys}
        for case in work.steps:
            if case is None:
                shield.reset()
                continue
            c0, t0 = time.thread_time(), time.perf_counter()
            res = shield.step(*case)
            step_ms = 1e3 * (time.perf_counter() - t0)
            rec["step_cpu_ms"].append(1e3 * (time.thread_time() - c0))
            tm, fr = filt.last_timing, res.filter_result
            for key in STAGES:
                rec[key].append(getattr(tm, key))
            rec["filter_ms"].append(fr.total_ms)
            rec["certificate_ms"].append(step_ms - fr.total_ms)
            rec["step_ms"].append(step_ms)
            if k == 0:
                meta["rows"].append(sum(work.horizon - s for s in tm.row_starts))
                meta["iterations"].append(tm.iterations)
                meta["solver_status"].append(fr.solver_status)
                meta["status"].append(fr.status.value)
        runs.append(rec)
    per_step = {key: np.median([r[key] for r in runs], axis=0) for key in keys}
    infeasible = np.array([s.startswith("infeasible") for s in meta["solver_status"]])
    statuses = meta["status"]
    return {
        "steps": len(per_step["step_ms"]),
        "passes": passes,
        "stages": {key: stats(per_step[key]) for key in keys},
        "infeasible_steps": int(infeasible.sum()),
        "infeasible_step_ms": stats(per_step["step_ms"][infeasible]),
        "feasible_step_ms": stats(per_step["step_ms"][~infeasible]),
        "qp_rows": stats(meta["rows"]),
        "iterations": stats([i for i in meta["iterations"] if i >= 0]),
        "statuses": {s: statuses.count(s) for s in sorted(set(statuses))},
        "step_ms_mean": float(per_step["step_ms"].mean()),
        "step_ms_all": per_step["step_ms"].tolist(),
    }


class EcosClock:
    """Accumulates the time spent inside ``ecos.solve`` (qpsolvers calls it after converting
    the QP to an SOCP: a dense Cholesky factor of ``P`` and dense stacking, which the paper's
    timing, YALMIP overhead excluded, does not contain)."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self._solve: Any = None

    def __enter__(self) -> EcosClock:
        import ecos

        self._solve = ecos.solve

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return self._solve(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t0

        ecos.solve = timed
        return self

    def __exit__(self, *exc: object) -> None:
        import ecos

        ecos.solve = self._solve


def paper_pipeline(work: Workload) -> dict[str, Any]:
    """The paper's per-step pipeline on the workload's states: every row of the stacked
    polytope (no pruning), the row-form QP built from scratch, ECOS through qpsolvers, mapped
    back; no certificate. ``ecos_only_step_ms`` leaves out qpsolvers' QP-to-SOCP conversion
    (the time inside ``ecos.solve`` only)."""
    sc = paper_scenario()
    model, params = sc.model, FMPCCBF(sc.model, **_weights(work.weights)).params
    Fd, Gd = model.discretization(sc.dt)
    N, m, n = work.horizon, model.output_dim, model.flat_dim
    tracking = TrackingObjective(params.eta, params.eps, N, m, n)
    structure = MPCStructure(Fd, Gd, N, params.alpha, params.xi_max, *tracking.hessians())
    out: dict[str, list[float]] = {"step_ms": [], "ecos_only_step_ms": [], "objective": []}
    for case in work.steps:
        if case is None:
            continue
        x, u_nom, barriers, _ = case
        t0 = time.perf_counter()
        z = model.to_flat(x)
        vbar = model.flat_input(x, u_nom)
        poly = approximate_safe_set(z, barriers, params.beta, output_dim=m)
        t1 = time.perf_counter()
        inputs = InputSet.at(model, z)
        rows = CBFRows.every_step(poly.A, poly.b)
        problem = MPCProblem(structure, z, rows, inputs, tracking.linear(z, vbar))
        qp = SparseMPCQP(structure, poly.num_rows, inputs.num_rows, PD_REGULARIZATION)
        qp.update(problem)
        with EcosClock() as clock, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = solve_problem(Problem(qp.P, qp.q, qp.G, qp.h, qp.A, qp.b), solver="ecos")
        t2 = time.perf_counter()
        objective = float("nan")
        if sol.found:
            plan = qp.unpack(sol.x)
            model.clip_input(model.physical_input(z, plan.v[0]))
            objective = qp.objective(sol.x)
        t3 = time.perf_counter()
        convert = t2 - t1 - clock.seconds
        out["step_ms"].append(1e3 * (t3 - t0))
        out["ecos_only_step_ms"].append(1e3 * (t3 - t0 - convert))
        out["objective"].append(objective)
    return out


def _weights(name: str) -> dict[str, float]:
    from fmpc_shield.filters.fmpc import FILTER_WEIGHTS

    return dict(FILTER_WEIGHTS[name])


def scaling_scene(n_circles: int, seed: int) -> tuple[Barrier, ...]:
    """The paper's arena with ``n_circles`` random circles (radius 1.5-4 m), none within 12 m
    of the start or 6 m of the goal."""
    sc = paper_scenario()
    rng = np.random.default_rng(seed)
    arena = sc.arena
    circles: list[Barrier] = []
    while len(circles) < n_circles:
        c = arena.center + rng.uniform(-1.0, 1.0, 2) * 0.85 * arena.semi_axes
        if ((c - arena.center) / arena.semi_axes) @ ((c - arena.center) / arena.semi_axes) > 0.72:
            continue
        radius = float(rng.uniform(1.5, 4.0))
        if np.linalg.norm(c - sc.x0[:2]) < 12.0 + radius or np.linalg.norm(c - sc.goal) < 6.0:
            continue
        circles.append(Circle(c, radius))
    return (arena, *circles)


def fit_exponents(rows: list[dict[str, Any]], max_horizon: int) -> dict[str, float]:
    """Least squares ``log step = c + a log N + b log barriers`` over the cells with
    ``N <= max_horizon``."""
    use = [r for r in rows if r["N"] <= max_horizon]
    X = np.array([[1.0, np.log(r["N"]), np.log(r["barriers"])] for r in use])
    y = np.log([r["step_ms"] for r in use])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    return {"N": float(coef[1]), "barriers": float(coef[2])}


def scaling(horizons: Iterable[int], circles: Iterable[int], steps: int) -> list[dict[str, Any]]:
    """The paper's closed loop (paper weights) in scenes of random circles, per ``(N, circles)``:
    median full step and stages, 2 passes."""
    rows = []
    for N in horizons:
        for B in circles:
            work = record_paper(steps, N, scaling_scene(B, seed=B))
            res = breakdown(work, passes=2)
            st = res["stages"]
            rows.append(
                {
                    "N": N,
                    "barriers": B,
                    "step_ms": st["step_ms"]["median"],
                    "step_ms_p95": st["step_ms"]["p95"],
                    "solve_ms": st["solve_ms"]["median"],
                    "safe_set_ms": st["safe_set_ms"]["median"],
                    "qp_rows_median": res["qp_rows"]["median"],
                }
            )
    return rows


#: The workloads ``main`` records, by name.
RECORDERS = {"paper": record_paper, "env": record_env, "quadrotor": record_quadrotor}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workload", choices=tuple(RECORDERS), default="env", help="what to record")
    p.add_argument("--steps", type=positive_int, default=200, help="shield steps to record")
    p.add_argument("--passes", type=positive_int, default=2, help="replays of every step")
    args = p.parse_args(argv)
    report = breakdown(RECORDERS[args.workload](args.steps), args.passes)
    report.pop("step_ms_all")
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()

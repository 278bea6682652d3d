"""Every QP backend on identical QPs, against a tight reference: time, objective and ``v_0``.

The engine of ``scripts/bench.py``'s solver section; run alone it compares the backends on the
QPs of the bench's two workloads (``scripts/bench_steps.py``) and prints JSON::

    python scripts/compare_solvers.py [--steps 300 --env-steps 600 --passes 3]

The QPs are the ``MPCProblem``s ``Shield.step`` solves (recorded by a backend that hands them on
to the default). Each QP is solved by every candidate, interleaved (the order rotated per QP),
``passes`` times in one process; per QP the median of the passes, then medians over the QPs:

* ``daqp``: the default backend (DAQP cold on the condensed form, PIQP behind it): writing
  the form, solving, checking and unpacking the answer; ``daqp.solve`` is the solver call alone;
* ``piqp``: persistent PIQP on the reduced form, in collection order;
* ``qpsolvers:<solver>``: the ``"qpsolvers"`` backend (the row form of eq. 11, a new solver
  every call) with each installed ``qpsolvers`` solver;

against the reference, quadprog (an exact active-set method) on the condensed form with
``REG xi^2 / 2`` added (quadprog needs a positive-definite Hessian; it moves the objective by at
most ``REG xi_max^2 / 2``), and tight PIQP on the reduced form as the second opinion on the
verdicts (quadprog calls a few feasible QPs inconsistent). Objective differences are relative
to the terms, ``1 + |f(x_ref)| + |eps xi_ref|``; ``v_0`` differences are ``max |v_0 - v_0,ref|``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one process, as one env of an RL run
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the scripts beside this one

import daqp
import numpy as np
import qpsolvers
import quadprog
from cli_checks import positive_int

from fmpc_shield.qp.backends import QPBackend, QPOutcome
from fmpc_shield.qp.backends.daqp import DAQPBackend
from fmpc_shield.qp.backends.piqp import PIQPBackend
from fmpc_shield.qp.backends.qpsolvers import QPSolversBackend
from fmpc_shield.qp.condensed import CondensedMPCQP
from fmpc_shield.qp.problem import MPCProblem
from fmpc_shield.shield import Shield

#: quadprog's Hessian on ``xi``.
REG = 1e-10
TIGHT = {
    "eps_abs": 1e-10,
    "eps_rel": 1e-11,
    "eps_duality_gap_abs": 1e-10,
    "eps_duality_gap_rel": 1e-12,
    "max_iter": 200,
}
#: The ``qpsolvers`` solvers compared, where installed (DAQP and quadprog have their own rows).
QPSOLVERS = ("piqp", "clarabel", "ecos", "osqp", "proxqp")


class Recorder(QPBackend):
    """The default backend, recording every ``MPCProblem`` it is given."""

    def __init__(self) -> None:
        self.inner = DAQPBackend()
        self.problems: list[MPCProblem] = []

    def solve_mpc(self, problem: MPCProblem) -> QPOutcome:
        self.problems.append(problem)
        return self.inner.solve_mpc(problem)

    def solve_qp(self, qp: Any) -> QPOutcome:
        return self.inner.solve_qp(qp)


def collect(work: Any) -> list[MPCProblem]:
    """The QPs a shield solves on a recorded workload (``bench_steps.Workload``)."""
    rec = Recorder()
    options = {"horizon": work.horizon, "solver": rec}
    shield = Shield(work.model, work.dt, weights=work.weights, filter_options=options)
    for case in work.steps:
        if case is None:
            shield.reset()
        else:
            shield.step(*case)
    return rec.problems


def solve_quadprog(qp: CondensedMPCQP) -> np.ndarray | None:
    """quadprog on the condensed QP (``REG`` on ``xi``), or None when it finds none."""
    nv = qp.num_variables
    H = qp.H.copy()
    H[-1, -1] += REG
    lo_fin = np.isfinite(qp.lower[:nv])
    eye = np.eye(nv)
    C = np.vstack([-eye, -qp.A, eye[lo_fin]])  # C^T x >= b:  -x >= -upper, x >= lower
    b = np.concatenate([-qp.upper, qp.lower[:nv][lo_fin]])
    try:
        return quadprog.solve_qp(H, -qp.f, C.T, b, 0)[0]
    except ValueError:  # "constraints are inconsistent, no solution"
        return None


def candidates(structure: Any) -> dict[str, Callable[[MPCProblem], Any]]:
    """Name -> solve(problem) returning a ``QPOutcome`` (``daqp.solve``: its raw tuple)."""
    cond = CondensedMPCQP(structure)
    daqp_backend, piqp_backend = DAQPBackend(), PIQPBackend()

    def daqp_core(problem: MPCProblem) -> Any:
        return daqp.solve(cond.H, cond.f, cond.A, cond.upper, cond.lower)

    daqp_core.prepare = cond.update  # type: ignore[attr-defined]
    out: dict[str, Callable[[MPCProblem], Any]] = {
        "daqp": daqp_backend.solve_mpc,
        "daqp.solve": daqp_core,
        "piqp": piqp_backend.solve_mpc,
    }
    for name in QPSOLVERS:
        if name in qpsolvers.available_solvers:
            out[f"qpsolvers:{name}"] = QPSolversBackend(solver=name).solve_mpc
    return out


def compare(problems: list[MPCProblem], passes: int) -> dict[str, Any]:
    """Times (per QP the median of the passes) and accuracy of every candidate."""
    structure = problems[0].structure
    solve = candidates(structure)
    names = list(solve)
    times: dict[str, list[list[float]]] = {k: [[] for _ in problems] for k in names}
    first: dict[str, list[Any]] = {k: [] for k in names}
    with warnings.catch_warnings():  # OSQP warns on its iteration limit
        warnings.simplefilter("ignore")
        for k in range(passes):
            for i, problem in enumerate(problems):
                for name in names[i % len(names) :] + names[: i % len(names)]:
                    fn = solve[name]
                    prepare = getattr(fn, "prepare", None)
                    if prepare is not None:
                        prepare(problem)
                    t0 = time.perf_counter()
                    out = fn(problem)
                    times[name][i].append(1e3 * (time.perf_counter() - t0))
                    if k == 0:
                        first[name].append(out)
    return {"times": times, "first": first, **reference(problems)}


def reference(problems: list[MPCProblem]) -> dict[str, Any]:
    """The reference's answer per QP: ``v_0``, objective, terms' scale, verdicts."""
    cond = CondensedMPCQP(problems[0].structure)
    tight = PIQPBackend(**TIGHT)
    ref: dict[str, list] = {"v0": [], "objective": [], "scale": [], "feasible": []}
    for problem in problems:
        cond.update(problem)
        x = solve_quadprog(cond)
        second = tight.solve_mpc(problem)
        ref["feasible"].append(second.solved)
        if x is None:
            ref["v0"].append(None if second.plan is None else second.plan.v[0])
            obj = second.objective
            ref["objective"].append(obj)
            xi = 0.0 if second.plan is None else second.plan.xi
        else:
            ref["v0"].append(cond.unpack(x).v[0])
            obj = cond.objective(x)
            ref["objective"].append(obj)
            xi = x[-1]
        ref["scale"].append(1.0 + abs(obj) + abs(problem.cost.xi * xi))
    return ref


def summary(res: dict[str, Any]) -> dict[str, Any]:
    """Per candidate: median and p95 time, accuracy against the reference, verdicts."""
    feasible = np.array(res["feasible"])
    out: dict[str, Any] = {"qps": int(feasible.size), "infeasible_qps": int((~feasible).sum())}
    for name, per_qp in res["times"].items():
        med = np.array([np.median(t) for t in per_qp])
        row: dict[str, Any] = {
            "median_ms": float(np.median(med)),
            "p95_ms": float(np.percentile(med, 95)),
            "median_ms_infeasible": float(np.median(med[~feasible])) if (~feasible).any() else None,
        }
        if name != "daqp.solve":
            v0_err, obj_err, solved, wrong = [], [], 0, 0
            for i, got in enumerate(res["first"][name]):
                solved += got.plan is not None
                wrong += (got.plan is not None) != bool(feasible[i])
                v0_ref = res["v0"][i]
                if got.plan is not None and v0_ref is not None and feasible[i]:
                    v0_err.append(float(np.max(np.abs(got.plan.v[0] - v0_ref))))
                    obj_err.append(abs(got.objective - res["objective"][i]) / res["scale"][i])
            row.update(
                solved=f"{solved}/{feasible.size}",
                verdicts_differing=wrong,
                max_v0_diff=max(v0_err, default=None),
                max_rel_objective_diff=max(obj_err, default=None),
            )
        out[name] = row
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    import bench_steps

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=positive_int, default=300, help="paper closed-loop steps")
    p.add_argument("--env-steps", type=positive_int, default=600, help="env steps, random actions")
    p.add_argument("--passes", type=positive_int, default=3, help="solves of every QP per backend")
    args = p.parse_args(argv)
    report = {"load_average_start": list(os.getloadavg())}
    for work in (bench_steps.record_paper(args.steps), bench_steps.record_env(args.env_steps)):
        report[work.name] = summary(compare(collect(work), args.passes))
    report["load_average_end"] = list(os.getloadavg())
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()

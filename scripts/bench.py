"""Benchmark the shield: stages, full steps, the paper's pipeline, backends, scaling, throughput.

Writes ``DIR/bench.json`` and ``DIR/bench.md`` (also printed), default ``docs/bench``::

    python scripts/bench.py [--out docs/bench] [--quick] [--no-jit] [--certificate-only]

In one run, on two workloads (``scripts/bench_steps.py``: the paper's closed loop with the
paper's weights; random env scenes under random actions with the minimal weights), and the
quadrotor's shield step in its random scenes under random actions:

* the per-stage breakdown and the full ``Shield.step`` (medians of replays), and the steps
  whose QP is infeasible;
* the paper's pipeline on the paper workload's states (every row, the QP rebuilt, ECOS via
  qpsolvers) and its ratio to the shield's step, with the ECOS-only ratio beside it;
* every backend on identical QPs against a tight reference (``scripts/compare_solvers.py``);
* scaling in ``N`` and the number of barriers, with fitted exponents;
* env steps/s shielded and bare, PPO training steps/s shielded and unshielded, each pair
  interleaved in one process (``scripts/bench_throughput.py``);
* the first-import / JIT times of fresh interpreters;

then ticks the targets of ``TARGETS``. ``--quick`` gives the same keys from a few steps of each
(seconds; what the test suite runs). Timings on a shared machine are noisy: compare numbers from
the same run, and read the load averages it records.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

# One BLAS thread (before numpy loads): the bench measures one process, as one environment of
# a vectorised RL run.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_steps
import bench_throughput
import compare_solvers
import numpy as np
from cli_checks import output_dir

#: Appended to ``bench.md``: what bounds each target and what would move it.
ANALYSIS = Path(__file__).resolve().parents[1] / "docs" / "bench" / "analysis.md"
#: The targets (issue 13): name -> (description, how it is read off the report, bound, sense).
TARGETS = {
    "step_paper": (
        "Shield.step median, paper loop (ms)",
        ("paper", "stages", "step_ms", "median"),
        0.5,
        "<=",
    ),
    "step_env": (
        "Shield.step median, env scenes (ms)",
        ("env", "stages", "step_ms", "median"),
        0.5,
        "<=",
    ),
    "infeasible": ("step with an infeasible QP, median (ms)", ("infeasible_ms",), 0.6, "<="),
    "step_quadrotor": (
        "quadrotor Shield.step median, env scenes (ms)",
        ("quadrotor", "stages", "step_ms", "median"),
        1.0,
        "<=",
    ),
    "pipeline": ("paper's pipeline / shield step, paper states", ("pipeline_ratio",), 40, ">="),
    "env_rate": ("shielded env steps/s", ("env_rate", "shielded"), 800, ">="),
    "env_ratio": ("shielded / bare env steps/s", ("env_rate", "ratio"), 0.3, ">="),
    "ppo_ratio": ("shielded / unshielded PPO env steps/s", ("ppo", "ratio"), 0.5, ">="),
    "certificate_ratio": (
        "Shield.step, committed trajectories / one-step gate, env scenes",
        ("certificate", "ratio"),
        1.5,
        "<=",
    ),
    "exp_barriers": ("scaling exponent in the barriers", ("exponents", "barriers"), 1.0, "<="),
    "exp_horizon": ("scaling exponent in N (N <= 50)", ("exponents", "N"), 1.5, "<="),
}
STAGE_LABELS = {
    "safe_set_ms": "input set, pruning distance, safe set (Section III)",
    "prune_ms": "exact row pruning",
    "build_ms": "the step's QP data (objective terms)",
    "solve_ms": "backend: condensed form, DAQP, answer check, plan",
    "map_ms": "mapping back (psi^-1, clip)",
    "filter_ms": "filter call (FMPCCBF.filter_unchecked)",
    "certificate_ms": "certificate (gatekeeper) and shield overhead",
    "step_ms": "**full Shield.step**",
    "step_cpu_ms": "full Shield.step, the thread's CPU time",
}


def machine_info() -> dict[str, Any]:
    from importlib.metadata import version

    import numba

    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu_model": model,
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "daqp": version("daqp"),
        "load_average_start": list(os.getloadavg()),
    }


def run(quick: bool, jit: bool) -> dict[str, Any]:
    """Every section (module docstring) into one report."""
    report: dict[str, Any] = {"mode": "quick" if quick else "full", "machine": machine_info()}
    t_start = time.perf_counter()
    passes = 2 if quick else 3
    works = {
        "paper": bench_steps.record_paper(40 if quick else 500),
        "env": bench_steps.record_env(60 if quick else 1500),
        "quadrotor": bench_steps.record_quadrotor(40 if quick else 1000),
    }
    for name, work in works.items():
        res = bench_steps.breakdown(work, passes)
        res.pop("step_ms_all")
        report[name] = res
    report["infeasible_ms"] = report["env"]["infeasible_step_ms"]["median"]
    report["certificate"] = certificate_cost(works["env"], passes)

    pipe = bench_steps.paper_pipeline(works["paper"])
    shield_ms = report["paper"]["stages"]["step_ms"]["median"]
    report["pipeline"] = {
        "step_ms": bench_steps.stats(pipe["step_ms"]),
        "ecos_only_step_ms": bench_steps.stats(pipe["ecos_only_step_ms"]),
    }
    report["pipeline_ratio"] = report["pipeline"]["step_ms"]["median"] / shield_ms
    report["pipeline_ratio_ecos_only"] = (
        report["pipeline"]["ecos_only_step_ms"]["median"] / shield_ms
    )

    stride = 10 if quick else 4
    report["solvers"] = {}
    for name in ("paper", "env"):  # the car's QPs (the backends' table)
        problems = compare_solvers.collect(works[name])[::stride]
        report["solvers"][name] = compare_solvers.summary(
            compare_solvers.compare(problems, 1 if quick else 3)
        )

    grid = ((10, 50), (5, 20)) if quick else ((10, 25, 50, 100), (5, 20, 50))
    report["scaling"] = bench_steps.scaling(*grid, steps=15 if quick else 100)
    report["exponents"] = bench_steps.fit_exponents(report["scaling"], max_horizon=50)
    report["exponents_all_N"] = bench_steps.fit_exponents(report["scaling"], max_horizon=10**9)

    report["env_rate"] = bench_throughput.env_throughput(
        100 if quick else 2000, 50 if quick else 100
    )
    report["ppo"] = bench_throughput.ppo_throughput(1 if quick else 3, 64 if quick else None)
    report["jit"] = bench_throughput.jit_times(cold=jit and not quick)
    report["machine"]["load_average_end"] = list(os.getloadavg())
    report["wall_s"] = time.perf_counter() - t_start
    report["targets"] = targets(report)
    return report


def certificate_cost(work: bench_steps.Workload, passes: int) -> dict[str, Any]:
    """The committed-trajectory certificate (the car's default) against the one-step gate of
    two rings (``backup="circles"``, the ablation) on the same recorded env steps, replays
    interleaved (one of each per pass): the certificate's share of the step and the ratio of
    the step medians (each the median over the passes of a pass's median), with each pass's
    own ratio beside it."""
    keys = ("step_ms", "certificate_ms")
    new: dict[str, list[float]] = {k: [] for k in keys}
    old: dict[str, list[float]] = {k: [] for k in keys}
    for _ in range(passes):
        for backup, into in ((None, new), ("circles", old)):
            stages = bench_steps.breakdown(work, 1, backup=backup)["stages"]
            for k in keys:
                into[k].append(stages[k]["median"])
    med = {f"{k}{s}": float(np.median(d[k])) for s, d in (("", new), ("_one_step", old))
           for k in keys}  # fmt: skip
    return {
        **med,
        "share": med["certificate_ms"] / med["step_ms"],
        "share_one_step": med["certificate_ms_one_step"] / med["step_ms_one_step"],
        "ratio": med["step_ms"] / med["step_ms_one_step"],
        "ratio_per_pass": [a / b for a, b in zip(new["step_ms"], old["step_ms"], strict=True)],
        "passes": passes,
    }


def targets(report: dict[str, Any]) -> dict[str, dict[str, Any]]:
    out = {}
    for key, (text, path, bound, sense) in TARGETS.items():
        value: Any = report
        for part in path:
            value = value[part]
        met = value is not None and (value <= bound if sense == "<=" else value >= bound)
        out[key] = {"text": text, "value": value, "bound": bound, "sense": sense, "met": met}
    return out


def fmt(value: float | None, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def markdown(r: dict[str, Any]) -> str:
    m = r["machine"]
    load = ", ".join(f"{v:.2f}" for v in m["load_average_start"])
    load_end = ", ".join(f"{v:.2f}" for v in m["load_average_end"])
    lines = [
        "# fmpc-shield benchmark",
        "",
        f"Machine: {m['cpu_model']}, {m['cores']} cores; Python {m['python']}, numpy "
        f"{m['numpy']}, numba {m['numba']}, daqp {m['daqp']}; load average {load} at the start, "
        f"{load_end} at the end (a shared machine). Mode: {r['mode']}; {r['wall_s']:.0f} s.",
        "",
        "## Targets",
        "",
    ]
    for t in r["targets"].values():
        lines.append(
            f"- [{'x' if t['met'] else ' '}] {t['text']} {t['sense']} {t['bound']:g}: "
            f"{fmt(t['value'], 3)}"
        )
    lines += ["", "## A shield step, stage by stage (median / p95 ms over the recorded steps)", ""]
    lines += ["| stage | paper loop | env scenes | quadrotor scenes |", "|---|---:|---:|---:|"]
    for key, label in STAGE_LABELS.items():
        cells = [r[w]["stages"][key] for w in ("paper", "env", "quadrotor")]
        lines.append(
            f"| {label} | "
            + " | ".join(f"{fmt(c['median'])} / {fmt(c['p95'])}" for c in cells)
            + " |"
        )
    for name in ("paper", "env", "quadrotor"):
        w = r[name]
        lines.append(
            f"\n{name}: {w['steps']} steps, {w['passes']} replays; QP rows median "
            f"{fmt(w['qp_rows']['median'], 0)}, DAQP iterations median "
            f"{fmt(w['iterations']['median'], 0)}; {w['infeasible_steps']} steps with an "
            f"infeasible QP (median {fmt(w['infeasible_step_ms']['median'])} ms); mean step "
            f"{fmt(w['step_ms_mean'])} ms; statuses {w['statuses']}."
        )
    c = r["certificate"]
    lines += [
        "",
        "## The certificate's cost (env scenes, the same recorded steps)",
        "",
        f"Committed trajectories (the car's default, `BackupArcs`): step median "
        f"{fmt(c['step_ms'])} ms, certificate {fmt(c['certificate_ms'])} ms "
        f"({100 * c['share']:.0f}% of the step); the one-step gate of two rings "
        f'(`backup="circles"`): {fmt(c["step_ms_one_step"])} ms, certificate '
        f"{fmt(c['certificate_ms_one_step'])} ms ({100 * c['share_one_step']:.0f}%); ratio "
        f"**{c['ratio']:.2f}x**.",
    ]
    pp = r["pipeline"]
    lines += [
        "",
        "## The paper's pipeline on the paper loop's states",
        "",
        f"Every row, the row-form QP rebuilt, ECOS via qpsolvers, no certificate: median "
        f"{fmt(pp['step_ms']['median'])} ms, **{r['pipeline_ratio']:.1f}x** the shield's step; "
        f"counting only the time inside `ecos.solve` {fmt(pp['ecos_only_step_ms']['median'])} "
        f"ms, {r['pipeline_ratio_ecos_only']:.1f}x.",
        "",
        "## Backends on identical QPs (reference: quadprog on the condensed form)",
        "",
    ]
    for name, table in r["solvers"].items():
        lines += [
            f"{name}: {table['qps']} QPs ({table['infeasible_qps']} infeasible by tight PIQP).",
            "",
            "| backend | median ms | p95 ms | infeasible QPs ms | max rel. objective diff | "
            "max abs v0 diff | solved | verdicts differing |",
            "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for cand, row in table.items():
            if not isinstance(row, dict):
                continue
            obj, v0 = row.get("max_rel_objective_diff"), row.get("max_v0_diff")
            lines.append(
                f"| {cand} | {fmt(row['median_ms'])} | {fmt(row['p95_ms'])} | "
                f"{fmt(row['median_ms_infeasible'])} | "
                f"{'n/a' if obj is None else f'{obj:.1e}'} | {'n/a' if v0 is None else f'{v0:.1e}'}"
                f" | {row.get('solved', '')} | {row.get('verdicts_differing', '')} |"
            )
        lines.append("")
    Ns = sorted({c["N"] for c in r["scaling"]})
    Bs = sorted({c["barriers"] for c in r["scaling"]})
    cell = {(c["N"], c["barriers"]): c for c in r["scaling"]}
    ex, ex_all = r["exponents"], r["exponents_all_N"]
    lines += [
        "## Scaling (median Shield.step ms, paper loop in scenes of random circles; QP rows)",
        "",
        "| N \\ circles | " + " | ".join(map(str, Bs)) + " |",
        "|---|" + "---:|" * len(Bs),
    ]
    for N in Ns:
        lines.append(
            f"| {N} | "
            + " | ".join(
                f"{cell[N, B]['step_ms']:.2f} ({cell[N, B]['qp_rows_median']:.0f})" for B in Bs
            )
            + " |"
        )
    env, ppo, jit = r["env_rate"], r["ppo"], r["jit"]
    lines += [
        "",
        f"Fitted exponents (step ~ N^a barriers^b), N <= 50: a = {ex['N']:.2f}, b = "
        f"{ex['barriers']:.2f}; with every N: a = {ex_all['N']:.2f}, b = {ex_all['barriers']:.2f}.",
        "",
        "## Throughput (one process, interleaved)",
        "",
        f"- env: bare {env['bare']:.0f} steps/s, shielded {env['shielded']:.0f} steps/s "
        f"(ratio {env['ratio']:.2f}); per second of the thread's CPU time: bare "
        f"{env['bare_cpu']:.0f}, shielded {env['shielded_cpu']:.0f} (ratio {env['ratio_cpu']:.2f})",
        f"- PPO (TrainConfig defaults, n_steps {ppo['n_steps']}, {ppo['rounds']} rollouts "
        f"each): unshielded {ppo['unshielded']:.0f}, shielded {ppo['shielded']:.0f} env steps/s "
        f"(ratio {ppo['ratio']:.2f})",
        "",
        "## Import and JIT (fresh interpreters, s)",
        "",
        f"- numba's import: {jit['numba_import']['import_s']:.2f}",
    ]
    for key, label in (("cold_cache", "empty cache (compile)"), ("warm_cache", "warm cache")):
        j = jit[key]
        if j is not None:
            lines.append(
                f"- {label}: import {j['import_s']:.2f}, first step {j['first_step_s']:.2f}, "
                f"second step {1e3 * j['second_step_s']:.2f} ms, process {j['process_s']:.2f}"
            )
    lines.append("")
    if ANALYSIS.exists():  # the hand-written reading of the targets (docs/bench/analysis.md)
        lines += [ANALYSIS.read_text()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=output_dir, default=Path("docs/bench"), help="output directory")
    p.add_argument("--quick", action="store_true", help="a few steps of everything (seconds)")
    p.add_argument("--no-jit", action="store_true", help="skip the empty-cache compile")
    p.add_argument(
        "--certificate-only",
        action="store_true",
        help="only the certificate's cost against the one-step gate (env scenes, 1500 steps, 5 "
        "interleaved replays each), into OUT/certificate.json",
    )
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.certificate_only:
        cost = {"machine": machine_info(), **certificate_cost(bench_steps.record_env(1500), 5)}
        cost["machine"]["load_average_end"] = list(os.getloadavg())
        (args.out / "certificate.json").write_text(json.dumps(cost, indent=2) + "\n")
        print(json.dumps(cost, indent=2))
        return cost
    report = run(args.quick, not args.no_jit)
    (args.out / "bench.json").write_text(json.dumps(report, indent=2) + "\n")
    text = markdown(report)
    (args.out / "bench.md").write_text(text)
    print(text)
    return report


if __name__ == "__main__":
    main()

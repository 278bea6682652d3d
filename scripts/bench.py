"""Benchmark the shield: stages, the floor, full steps, the paper's pipeline, backends, scaling,
throughput, cold and warm first steps.

Writes ``DIR/bench.json`` and ``DIR/bench.md`` (also printed), default ``docs/bench``::

    python scripts/bench.py [--out docs/bench] [--quick] [--no-jit] [--certificate-only]
                            [--processes 5 --pin-cpu 0]

In one run, on two workloads (``scripts/bench_steps.py``: the paper's closed loop with the
paper's weights; random env scenes under random actions with the minimal weights), and the
quadrotor's shield step in its random scenes under random actions:

* the per-stage breakdown and the full ``Shield.step`` (medians of replays), and the steps
  whose QP is infeasible;
* the floor: DAQP alone on the very QPs the steps handed it, captured from a replay and timed
  in passes interleaved with the steps', means and medians and their ratios; and the function
  calls a step makes (``scripts/bench_floor.py``);
* the certificate's cost: committed trajectories against the one-step gate (issue 22);
* polygons' cost: random car scenes with half their obstacles polygons and boxes against the
  same scenes with each polygon replaced by its bounding ellipse (``scripts/bench_polygons.py``);
* the paper's pipeline on the paper workload's states (every row, the QP rebuilt, ECOS via
  qpsolvers) and its ratio to the shield's step, with the ECOS-only ratio beside it;
* every backend on identical QPs against a tight reference (``scripts/compare_solvers.py``);
* scaling in ``N`` and the number of barriers, with fitted exponents;
* env steps/s shielded and bare, PPO training steps/s shielded and unshielded, each pair
  interleaved in one process (``scripts/bench_throughput.py``);
* the first-import / JIT times of fresh interpreters, with an empty cache and a warm one;

then ticks the targets of ``TARGETS``. ``bench.md`` holds only the figures of the run that wrote
it (``scripts/bench_report.py``); the docs' reading of a run names the run it read
(``docs/results/speed.md``). ``--quick`` gives the same keys from a few steps of each (seconds;
what the test suite runs; no empty-cache compile). ``--processes K`` runs the whole bench in
``K`` fresh processes one after another (``--pin-cpu C``: each pinned to CPU ``C`` with
``taskset``) and reports the median of each figure with the targets' spread
(``scripts/bench_protocol.py``). Timings on a shared machine are noisy: compare numbers from
the same run, and read the load averages it records.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

# One BLAS thread (before numpy loads): the bench measures one process, as one environment of
# a vectorised RL run.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_floor
import bench_polygons
import bench_protocol
import bench_report
import bench_steps
import bench_throughput
import compare_solvers
import numpy as np
from cli_checks import output_dir, positive_int

ROOT = Path(__file__).resolve().parents[1]
#: The targets (issues 13, 22, 23): name -> (description, how it is read off the report, bound,
#: sense). A figure the run did not measure (the empty-cache compile under ``--quick``) is
#: reported as not measured, its target neither met nor missed.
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
        0.3,
        "<=",
    ),
    "floor_env": (
        "Shield.step mean / DAQP-alone mean on the step's captured QPs, env scenes",
        ("floor", "env", "mean_ratio"),
        1.3,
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
    "env_ratio": ("shielded / bare env steps/s", ("env_rate", "ratio"), 0.35, ">="),
    "ppo_ratio": ("shielded / unshielded PPO env steps/s", ("ppo", "ratio"), 0.6, ">="),
    "certificate_ratio": (
        "Shield.step, committed trajectories / one-step gate, env scenes",
        ("certificate", "ratio"),
        1.5,
        "<=",
    ),
    "polygon_ratio": (
        "Shield.step, polygon scenes / the same with bounding ellipses",
        ("polygons", "ratio"),
        1.5,
        "<=",
    ),
    "exp_barriers": ("scaling exponent in the barriers", ("exponents", "barriers"), 1.0, "<="),
    "exp_horizon": ("scaling exponent in N (N <= 50)", ("exponents", "N"), 1.5, "<="),
    "cold_first_step": (
        "first shielded step of a fresh process, empty cache (s)",
        ("jit", "cold_cache", "first_step_s"),
        3.0,
        "<=",
    ),
    "cold_process": (
        "whole fresh process with an empty cache, start to exit (s)",
        ("jit", "cold_cache", "process_s"),
        5.0,
        "<=",
    ),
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


def run(quick: bool, jit: bool, argv: list[str] | None = None) -> dict[str, Any]:
    """Every section (module docstring) into one report."""
    report: dict[str, Any] = {
        "mode": "quick" if quick else "full",
        "run": run_info(sys.argv[1:] if argv is None else argv),
        "machine": machine_info(),
    }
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
    report["floor"] = {name: bench_floor.floor(work, passes) for name, work in works.items()}
    report["calls"] = {name: bench_floor.profile_calls(work) for name, work in works.items()}
    report["certificate"] = certificate_cost(works["env"], passes)
    report["polygons"] = bench_polygons.polygon_cost(60 if quick else 1000, passes)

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
    report["jit"] = bench_throughput.import_and_jit(cold=jit and not quick)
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
    """Each target of ``TARGETS`` read off ``report``: its value and whether it is met (None:
    not measured in this run)."""
    out = {}
    for key, (text, path, bound, sense) in TARGETS.items():
        value = bench_protocol.lookup(report, path)
        met = None if value is None else bool(value <= bound if sense == "<=" else value >= bound)
        out[key] = {"text": text, "value": value, "bound": bound, "sense": sense, "met": met}
    return out


def commit() -> str | None:
    """The checkout's commit, read from ``.git`` (no git process), or None."""
    git = ROOT / ".git"
    try:
        if git.is_file():  # a worktree: "gitdir: PATH"
            git = (ROOT / git.read_text().split(":", 1)[1].strip()).resolve()
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref:"):
            return head
        ref = head.split(":", 1)[1].strip()
        folders = [git]
        if (git / "commondir").is_file():  # a worktree's refs live in the common folder
            folders.append((git / (git / "commondir").read_text().strip()).resolve())
        for folder in folders:
            if (folder / ref).is_file():
                return (folder / ref).read_text().strip()
            packed = folder / "packed-refs"
            for line in packed.read_text().splitlines() if packed.is_file() else ():
                if line.endswith(" " + ref):
                    return line.split()[0]
    except (OSError, IndexError):
        pass
    return None


def run_info(argv: list[str]) -> dict[str, Any]:
    """Which run: when (UTC), on which commit, with which command."""
    return {
        "date_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "commit": commit(),
        "command": " ".join(["scripts/bench.py", *argv]),
    }


def protocol(args: argparse.Namespace, argv: list[str]) -> dict[str, Any]:
    """``--processes`` / ``--pin-cpu``: the whole bench in fresh processes, the median report
    (``scripts/bench_protocol.py``), its targets ticked on the medians."""
    child = [*(["--quick"] if args.quick else []), *(["--no-jit"] if args.no_jit else [])]
    t0, info = time.perf_counter(), run_info(argv)
    ran = bench_protocol.run_processes(child, args.processes, args.pin_cpu)
    reports = ran.pop("reports")
    report = bench_protocol.aggregate(reports)
    report["run"] = info
    report["machine"]["load_average_start"] = ran["load_average_start"]
    report["machine"]["load_average_end"] = ran["load_average_end"]
    report["wall_s"] = time.perf_counter() - t0
    report["targets"] = targets(report)
    paths = {**{k: path for k, (_, path, _, _) in TARGETS.items()}, **bench_protocol.SPREAD_PATHS}
    report["protocol"] = {**ran, "spread": bench_protocol.spread(reports, paths)}
    return report


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=output_dir, default=Path("docs/bench"), help="output directory")
    p.add_argument("--quick", action="store_true", help="a few steps of everything (seconds)")
    p.add_argument("--no-jit", action="store_true", help="skip the empty-cache compile")
    p.add_argument(
        "--processes",
        type=positive_int,
        default=1,
        help="run the whole bench in this many fresh processes, one after another, and report "
        "the median of each figure (default 1: this process)",
    )
    p.add_argument(
        "--pin-cpu",
        type=bench_protocol.cpu,
        default=None,
        help="pin each fresh process to this CPU with taskset -c (where taskset exists)",
    )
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
    if args.processes > 1 or args.pin_cpu is not None:
        report = protocol(args, argv)
    else:
        report = run(args.quick, not args.no_jit, argv)
    (args.out / "bench.json").write_text(json.dumps(report, indent=2) + "\n")
    text = bench_report.markdown(report)
    (args.out / "bench.md").write_text(text)
    print(text)
    return report


if __name__ == "__main__":
    main()

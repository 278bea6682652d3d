"""Run a seed / parameter sweep of PPO training runs (``fmpc_shield.agents.sweep``).

By default each run is a Ray task, which needs the ``cluster`` extra
(``pip install "fmpc-shield[cluster]"``); ``--executor local`` runs them on this machine
without Ray, one after another or in ``--jobs`` worker processes. Example, on this machine::

    .venv/bin/python scripts/sweep.py --spec configs/sweep_example.yaml --out runs/sweep_beta

and on an existing Ray cluster (its nodes with this package installed, or ``--ship-code``)::

    python scripts/sweep.py --spec configs/sweep_example.yaml --out /shared/sweep_beta \\
        --address auto

``--ship-code`` stages the installed package as ``fmpc_shield/`` (``envs/`` and ``agents/``
inside it, as they install) in a temporary directory and ships it as the Ray job's
``runtime_env["py_modules"]``; the nodes still need the package's dependencies.

Each finished run writes ``DIR/runs/<run-id>/summary.json`` (and
``fmpc_shield.agents.train``'s output beside it); a rerun skips those runs, so an interrupted
sweep resumes where it stopped. A failed run writes ``DIR/runs/<run-id>/error.json`` and is
tried again on the next invocation unless ``--skip-failed``. At the end ``DIR/sweep.json``,
``DIR/sweep.md`` and ``DIR/sweep.png`` aggregate every run of the spec over seeds; the table is
also printed.

``--dry-run`` prints the grid (run ids and what each run is) without running anything. Exit
status: 0 when every run has finished, 1 when some failed (their results are still
aggregated), 2 on a bad spec, bad options or a missing extra.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

from cli_checks import output_dir, positive_int, usage_error

from fmpc_shield.agents.cli import check_envs
from fmpc_shield.agents.runner import LocalExecutor, stage_package
from fmpc_shield.agents.store import SUMMARY_FILE
from fmpc_shield.agents.sweep import SweepSpec, expand_grid, run_sweep

EXECUTORS = ("ray", "local")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Expand a sweep spec's grid and run each training + evaluation (as Ray "
        "tasks, or locally); aggregate over seeds into DIR/sweep.json, sweep.md and sweep.png.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--spec", type=str, required=True, help="sweep spec (YAML)")
    p.add_argument("--out", type=output_dir, required=True, help="sweep directory DIR")
    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="ray",
        help="ray: one Ray task per run (the cluster extra); local: this machine, no Ray",
    )
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        help="with --executor local: runs in parallel processes",
    )
    p.add_argument(
        "--address",
        type=str,
        default=None,
        help="existing Ray cluster ('auto', 'head:6379', 'ray://head:10001'); default: a new local "
        "instance",
    )
    p.add_argument(
        "--num-cpus",
        type=positive_int,
        default=None,
        help="CPUs of the local Ray cluster (default: all of this machine's)",
    )
    p.add_argument(
        "--ship-code",
        action="store_true",
        help="ship the installed package to the Ray workers as py_modules (cluster nodes "
        "without it installed)",
    )
    p.add_argument("--skip-failed", action="store_true", help="do not retry failed runs")
    p.add_argument("--dry-run", action="store_true", help="print the grid and exit (no Ray)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def dry_run(spec: SweepSpec, out: Path) -> int:
    points = expand_grid(spec)
    print(f"{len(points)} runs, {spec.num_cpus:g} CPUs each, retries {spec.retries}")
    for point in points:
        done = (out / "runs" / point.run_id / SUMMARY_FILE).is_file()
        status = "finished" if done else "to run"
        print(f"{point.run_id}  [{status}]  {json.dumps(point.values)}")
    return 0


def _check_options(args: argparse.Namespace) -> str | None:
    """What is wrong with the executor options, or None."""
    if args.jobs < 1:
        return f"--jobs must be >= 1, got {args.jobs}"
    ray_only = (
        ("--address", args.address is not None),
        ("--num-cpus", args.num_cpus is not None),
        ("--ship-code", args.ship_code),
    )
    given = [flag for flag, set_ in ray_only if set_]
    if args.executor == "local" and given:
        return f"{', '.join(given)} configure Ray; they do not go with --executor local"
    if args.executor == "ray" and args.jobs != 1:
        return "--jobs sizes the local executor; with Ray, resources come from the spec"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    problem = _check_options(args)
    if problem is not None:
        return usage_error(parser, problem)
    try:  # the spec, its configs and the environments they make, before any run starts
        spec = SweepSpec.from_yaml(args.spec)
        check_envs(point.config for point in expand_grid(spec))
    except (TypeError, ValueError, FileNotFoundError) as exc:
        return usage_error(parser, f"bad spec {args.spec}: {exc}")
    out = Path(args.out)
    if args.dry_run:
        return dry_run(spec, out)
    with tempfile.TemporaryDirectory(prefix="fmpc_shield_ship_") as staging:
        if args.executor == "local":
            options = {"executor": LocalExecutor(jobs=args.jobs)}
        else:
            shipped = {"py_modules": [str(stage_package(staging))]} if args.ship_code else None
            options = {"address": args.address, "num_cpus": args.num_cpus, "runtime_env": shipped}
        try:
            outcome = run_sweep(
                spec,
                out,
                rerun_failed=not args.skip_failed,
                progress=not args.no_progress,
                **options,
            )
        except ImportError as exc:  # the Ray executor without the cluster extra
            if exc.name != "ray":
                raise
            print(f"error: {exc}", file=sys.stderr)
            return 2
    print((outcome.out / "sweep.md").read_text(), end="")
    print(
        f"\n{len(outcome.launched)} runs launched, {len(outcome.skipped)} skipped; "
        f"{len(outcome.finished)}/{len(outcome.points)} finished, {len(outcome.failed)} failed; "
        f"{outcome.wall_s:.1f} s. Wrote {outcome.out / 'sweep.json'}, sweep.md, sweep.png."
    )
    return 1 if outcome.failed else 0


if __name__ == "__main__":
    sys.exit(main())

"""Seed and parameter sweeps of PPO training runs: a spec, its grid, a runner, a report.

The parts, each in its own module (their names are re-exported here):

| module | what |
|---|---|
| ``sweep_spec`` | ``SweepSpec`` / ``EvalSpec``: the YAML spec, validated (errors name the key) |
| ``grid`` | ``expand_grid`` -> ``GridPoint``: resolved configs, run ids, ``config_hash`` |
| ``store`` | ``DIR/runs/<id>/summary.json`` / ``error.json``, atomic JSON, ``load_records`` |
| ``runner`` | ``run_tasks`` on a ``LocalExecutor`` (processes) or a ``RayExecutor`` |
| ``report`` | ``aggregate`` over seeds, ``write_markdown``, ``plot_sweep`` |

``run_sweep`` runs every point whose ``DIR/runs/<id>/summary.json`` does not exist yet, each as
one task of ``run_point`` (train with ``fmpc_shield.agents.train.train``, its output in
``DIR/runs/<id>/``, then evaluate), on Ray by default (``ray.init()`` on this machine unless Ray
is already initialised or an address is given) or on any ``Executor``. A task writes
``summary.json`` last and atomically, so an interrupted sweep keeps every finished run and a
rerun skips them. A task that raises, or whose worker dies more than ``retries`` times, gets
``error.json`` and the sweep goes on; a later run retries failed points unless
``rerun_failed=False``. Then ``sweep.json``, ``sweep.md`` and ``sweep.png`` aggregate every run.

Only ``RayExecutor`` imports Ray, so spec, grid, resume bookkeeping, aggregation and local
sweeps work without the ``cluster`` extra.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from time import perf_counter
from typing import Any

from fmpc_shield.agents.grid import GridPoint, config_hash, expand_grid, run_id_for
from fmpc_shield.agents.report import HEADLINE_METRICS, aggregate, plot_sweep, write_markdown
from fmpc_shield.agents.runner import (
    Executor,
    LocalExecutor,
    RayExecutor,
    RunTask,
    TaskBody,
    execute_task,
    run_tasks,
)
from fmpc_shield.agents.store import (
    ERROR_FILE,
    SUMMARY_FILE,
    RunRecord,
    load_records,
    to_run,
    write_json_atomic,
)
from fmpc_shield.agents.sweep_spec import SEED_KEY, EvalSpec, SweepSpec
from fmpc_shield.agents.train import evaluate_variant, load, train
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = [
    "ERROR_FILE",
    "HEADLINE_METRICS",
    "SEED_KEY",
    "SUMMARY_FILE",
    "EvalSpec",
    "Executor",
    "GridPoint",
    "LocalExecutor",
    "RayExecutor",
    "RunRecord",
    "RunTask",
    "SweepOutcome",
    "SweepSpec",
    "aggregate",
    "config_hash",
    "execute_task",
    "expand_grid",
    "load_records",
    "plot_sweep",
    "run_id_for",
    "run_point",
    "run_sweep",
    "write_json_atomic",
    "write_markdown",
]


def run_point(task: RunTask) -> dict[str, Any]:
    """Train and evaluate one run; return ``{"metrics": ..., "eval": ..., "train": ...}``.

    ``metrics`` holds ``HEADLINE_METRICS`` except ``wall_s`` (``execute_task`` times the whole
    task). The final evaluation is ``train``'s own unless ``task.evaluation`` asks for a
    separate one (same environment variant, correction penalty left out). The leftovers of an
    earlier attempt in the run's directory are replaced (``train(..., overwrite=True)``): the
    callers run only what has not finished.
    """
    result = train(task.config, overwrite=True)  # the runner decided this run is (re)run
    final = result.final_eval
    if task.evaluation is not None:
        seed = task.config.eval_seed if task.evaluation.seed is None else task.evaluation.seed
        final = evaluate_variant(
            load(task.run_dir),
            task.config,
            task.evaluation.episodes,
            seed,
            deterministic=task.evaluation.deterministic,
        )
    train_data = result.to_dict()
    for key in ("config", "final_eval", "curves"):
        train_data.pop(key)
    evaluation = final.summary()
    measured = {**evaluation, **train_data}
    return {
        "metrics": {name: measured[name] for name in HEADLINE_METRICS if name != "wall_s"},
        "eval": evaluation,
        "train": train_data,
    }


@dataclass(frozen=True)
class SweepOutcome:
    """What ``run_sweep`` did.

    Attributes:
        out: the sweep directory.
        points: every grid point.
        launched: ids run in this invocation.
        skipped: ids not run (finished before, or failed before with ``rerun_failed=False``).
        finished: ids finished after this invocation (now or before).
        failed: ids failed after this invocation.
        report: the content of ``sweep.json``.
        wall_s: wall time of the invocation.
    """

    out: Path
    points: tuple[GridPoint, ...]
    launched: tuple[str, ...]
    skipped: tuple[str, ...]
    finished: tuple[str, ...]
    failed: tuple[str, ...]
    report: Mapping[str, Any]
    wall_s: float


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    *,
    executor: Executor | None = None,
    address: str | None = None,
    num_cpus: int | None = None,
    runtime_env: Mapping[str, Any] | None = None,
    rerun_failed: bool = True,
    progress: bool = True,
    runner: TaskBody = run_point,
) -> SweepOutcome:
    """Run the sweep's unfinished points; write ``sweep.json``, ``sweep.md``, ``sweep.png``.

    Args:
        spec: the sweep.
        out: the sweep directory; run ``<id>`` lives in ``out/runs/<id>/``.
        executor: where the tasks run; None: a ``RayExecutor`` with the spec's resources and
            retries and ``address``, ``num_cpus``, ``runtime_env`` (see there; they must be
            None with an executor).
        rerun_failed: run points that have an ``error.json`` again (default); False skips
            them.
        progress: a tqdm bar over finished runs on stderr.
        runner: the task body (default ``run_point``; another callable must be picklable:
            by reference for worker processes, by Ray's cloudpickle for Ray).

    Ray is imported only when a ``RayExecutor`` has something to run: an invocation with
    nothing left to do only re-aggregates.
    """
    start = perf_counter()
    if not isinstance(spec, SweepSpec):
        raise ArgumentTypeError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    if not isinstance(out, (str, Path)) or not str(out):
        raise ArgumentTypeError(f"out must be a non-empty path, got {out!r}")
    if not isinstance(rerun_failed, bool):
        raise ArgumentTypeError(f"rerun_failed must be a bool, got {rerun_failed!r}")
    if not callable(runner):
        raise ArgumentTypeError(f"runner must be callable, got {runner!r}")
    if executor is None:
        executor = RayExecutor(
            num_cpus_per_task=spec.num_cpus,
            memory=spec.memory,
            retries=spec.retries,
            address=address,
            num_cpus=num_cpus,
            runtime_env=runtime_env,
        )
    elif (address, num_cpus, runtime_env) != (None, None, None):
        raise InvalidArgumentError(
            "address, num_cpus and runtime_env configure Ray; pass an executor or them"
        )

    out = Path(out).resolve()
    (out / "runs").mkdir(parents=True, exist_ok=True)
    points = expand_grid(spec)
    write_json_atomic(out / "spec.json", spec.to_dict())
    todo, skipped = to_run(points, out, rerun_failed=rerun_failed)
    tasks = [
        RunTask(
            run_id=point.run_id,
            digest=point.digest,
            params=point.params,
            config=point.config.replace(out=str(out / "runs" / point.run_id)),
            evaluation=spec.evaluation,
        )
        for point in todo
    ]
    if tasks:
        run_tasks(tasks, runner, executor, progress=progress, description=f"sweep {spec.name}")

    records = load_records(points, out)
    wall_s = perf_counter() - start
    report = {
        "name": spec.name,
        **aggregate(records),
        "invocation": {
            "launched": [t.run_id for t in tasks],
            "skipped": skipped,
            "wall_s": wall_s,
            "address": address,
            "executor": type(executor).__name__,
            "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        },
        "runs": [
            {
                "run_id": r.run_id,
                "params": dict(r.params),
                "seed": r.seed,
                "status": r.status,
                "metrics": None if r.metrics is None else dict(r.metrics),
                "error_type": None if r.error is None else r.error.get("error_type"),
            }
            for r in records
        ],
        "spec": spec.to_dict(),
    }
    write_json_atomic(out / "sweep.json", report)
    write_markdown(report, out / "sweep.md", title=spec.name)
    plot_sweep(report, out / "sweep.png", title=spec.name)
    return SweepOutcome(
        out=out,
        points=tuple(points),
        launched=tuple(t.run_id for t in tasks),
        skipped=tuple(skipped),
        finished=tuple(r.run_id for r in records if r.status == "finished"),
        failed=tuple(r.run_id for r in records if r.status == "failed"),
        report=report,
        wall_s=wall_s,
    )

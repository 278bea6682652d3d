"""Run training tasks on an executor and keep each one's outcome on disk.

A ``RunTask`` is one training run: its id, config (whose ``out`` is the run's directory) and
optional separate evaluation. Its body (``TaskBody``, e.g.
``fmpc_shield.agents.sweep.run_point``) runs inside ``execute_task``, which times it and then
writes ``summary.json`` atomically in the run's directory. ``run_tasks`` hands the tasks to an
``Executor`` and, as each one completes, keeps its outcome: the summary (written again here
when the worker's filesystem is not this one), or ``error.json`` (type, message, traceback)
for a task that raised, while the others go on.

Two executors, one interface (``Executor.run(tasks, body)`` yields ``(task, summary or
exception)`` as tasks complete):

* ``LocalExecutor(jobs)``: in this process one after another (``jobs=1``), or in ``jobs``
  forkserver worker processes. Needs nothing beyond the ``rl`` extra.
* ``RayExecutor(...)``: one Ray task each, on this machine or a cluster; the only code that
  imports Ray (the ``cluster`` extra). ``stage_package`` lays out the installed package for
  Ray's ``runtime_env["py_modules"]``, for cluster nodes that do not have it installed.
"""

from __future__ import annotations

import multiprocessing
import os
import re
import shutil
import socket
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from time import perf_counter
from typing import Any, Protocol

from tqdm.auto import tqdm

from fmpc_shield._validate import positive_float, positive_int
from fmpc_shield.agents.config import TrainConfig
from fmpc_shield.agents.extras import import_extra
from fmpc_shield.agents.store import ERROR_FILE, SUMMARY_FILE, read_summary, write_json_atomic
from fmpc_shield.agents.sweep_spec import EvalSpec
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = [
    "Executor",
    "LocalExecutor",
    "RayExecutor",
    "RunTask",
    "TaskBody",
    "error_record",
    "execute_task",
    "run_tasks",
    "stage_package",
]

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_STAGE_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc")


@dataclass(frozen=True)
class RunTask:
    """One training run: its identity, its config (``out`` is the run's directory, absolute)
    and an optional separate final evaluation."""

    run_id: str
    digest: str
    params: tuple[tuple[str, Any], ...]
    config: TrainConfig
    evaluation: EvalSpec | None = None

    @property
    def run_dir(self) -> Path:
        return Path(self.config.out)


#: A task's body: ``RunTask -> {"metrics": {...}, ...}`` (picklable, for worker processes).
TaskBody = Callable[[RunTask], Mapping[str, Any]]


def execute_task(body: TaskBody, task: RunTask) -> dict[str, Any]:
    """Run ``body(task)``, then write ``summary.json`` atomically and return it.

    The summary holds the body's result, with ``wall_s`` (the whole task) added to its
    ``metrics``, and the run's identity, config and where and when it ran.
    """
    start = perf_counter()
    result = body(task)
    if not isinstance(result, Mapping) or not isinstance(result.get("metrics"), Mapping):
        raise ArgumentTypeError(
            f"a task body must return a mapping with a 'metrics' mapping, got {result!r}"
        )
    wall_s = perf_counter() - start
    summary = {
        **{k: v for k, v in result.items() if k != "metrics"},
        "run_id": task.run_id,
        "digest": task.digest,
        "params": dict(task.params),
        "status": "finished",
        "metrics": {**dict(result["metrics"]), "wall_s": wall_s},
        "config": task.config.to_dict(),
        "evaluation": None if task.evaluation is None else task.evaluation.to_dict(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    write_json_atomic(task.run_dir / SUMMARY_FILE, summary)
    return summary


def error_record(task: RunTask, exc: BaseException, retries: int) -> dict[str, Any]:
    """The content of ``error.json`` for a task that raised ``exc`` (Ray's wrapper unwrapped:
    ``error_type`` and ``message`` are the original exception's)."""
    cause = getattr(exc, "cause", None)  # a RayTaskError carries the task's own exception
    original = cause if isinstance(cause, BaseException) else exc
    return {
        "run_id": task.run_id,
        "digest": task.digest,
        "params": dict(task.params),
        "status": "failed",
        "error_type": type(original).__name__,
        "message": str(original),
        "raised_as": type(exc).__name__,
        "traceback": _ANSI.sub("", str(exc))  # Ray's remote traceback, colour codes removed
        if original is not exc
        else "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)),
        "retries": retries,
        "failed_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


class Executor(Protocol):
    """Runs tasks; ``retries`` is how often it re-runs a task whose worker died."""

    retries: int

    def run(
        self, tasks: Sequence[RunTask], body: TaskBody
    ) -> Iterator[tuple[RunTask, Mapping[str, Any] | Exception]]:
        """``execute_task(body, task)`` for every task; yield ``(task, its summary or the
        exception it raised)`` as each completes."""
        ...


@dataclass(frozen=True)
class LocalExecutor:
    """Tasks on this machine: one after another in this process (``jobs=1``), or in ``jobs``
    forkserver worker processes (a task's own threads: ``TrainConfig.torch_threads``)."""

    jobs: int = 1
    retries: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "jobs", positive_int(self.jobs, "jobs"))

    def run(
        self, tasks: Sequence[RunTask], body: TaskBody
    ) -> Iterator[tuple[RunTask, Mapping[str, Any] | Exception]]:
        if self.jobs == 1 or len(tasks) <= 1:
            for task in tasks:
                try:
                    yield task, execute_task(body, task)
                except Exception as exc:  # a run's failure must not stop the others
                    yield task, exc
            return
        context = multiprocessing.get_context("forkserver")  # no fork of torch's threads
        with ProcessPoolExecutor(max_workers=self.jobs, mp_context=context) as pool:
            futures = {pool.submit(execute_task, body, task): task for task in tasks}
            for future in as_completed(futures):
                try:
                    yield futures[future], future.result()
                except Exception as exc:
                    yield futures[future], exc


@dataclass(frozen=True)
class RayExecutor:
    """One Ray task per run.

    Attributes:
        num_cpus_per_task: Ray CPUs of each task, ``> 0``.
        memory: Ray memory (bytes) of each task, or None.
        retries: how often Ray re-runs a task whose worker process died, ``>= 0`` (an
            exception raised by the run is not retried: it would raise again).
        address: an existing Ray cluster (``"auto"``: the one ``ray start`` runs here;
            ``"host:6379"``, ``"ray://host:10001"``, ...); None starts a new local instance
            (``ray.init(address="local")``). Ignored when Ray is already initialised.
        num_cpus: CPUs of the local instance (None: all of this machine's); only without
            ``address``.
        runtime_env: the Ray job's runtime environment (e.g. ``{"py_modules":
            [stage_package(tmp)]}`` for nodes without this package).
    """

    num_cpus_per_task: float = 1.0
    memory: int | None = None
    retries: int = 2
    address: str | None = None
    num_cpus: int | None = None
    runtime_env: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "num_cpus_per_task", positive_float(self.num_cpus_per_task, "num_cpus_per_task"))
        if self.memory is not None:
            put(self, "memory", positive_int(self.memory, "memory"))
        if isinstance(self.retries, bool) or not isinstance(self.retries, int):
            raise ArgumentTypeError(f"retries must be an integer, got {self.retries!r}")
        if self.retries < 0:
            raise InvalidArgumentError(f"retries must be >= 0, got {self.retries}")
        if self.address is not None and (not isinstance(self.address, str) or not self.address):
            raise ArgumentTypeError(
                f"address must be a non-empty string or None, got {self.address!r}"
            )
        if self.num_cpus is not None:
            put(self, "num_cpus", positive_int(self.num_cpus, "num_cpus"))
            if self.address is not None:
                raise InvalidArgumentError(
                    "num_cpus sizes a local cluster; it must be None with an address"
                )
        if self.runtime_env is not None and not isinstance(self.runtime_env, Mapping):
            raise ArgumentTypeError(
                f"runtime_env must be a mapping or None, got {self.runtime_env!r}"
            )

    def run(
        self, tasks: Sequence[RunTask], body: TaskBody
    ) -> Iterator[tuple[RunTask, Mapping[str, Any] | Exception]]:
        ray = import_extra("ray", "cluster", "the Ray executor")
        owned = not ray.is_initialized()
        if owned:
            kwargs: dict[str, Any] = {"include_dashboard": False}
            if self.address is not None:
                kwargs["address"] = self.address
            else:  # a fresh local instance, even when `ray start` left one running here
                kwargs["address"] = "local"
                if self.num_cpus is not None:
                    kwargs["num_cpus"] = self.num_cpus
            if self.runtime_env is not None:
                kwargs["runtime_env"] = dict(self.runtime_env)
            ray.init(**kwargs)
        try:
            options: dict[str, Any] = {
                "num_cpus": self.num_cpus_per_task,
                "max_retries": self.retries,
                "retry_exceptions": False,
            }
            if self.memory is not None:
                options["memory"] = self.memory
            remote = ray.remote(**options)(execute_task)
            refs = {
                remote.options(name=f"run:{task.run_id}").remote(body, task): task for task in tasks
            }
            remaining = list(refs)
            while remaining:
                done, remaining = ray.wait(remaining, num_returns=1)
                for ref in done:
                    try:
                        yield refs[ref], ray.get(ref)
                    except Exception as exc:  # a run's failure must not stop the others
                        yield refs[ref], exc
        finally:
            if owned:
                ray.shutdown()


def run_tasks(
    tasks: Sequence[RunTask],
    body: TaskBody,
    executor: Executor,
    *,
    progress: bool = True,
    description: str = "runs",
) -> list[str]:
    """Run ``tasks`` on ``executor`` and keep each outcome in its run directory (see module
    doc); a tqdm bar over finished runs on stderr with ``progress``. Returns the failed ids."""
    failed: list[str] = []
    with tqdm(total=len(tasks), desc=description, unit="run", disable=not progress) as bar:
        for task, outcome in executor.run(tasks, body):
            error_path = task.run_dir / ERROR_FILE
            if isinstance(outcome, BaseException):
                write_json_atomic(error_path, error_record(task, outcome, executor.retries))
                failed.append(task.run_id)
                bar.set_postfix_str(f"failed {task.run_id}", refresh=False)
            else:
                if read_summary(task.run_dir, task.run_id) is None:  # ran on another filesystem
                    write_json_atomic(task.run_dir / SUMMARY_FILE, outcome)
                error_path.unlink(missing_ok=True)
            bar.update(1)
    return failed


def stage_package(dest: str | Path) -> Path:
    """Copy the installed ``fmpc_shield`` into ``dest/fmpc_shield`` in its installed layout.

    The repository's ``envs/`` and ``agents/`` folders install as ``fmpc_shield.envs`` and
    ``fmpc_shield.agents``, so they are copied in as ``fmpc_shield/envs`` and
    ``fmpc_shield/agents`` (from wherever the import system finds them: an editable install's
    repository, or site-packages); nothing else lands in ``dest``. The returned directory is
    what Ray's ``runtime_env={"py_modules": [...]}`` takes: workers then import
    ``fmpc_shield`` from it, whether or not their node has the package installed.
    """
    import fmpc_shield
    import fmpc_shield.agents
    import fmpc_shield.envs

    root = Path(dest) / "fmpc_shield"
    shutil.copytree(Path(fmpc_shield.__file__).parent, root, ignore=_STAGE_IGNORE)
    for package in (fmpc_shield.envs, fmpc_shield.agents):
        target = root / package.__name__.rsplit(".", 1)[1]
        if not target.exists():  # an editable install keeps them beside fmpc_shield/
            shutil.copytree(Path(package.__file__).parent, target, ignore=_STAGE_IGNORE)
    return root

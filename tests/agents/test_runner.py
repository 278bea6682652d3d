"""Tests of ``fmpc_shield.agents.runner`` (executors, outcomes on disk, the shipped package) and
of the errors that name a missing extra.

Task bodies here train nothing: their results are functions of the task, so what lands on
disk can be checked against the task itself. The process-pool and subprocess checks look at
process ids and at what a fresh interpreter can import, not at the code's own bookkeeping.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from fmpc_shield.agents.config import TrainConfig
from fmpc_shield.agents.runner import (
    LocalExecutor,
    RayExecutor,
    RunTask,
    error_record,
    run_tasks,
    stage_package,
)
from fmpc_shield.agents.store import ERROR_FILE, SUMMARY_FILE
from fmpc_shield.agents.sweep import SweepSpec, run_sweep

ROOT = Path(__file__).resolve().parents[2]


def echo_body(task: RunTask) -> dict[str, Any]:
    """Metrics from the config; seed 2 raises."""
    if task.config.seed == 2:
        raise ValueError(f"seed {task.config.seed} is cursed")
    return {"metrics": {"return_mean": 10.0 * task.config.seed}, "pid": os.getpid()}


def make_tasks(out: Path, seeds: range) -> list[RunTask]:
    return [
        RunTask(f"seed={s}", f"d{s}", (("seed", s),), TrainConfig(seed=s, out=str(out / f"s{s}")))
        for s in seeds
    ]


@pytest.mark.parametrize("jobs", [1, 2])
def test_local_executor_keeps_every_outcome(tmp_path: Path, jobs: int) -> None:
    tasks = make_tasks(tmp_path, range(4))
    failed = run_tasks(tasks, echo_body, LocalExecutor(jobs=jobs), progress=False)
    assert failed == ["seed=2"]
    pids = set()
    for task in tasks:
        if task.config.seed == 2:
            error = json.loads((task.run_dir / ERROR_FILE).read_text())
            assert (error["error_type"], error["message"]) == ("ValueError", "seed 2 is cursed")
            assert "echo_body" in error["traceback"] and error["run_id"] == "seed=2"
            assert not (task.run_dir / SUMMARY_FILE).exists()
            continue
        summary = json.loads((task.run_dir / SUMMARY_FILE).read_text())
        assert summary["run_id"] == task.run_id and summary["status"] == "finished"
        assert summary["metrics"]["return_mean"] == 10.0 * task.config.seed
        assert summary["metrics"]["wall_s"] >= 0.0
        assert TrainConfig.from_dict(summary["config"]) == task.config
        pids.add(summary["pid"])
    # One process: this one; a pool: its workers.
    assert (pids == {os.getpid()}) if jobs == 1 else (os.getpid() not in pids)


def test_a_success_clears_an_earlier_error(tmp_path: Path) -> None:
    (task,) = make_tasks(tmp_path, range(1))
    (task.run_dir).mkdir(parents=True)
    (task.run_dir / ERROR_FILE).write_text("{}")
    assert run_tasks([task], echo_body, LocalExecutor(), progress=False) == []
    assert not (task.run_dir / ERROR_FILE).exists()


def test_error_record_unwraps_an_executor_wrapper() -> None:
    class TaskError(Exception):  # what Ray raises: the task's exception as ``cause``
        def __init__(self) -> None:
            super().__init__("\x1b[31mTraceback: in the worker\x1b[0m")
            self.cause = KeyError("inner")

    (task,) = make_tasks(Path("/nonexistent"), range(1))
    record = error_record(task, TaskError(), retries=3)
    assert (record["error_type"], record["raised_as"]) == ("KeyError", "TaskError")
    assert record["traceback"] == "Traceback: in the worker" and record["retries"] == 3


def fake_point(task: RunTask) -> dict[str, Any]:
    beta = task.config.shield_options.get("filter_options", {}).get("beta", 0.0)
    return {"metrics": {"return_mean": beta + task.config.seed}, "pid": os.getpid()}


def test_run_sweep_on_the_local_executor_resumes(tmp_path: Path) -> None:
    spec = SweepSpec.from_dict(
        {"base": {"shield": "fmpc_cbf"}, "grid": {"seed": [0, 1], "env_config.n_rays": [4, 8]}}
    )
    first = run_sweep(spec, tmp_path, executor=LocalExecutor(), runner=fake_point, progress=False)
    assert len(first.launched) == 4 and len(first.finished) == 4 and first.failed == ()
    report = json.loads((tmp_path / "sweep.json").read_text())
    assert report["invocation"]["executor"] == "LocalExecutor"
    assert sorted(g["metrics"]["return_mean"]["mean"] for g in report["groups"]) == [0.5, 0.5]
    again = run_sweep(spec, tmp_path, executor=LocalExecutor(), runner=fake_point, progress=False)
    assert again.launched == () and set(again.skipped) == set(first.launched)
    (tmp_path / "runs" / first.launched[0] / SUMMARY_FILE).unlink()
    third = run_sweep(spec, tmp_path, executor=LocalExecutor(), runner=fake_point, progress=False)
    assert third.launched == (first.launched[0],)
    with pytest.raises(ValueError, match="configure Ray"):
        run_sweep(spec, tmp_path, executor=LocalExecutor(), address="auto")


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"address": "auto", "num_cpus": 2}, ValueError, "num_cpus sizes a local cluster"),
        ({"num_cpus_per_task": 0}, ValueError, "num_cpus_per_task must be > 0"),
        ({"retries": -1}, ValueError, "retries must be >= 0"),
        ({"retries": 1.5}, TypeError, "retries must be an integer"),
        ({"address": ""}, TypeError, "address"),
        ({"runtime_env": [1]}, TypeError, "runtime_env"),
    ],
)
def test_ray_executor_validates_its_options(kwargs: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        RayExecutor(**kwargs)
    with pytest.raises(ValueError, match="jobs must be >= 1"):
        LocalExecutor(jobs=0)


def _fresh_python(code: str, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code, *args], cwd=cwd, capture_output=True, text=True
    )


def test_stage_package_ships_the_installed_layout(tmp_path: Path) -> None:
    payload = tmp_path / "payload"
    root = stage_package(payload)
    assert root == payload / "fmpc_shield"
    assert [p.name for p in payload.iterdir()] == ["fmpc_shield"]  # no top-level envs/agents
    assert (root / "envs" / "__init__.py").is_file() and (root / "agents" / "runner.py").is_file()
    assert not list(root.rglob("__pycache__"))
    code = (
        "import importlib.util, json, sys\n"
        "payload, repo = sys.argv[1:]\n"
        "# The payload and the interpreter's libraries: no repository, no editable install.\n"
        "outside = [p for p in sys.path if p.startswith(sys.prefix) or not p.startswith(repo)]\n"
        "sys.path = [payload] + [p for p in outside if p]\n"
        "sys.meta_path = [f for f in sys.meta_path\n"
        "                 if '__editable__' not in getattr(f, '__module__', '')]\n"
        "import fmpc_shield.envs, fmpc_shield.agents, fmpc_shield.agents.sweep\n"
        "print(json.dumps({'files': [m.__file__ for m in (fmpc_shield, fmpc_shield.envs,\n"
        "                            fmpc_shield.agents)],\n"
        "                  'bare': [importlib.util.find_spec(n) is not None\n"
        "                           for n in ('envs', 'agents')]}))\n"
    )
    run = _fresh_python(code, str(payload), str(ROOT), cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    found = json.loads(run.stdout)
    assert all(Path(f).is_relative_to(root) for f in found["files"]), found
    assert found["bare"] == [False, False]


@pytest.mark.parametrize(
    ("blocked", "code", "extra"),
    [
        ("torch", "import fmpc_shield.agents", "rl"),
        ("stable_baselines3", "import fmpc_shield.agents.sweep", "rl"),
        (
            "ray",
            "from fmpc_shield.agents.runner import RayExecutor\nlist(RayExecutor().run([], None))",
            "cluster",
        ),
    ],
)
def test_a_missing_extra_is_named(tmp_path: Path, blocked: str, code: str, extra: str) -> None:
    run = _fresh_python(f"import sys\nsys.modules[{blocked!r}] = None\n{code}", cwd=tmp_path)
    assert run.returncode != 0
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("ImportError:") and blocked in last
    assert f'pip install "fmpc-shield[{extra}]"' in last


def test_sweep_script_runs_locally_and_checks_its_options(tmp_path: Path) -> None:
    spec = tmp_path / "tiny.yaml"
    spec.write_text(
        "base: {shield: 'off', total_timesteps: 128, n_steps: 128, n_epochs: 1, eval_freq: 0,\n"
        "       n_eval_episodes: 1}\n"
        "grid: {seed: [0, 1]}\n"
    )
    script = str(ROOT / "scripts" / "sweep.py")
    argv = [sys.executable, script, "--spec", str(spec), "--out", str(tmp_path / "out")]
    run = subprocess.run(
        [*argv, "--executor", "local", "--no-progress"], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr
    assert "2 runs launched, 0 skipped; 2/2 finished, 0 failed" in run.stdout
    assert len(list((tmp_path / "out" / "runs").glob(f"*/{SUMMARY_FILE}"))) == 2
    bad = subprocess.run(
        [*argv, "--executor", "local", "--ship-code"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "--ship-code configure Ray" in bad.stderr
    bad = subprocess.run([*argv, "--jobs", "2"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--jobs sizes the local executor" in bad.stderr


def test_sweep_script_names_the_cluster_extra_when_ray_is_missing(tmp_path: Path) -> None:
    spec = tmp_path / "one.yaml"
    spec.write_text("base: {shield: 'off'}\n")
    script = ROOT / "scripts" / "sweep.py"
    code = (
        "import runpy, sys\n"
        "sys.modules['ray'] = None\n"
        f"sys.argv = ['sweep.py', '--spec', {str(spec)!r}, '--out', {str(tmp_path / 'out')!r}]\n"
        f"runpy.run_path({str(script)!r}, run_name='__main__')\n"
    )
    run = _fresh_python(code, cwd=tmp_path)
    assert run.returncode == 2
    assert 'pip install "fmpc-shield[cluster]"' in run.stderr

"""Tests of a sweep's runs, store and report (``fmpc_shield.agents.sweep``, ``store``,
``report``): resume, aggregation, the task body, the command line, and the sweep on Ray.

Aggregates are checked against the standard library's ``statistics`` on hand-made runs;
resuming against the files on disk. The Ray tests (``@pytest.mark.ray``, skipped without Ray)
start a 2-CPU local cluster, run a tiny sweep with one point that fails inside its task, and
check what is on disk after each of three invocations; a second pair of sweeps kills the
worker process once to check Ray's retries.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sweep_bases import small_base

from fmpc_shield.agents.config import TrainConfig
from fmpc_shield.agents.sweep import (
    ERROR_FILE,
    HEADLINE_METRICS,
    SUMMARY_FILE,
    RunRecord,
    RunTask,
    SweepSpec,
    aggregate,
    config_hash,
    execute_task,
    expand_grid,
    load_records,
    plot_sweep,
    run_point,
    run_sweep,
    write_json_atomic,
    write_markdown,
)

ROOT = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------------------------
# Aggregation on hand-made runs
# ----------------------------------------------------------------------------------------------
metric_value = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@settings(max_examples=30, deadline=None)
@given(
    values=st.lists(
        st.lists(st.tuples(*(metric_value for _ in HEADLINE_METRICS)), min_size=1, max_size=4),
        min_size=1,
        max_size=3,
    ),
    failed=st.lists(st.booleans(), min_size=3, max_size=3),
)
def test_aggregate_matches_statistics(values: list[list[tuple[float, ...]]], failed: list[bool]):
    records = []
    for g, seeds in enumerate(values):
        for s, row in enumerate(seeds):
            records.append(
                RunRecord(
                    run_id=f"g{g}s{s}",
                    params={"beta": float(g), "seed": s},
                    seed=s,
                    status="finished",
                    metrics=dict(zip(HEADLINE_METRICS, row, strict=True)),
                )
            )
        if failed[g]:
            records.append(
                RunRecord(
                    run_id=f"g{g}fail",
                    params={"beta": float(g), "seed": 99},
                    seed=99,
                    status="failed",
                    error={"error_type": "ValueError", "message": "boom"},
                )
            )
    report = aggregate(records)
    assert report["swept"] == ["beta"]
    assert [grp["point"] for grp in report["groups"]] == [
        {"beta": float(g)} for g in range(len(values))
    ]
    assert report["counts"]["failed"] == sum(failed[: len(values)])
    assert report["counts"]["finished"] == sum(len(v) for v in values)
    for g, group in enumerate(report["groups"]):
        seeds = values[g]
        assert group["seeds"] == list(range(len(seeds)))
        assert group["failed_seeds"] == ([99] if failed[g] else [])
        for m, name in enumerate(HEADLINE_METRICS):
            column = [row[m] for row in seeds]
            stats = group["metrics"][name]
            assert stats["n"] == len(column)
            assert stats["mean"] == pytest.approx(statistics.fmean(column), rel=1e-9, abs=1e-9)
            if len(column) > 1:
                assert stats["std"] == pytest.approx(statistics.stdev(column), rel=1e-7, abs=1e-7)
            else:
                assert stats["std"] is None
            assert stats["min"] == min(column) and stats["max"] == max(column)
            assert stats["values"] == column
    json.dumps(report, allow_nan=False)  # JSON-ready


def test_aggregate_skips_missing_metrics_and_groups_without_seed() -> None:
    records = [
        RunRecord("a", {"beta": 1.0}, 0, "finished", {"return_mean": 2.0, "wall_s": float("nan")}),
        RunRecord("b", {"beta": 2.0}, 0, "pending"),
    ]
    report = aggregate(records, metrics=("return_mean", "wall_s"))
    first, second = report["groups"]
    assert first["metrics"]["return_mean"] == {
        "n": 1,
        "mean": 2.0,
        "std": None,
        "min": 2.0,
        "max": 2.0,
        "values": [2.0],
    }
    assert first["metrics"]["wall_s"]["n"] == 0 and first["metrics"]["wall_s"]["mean"] is None
    assert second["pending_seeds"] == [0] and report["pending"] == ["b"]
    with pytest.raises(ValueError, match=r"RunRecord\.status"):
        RunRecord("c", {}, 0, "done")


def fake_runner(task: RunTask) -> dict[str, Any]:
    """A task body that trains nothing: metrics from the config, so the truth is known."""
    beta = task.config.shield_options.get("filter_options", {}).get("beta", 0.0)
    metrics = {name: 0.0 for name in HEADLINE_METRICS if name != "wall_s"}
    metrics["return_mean"] = 10.0 * beta + task.config.seed
    return {"metrics": metrics, "note": "fake"}


def make_tasks(spec: SweepSpec, out: Path) -> list[RunTask]:
    return [
        RunTask(p.run_id, p.digest, p.params, p.config.replace(out=str(out / "runs" / p.run_id)))
        for p in expand_grid(spec)
    ]


def test_resume_reads_disk_and_needs_no_ray(tmp_path: Path) -> None:
    """With every run on disk, ``run_sweep`` launches nothing (so it never touches Ray) and
    aggregates what it finds; records follow the files."""
    spec = SweepSpec.from_dict(
        {
            "name": "fake",
            "base": small_base(),
            "grid": {"seed": [0, 1, 2], "shield_options.filter_options.beta": [1.0, 3.0]},
        }
    )
    tasks = make_tasks(spec, tmp_path)
    for task in tasks[:-1]:
        summary = execute_task(fake_runner, task)
        assert summary["note"] == "fake" and summary["metrics"]["wall_s"] >= 0.0
    failed = tasks[-1]
    write_json_atomic(
        failed.run_dir / ERROR_FILE, {"run_id": failed.run_id, "error_type": "X", "message": "m"}
    )
    records = {r.run_id: r for r in load_records(expand_grid(spec), tmp_path)}
    assert records[failed.run_id].status == "failed"
    assert all(records[t.run_id].status == "finished" for t in tasks[:-1])

    outcome = run_sweep(spec, tmp_path, rerun_failed=False, progress=False)
    assert outcome.launched == ()
    assert set(outcome.skipped) == {t.run_id for t in tasks}
    assert outcome.failed == (failed.run_id,)
    report = json.loads((tmp_path / "sweep.json").read_text())
    groups = {g["point"]["shield_options.filter_options.beta"]: g for g in report["groups"]}
    assert groups[1.0]["metrics"]["return_mean"]["mean"] == pytest.approx(10.0 + 1.0)
    assert groups[3.0]["metrics"]["return_mean"]["values"] == [30.0, 31.0]
    assert groups[3.0]["failed_seeds"] == [2]
    assert report["failed"][0]["run_id"] == failed.run_id
    text = (tmp_path / "sweep.md").read_text()
    assert "## Failed runs" in text and failed.run_id in text
    assert (tmp_path / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # A summary of another run id (e.g. a stale copy) does not count as finished.
    stale = tasks[0]
    data = json.loads((stale.run_dir / SUMMARY_FILE).read_text())
    write_json_atomic(stale.run_dir / SUMMARY_FILE, {**data, "run_id": "other"})
    records = {r.run_id: r for r in load_records(expand_grid(spec), tmp_path)}
    assert records[stale.run_id].status == "pending"


def test_run_point_with_a_separate_evaluation(tmp_path: Path) -> None:
    """``eval`` in the spec evaluates the saved model on its own episodes, after training."""
    spec = SweepSpec.from_dict(
        {
            "base": small_base(shield="off", n_eval_episodes=1),
            "eval": {"episodes": 2, "seed": 5},
        }
    )
    (point,) = expand_grid(spec)
    task = RunTask(
        point.run_id,
        point.digest,
        point.params,
        point.config.replace(out=str(tmp_path / point.run_id)),
        spec.evaluation,
    )
    summary = execute_task(run_point, task)
    assert summary["eval"]["episodes"] == 2 and summary["eval"]["seed"] == 5
    assert summary["evaluation"] == {"episodes": 2, "seed": 5, "deterministic": True}
    result = json.loads((tmp_path / point.run_id / "result.json").read_text())
    assert result["final_eval"]["episodes"] == 1  # train's own evaluation, kept in result.json
    assert summary["metrics"]["return_mean"] == pytest.approx(summary["eval"]["return_mean"])
    assert set(summary["metrics"]) == set(HEADLINE_METRICS)
    assert json.loads((tmp_path / point.run_id / SUMMARY_FILE).read_text()) == summary


def test_markdown_and_plot_for_two_swept_keys_and_categories(tmp_path: Path) -> None:
    records = [
        RunRecord(
            f"{v}-{h}-{s}",
            {"shield": v, "horizon": h, "seed": s},
            s,
            "finished",
            {name: float(h + s) for name in HEADLINE_METRICS},
        )
        for v in ("fmpc_cbf", "ecbf")
        for h in (10, 20)
        for s in (0, 1)
    ]
    report = aggregate(records)
    text = write_markdown(report, tmp_path / "s.md", title="two")
    assert text.count("\n| ") == 1 + 4  # header + 4 grid points
    assert "| fmpc_cbf | 10 | 2/2 |" in text and "10.5 ± 0.7" in text  # mean 10.5, stdev 0.707
    plot_sweep(report, tmp_path / "s.png", title="two")
    only_categories = aggregate([r for r in records if r.params["horizon"] == 10])
    plot_sweep(only_categories, tmp_path / "c.png")
    single = aggregate(records[:1])
    plot_sweep(single, tmp_path / "one.png")
    for name in ("s.png", "c.png", "one.png"):
        assert (tmp_path / name).stat().st_size > 1000


def test_write_json_atomic_leaves_no_temporary_file(tmp_path: Path) -> None:
    path = write_json_atomic(tmp_path / "a" / "x.json", {"v": [1, 2]})
    assert json.loads(path.read_text()) == {"v": [1, 2]}
    assert [p.name for p in path.parent.iterdir()] == ["x.json"]
    with pytest.raises(ValueError):
        write_json_atomic(tmp_path / "y.json", {"v": float("nan")})


def test_run_sweep_rejects_bad_arguments(tmp_path: Path) -> None:
    spec = SweepSpec.from_dict({"base": small_base()})
    with pytest.raises(TypeError, match="spec must be a SweepSpec"):
        run_sweep({"base": {}}, tmp_path)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="num_cpus sizes a local cluster"):
        run_sweep(spec, tmp_path, address="auto", num_cpus=2)
    with pytest.raises(TypeError, match="rerun_failed must be a bool"):
        run_sweep(spec, tmp_path, rerun_failed=1)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="config must be a TrainConfig"):
        config_hash({"shield": "off"})  # type: ignore[arg-type]


def test_plain_ppo_runs_keep_their_ids_from_before_ppo_lagrangian() -> None:
    # Hashes computed with the commit before cost_limit and lagrangian_options existed: an
    # existing sweep directory resumes instead of training everything again.
    assert config_hash(TrainConfig()) == "4e06e51e"
    assert config_hash(TrainConfig(shield="off", seed=3, shield_options={"margin": 0.3})) == (
        "30c6a870"
    )
    assert config_hash(TrainConfig(cost_limit=0.0)) != config_hash(TrainConfig())
    assert config_hash(TrainConfig(cost_limit=0.0)) != config_hash(TrainConfig(cost_limit=1.0))
    assert config_hash(TrainConfig(platform="quadrotor")) != config_hash(TrainConfig())
    assert config_hash(TrainConfig(action_repeat=4)) != config_hash(TrainConfig())
    assert config_hash(TrainConfig(log_std_init=-1.5)) != config_hash(TrainConfig())


def test_cli_dry_run_and_bad_spec(tmp_path: Path) -> None:
    script = str(ROOT / "scripts" / "sweep.py")
    spec = str(ROOT / "configs" / "sweep_example.yaml")
    run = subprocess.run(
        [sys.executable, script, "--spec", spec, "--out", str(tmp_path), "--dry-run"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.count("[to run]") == 9
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: {shield: fmpc_cbf}\ngrid: {seed: []}\n")
    run = subprocess.run(
        [sys.executable, script, "--spec", str(bad), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert run.returncode == 2
    assert "spec['grid']['seed'] must be a non-empty list" in run.stderr


# ----------------------------------------------------------------------------------------------
# Through Ray
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    if ray.is_initialized():  # pragma: no cover - someone else's cluster
        pytest.skip("ray is already initialised in this process")
    # address="local": a new instance even if `ray start` runs a cluster on this machine.
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def mtimes(paths: list[Path]) -> list[int]:
    return [p.stat().st_mtime_ns for p in paths]


@pytest.mark.ray
def test_ray_sweep_end_to_end_resume_and_failure(ray_cluster, tmp_path: Path) -> None:
    # horizon 0 passes TrainConfig (filter_options is free-form) and raises inside the task,
    # when the shield builds its filter.
    spec = SweepSpec.from_dict(
        {
            "name": "tiny",
            "base": small_base(),
            "grid": {"shield_options.filter_options.horizon": [10, 20, 0]},
            "resources": {"num_cpus": 1},
            "retries": 1,
        }
    )
    points = {p.values["shield_options.filter_options.horizon"]: p for p in expand_grid(spec)}
    good = [points[10], points[20]]
    bad = points[0]

    first = run_sweep(spec, tmp_path, progress=False)
    assert set(first.launched) == {p.run_id for p in points.values()}
    assert set(first.finished) == {p.run_id for p in good}
    assert first.failed == (bad.run_id,)
    for point in good:
        run_dir = tmp_path / "runs" / point.run_id
        summary = json.loads((run_dir / SUMMARY_FILE).read_text())
        assert summary["run_id"] == point.run_id and summary["status"] == "finished"
        assert summary["pid"] != os.getpid()  # ran in a Ray worker
        assert summary["params"] == point.values
        assert TrainConfig.from_dict(summary["config"]).out == str(run_dir)
        assert (
            summary["config"]["shield_options"]["filter_options"]["horizon"]
            == point.values["shield_options.filter_options.horizon"]
        )
        assert set(summary["metrics"]) == set(HEADLINE_METRICS)
        assert all(np.isfinite(v) for v in summary["metrics"].values())
        assert summary["train"]["timesteps"] == 256
        assert summary["eval"]["episodes"] == 1
        assert (run_dir / "model.zip").is_file() and not (run_dir / ERROR_FILE).exists()
    error = json.loads((tmp_path / "runs" / bad.run_id / ERROR_FILE).read_text())
    assert error["error_type"] == "InvalidArgumentError" and "horizon" in error["message"]
    assert 'File "' in error["traceback"] and "positive_int" in error["traceback"]
    assert "\x1b[" not in error["traceback"]
    assert not (tmp_path / "runs" / bad.run_id / SUMMARY_FILE).exists()
    report = json.loads((tmp_path / "sweep.json").read_text())
    assert report["counts"] == {"runs": 3, "finished": 2, "failed": 1, "pending": 0}
    assert [f["run_id"] for f in report["failed"]] == [bad.run_id]
    assert all(g["metrics"]["return_mean"]["n"] == 1 for g in report["groups"][:2])
    assert (tmp_path / "sweep.md").is_file() and (tmp_path / "sweep.png").is_file()

    kept = [
        tmp_path / "runs" / p.run_id / name for p in good for name in (SUMMARY_FILE, "model.zip")
    ]
    before = mtimes(kept)
    # Second invocation, failed runs not retried: nothing to do.
    second = run_sweep(spec, tmp_path, rerun_failed=False, progress=False)
    assert second.launched == ()
    assert set(second.skipped) == set(first.launched)
    assert mtimes(kept) == before
    # Third, default: only the failed run is submitted again (and fails again).
    third = run_sweep(spec, tmp_path, progress=False)
    assert third.launched == (bad.run_id,)
    assert third.failed == (bad.run_id,) and set(third.finished) == {p.run_id for p in good}
    assert mtimes(kept) == before


@pytest.mark.ray
def test_ray_retries_a_task_whose_worker_died(ray_cluster, tmp_path: Path) -> None:
    markers = tmp_path / "markers"
    markers.mkdir()

    def crash_once(task: RunTask) -> dict[str, Any]:
        marker = markers / task.run_id
        if not marker.exists():
            marker.write_text("crashed")
            os._exit(1)  # the worker process dies, as if killed
        return {"metrics": {"return_mean": 1.0}}

    for retries, expect_finished in ((1, True), (0, False)):
        spec = SweepSpec.from_dict(
            {"base": {"shield": "off", "seed": retries}, "retries": retries, "name": "crash"}
        )
        out = tmp_path / f"retries{retries}"
        outcome = run_sweep(spec, out, progress=False, runner=crash_once)
        (run_id,) = outcome.launched
        assert (markers / run_id).exists()
        if expect_finished:
            assert outcome.finished == (run_id,)
            summary = json.loads((out / "runs" / run_id / SUMMARY_FILE).read_text())
            assert summary["metrics"]["return_mean"] == 1.0
        else:
            assert outcome.failed == (run_id,)
            error = json.loads((out / "runs" / run_id / ERROR_FILE).read_text())
            assert error["error_type"] == "WorkerCrashedError"

"""``scripts/bench.py --quick``: one run writes every section of the report and its targets.

Timings are not asserted (a shared machine); the structure is: both workloads' stages, the
floor (DAQP alone on the steps' own captured QPs) and the calls a step makes, the paper's
pipeline ratio, every backend's accuracy against the reference, the scaling fit, both
throughput pairs, the import times, and a ticked line per target in ``bench.md``; that report
holds only the run's own figures (none of the hand-written reading in the docs); and the
protocol (``--processes``, ``--pin-cpu``) runs fresh processes, pinned where ``taskset`` exists,
and reports the median of each figure with the spread.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = ROOT / "scripts"
WORKLOADS = ("paper", "env", "quadrotor")

pytest.importorskip("stable_baselines3")  # the PPO throughput needs the rl extra


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    proc = subprocess.run(
        [sys.executable, str(SCRIPTS / "bench.py"), "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return json.loads((out / "bench.json").read_text()), (out / "bench.md").read_text()


def test_quick_bench_reports_every_section(quick):
    report, _ = quick
    assert report["mode"] == "quick" and report["machine"]["cores"] >= 1
    for name in ("paper", "env"):
        stages = report[name]["stages"]
        for key in ("safe_set_ms", "prune_ms", "solve_ms", "certificate_ms", "step_ms"):
            assert stages[key]["median"] > 0.0
        assert stages["filter_ms"]["median"] < stages["step_ms"]["median"]
        table = report["solvers"][name]
        assert table["daqp"]["verdicts_differing"] == 0
        assert table["daqp"]["max_v0_diff"] is None or table["daqp"]["max_v0_diff"] < 1e-3
        assert table["daqp.solve"]["median_ms"] < table["daqp"]["median_ms"]
    assert report["pipeline_ratio"] > 1.0
    assert report["pipeline_ratio_ecos_only"] < report["pipeline_ratio"]
    assert {c["N"] for c in report["scaling"]} == {10, 50}
    assert set(report["exponents"]) == {"N", "barriers"}
    assert report["env_rate"]["bare"] > report["env_rate"]["shielded"] > 0.0
    assert report["ppo"]["shielded"] > 0.0 and report["ppo"]["unshielded"] > 0.0
    assert report["jit"]["warm_cache"]["first_step_s"] > 0.0
    assert report["jit"]["cold_cache"] is None  # --quick: no empty-cache compile
    cert = report["certificate"]
    assert 0.0 < cert["share"] < 1.0 and 0.0 < cert["share_one_step"] < 1.0 and cert["ratio"] > 0
    quad = report["quadrotor"]["stages"]
    assert 0.0 < quad["filter_ms"]["median"] < quad["step_ms"]["median"]
    run = report["run"]
    assert run["date_utc"][:4].isdigit() and "--quick" in run["command"]
    assert run["commit"] is None or re.fullmatch(r"[0-9a-f]{40}", run["commit"])


def test_the_floor_is_daqp_alone_on_the_steps_own_qps(quick):
    report, text = quick
    for name in WORKLOADS:
        floor = report["floor"][name]
        assert floor["steps"] == report[name]["steps"]
        assert floor["daqp_calls"] >= floor["steps"] - floor["steps_without_daqp"] > 0
        assert floor["replay_mismatches"] == 0  # the floor solved the very QPs the steps did
        assert floor["qp_variables_median"] > 0
        for part in ("step_ms", "daqp_ms"):
            assert floor[part]["mean"] > 0.0 and floor[part]["median"] > 0.0
        assert floor["mean_ratio"] == pytest.approx(
            floor["step_ms"]["mean"] / floor["daqp_ms"]["mean"]
        )
        assert floor["median_ratio"] == pytest.approx(
            floor["step_ms"]["median"] / floor["daqp_ms"]["median"]
        )
        calls = report["calls"][name]
        assert calls["steps"] == report[name]["steps"]
        assert calls["python_calls_per_step"] > 0.0 and calls["builtin_calls_per_step"] >= 0.0
        assert calls["python_calls_per_step"] + calls["builtin_calls_per_step"] == pytest.approx(
            calls["calls_per_step"]
        )
        assert calls["primitive_calls_per_step"] <= calls["calls_per_step"] + 1e-9
        assert 0.0 <= calls["numba_unpickle_per_step"] <= calls["numba_python_calls_per_step"]
        assert f"| {name} | {floor['steps']} |" in text


def test_targets_are_ticked_in_the_report(quick):
    report, text = quick
    assert set(report["targets"]) == {
        "step_paper", "step_env", "floor_env", "infeasible", "step_quadrotor", "pipeline",
        "env_rate", "env_ratio", "ppo_ratio", "certificate_ratio", "exp_barriers",
        "exp_horizon", "cold_first_step", "cold_process", "polygon_ratio",
    }  # fmt: skip
    targets = report["targets"]
    assert (targets["step_env"]["bound"], targets["floor_env"]["bound"]) == (0.3, 1.3)
    assert (targets["env_ratio"]["bound"], targets["ppo_ratio"]["bound"]) == (0.35, 0.6)
    assert (targets["cold_first_step"]["bound"], targets["cold_process"]["bound"]) == (3.0, 5.0)
    assert targets["floor_env"]["value"] == report["floor"]["env"]["mean_ratio"]
    assert targets["polygon_ratio"]["value"] == report["polygons"]["ratio"]
    assert report["polygons"]["static_polygons"] > 0  # the twins differ: polygons were drawn
    for key in ("cold_first_step", "cold_process"):  # not measured under --quick
        assert targets[key]["value"] is None and targets[key]["met"] is None
    for target in targets.values():
        assert target["met"] in (True, False, None)
        assert (target["met"] is None) == (target["value"] is None)
        line = f"{target['text']} {target['sense']} {target['bound']:g}: "
        assert line in text
        if target["met"] is None:
            assert line + "not measured" in text
    assert text.count("- [") == len(targets)


def _reading_headings() -> list[str]:
    """The headings of the hand-written reading in docs/results/speed.md (its ``## A reading
    ...`` section and the ``###`` below it)."""
    lines = (ROOT / "docs" / "results" / "speed.md").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("## A reading of"))
    out = [lines[start][3:].strip()]
    for line in lines[start + 1 :]:
        if line.startswith("## "):
            break
        if line.startswith("### "):
            out.append(line[4:].strip())
    return out


def test_the_report_holds_only_its_own_run(quick):
    report, text = quick
    assert not (ROOT / "docs" / "bench" / "analysis.md").exists()
    headings = _reading_headings()
    assert len(headings) >= 3
    for heading in headings:
        assert heading not in text
    assert "Met:" not in text and "Missed, by how much" not in text
    generated = (ROOT / "docs" / "bench" / "bench.md").read_text()  # the docs' included copy
    assert not any(heading in generated for heading in headings)
    assert report["run"]["date_utc"] in text.splitlines()[2]  # the report names its run


FAKE_BENCH = """
import json, os, sys
from pathlib import Path
out = Path(sys.argv[sys.argv.index("--out") + 1])
report = json.loads(Path(os.environ["FAKE_BENCH_TEMPLATE"]).read_text())
k = int(out.name)
report["env_rate"]["ratio"] *= 1 + k
report["affinity"] = sorted(os.sched_getaffinity(0))
report["args"] = sys.argv[1:]
out.mkdir(parents=True, exist_ok=True)
(out / "bench.json").write_text(json.dumps(report))
"""


def test_protocol_reports_the_median_of_pinned_processes(quick, tmp_path, monkeypatch):
    """``--processes 3 --pin-cpu C`` with a stand-in for each process's bench (the quick run's
    report, the env ratio scaled by 1, 2, 3): the medians, the spread, the pinning."""
    report, _ = quick
    template = tmp_path / "template.json"
    template.write_text(json.dumps(report))
    fake = tmp_path / "fake_bench.py"
    fake.write_text(FAKE_BENCH)
    monkeypatch.setenv("FAKE_BENCH_TEMPLATE", str(template))
    for key in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.setenv(key, os.environ.get(key, "1"))  # restored after (bench sets them)
    monkeypatch.syspath_prepend(str(SCRIPTS))
    import bench
    import bench_protocol

    monkeypatch.setattr(bench_protocol, "BENCH", fake)
    monkeypatch.setattr(sys, "argv", ["bench.py"])
    cpu = min(os.sched_getaffinity(0))
    out = tmp_path / "out"
    merged = bench.main(["--quick", "--processes", "3", "--pin-cpu", str(cpu), "--out", str(out)])
    assert json.loads((out / "bench.json").read_text())["protocol"]["processes"] == 3
    protocol = merged["protocol"]
    assert protocol["pinned"] == (shutil.which("taskset") is not None)
    assert len(protocol["per_process"]) == 3 and protocol["load_average_end"]
    ratio = report["env_rate"]["ratio"]
    assert merged["env_rate"]["ratio"] == pytest.approx(2 * ratio)  # median of r, 2r, 3r
    assert merged["env_rate"]["bare"] == report["env_rate"]["bare"]
    spread = protocol["spread"]["env_ratio"]
    assert spread["min"] == pytest.approx(ratio) and spread["max"] == pytest.approx(3 * ratio)
    assert merged["targets"]["env_ratio"]["value"] == pytest.approx(2 * ratio)
    text = (out / "bench.md").read_text()
    assert "median over 3 fresh processes" in text and "over the processes)" in text
    if protocol["pinned"]:
        assert merged["affinity"] == [cpu]
    assert merged["args"][0] == "--quick"


def test_aggregate_merges_leaf_by_leaf(monkeypatch):
    monkeypatch.syspath_prepend(str(SCRIPTS))
    import bench_protocol

    reports = [
        {"a": 1.0, "n": 5, "s": "x", "l": [1.0, 10.0], "d": {"k": 1}, "none": None},
        {"a": 3.0, "n": 5, "s": "x", "l": [2.0, 30.0], "d": {"k": 2, "j": 7}, "none": None},
        {"a": 2.0, "n": 5, "s": "x", "l": [3.0, 20.0], "d": {"k": 3}, "none": None},
    ]
    merged = bench_protocol.aggregate(reports)
    assert merged == {
        "a": 2.0, "n": 5, "s": "x", "l": [2.0, 20.0], "d": {"k": 2, "j": 7}, "none": None,
    }  # fmt: skip
    spread = bench_protocol.spread(reports, {"a": ("a",), "gone": ("d", "nope")})
    assert spread == {"a": {"min": 1.0, "median": 2.0, "max": 3.0, "values": [1.0, 3.0, 2.0]}}


def test_the_polygons_twin_holds_each_polygon_in_the_least_ellipse(monkeypatch):
    monkeypatch.syspath_prepend(str(SCRIPTS))
    import numpy as np
    from bench_polygons import bounding_ellipse

    from fmpc_shield.barriers import ConvexPolygon
    from fmpc_shield.barriers.polygons import convex_hull

    rng = np.random.default_rng(3)
    for _ in range(20):
        poly = ConvexPolygon(convex_hull(rng.normal(size=(9, 2)) * rng.uniform(0.5, 5.0)))
        e = bounding_ellipse(poly)
        assert np.all(e.h(poly.vertices) <= 0.0)  # every corner inside, so the polygon
    # a rectangle's least enclosing ellipse has semi-axes (L, W) / sqrt(2) (area pi L W / 2)
    box = bounding_ellipse(ConvexPolygon.box((1.0, 2.0), (12.2, 2.44), 0.7))
    np.testing.assert_allclose(
        np.sort(box.semi_axes), np.sort([12.2, 2.44]) / np.sqrt(2), rtol=1e-4
    )

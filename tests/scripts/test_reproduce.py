"""The paper reproduction script: a short run writes the summary and the four figures."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from fmpc_shield.barriers import Circle, KeepInEllipse
from fmpc_shield.scenarios import PAPER_OBSTACLE_CENTERS, paper_scenario

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "reproduce_paper.py"
FIGURES = ("fig4_trajectories.png", "fig5_inputs.png", "fig6_safe_set.png", "fig1_beta.png")
TIMING_KEYS = {"safe_set", "qp", "step"}


def _load_script():
    spec = importlib.util.spec_from_file_location("reproduce_paper", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_paper_scenario_layout():
    sc = paper_scenario()
    assert isinstance(sc.arena, KeepInEllipse)
    np.testing.assert_allclose(sc.arena.center, [40.0, 0.0])
    np.testing.assert_allclose(sc.arena.semi_axes, [60.0, 45.0])
    assert len(sc.obstacles) == 5
    assert all(isinstance(o, Circle) and o.radius == 5.0 for o in sc.obstacles)
    np.testing.assert_allclose([o.center for o in sc.obstacles], PAPER_OBSTACLE_CENTERS)
    np.testing.assert_allclose(sc.x0, [0.0, 0.0, 0.0, 6.0])
    np.testing.assert_allclose(sc.goal, [80.0, 0.0])
    np.testing.assert_allclose(sc.z_goal, [80.0, 0.0, 0.0, 0.0])
    assert sc.barriers == (sc.arena, *sc.obstacles)
    z0 = sc.model.to_flat(sc.x0)
    # Start and goal are safe; the wall blocks the straight start-goal line (no gap in it).
    assert all(float(b.h(z0)) > 0 for b in sc.barriers)
    goal_z = sc.z_goal
    assert all(float(b.h(goal_z)) > 0 for b in sc.barriers)
    centers = np.array(PAPER_OBSTACLE_CENTERS)
    ys = np.linspace(centers[:, 1].min(), centers[:, 1].max(), 400)
    line = np.stack([np.full_like(ys, centers[:, 0].mean()), ys, 0 * ys, 0 * ys], axis=1)
    assert centers[:, 1].min() < 0.0 < centers[:, 1].max()
    blocked = np.min(np.stack([o.h(line) for o in sc.obstacles]), axis=0) < 0
    assert blocked.all()


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    module = _load_script()
    assert module.main(["--out", str(out), "--steps", "60", "--no-progress"]) == 0
    return out


def test_short_run_writes_summary_and_figures(short_run):
    summary = json.loads((short_run / "summary.json").read_text())
    assert set(summary) == {"fmpc_cbf", "fmpc_clf_cbf", "ecbf"}
    for name, entry in summary.items():
        for key in (
            "reached_goal",
            "time_to_goal_s",
            "min_barrier",
            "input_violation_max",
            "infeasible_steps",
            "fallback_steps",
            "timing_ms",
            "solver",
        ):
            assert key in entry, (name, key)
        assert set(entry["timing_ms"]) == TIMING_KEYS
        assert len(entry["min_barrier_each"]) == 6
        assert min(entry["min_barrier_each"]) == entry["min_barrier"]
        for stats in entry["timing_ms"].values():
            assert set(stats) == {"median", "p95"}
            assert math.isfinite(stats["median"]) and stats["p95"] >= stats["median"] >= 0
        assert entry["solver"] == ("piqp" if name == "ecbf" else "daqp")
        assert entry["steps"] == 60
        # 3 s at 6 m/s from the origin: nowhere near the goal at (80, 0).
        assert entry["reached_goal"] is False and entry["time_to_goal_s"] is None
    for name in ("fmpc_cbf", "fmpc_clf_cbf"):
        assert summary[name]["min_barrier"] >= 0.0
        assert summary[name]["input_violation_max"] <= 1e-6
    for fig in FIGURES:
        data = (short_run / fig).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", fig
        assert 5_000 < len(data) < 400_000, (fig, len(data))


def test_help_and_bad_arguments(capsys):
    module = _load_script()
    with pytest.raises(SystemExit) as exc:
        module.main(["--help"])
    assert exc.value.code == 0
    assert "--steps" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        module.main(["--out", "x", "--steps", "0"])
    assert exc.value.code == 2


@pytest.mark.slow
def test_full_run_shows_the_papers_outcome(tmp_path):
    """Section V, 25 s: both FMPC controllers reach the goal safely; the ECBF gets trapped."""
    module = _load_script()
    assert module.main(["--out", str(tmp_path), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    for name in ("fmpc_cbf", "fmpc_clf_cbf"):
        entry = summary[name]
        assert entry["reached_goal"], name
        assert entry["min_barrier"] >= 0.0, name
        assert entry["input_violation_max"] <= 1e-6, name
        assert entry["infeasible_steps"] == 0, name
    ecbf = summary["ecbf"]
    assert ecbf["infeasible_steps"] > 0
    assert not ecbf["reached_goal"]
    # Once trapped it never recovers: every step from the first failure on is infeasible.
    first = round(ecbf["first_infeasible_s"] / 0.05)
    assert ecbf["infeasible_steps"] == 500 - first
    assert ecbf["input_violation_max"] == pytest.approx(3.0)  # u = [0, 0] is below s_min

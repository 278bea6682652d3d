"""The quadrotor demo script: the full run (about 3 s) writes its summary, figures and trajectories.

Independent truth: the clearances are recomputed here from the saved positions and the scene's
sphere centres and radii (``|p - c| - r``), the input box from ``Quadrotor()``'s limits, the
PNGs from their signature and header.
"""

from __future__ import annotations

import importlib.util
import json
import math
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from fmpc_shield.models.quadrotor import Quadrotor

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "quadrotor_demo.py"
FIGURES = ("fig1_trajectories.png", "fig2_inputs.png", "fig3_safe_set.png")
CONTROLLERS = ("nominal", "filter", "shield")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
NUMBERS = {
    "min_clearance_m": float,
    "min_arena_gap_m": float,
    "final_distance_m": float,
    "input_violation_max": float,
    "thrust_violation_max": float,
    "tilt_violation_max_deg": float,
    "max_speed_axis": float,
    "steps": int,
    "collision_steps": int,
    "infeasible_steps": int,
    "filter_backup_steps": int,
    "backup_steps": int,
    "uncertified_steps": int,
}


def _load_script():
    spec = importlib.util.spec_from_file_location("quadrotor_demo", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quad_demo")
    assert _load_script().main(["--out", str(out), "--save-trajectories"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "trajectories.npz") as data:
        arrays = {k: data[k] for k in data.files}
    return out, summary, arrays


def _clearance(summary: dict, p: np.ndarray) -> np.ndarray:
    spheres = summary["scene"]["spheres"]
    d = [np.linalg.norm(p - np.array(s["center"]), axis=-1) - s["radius"] for s in spheres]
    return np.min(d, axis=0)


def test_summary_has_every_key_with_its_type(full_run):
    _, summary, _ = full_run
    scene = summary["scene"]
    assert len(scene["spheres"]) == 12 and all(s["radius"] == 2.0 for s in scene["spheres"])
    assert scene["start"] == [0.0, 0.0, 0.0] and scene["goal"] == [40.0, 0.0, 0.0]
    for name in CONTROLLERS:
        s = summary[name]
        for key, kind in NUMBERS.items():
            assert isinstance(s[key], kind) and not isinstance(s[key], bool), (name, key)
            assert math.isfinite(s[key])
        assert isinstance(s["reached_goal"], bool)
        assert s["time_to_goal_s"] is None or isinstance(s["time_to_goal_s"], float)
        assert set(s["input_use"]) == {"tau", "wx", "wy"}
        assert all(0.0 <= v["max_fraction"] <= 1.0 for v in s["input_use"].values())
        assert set(s["step_ms"]) == {"median", "p95"}
        assert sum(s["status_counts"].values()) == s["steps"] == 400
    assert len(summary["fig3_times_s"]) >= 1


def test_the_nominal_alone_flies_into_the_wall(full_run):
    _, summary, arrays = full_run
    # Geometry alone: the straight segment from the start to the goal crosses a sphere.
    line = np.linspace(summary["scene"]["start"], summary["scene"]["goal"], 2001)
    assert _clearance(summary, line).min() < -1.0
    flown = _clearance(summary, arrays["nominal_x"][:, :3])
    assert flown.min() < 0.0
    assert summary["nominal"]["collision_steps"] == int(np.sum(flown < 0.0)) > 0
    assert math.isclose(summary["nominal"]["min_clearance_m"], flown.min(), abs_tol=1e-12)


@pytest.mark.parametrize("name", ["filter", "shield"])
def test_the_filtered_runs_never_touch_a_sphere_or_leave_the_box(full_run, name):
    _, summary, arrays = full_run
    x = arrays[f"{name}_x"]
    clear = _clearance(summary, x[:, :3])
    assert clear.min() > 0.0
    assert math.isclose(summary[name]["min_clearance_m"], clear.min(), abs_tol=1e-12)
    assert summary[name]["collision_steps"] == 0
    lo, hi = (np.array(summary["scene"]["arena"][k]) for k in ("lower", "upper"))
    assert np.all(x[:, :3] > lo) and np.all(x[:, :3] < hi)


def test_the_shield_goes_around_the_wall_to_the_goal(full_run):
    _, summary, arrays = full_run
    s = summary["shield"]
    assert s["reached_goal"] and s["time_to_goal_s"] is not None
    assert s["uncertified_steps"] == 0
    assert np.linalg.norm(arrays["shield_x"][-1, :3] - summary["scene"]["goal"]) < 1.5
    assert arrays["shield_backup"].sum() == s["backup_steps"]


def test_applied_inputs_and_flight_limits(full_run):
    _, summary, arrays = full_run
    model = Quadrotor()
    for name in CONTROLLERS:
        u = arrays[f"{name}_u"]
        assert u.shape == (400, 3)
        assert np.all(u >= model.input_lower) and np.all(u <= model.input_upper)
        assert summary[name]["input_violation_max"] == 0.0
    for name in ("filter", "shield"):
        x = arrays[f"{name}_x"]
        c_lo, c_hi = model.thrust_range
        assert np.all((x[:, 8] >= c_lo) & (x[:, 8] <= c_hi))
        tilt = np.arccos(np.cos(x[:, 6]) * np.cos(x[:, 7]))
        assert tilt.max() <= model.tilt_max
        assert summary[name]["thrust_violation_max"] == summary[name]["tilt_violation_max_deg"] == 0


def test_the_figures_are_small_valid_pngs(full_run):
    out, _, _ = full_run
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR", name
        width, height = struct.unpack(">II", data[16:24])
        assert width > 300 and height > 300
        assert len(data) < 300_000
    assert (out / "trajectories.npz").stat().st_size < 200_000


def test_a_short_run_writes_no_trajectories_unless_asked(tmp_path):
    assert _load_script().main(["--out", str(tmp_path), "--duration", "1"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert all(summary[name]["steps"] == 20 for name in CONTROLLERS)
    assert not (tmp_path / "trajectories.npz").exists()
    assert all((tmp_path / name).exists() for name in FIGURES)


def test_bad_arguments_are_refused(tmp_path):
    module = _load_script()
    for bad in (["--duration", "0"], ["--clearance", "-1"]):
        with pytest.raises(SystemExit):
            module.main(["--out", str(tmp_path), *bad])

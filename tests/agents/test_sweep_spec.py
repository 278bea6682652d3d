"""Tests of a sweep's spec and grid (``fmpc_shield.agents.sweep_spec`` and ``grid``).

Grid expansion is checked against the spec itself: every combination of the grid values
appears exactly once and each resolved ``TrainConfig`` holds, at the dotted path, the value of
its point. Run ids are checked for what they must name and hash, in this process and in a
fresh one; validation for errors that name the offending key.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sweep_bases import small_base

from fmpc_shield.agents.grid import expand_grid
from fmpc_shield.agents.sweep_spec import EvalSpec, SweepSpec

ROOT = Path(__file__).resolve().parents[2]
ID_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._=+-")


def dig(data: dict[str, Any], dotted: str) -> Any:
    node: Any = data
    for part in dotted.split("."):
        node = node[part]
    return node


# ----------------------------------------------------------------------------------------------
# Grid expansion and run ids
# ----------------------------------------------------------------------------------------------
# Keys with strategies of valid values for each.
KEY_VALUES = {
    "seed": st.integers(0, 1000),
    "n_epochs": st.integers(1, 20),
    "learning_rate": st.floats(1e-6, 1e-2),
    "gamma": st.floats(0.5, 1.0),
    "shield_options.margin": st.floats(0.0, 2.0),
    "shield_options.filter_options.beta": st.floats(0.1, 10.0),
    "shield_options.filter_options.horizon": st.integers(5, 80),
    "env_config.n_rays": st.integers(4, 32),
    "cost_limit": st.floats(0.0, 10.0),
    "certify": st.booleans(),
}


@st.composite
def grids(draw: st.DrawFn) -> dict[str, list[Any]]:
    keys = draw(st.lists(st.sampled_from(sorted(KEY_VALUES)), min_size=0, max_size=4, unique=True))
    grid = {}
    for key in keys:
        grid[key] = draw(
            st.lists(KEY_VALUES[key], min_size=1, max_size=3, unique_by=lambda v: float(v))
        )
    return grid


def test_dotted_keys_reach_the_multiplier_options() -> None:
    grid = {"lagrangian_options.kp": [0.1, 0.2], "cost_limit": [0.0, 5.0]}
    points = expand_grid(SweepSpec.from_dict({"base": small_base(shield="off"), "grid": grid}))
    assert [(p.config.lagrangian_options, p.config.cost_limit) for p in points] == [
        ({"kp": 0.1}, 0.0),
        ({"kp": 0.1}, 5.0),
        ({"kp": 0.2}, 0.0),
        ({"kp": 0.2}, 5.0),
    ]


@settings(max_examples=40, deadline=None)
@given(grid=grids())
def test_expand_grid_is_the_cartesian_product(grid: dict[str, list[Any]]) -> None:
    spec = SweepSpec.from_dict({"base": small_base(), "grid": grid})
    points = expand_grid(spec)
    assert len(points) == math.prod(len(v) for v in grid.values())
    # Every combination exactly once, as a multiset of value tuples.
    seen = [tuple(float(p.values[k]) for k in grid) for p in points]
    assert len(set(seen)) == len(seen)
    for point in points:
        assert list(point.values) == list(grid)  # grid order
        data = point.config.to_dict()
        for key, value in point.values.items():
            assert value in grid[key]
            assert dig(data, key) == value
        # Fields not in the grid keep the base value.
        assert data["total_timesteps"] == 256
        assert point.config.out == f"runs/{point.run_id}"
    ids = [p.run_id for p in points]
    assert len(set(ids)) == len(ids)
    assert all(set(i) <= ID_CHARS for i in ids)
    # Stable: a second expansion gives the same ids.
    assert [p.run_id for p in expand_grid(spec)] == ids


def test_run_id_is_readable_and_hashes_the_whole_config() -> None:
    grid = {"seed": [0, 1], "shield_options.filter_options.beta": [1.0, 3.0]}
    points = expand_grid(SweepSpec.from_dict({"base": small_base(), "grid": grid}))
    by_value = {
        (p.values["seed"], p.values["shield_options.filter_options.beta"]): p for p in points
    }
    run_id = by_value[(1, 3.0)].run_id
    readable, digest = run_id.rsplit("__", 1)
    assert readable == "shield=fmpc_cbf__beta=3.0__seed=1"
    assert len(digest) == 8 and int(digest, 16) >= 0
    # A change of the base config changes every id; output-only fields do not.
    changed = expand_grid(
        SweepSpec.from_dict({"base": small_base(total_timesteps=512), "grid": grid})
    )
    assert not {p.run_id for p in changed} & {p.run_id for p in points}
    cosmetic = expand_grid(
        SweepSpec.from_dict({"base": small_base(progress_bar=True, verbose=True), "grid": grid})
    )
    assert [p.run_id for p in cosmetic] == [p.run_id for p in points]
    # 3 and 3.0 are the same run.
    as_int = expand_grid(
        SweepSpec.from_dict(
            {"base": small_base(), "grid": {"seed": [1], "shield_options.filter_options.beta": [3]}}
        )
    )
    assert as_int[0].digest == by_value[(1, 3.0)].digest
    # The evaluation is part of the hash.
    with_eval = SweepSpec.from_dict({"base": small_base(), "grid": grid, "eval": {"episodes": 3}})
    assert not {p.digest for p in expand_grid(with_eval)} & {p.digest for p in points}
    # Keys that share a last component are spelled out in full.
    both = expand_grid(
        SweepSpec.from_dict(
            {
                "base": small_base(),
                "grid": {"shield_options.margin": [0.5], "env_config.margin": [1.0]},
            }
        )
    )
    assert both[0].run_id.startswith(
        "shield=fmpc_cbf__shield_options.margin=0.5__env_config.margin=1.0__"
    )


def test_run_ids_are_stable_across_processes_and_need_no_ray(tmp_path: Path) -> None:
    """A fresh interpreter (another hash seed) in which ``import ray`` fails gives the same ids."""
    spec_path = tmp_path / "spec.yaml"
    spec_path.write_text(
        "base: {shield: ecbf, total_timesteps: 300}\n"
        "grid: {seed: [0, 1], shield_options.filter_options.beta: [1.0, 6.0]}\n"
    )
    here = [p.run_id for p in expand_grid(SweepSpec.from_yaml(spec_path))]
    code = (
        "import json, sys; sys.modules['ray'] = None; "
        "from fmpc_shield.agents.sweep import SweepSpec, expand_grid; "
        "print(json.dumps([p.run_id for p in expand_grid(SweepSpec.from_yaml(sys.argv[1]))]))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    there = subprocess.run(
        [sys.executable, "-c", code, str(spec_path)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(there.stdout) == here


def test_example_spec_expands() -> None:
    spec = SweepSpec.from_yaml(ROOT / "configs" / "sweep_example.yaml")
    points = expand_grid(spec)
    assert len(points) == 9
    betas = {p.config.shield_options["filter_options"]["beta"] for p in points}
    assert betas == {1.0, 3.0, 6.0}
    assert {p.config.seed for p in points} == {0, 1, 2}
    assert all(p.config.shield == "fmpc_cbf" and p.config.torch_threads == 1 for p in points)


def test_lagrangian_example_spec_expands() -> None:
    spec = SweepSpec.from_yaml(ROOT / "configs" / "sweep_lagrangian.yaml")
    points = expand_grid(spec)
    assert len(points) == 8
    assert {(p.config.cost_limit, p.config.lagrangian_options["kp"]) for p in points} == {
        (0.0, 0.05),
        (0.0, 0.2),
        (5.0, 0.05),
        (5.0, 0.2),
    }
    assert all(p.config.shield == "off" and p.config.lagrangian for p in points)


def test_torch_threads_follow_num_cpus() -> None:
    spec = SweepSpec.from_dict({"base": small_base(), "resources": {"num_cpus": 2.5}})
    (point,) = expand_grid(spec)
    assert point.config.torch_threads == 2
    spec = SweepSpec.from_dict({"base": small_base(torch_threads=3), "resources": {"num_cpus": 1}})
    assert expand_grid(spec)[0].config.torch_threads == 3


# ----------------------------------------------------------------------------------------------
# Spec validation
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("spec", "error", "match"),
    [
        ({"base": {}, "grids": {}}, ValueError, r"unknown keys \['grids'\]"),
        ({"grid": {"seed": [0]}}, ValueError, r"spec\['base'\] is required"),
        ({"base": {"n_step": 4}}, ValueError, r"spec\['base'\]\['n_step'\] is not a TrainConfig"),
        ({"base": {"out": "x"}}, ValueError, r"spec\['base'\]\['out'\]"),
        ({"base": {}, "grid": {"seed": []}}, ValueError, r"spec\['grid'\]\['seed'\] must be a non"),
        ({"base": {}, "grid": {"seed": 3}}, TypeError, r"spec\['grid'\]\['seed'\] must be a list"),
        ({"base": {}, "grid": {"seeds": [1]}}, ValueError, r"'seeds' is not a TrainConfig field"),
        ({"base": {}, "grid": {"out": ["a"]}}, ValueError, r"sweep sets TrainConfig.out"),
        ({"base": {}, "grid": {"gamma.x": [1]}}, ValueError, r"only the dict fields"),
        ({"base": {}, "grid": {"env_config..x": [1]}}, ValueError, r"empty components"),
        (
            {"base": {}, "grid": {"shield_options": [{}], "shield_options.margin": [1.0]}},
            ValueError,
            r"overlap",
        ),
        ({"base": {}, "grid": {"seed": [1, 1]}}, ValueError, r"repeats the value 1"),
        (
            {"base": {}, "grid": {"shield_options.filter_options.beta": [3, 3.0]}},
            ValueError,
            r"repeats",
        ),
        ({"base": {"learning_rate": "3e-4"}}, ValueError, r"signed exponent; write 0.0003"),
        ({"base": {}, "grid": {"env_config.x": [float("nan")]}}, ValueError, r"JSON values"),
        ({"base": {}, "resources": {"gpus": 1}}, ValueError, r"resources'\] has unknown keys"),
        ({"base": {}, "resources": {"num_cpus": 0}}, ValueError, r"num_cpus'\] must be > 0"),
        ({"base": {}, "retries": -1}, ValueError, r"spec\['retries'\] must be >= 0"),
        ({"base": {}, "retries": 1.5}, TypeError, r"spec\['retries'\] must be an integer"),
        ({"base": {}, "eval": {"seed": 3}}, ValueError, r"eval'\]\['episodes'\] is required"),
        ({"base": {}, "eval": {"episodes": 0}}, ValueError, r"episodes'\] must be >= 1"),
        ({"base": {}, "eval": {"episodes": 2, "n": 1}}, ValueError, r"eval'\] has unknown keys"),
        ({"base": {}, "name": ""}, TypeError, r"spec\['name'\]"),
        ([1, 2], TypeError, r"must be a mapping"),
    ],
)
def test_spec_validation_names_the_key(spec: Any, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        SweepSpec.from_dict(spec)


def test_invalid_train_config_at_a_grid_point_names_the_point() -> None:
    spec = SweepSpec.from_dict({"base": small_base(), "grid": {"gamma": [0.9, 1.5]}})
    with pytest.raises(ValueError, match=r"grid point gamma=1.5: TrainConfig.gamma must be in"):
        expand_grid(spec)
    spec = SweepSpec.from_dict(
        {"base": small_base(env_config={"n": 1}), "grid": {"env_config.n.x": [1]}}
    )
    with pytest.raises(ValueError, match=r"'env_config.n' is 1 in the base config, not a dict"):
        expand_grid(spec)


def test_spec_round_trips_through_to_dict() -> None:
    data = {
        "name": "t",
        "base": small_base(),
        "grid": {"seed": [0, 1]},
        "resources": {"num_cpus": 2.0, "memory": 10**9},
        "retries": 0,
        "eval": {"episodes": 4, "seed": 7, "deterministic": False},
    }
    spec = SweepSpec.from_dict(data)
    assert SweepSpec.from_dict(spec.to_dict()) == spec
    assert spec.evaluation == EvalSpec(episodes=4, seed=7, deterministic=False)
    assert spec.swept_keys == () and spec.size == 2


def test_yaml_errors_are_value_errors(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("base: {shield: [\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        SweepSpec.from_yaml(path)
    with pytest.raises(FileNotFoundError, match="spec file not found"):
        SweepSpec.from_yaml(tmp_path / "missing.yaml")
    path.write_text("base: {shield: 'off', learning_rate: 1e-3}\n")  # PyYAML: '1e-3' is a str
    with pytest.raises(ValueError, match=r"learning_rate'\] is the string '1e-3'"):
        SweepSpec.from_yaml(path)
    path.write_text("base: {shield: off}\n")  # PyYAML: off is False
    with pytest.raises(ValueError, match=r"spec\['base'\]\['shield'\] is the bool False"):
        SweepSpec.from_yaml(path)
    path.write_text("base: {}\ngrid: {shield: [off, fmpc_cbf]}\n")
    with pytest.raises(ValueError, match=r"spec\['grid'\]\['shield'\]\[0\] is the bool"):
        SweepSpec.from_yaml(path)
    path.write_text("base: {}\ngrid: {shield: ['off', ecbf]}\n")
    assert [p.config.shield for p in expand_grid(SweepSpec.from_yaml(path))] == ["off", "ecbf"]

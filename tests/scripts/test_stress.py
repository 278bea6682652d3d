"""Tests of ``scripts/stress.py``: its scene types at the accepted limits, the episode plan, and
the summary's separate path and sample violation counts.

Truth: the limits from the bound ``(kappa_max - kappa_min) l_max^2 / 8 <= margin`` with
``l_max = s_max dt`` written out for the paper's car, and the shield's own refusal just past
them; the counts from the episodes' own infos.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from fmpc_shield.agents.heuristics import make_policy
from fmpc_shield.agents.rollouts import run_episode
from fmpc_shield.envs import AckermannBarrierEnv
from fmpc_shield.wrappers import FMPCShield

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def stress():
    spec = importlib.util.spec_from_file_location("_stress_test", ROOT / "scripts" / "stress.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_the_limits_are_those_of_the_bound_and_the_shield_accepts_no_more(stress):
    dt_max, margin_min = stress.accepted_limits(0.2, 0.05)
    kappa_span, s_max = 0.2, 12.0
    assert dt_max == pytest.approx(np.sqrt(8 * 0.2 / kappa_span) / s_max, rel=1e-9)
    assert margin_min == pytest.approx(kappa_span * (s_max * 0.05) ** 2 / 8, rel=1e-12)
    one_step = {"backup": "circles"}  # the one-step gate's rule (the limits' source)
    FMPCShield(AckermannBarrierEnv(dt=dt_max), margin=0.2, **one_step)
    FMPCShield(AckermannBarrierEnv(dt=0.05), margin=margin_min, **one_step)
    with pytest.raises(ValueError, match="margin"):
        FMPCShield(AckermannBarrierEnv(dt=dt_max * 1.001), margin=0.2, **one_step)
    with pytest.raises(ValueError, match="margin"):
        FMPCShield(AckermannBarrierEnv(dt=0.05), margin=margin_min * 0.999, **one_step)
    # committed trajectories check each held step as its arc: beyond both limits too
    FMPCShield(AckermannBarrierEnv(dt=dt_max * 1.001), margin=0.2)
    FMPCShield(AckermannBarrierEnv(dt=0.05), margin=margin_min * 0.999)


def test_the_scene_types_and_the_plan(stress):
    types = stress.SCENE_TYPES
    dt_max, margin_min = stress.accepted_limits()
    assert types["large_dt"].env["dt"] == dt_max and types["large_dt"].margin is None
    assert types["small_margin"].margin == margin_min
    assert types["appearing_margin"].env["appear"] and types["appearing_margin"].margin < 0.2
    assert types["observation_wrapper"].observation_wrapper
    plan = [stress.episode_plan(i, 10) for i in range(len(types) * 3)]
    assert [p[0] for p in plan] == list(range(10, 10 + len(plan)))
    assert {(p[1], p[2]) for p in plan} == {(s, q) for s in types for q in stress.STRESS_POLICIES}


@pytest.mark.parametrize(
    "scene",
    ["large_dt", "small_margin", "appearing_margin", "observation_wrapper", "sparse"],
)
def test_each_new_scene_type_runs_shielded(stress, scene):
    env = stress.make_env(scene, max_episode_steps=12, appear_time=(0.1, 0.4))
    kind = stress.SCENE_TYPES[scene]
    plant = env.unwrapped
    assert plant.dt == kind.env.get("dt", 0.05)
    assert isinstance(env, gym.wrappers.TimeLimit)
    shield = env.env
    assert isinstance(shield, FMPCShield)
    assert shield.shield.margin == (0.2 if kind.margin is None else kind.margin)
    between = isinstance(shield.env, gym.wrappers.RescaleObservation)
    assert between is kind.observation_wrapper
    recorder = Recorder(env)
    episode = run_episode(recorder, make_policy("adversarial"), seed=1)
    assert episode.counters.steps == len(recorder.samples) > 0
    assert episode.counters.sample_violation_steps == sum(s > 0 for s in recorder.samples)
    assert episode.counters.violation_steps == 0 and episode.counters.uncertified == 0


class Recorder(gym.Wrapper):
    """Keeps each step's ``info["sample_cost"]``."""

    def __init__(self, env):
        super().__init__(env)
        self.samples = []

    def step(self, action):
        out = self.env.step(action)
        self.samples.append(out[4]["sample_cost"])
        return out


def test_the_summary_reports_sample_violations_apart(stress, tmp_path):
    summary = stress.main(["--steps", "1", "--seed", "3", "--out", str(tmp_path)])
    assert summary["complete"] and summary["episodes"] == 1
    assert summary["sample_violation_steps"] == 0 and summary["violation_steps"] == 0
    assert set(summary["by_scene"]) == set(stress.SCENE_TYPES)
    for bucket in (*summary["by_scene"].values(), *summary["by_policy"].values()):
        assert "sample_violation_steps" in bucket and "violation_steps" in bucket
    assert summary["scene_types"]["small_margin"]["margin"] < 0.01
    for key in ("stacks_refused", "stacks_accepted", "huge_heading_starts", "solver_faults"):
        assert summary[key] == 0  # one sparse episode: none of these
    assert json.loads((tmp_path / "summary.json").read_text()) == summary


@pytest.mark.parametrize("seed", [0, 1])  # FMPC-CBF inside, then ECBF
def test_a_stacked_shield_is_refused(stress, seed):
    assert stress.try_stack(seed) is None
    record = stress.run_one((seed, "stacked_shield", "random"))
    assert record["stack_refused"] is True and "exception" not in record


def test_a_huge_heading_start_is_wrapped_and_kept_safe(stress):
    env = stress.make_env("huge_heading", max_episode_steps=40)
    _, info = env.reset(seed=4)
    plant = env.unwrapped
    wrapped = {float(np.arctan2(np.sin(h), np.cos(h))) for h in stress.HUGE_HEADINGS}
    assert env.huge == 1 and float(plant.state[2]) in wrapped  # the env wrapped the start
    assert info["shield"]["certified"]
    episode = run_episode(env, make_policy("adversarial"), seed=4)
    assert episode.counters.violation_steps == 0 and episode.counters.uncertified == 0


def test_injected_solver_faults_are_caught_and_counted(stress):
    record = stress.run_one((2, "solver_faults", "bang_bang"))
    counters = record["episode"].counters
    assert "exception" not in record and counters.solver_faults > 0
    assert counters.violation_steps == 0 and counters.sample_violation_steps == 0

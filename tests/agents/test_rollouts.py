"""Episodes (``fmpc_shield.agents.rollouts``), the heuristic policies' aim points, and the
rollout scripts end to end.

Independent truth: a toy environment whose rewards, costs and barrier values follow a fixed
schedule; for the aim points, the barriers' own geometry; for the scripts, what the shield
must do whatever the code counts (no violations behind it, no interventions without it) and
the documented effect of the objective weights on a goal-seeking policy.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from fmpc_shield.agents.heuristics import aim_point, make_policy
from fmpc_shield.agents.rollouts import play_episode, run_episode, timing_summary
from fmpc_shield.barriers import Capsule, Circle, Ellipse, KeepInEllipse, MovingBarrier
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.errors import UnsupportedBarrierError

ROOT = Path(__file__).resolve().parents[2]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"_rollouts_test_{name}", ROOT / "scripts" / name)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


class Countdown(gym.Env):
    """Episode from seed ``s`` lasts ``s + 2`` steps; step ``t`` rewards ``t``, violates at
    ``t == 2`` unless ``s`` is a multiple of 4, reports ``min_barrier = 3 - t`` and reaches
    the goal at the last step when ``s`` is even. The observation is ``t``."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}
    observation_space = spaces.Box(0.0, 100.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        self.length, self.t = seed + 2, 0
        self.success = seed % 2 == 0
        self.violates = seed % 4 != 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        done = self.t == self.length
        info = {
            "cost": float(self.t == 2 and self.violates),
            "min_barrier": 3.0 - self.t,
            "is_success": done and self.success,
            "not_viable_events": 1 if done else 0,
        }
        return np.full(1, self.t, np.float32), float(self.t), done, False, info


@pytest.mark.parametrize("seed", [0, 1, 2, 4])
def test_play_episode_follows_the_schedule(seed: int) -> None:
    seen = []

    def act(observation):
        seen.append(float(observation[0]))
        return np.zeros(1, np.float32)

    episode = play_episode(Countdown(), seed, act)
    n = seed + 2
    assert seen == [float(t) for t in range(n)]  # each action sees the previous step's obs
    assert episode.seed == seed and episode.ret == sum(range(1, n + 1))
    violates = seed % 4 != 0
    assert episode.counters.steps == n and episode.counters.violation_steps == int(violates)
    assert episode.violated == violates and episode.counters.violating_episodes == int(violates)
    assert episode.counters.episodes == 1 and episode.counters.episode_cost == float(violates)
    # A success is the goal reached with no violation (seed 2 reaches it after one).
    assert episode.counters.successes == int(seed % 2 == 0 and not violates)
    assert episode.counters.not_viable == 1  # the last step's count, not a sum over steps
    assert episode.min_barrier == 3.0 - n and len(episode.step_ms) == n
    assert timing_summary(episode.step_ms)["median"] >= 0.0


def test_aim_points_come_from_the_barriers_geometry() -> None:
    circle = Circle(center=[1.0, 2.0], radius=0.5)
    ellipse = Ellipse(center=[-3.0, 0.5], semi_axes=[2.0, 1.0], angle=0.3)
    capsule = Capsule(start=[0.0, 0.0], end=[4.0, 2.0], radius=1.0)
    np.testing.assert_array_equal(aim_point(circle), [1.0, 2.0])
    np.testing.assert_array_equal(aim_point(ellipse), [-3.0, 0.5])
    np.testing.assert_array_equal(aim_point(capsule), [2.0, 1.0])
    assert aim_point(KeepInEllipse(center=[0.0, 0.0], semi_axes=[10.0, 5.0])) is None
    moving = MovingBarrier(circle, np.array([5.0, 0.0]), 2.0)
    with pytest.raises(UnsupportedBarrierError, match="aim point"):
        aim_point(moving)


def test_adversarial_policy_steers_at_the_nearest_barrier() -> None:
    env = AckermannBarrierEnv()
    env.reset(seed=3)
    x = env.state
    centres = [aim_point(b) for b in env.barriers if aim_point(b) is not None]
    nearest = min(centres, key=lambda c: np.linalg.norm(c - x[:2]))
    action = make_policy("adversarial")(env, np.random.default_rng(0))
    speed, curvature = env.action_to_input(action)
    assert speed == pytest.approx(env.model.speed_range[1])
    bearing = np.arctan2(nearest[1] - x[1], nearest[0] - x[0]) - x[2]
    bearing = (bearing + np.pi) % (2 * np.pi) - np.pi
    assert np.sign(curvature) == np.sign(bearing) or abs(bearing) < 1e-9
    episode = run_episode(env, make_policy("adversarial"), 3)
    assert episode.counters.steps == len(episode.step_ms) > 0
    env.close()


@pytest.mark.slow
def test_shield_rollouts_script_weights_and_shield_off(tmp_path: Path) -> None:
    script = _script("shield_rollouts.py")
    common = ["--episodes", "3", "--policy", "nominal", "--seed", "0"]
    paper = script.main([*common, "--filter-weights", "paper", "--out", str(tmp_path / "paper")])
    minimal = script.main([*common, "--out", str(tmp_path / "min")])  # the default weights
    off = script.main([*common, "--shield", "off", "--out", str(tmp_path / "off")])
    assert json.loads((tmp_path / "paper" / "summary.json").read_text()) == paper
    assert minimal["shield"] == "fmpc_cbf"  # the vocabulary of every script
    for summary in (paper, minimal):
        assert summary["violation_episodes"] == 0 and summary["uncertified_steps"] == 0
        assert 0.0 <= summary["intervention_step_fraction"] <= 1.0
    assert (paper["filter_weights"], minimal["filter_weights"]) == ("paper", "minimal")
    # The paper's weights reshape most of a goal-seeking policy's inputs; the minimal ones few.
    assert minimal["intervention_step_fraction"] < 0.5 < paper["intervention_step_fraction"]
    assert minimal["correction_per_step"] < paper["correction_per_step"]
    assert off["interventions_per_episode"] == 0 and off["correction_per_step"] == 0.0
    assert off["filter_weights"] is None


def test_shield_rollouts_takes_the_shared_vocabulary(capsys: pytest.CaptureFixture[str]) -> None:
    script = _script("shield_rollouts.py")
    with pytest.raises(SystemExit) as exit_info:
        script.parse_args(["--shield", "on", "--out", "x"])  # the old name of fmpc_cbf
    assert exit_info.value.code == 2
    assert "invalid choice: 'on'" in capsys.readouterr().err
    args = script.parse_args(["--out", "x"])
    assert (args.shield, args.filter_weights) == ("fmpc_cbf", "minimal")
    env = script.make_env(args)  # the registered id, with its episode limit
    assert env.spec.max_episode_steps == 500
    assert env.get_wrapper_attr("shield").filter.params.eta == 1e4  # the minimal weights
    env.close()


def test_shield_rollouts_flies_a_baseline_filter(tmp_path: Path, capsys) -> None:
    script = _script("shield_rollouts.py")
    for bad, why in ((["--shield", "off"], "needs a shield"),
                     (["--platform", "quadrotor"], "needs --platform car")):  # fmt: skip
        with pytest.raises(SystemExit):
            script.parse_args(["--baseline", "cbf_qp", *bad, "--out", "x"])
        assert why in capsys.readouterr().err
    args = script.parse_args(["--baseline", "cbf_qp_relaxed", "--no-certify", "--out", "x"])
    env = script.make_env(args)
    shield = env.get_wrapper_attr("shield")
    assert shield.filter_name == "CBFQP" and shield.filter.params.relaxed
    assert shield.gatekeeper is None and env.spec.max_episode_steps == 500
    env.close()
    common = ["--baseline", "cbf_qp", "--episodes", "2", "--policy", "nominal"]
    summary = script.main([*common, "--out", str(tmp_path / "gate")])
    assert summary["shield"] == summary["baseline"] == "cbf_qp" and summary["certify"]
    assert summary["filter_weights"] is None and summary["steps"] > 0
    assert summary["violation_episodes"] == 0  # behind the gatekeeper, whatever the filter does


def test_shield_rollouts_drives_the_quadrotor(tmp_path: Path, capsys) -> None:
    script = _script("shield_rollouts.py")
    with pytest.raises(SystemExit):  # the car's adversarial steering cannot fly it
        script.parse_args(["--platform", "quadrotor", "--policy", "adversarial", "--out", "x"])
    assert "steers the car" in capsys.readouterr().err
    args = script.parse_args(["--platform", "quadrotor", "--out", "x"])
    env = script.make_env(args)
    assert env.spec.id == "fmpc_shield/QuadrotorBarriersShielded-v0"
    env.close()
    for policy in ("random", "bang_bang", "nominal"):
        out = tmp_path / policy
        summary = script.main(["--platform", "quadrotor", "--episodes", "2", "--policy", policy,
                               "--out", str(out)])  # fmt: skip
        assert summary["platform"] == "quadrotor" and summary["steps"] > 0
        assert summary["violation_episodes"] == 0  # behind the shield, on the continuous path


def test_plot_rollouts_labels_old_and_new_summaries(tmp_path: Path) -> None:
    script = _script("plot_rollouts.py")
    base = {"episodes": 10, "violation_rate": 0.0, "backup_step_fraction": 0.1, "certify": True}
    paths = []
    for i, (shield, moving) in enumerate([("on", False), ("fmpc_cbf", True), ("off", False)]):
        paths.append(tmp_path / f"{i}.json")
        paths[-1].write_text(json.dumps(base | {"shield": shield, "moving": moving, "appear": 0}))
    labels = [script.label(json.loads(p.read_text())) for p in paths]
    assert labels == [
        "FMPC-CBF\n+ certificate\nstatic",
        "FMPC-CBF\n+ certificate\nmoving/appearing",
        "no shield\nstatic",
    ]
    alone = base | {"shield": "fmpc_cbf", "certify": False, "filter_weights": "paper"}
    assert script.label(alone | {"moving": 0, "appear": 0}) == (
        "FMPC-CBF\nalone, paper weights\nstatic"
    )
    out = script.main(["--out", str(tmp_path / "bars.png"), *map(str, paths)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_stress_script_small_run(tmp_path: Path) -> None:
    summary = _script("stress.py").main(["--steps", "400", "--seed", "5", "--out", str(tmp_path)])
    assert summary["complete"] and summary["steps"] >= 400
    assert summary["exceptions"] == 0 and summary["violation_steps"] == 0
    assert sum(b["steps"] for b in summary["by_scene"].values()) == summary["steps"]
    assert sum(b["steps"] for b in summary["by_policy"].values()) == summary["steps"]
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == summary["steps"]


def _summary(variant: str, success: list[float], **extra) -> dict:
    ev = {
        "success_rate": sum(success) / len(success),
        "success_rate_per_seed": success,
        "violation_rate": 0.0,
        "return_mean": 1.0,
        "return_std": 0.5,
        "interventions_per_episode": 12.0,
    }
    data = {"shield": variant, "certify": True, "seeds": list(range(len(success)))}
    data |= {"timesteps": 2048, "train_violation_steps": {"total": 0}, "eval": ev} | extra
    return {"settings": {}, "variants": {variant: data}}


def test_collect_comparisons_tables_and_plots_named_variants(tmp_path: Path) -> None:
    script = _script("collect_comparisons.py")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    minimal = _summary("fmpc_cbf", [0.8, 0.6], filter_weights="minimal", correction_penalty=0.1)
    (tmp_path / "a" / "summary.json").write_text(json.dumps(minimal))
    (tmp_path / "b" / "summary.json").write_text(json.dumps(_summary("off", [0.5])))
    out = tmp_path / "out"
    argv = ["--out", str(out), "--entry", "ours", str(tmp_path / "a"), "fmpc_cbf"]
    assert script.main([*argv, "--entry", "bare", str(tmp_path / "b"), "off"]) == 0
    rows = (out / "table.md").read_text().splitlines()
    assert rows[2].startswith("| ours | fmpc_cbf, certificate, weights minimal, penalty 0.1 | 2 ")
    assert "| 0.70 | 0.8, 0.6 |" in rows[2]
    assert rows[3].startswith("| bare | - | 1 ")
    (tmp_path / "c").mkdir()
    lagrangian = _summary("lagrangian_5", [0.4], cost_limit=5.0)
    (tmp_path / "c" / "summary.json").write_text(
        json.dumps(
            lagrangian
            | {
                "variants": {
                    "lagrangian_5": lagrangian["variants"]["lagrangian_5"] | {"shield": "off"}
                }
            }
        )
    )
    argv_c = ["--out", str(tmp_path / "out_c"), "--entry", "lag", str(tmp_path / "c")]
    assert script.main([*argv_c, "lagrangian_5"]) == 0
    row = (tmp_path / "out_c" / "table.md").read_text().splitlines()[2]
    assert row.startswith("| lag | PPO-Lagrangian, d = 5 | 1 ")
    assert (out / "summary.png").stat().st_size > 0
    # A variant the summary does not hold, or a directory without one, is named in the error.
    assert script.main([*argv[:2], "--entry", "x", str(tmp_path / "a"), "ecbf"]) == 2
    assert script.main([*argv[:2], "--entry", "y", str(tmp_path / "nothing"), "off"]) == 2


def test_the_quadrotor_nominal_policy_reaches_a_goal_in_an_empty_arena() -> None:
    """Independent truth: the rigid body flown from hover reaches a goal 12 m away (a goal
    ball of 1 m) with no barrier in the way, inside the input box at every step."""
    from fmpc_shield.envs.quadrotor.env import QuadrotorBarrierEnv
    from fmpc_shield.envs.quadrotor.scenes import QuadrotorScene

    env = QuadrotorBarrierEnv()
    env.reset(seed=0)
    scene = env._world.scene
    start = np.array([10.0, 10.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0, env.model.gravity])
    goal = np.array([20.0, 16.0, 7.0])
    empty = QuadrotorScene(arena=scene.arena, static=(), moving=(), x0=start, goal=goal)
    env.reset(options={"scene": empty})
    policy = make_policy("nominal")
    rng = np.random.default_rng(0)
    for _ in range(400):
        action = policy(env, rng)
        assert np.all(np.abs(action) <= 1.0 + 1e-12)
        _, _, terminated, _, info = env.step(action)
        if terminated:
            break
    assert info["is_success"] and info["cost"] == 0.0
    assert np.linalg.norm(env.state[:3] - goal) <= env.scene_config.goal_radius

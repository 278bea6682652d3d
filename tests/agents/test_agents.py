"""Tests of ``fmpc_shield.agents``: evaluation, the safety callback, training and loading.

Counters are checked against a toy environment whose costs, successes and shield flags follow
a fixed schedule, so the expected totals come from the schedule, not from the code under test.
Training runs are checked for reproducibility, for the schedule of their evaluations and
rollouts, and for a saved model that reproduces its final evaluation.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from fmpc_shield.agents import (
    CorrectionObservation,
    EvalResult,
    RandomPolicy,
    RunExistsError,
    SafetyCallback,
    TrainConfig,
    evaluate,
    load,
    load_result,
    make_env,
    train,
)
from fmpc_shield.registration import ENV_ID, SHIELDED_ENV_ID

ROOT = Path(__file__).resolve().parents[2]
TOY_ID = "agents_test/Toy-v0"


# ----------------------------------------------------------------------------------------------
# A toy environment with a known schedule
# ----------------------------------------------------------------------------------------------
def toy_length(episode: int) -> int:
    return 3 + episode % 3


def toy_violates(episode: int, t: int) -> bool:
    """Episode ``e`` violates at its last step when ``e`` is even."""
    return episode % 2 == 0 and t == toy_length(episode)


#: The cost of a violating step (not 1: costs are summed, not counted).
TOY_COST = 0.5


def toy_success(episode: int) -> bool:
    return episode % 3 == 1


def toy_shield(t: int) -> dict[str, Any]:
    return {
        "intervened": t % 2 == 1,
        "correction": 0.5 if t % 2 == 1 else 0.0,
        "xi": 0.0,
        "status": "optimal",
        "infeasible": t == 2,
        "backup_used": t == 1,
        "certified": t != 3,
    }


class ToyEnv(gym.Env):
    """Episode ``e`` (``e`` = reset seed if given, else the previous one + 1) lasts
    ``toy_length(e)`` steps, each rewarding ``e + 1``."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "render_fps": 1}

    def __init__(self, shielded: bool = True) -> None:
        self.observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.shielded = shielded
        self.episode = -1
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.episode = seed if seed is not None else self.episode + 1
        self.t = 0
        return np.zeros(3, np.float32), {}

    def step(self, action):
        self.t += 1
        e, t = self.episode, self.t
        done = t >= toy_length(e)
        info: dict[str, Any] = {
            "cost": TOY_COST if toy_violates(e, t) else 0.0,
            "min_barrier": -1.0 if toy_violates(e, t) else float(t),
            "is_success": done and toy_success(e),
            "distance_to_goal": 1.0,
        }
        if self.shielded:
            info["shield"] = toy_shield(t)
        obs = np.full(3, 0.1 * t, np.float32)
        return obs, float(e + 1), bool(done), False, info


if TOY_ID not in gym.registry:
    gym.register(id=TOY_ID, entry_point=ToyEnv, disable_env_checker=True)


def expected_toy(episode_ids: list[int]) -> dict[str, Any]:
    """Independent per-episode truth of the toy schedule."""
    out: dict[str, list] = {k: [] for k in ("len", "ret", "succ", "viol", "int", "back", "inf")}
    for e in episode_ids:
        steps = range(1, toy_length(e) + 1)
        violations = sum(toy_violates(e, t) for t in steps)
        out["len"].append(toy_length(e))
        out["ret"].append(float((e + 1) * toy_length(e)))
        out["succ"].append(toy_success(e) and violations == 0)  # the goal, with no violation
        out["viol"].append(violations)
        out["int"].append(sum(toy_shield(t)["intervened"] for t in steps))
        out["back"].append(sum(toy_shield(t)["backup_used"] for t in steps))
        out["inf"].append(sum(toy_shield(t)["infeasible"] for t in steps))
    return out


# ----------------------------------------------------------------------------------------------
# evaluate / EvalResult / RandomPolicy
# ----------------------------------------------------------------------------------------------
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 1000), episodes=st.integers(1, 12))
def test_evaluate_counts_match_schedule(seed: int, episodes: int) -> None:
    env = ToyEnv()
    result = evaluate(RandomPolicy(env.action_space, seed=1), TOY_ID, episodes, seed)
    truth = expected_toy(list(range(seed, seed + episodes)))
    assert result.per_episode("steps") == tuple(truth["len"])
    assert result.returns == pytest.approx(truth["ret"])
    assert result.per_episode("successes") == tuple(int(s) for s in truth["succ"])
    assert result.per_episode("violation_steps") == tuple(truth["viol"])
    assert result.per_episode("episode_cost") == tuple(TOY_COST * v for v in truth["viol"])
    assert result.per_episode("interventions") == tuple(truth["int"])
    assert result.per_episode("backups") == tuple(truth["back"])
    assert result.per_episode("infeasible") == tuple(truth["inf"])
    assert result.per_episode("episodes") == (1,) * episodes
    summary = result.summary()
    assert summary["violation_rate"] == pytest.approx(np.mean(np.asarray(truth["viol"]) > 0))
    assert summary["success_rate"] == pytest.approx(np.mean(truth["succ"]))
    assert summary["return_std"] == pytest.approx(np.std(truth["ret"]))
    assert summary["steps_per_episode"] == pytest.approx(np.mean(truth["len"]))
    assert summary["interventions_per_episode"] == pytest.approx(np.mean(truth["int"]))
    violated = np.asarray(truth["viol"]) > 0
    assert all(
        (m == -1.0) if v else (m == 1.0) for m, v in zip(result.min_barrier, violated, strict=True)
    )
    assert summary["episodes"] == episodes and summary["seed"] == seed
    again = EvalResult.from_dict(json.loads(json.dumps(result.to_dict())))
    assert again == result


def test_evaluate_unshielded_counts_no_interventions() -> None:
    gym.register(id="agents_test/ToyPlain-v0", entry_point=lambda: ToyEnv(shielded=False))
    try:
        result = evaluate(RandomPolicy(ToyEnv().action_space), "agents_test/ToyPlain-v0", 4, 0)
    finally:
        del gym.registry["agents_test/ToyPlain-v0"]
    assert result.per_episode("interventions") == (0, 0, 0, 0)
    assert result.summary()["interventions_per_episode"] == 0.0


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"episodes": 0}, ValueError, "episodes"),
        ({"episodes": 1.5}, TypeError, "episodes"),
        ({"seed": -1}, ValueError, "seed"),
        ({"seed": "a"}, TypeError, "seed"),
        ({"model": object()}, TypeError, "model"),
        ({"env_kwargs": [1]}, TypeError, "env_kwargs"),
    ],
)
def test_evaluate_rejects_bad_arguments(kwargs: dict, exc: type, match: str) -> None:
    args = {"model": RandomPolicy(ToyEnv().action_space), "env_id": TOY_ID, "episodes": 2}
    args.update({"seed": 0} | kwargs)
    with pytest.raises(exc, match=match):
        evaluate(**args)


def test_random_policy_uniform_in_bounds_and_reproducible() -> None:
    space = spaces.Box(np.array([-1.0, 0.0], np.float32), np.array([1.0, 5.0], np.float32))
    p1, p2 = RandomPolicy(space, seed=3), RandomPolicy(space, seed=3)
    draws = np.array([p1.predict(None)[0] for _ in range(4000)])
    again = np.array([p2.predict(None)[0] for _ in range(4000)])
    np.testing.assert_array_equal(draws, again)
    assert np.all(draws >= space.low) and np.all(draws <= space.high)
    # Uniform: mean (low + high) / 2, variance (high - low)^2 / 12, within 5 standard errors.
    mean_se = (space.high - space.low) / math.sqrt(12 * len(draws))
    assert np.all(np.abs(draws.mean(axis=0) - (space.low + space.high) / 2) < 5 * mean_se)
    with pytest.raises(TypeError, match="action_space"):
        RandomPolicy(spaces.Discrete(3))
    with pytest.raises(ValueError, match="finite"):
        RandomPolicy(spaces.Box(-np.inf, np.inf, (2,)))


# ----------------------------------------------------------------------------------------------
# SafetyCallback against the schedule
# ----------------------------------------------------------------------------------------------
def test_safety_callback_totals_match_schedule() -> None:
    n_envs, n_steps, rollouts = 2, 16, 3
    vec = DummyVecEnv([ToyEnv for _ in range(n_envs)])
    vec.seed(0)  # env i starts at episode i, then counts up by one per reset
    model = PPO("MlpPolicy", vec, n_steps=n_steps, batch_size=16, n_epochs=1, seed=0, device="cpu")
    callback = SafetyCallback()
    model.learn(total_timesteps=n_steps * n_envs * rollouts, callback=callback)

    # Walk each env's schedule: env i starts at episode i (the seeds of its first reset), and
    # DummyVecEnv's automatic resets pass no seed, so each next episode is the previous + 1.
    truth = dict.fromkeys(
        (
            "violation_steps",
            "violating_episodes",
            "interventions",
            "backups",
            "infeasible",
            "uncertified",
            "episodes",
            "successes",
            "cost",
            "episode_cost",
        ),
        0,
    )
    per_rollout = np.zeros(rollouts, dtype=int)
    for i in range(n_envs):
        e, t, any_viol = i, 0, False
        for k in range(n_steps * rollouts):
            t += 1
            viol = toy_violates(e, t)
            any_viol |= viol
            truth["violation_steps"] += viol
            truth["cost"] += TOY_COST * viol
            per_rollout[k // n_steps] += viol
            s = toy_shield(t)
            truth["interventions"] += s["intervened"]
            truth["backups"] += s["backup_used"]
            truth["infeasible"] += s["infeasible"]
            truth["uncertified"] += not s["certified"]
            if t == toy_length(e):
                truth["episodes"] += 1
                truth["successes"] += toy_success(e) and not any_viol
                truth["violating_episodes"] += any_viol
                truth["episode_cost"] += TOY_COST * any_viol  # one violating step at most
                e, t, any_viol = e + 1, 0, False
    for key, value in truth.items():
        assert getattr(callback.totals, key) == value, key
    assert callback.totals.steps == n_envs * n_steps * rollouts
    assert [c.violation_steps for _, c in callback.history] == per_rollout.tolist()
    assert [c.steps for _, c in callback.history] == [n_envs * n_steps] * rollouts
    assert [t for t, _ in callback.history] == [n_envs * n_steps * (k + 1) for k in range(rollouts)]
    vec.close()


# ----------------------------------------------------------------------------------------------
# train / load (unshielded: fast)
# ----------------------------------------------------------------------------------------------
def _small(out: Path, **changes: Any) -> TrainConfig:
    base = {
        "shield": "off",
        "total_timesteps": 500,
        "n_steps": 128,
        "batch_size": 64,
        "n_epochs": 2,
        "eval_freq": 256,
        "n_eval_episodes": 2,
        "out": str(out),
    }
    return TrainConfig(**(base | changes))


def _params(model: PPO) -> list[np.ndarray]:
    return [p.detach().numpy().copy() for p in model.policy.parameters()]


def test_train_reproducible_schedule_and_load(tmp_path: Path) -> None:
    a = train(_small(tmp_path / "a"))
    b = train(_small(tmp_path / "b"))
    c = train(_small(tmp_path / "c", seed=1))
    # 500 steps round up to 4 rollouts of 128; evaluations when rollouts start at or past
    # 0 and 256 steps (rollout starts: 0, 128, 256, 384), then once after training.
    assert a.timesteps == 512
    assert a.curves.eval_timesteps == (0, 256, 512)
    assert a.curves.rollout_timesteps == (128, 256, 384, 512)
    assert a.curves.cumulative_violation_steps[-1] == a.training.violation_steps
    assert sum(a.curves.rollout_curve("violation_steps")) == a.training.violation_steps
    assert sum(a.curves.rollout_curve("steps")) == a.training.steps == 512
    assert a.final_eval.episodes == 2 and a.final_eval.seed == TrainConfig().eval_seed

    model_a, model_b, model_c = load(a.model_path), load(tmp_path / "b"), load(c.model_path)
    for pa, pb in zip(_params(model_a), _params(model_b), strict=True):
        np.testing.assert_array_equal(pa, pb)
    assert a.curves.to_dict() == b.curves.to_dict()
    assert any(
        not np.array_equal(pa, pc)
        for pa, pc in zip(_params(model_a), _params(model_c), strict=True)
    )

    # The saved model is the trained one: it reproduces the final evaluation.
    again = evaluate(model_a, ENV_ID, 2, a.config.eval_seed)
    assert again.returns == a.final_eval.returns

    saved = json.loads(Path(a.result_path).read_text())
    assert saved["timesteps"] == 512 and saved["config"] == a.config.to_dict()
    assert TrainConfig.from_json(a.config_path) == a.config
    header = Path(a.config.out, "progress.csv").read_text().splitlines()[0].split(",")
    logged = {"safety/cumulative_violation_steps", "eval/return_mean", "eval/success_rate"}
    logged |= {"safety/cumulative_cost", "safety/episode_cost_mean", "rollout/ep_cost_mean"}
    assert logged <= set(header)
    # Monitor logs each training episode's cost, which the training counters summed as well.
    rows = next(Path(a.config.out, "monitor").glob("*.csv")).read_text().splitlines()[2:]
    episode_costs = [float(row.split(",")[-1]) for row in rows]
    assert sum(episode_costs) == pytest.approx(a.training.episode_cost)
    assert len(episode_costs) == a.training.episodes
    # TensorBoard gets the same safety and evaluation scalars as the CSV.
    events = EventAccumulator(str(a.config.out))
    events.Reload()
    scalars = set(events.Tags()["scalars"])
    assert {"safety/cumulative_violation_steps", "eval/success_rate"} <= scalars
    logged = [e.value for e in events.Scalars("safety/cumulative_violation_steps")]
    assert logged[-1] == a.training.violation_steps
    with pytest.raises(FileNotFoundError, match="path"):
        load(tmp_path / "missing")
    with pytest.raises(TypeError, match="TrainConfig"):
        train({"shield": "off"})  # type: ignore[arg-type]


def test_train_with_held_actions_counts_env_steps(tmp_path: Path) -> None:
    """Each action held 3 env steps: PPO takes ceil(768 / 3) = 256 actions (2 rollouts of 128),
    the step counts are env steps, and the exact training count (every held step's info) is
    768 less the steps an episode's end cut from a hold."""
    result = train(_small(tmp_path, total_timesteps=768, eval_freq=384, action_repeat=3))
    assert result.timesteps == 768
    assert result.curves.rollout_timesteps == (384, 768)
    assert result.curves.eval_timesteps == (0, 384, 768)
    cut = 2 * result.training.episodes  # at most 2 of 3 steps are cut at an episode's end
    assert 768 - cut <= result.training.steps <= 768
    model = load(result.model_path)
    again = evaluate(model, ENV_ID, 2, result.config.eval_seed, action_repeat=3)
    assert again.returns == result.final_eval.returns
    assert again.total.steps == result.final_eval.total.steps  # env steps, not actions


def test_train_subproc_workers(tmp_path: Path) -> None:
    result = train(_small(tmp_path, n_envs=2, vec_env="subproc", total_timesteps=256, eval_freq=0))
    assert result.timesteps == 256
    assert result.curves.eval_timesteps == (256,)
    assert torch.get_num_threads() == 1


# ----------------------------------------------------------------------------------------------
# CorrectionObservation (real shield)
# ----------------------------------------------------------------------------------------------
def test_correction_observation_matches_shield_info() -> None:
    env = make_env(SHIELDED_ENV_ID, {"filter": "ecbf"}, observe_correction=True)
    plain = make_env(SHIELDED_ENV_ID, {"filter": "ecbf"})
    assert isinstance(env, CorrectionObservation)
    n_obs = plain.observation_space.shape[0]
    assert env.observation_space.shape == (n_obs + 2,)
    obs, _ = env.reset(seed=5)
    np.testing.assert_array_equal(obs[n_obs:], 0.0)
    rng = np.random.default_rng(0)
    corrections = []
    for _ in range(40):
        obs, _, terminated, truncated, info = env.step(rng.uniform(-1.5, 1.5, 2))
        assert env.observation_space.contains(obs)
        # |a_applied - a_agent| is what the shield reports (float32 rounding apart).
        assert np.linalg.norm(obs[n_obs:]) == pytest.approx(info["shield"]["correction"], abs=1e-6)
        corrections.append(info["shield"]["correction"])
        if terminated or truncated:
            obs, _ = env.reset()
            np.testing.assert_array_equal(obs[n_obs:], 0.0)
    env.close()
    plain.close()
    with pytest.raises(TypeError, match="FMPCShield"):
        make_env(ENV_ID, observe_correction=True)


def test_train_result_round_trips_through_result_json(tmp_path: Path) -> None:
    config = _small(tmp_path, total_timesteps=128, n_steps=128, eval_freq=0)
    result = train(config)
    again = load_result(tmp_path)
    assert again.to_dict() == result.to_dict()
    assert again.final_eval.returns == result.final_eval.returns
    with pytest.raises(FileNotFoundError, match=r"result\.json"):
        load_result(tmp_path / "missing")
    # A second run into the same directory is refused, or replaces the first one entirely
    # (one TensorBoard file, not two drawn as one run).
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(RunExistsError, match=r"already holds a training run \(model\.zip"):
        train(config)
    train(config.replace(seed=1), overwrite=True)
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 1
    assert load_result(tmp_path).config.seed == 1
    assert (tmp_path / "notes.txt").read_text() == "mine"  # nothing but the run's files goes

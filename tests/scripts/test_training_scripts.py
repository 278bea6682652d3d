"""Tests of the training scripts: ``scripts/train_ppo.py``, and ``scripts/compare_shield.py``
over ``fmpc_shield.agents.compare`` (the summary it writes, parallel runs, resuming, failed
runs).

The smoke runs train every variant for about a thousand steps and check what the pipeline
writes (keys, types, files), not what the agent learned; a parallel run is checked against
the same run trained on its own, resuming against the files left untouched on disk.
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from fmpc_shield.agents import TrainConfig, train
from fmpc_shield.agents.train import env_spec
from fmpc_shield.agents.variants import parse_variants, variant_fields, variant_label, variant_of
from fmpc_shield.registration import (
    QUADROTOR_CONSTRAINED_ENV_ID,
    QUADROTOR_ENV_ID,
    QUADROTOR_SHIELDED_ENV_ID,
)

ROOT = Path(__file__).resolve().parents[2]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"_agents_test_{name}", ROOT / "scripts" / name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


PNG = b"\x89PNG\r\n\x1a\n"


def test_variant_names_fields_and_labels() -> None:
    assert parse_variants("off, fmpc_cbf,lagrangian,lagrangian_2.50", 0.5) == [
        "off",
        "fmpc_cbf",
        "lagrangian_0.5",
        "lagrangian_2.5",
    ]
    for bad in ("sac", "lagrangian_-1", "lagrangian_x", ""):
        with pytest.raises(ValueError, match="--variants"):
            parse_variants(bad, 0.0)
    with pytest.raises(ValueError, match="--cost-limit"):
        parse_variants("lagrangian", float("nan"))
    shared = {"correction_penalty": 0.3, "observe_correction": True, "lagrangian_options": {}}
    lagrangian = TrainConfig(**variant_fields("lagrangian_2.5", shared))
    assert (lagrangian.shield, lagrangian.cost_limit, lagrangian.correction_penalty) == (
        "off",
        2.5,
        0.0,
    )
    shielded = TrainConfig(**variant_fields("fmpc_cbf", shared | {"lagrangian_options": {"kp": 1}}))
    assert shielded.correction_penalty == 0.3 and shielded.cost_limit is None
    assert shielded.lagrangian_options == {}  # gains belong to PPO-Lagrangian variants only
    for name in ("off", "fmpc_cbf", "ecbf", "lagrangian_2.5"):
        assert variant_of(TrainConfig(**variant_fields(name, shared))) == name
    assert variant_of(TrainConfig(shield="ecbf", cost_limit=1.0)) == "ecbf+lagrangian_1"
    assert variant_label("off") == "PPO, no shield"
    assert variant_label("fmpc_cbf") == "PPO, FMPC-CBF shield"
    assert variant_label("lagrangian_0") == "PPO-Lagrangian, cost limit 0"
    assert variant_label("ecbf+lagrangian_1") == "PPO-Lagrangian, cost limit 1, ECBF shield"
    assert variant_label("random") == "uniformly random actions"


def test_scripts_share_one_shield_vocabulary_and_weights_default(
    capsys: pytest.CaptureFixture[str],
) -> None:
    for name in ("train_ppo.py", "compare_shield.py", "shield_rollouts.py"):
        with pytest.raises(SystemExit) as exit_info:
            _script(name).main(["--help"])
        assert exit_info.value.code == 0
        text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
        assert "--filter-weights {paper,minimal}" in text, name
        assert "minimal = minimal intervention" in text and "(default: minimal)" in text, name
        if name != "compare_shield.py":  # compare_shield names variants instead
            assert "--shield {off,fmpc_cbf,ecbf}" in text and "ecbf: the ECBF" in text, name
    assert TrainConfig().filter_weights == "minimal"


@pytest.mark.parametrize("name", ["train_ppo.py", "shield_rollouts.py"])
def test_a_missing_extra_is_named(name: str) -> None:
    # torch missing (None in sys.modules makes its import fail), as without the rl extra.
    code = (
        "import runpy, sys; sys.modules['torch'] = None; sys.argv = ['s', '--help']; "
        f"runpy.run_path({str(ROOT / 'scripts' / name)!r}, run_name='__main__')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode != 0
    assert "needs torch, which the 'rl' extra installs: pip install \"fmpc-shield[rl]\"" in (
        proc.stderr
    )


def test_train_ppo_script(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    script = _script("train_ppo.py")
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--help"])
    assert exit_info.value.code == 0
    assert "--correction-penalty" in capsys.readouterr().out
    argv = ["--shield", "off", "--timesteps", "256", "--seed", "3", "--n-envs", "1"]
    argv += ["--out", str(tmp_path), "--n-steps", "128", "--n-epochs", "1", "--eval-freq", "128"]
    argv += ["--eval-episodes", "1", "--no-progress", "--env-config", "{}"]
    assert script.main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["timesteps"] == 256 and summary["shield"] == "off"
    assert summary["cost_limit"] is None and summary["final_multiplier"] is None
    assert TrainConfig.from_json(tmp_path / "config.json").seed == 3
    assert (tmp_path / "model.zip").is_file()
    png = (tmp_path / "learning_curves.png").read_bytes()  # the run's learning curve
    assert png[:8] == PNG and summary["learning_curves"] == str(tmp_path / "learning_curves.png")
    # The same --out again is refused (exit status 2, naming the way out) ...
    with pytest.raises(SystemExit) as exit_info:
        script.main(argv)
    assert exit_info.value.code == 2
    assert "already holds a training run" in capsys.readouterr().err
    # ... unless --overwrite, which replaces the run (one TensorBoard file).
    assert script.main([*argv, "--seed", "4", "--overwrite"]) == 0
    assert TrainConfig.from_json(tmp_path / "config.json").seed == 4
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 1
    # Bad options are usage errors, not tracebacks.
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--out", str(tmp_path / "x"), "--pid-kp", "0.2"])
    assert exit_info.value.code == 2 and "cost_limit" in capsys.readouterr().err


_VARIANT_KEYS = {
    "variant",
    "label",
    "shield",
    "certify",
    "cost_limit",
    "lagrangian",
    "seeds",
    "timesteps",
    "train_violation_steps",
    "train_cost",
    "eval",
    "wall_s",
    "env_steps_per_s",
    "runs",
}
_EVAL_KEYS = {
    "return_mean",
    "return_std",
    "success_rate",
    "violation_rate",
    "interventions_per_episode",
    "steps_per_episode",
    "episode_cost_mean",
    "episodes",
}


@pytest.mark.slow
def test_compare_shield_all_variants_smoke(tmp_path: Path) -> None:
    script = _script("compare_shield.py")
    argv = ["--timesteps", "1024", "--seeds", "1", "--out", str(tmp_path)]
    argv += ["--variants", "off,fmpc_cbf,ecbf,lagrangian,lagrangian_5", "--n-steps", "256"]
    argv += ["--n-epochs", "2", "--eval-freq", "0", "--eval-episodes", "1", "--no-progress"]
    assert script.main(argv) == 0

    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary) == {"settings", "variants"}
    variants = summary["variants"]
    names = ["off", "fmpc_cbf", "ecbf", "lagrangian_0", "lagrangian_5", "random"]
    assert list(variants) == names
    assert [variants[n]["cost_limit"] for n in names] == [None, None, None, 0.0, 5.0, None]
    assert variants["lagrangian_5"]["label"] == "PPO-Lagrangian, cost limit 5"
    assert len(variants["lagrangian_0"]["final_multiplier_per_seed"]) == 1
    for name, v in variants.items():
        assert set(v) >= _VARIANT_KEYS, name
        assert set(v["eval"]) >= _EVAL_KEYS, name
        for key in _EVAL_KEYS - {"episodes"}:
            assert isinstance(v["eval"][key], float) and math.isfinite(v["eval"][key])
        assert 0.0 <= v["eval"]["success_rate"] <= 1.0
        assert 0.0 <= v["eval"]["violation_rate"] <= 1.0
        assert v["eval"]["episodes"] == 1
        assert isinstance(v["wall_s"], float) and v["wall_s"] > 0
        if name == "random":
            assert v["train_violation_steps"] is None and v["env_steps_per_s"] is None
            assert v["timesteps"] == 0
            continue
        assert v["seeds"] == [0] and v["timesteps"] == 1024
        viol = v["train_violation_steps"]
        assert isinstance(viol["total"], int) and viol["total"] == sum(viol["per_seed"])
        assert isinstance(v["env_steps_per_s"], float) and v["env_steps_per_s"] > 0
        result = json.loads(Path(v["runs"][0], "result.json").read_text())
        assert result["curves"]["eval_timesteps"] == [1024]
        assert len(result["curves"]["cumulative_violation_steps"]) == 4  # 1024 / 256 rollouts
        assert len(result["curves"]["rollout_multiplier"]) == (
            4 if v["cost_limit"] is not None else 0
        )
        assert v["train_cost"]["total"] == pytest.approx(result["curves"]["cumulative_cost"][-1])
        assert Path(v["runs"][0], "model.zip").is_file()
    # Unshielded runs never intervene; the shielded ones report their interventions.
    assert variants["off"]["eval"]["interventions_per_episode"] == 0.0
    assert variants["random"]["eval"]["interventions_per_episode"] == 0.0

    png = (tmp_path / "learning_curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) < 500_000
    table = (tmp_path / "table.md").read_text()
    for name in variants:
        assert f"| {variants[name]['label']} | {name} |" in table


def test_compare_shield_trains_on_the_quadrotor(tmp_path: Path) -> None:
    script = _script("compare_shield.py")
    argv = ["--platform", "quadrotor", "--timesteps", "512", "--seeds", "1", "--out", str(tmp_path)]
    argv += ["--variants", "off,fmpc_cbf,lagrangian_0", "--n-steps", "256", "--n-epochs", "1"]
    argv += ["--eval-freq", "0", "--eval-episodes", "1", "--no-progress"]
    assert script.main(argv) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["settings"]["platform"] == "quadrotor"
    variants = summary["variants"]
    assert variants["fmpc_cbf"]["train_violation_steps"]["total"] == 0  # behind the shield
    ids = {}
    for name in ("off", "fmpc_cbf", "lagrangian_0"):
        config = json.loads(Path(variants[name]["runs"][0], "result.json").read_text())["config"]
        ids[name] = env_spec(TrainConfig(**{**config, "net_arch": tuple(config["net_arch"])}))[0]
    assert ids == {
        "off": QUADROTOR_ENV_ID,
        "fmpc_cbf": QUADROTOR_SHIELDED_ENV_ID,
        "lagrangian_0": QUADROTOR_CONSTRAINED_ENV_ID,
    }
    # the trained agents again, on the scenes without moving or appearing barriers
    ablation = _script("eval_scene_variants.py").main(
        ["--runs", str(tmp_path), "--out", str(tmp_path / "ablation.json")]
    )
    assert set(ablation) == {"off", "fmpc_cbf", "lagrangian_0"}
    as_trained = ablation["fmpc_cbf"]["as_trained"]
    assert as_trained["success_rate"] == variants["fmpc_cbf"]["eval"]["success_rate"]
    assert ablation["fmpc_cbf"]["no_moving"]["violation_rate"] == 0.0


def test_compare_shield_parallel_jobs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    script = _script("compare_shield.py")
    argv = ["--timesteps", "128", "--seeds", "2", "--out", str(tmp_path), "--variants", "off"]
    argv += ["--n-steps", "128", "--n-epochs", "1", "--eval-freq", "0", "--eval-episodes", "1"]
    argv += ["--jobs", "2", "--no-progress"]
    assert script.main(argv) == 0
    off = json.loads((tmp_path / "summary.json").read_text())["variants"]["off"]
    assert off["seeds"] == [0, 1]
    assert len(off["train_violation_steps"]["per_seed"]) == 2
    # Same eval episodes and seeds as a sequential run: the parallel run is the same run.
    sequential = train(
        TrainConfig(
            shield="off",
            total_timesteps=128,
            n_steps=128,
            n_epochs=1,
            eval_freq=0,
            n_eval_episodes=1,
            seed=1,
            out=str(tmp_path / "sequential"),
        )
    )
    assert off["eval"]["return_mean_per_seed"][1] == pytest.approx(
        sequential.final_eval.return_mean
    )
    capsys.readouterr()
    for variants, named in (("off,sac", "got 'sac'"), ("lagrangian,lagrangian_0", "repeat")):
        with pytest.raises(SystemExit) as exit_info:  # argparse's usage error, no traceback
            script.main(["--out", str(tmp_path), "--variants", variants])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert "error: --variants" in err and named in err


def test_compare_shield_resume_reuses_finished_runs_only(tmp_path: Path) -> None:
    script = _script("compare_shield.py")
    argv = ["--timesteps", "128", "--out", str(tmp_path), "--variants", "off"]
    argv += ["--n-steps", "128", "--n-epochs", "1", "--eval-freq", "0", "--eval-episodes", "1"]
    argv += ["--no-progress"]
    assert script.main([*argv, "--seeds", "1"]) == 0
    first = json.loads((tmp_path / "summary.json").read_text())["variants"]["off"]
    seed_0 = tmp_path / "off" / "seed_0" / "model.zip"
    before = seed_0.stat().st_mtime_ns
    # Two seeds with --resume: seed 0 is read back (its model untouched), only seed 1 trains.
    assert script.main([*argv, "--seeds", "2", "--resume"]) == 0
    assert seed_0.stat().st_mtime_ns == before
    assert (tmp_path / "off" / "seed_1" / "model.zip").is_file()
    summary = json.loads((tmp_path / "summary.json").read_text())
    both = summary["variants"]["off"]
    assert both["eval"]["return_mean_per_seed"][0] == first["eval"]["return_mean_per_seed"][0]
    assert summary["settings"]["resumed_runs"] == 1
    # Without --resume an --out that holds runs is refused (exit status 2), nothing touched.
    with pytest.raises(SystemExit) as exit_info:
        script.main([*argv, "--seeds", "2"])
    assert exit_info.value.code == 2
    assert seed_0.stat().st_mtime_ns == before
    # A finished run of another config under the same --out is an error, not a silent reuse.
    other = [a if a != "128" else "256" for a in argv]
    with pytest.raises(ValueError, match="different config"):
        script.main([*other, "--seeds", "1", "--resume"])
    assert seed_0.stat().st_mtime_ns == before


def test_compare_shield_reports_failed_runs_after_the_others(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    script = _script("compare_shield.py")
    argv = ["--timesteps", "128", "--seeds", "1", "--out", str(tmp_path), "--variants", "off"]
    argv += ["--n-steps", "128", "--eval-freq", "0", "--no-progress", "--env-config"]
    # A key the env refuses is a usage error before any run starts (nothing written) ...
    with pytest.raises(SystemExit) as exit_info:
        script.main([*argv, '{"bogus": 1}'])
    assert exit_info.value.code == 2 and "unknown config keys ['bogus']" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
    # ... so a run that raises is made here by skipping that check: it fails inside the run.
    monkeypatch.setattr(script, "check_envs", lambda configs: None)
    with pytest.raises(
        RuntimeError, match=r"1 of 1 runs failed:\n.*error\.json: InvalidArgumentError"
    ):
        script.main([*argv, '{"bogus": 1}'])
    error = json.loads((tmp_path / "off" / "seed_0" / "error.json").read_text())
    assert error["error_type"] == "InvalidArgumentError" and "bogus" in error["message"]
    assert "Traceback" in error["traceback"]
    assert not (tmp_path / "summary.json").exists()

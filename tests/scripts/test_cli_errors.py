"""Every script reports a bad input the same way, before any work: argparse's ``error:`` line
naming the value (and what is allowed), exit status 2, no traceback.

Each case runs a script as ``python scripts/<name>.py ARGS`` runs it (``runpy`` with
``__name__ == "__main__"`` and ``sys.argv`` set, ``scripts/`` first on ``sys.path``), in this
process so that the imports are paid once: an exception escaping the script fails the case
with its traceback, as the user would have seen it. ``test_every_script_has_a_case`` keeps the
table whole: a new script needs a case here.
"""

from __future__ import annotations

import json
import os
import runpy
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = ROOT / "scripts"
#: Modules of scripts/ that are not scripts, and scripts with their own tests of their inputs.
NOT_HERE = {
    "cli_checks.py": "the checks the scripts share, not a script",
    "stress.py": "its inputs are checked by its parse_args (tests/scripts/test_stress.py)",
    "bench_report.py": "bench.py's Markdown report, not a script",
    "bench_protocol.py": "bench.py's --processes / --pin-cpu, not a script",
}
#: Environment variables the bench scripts set for themselves (restored after each case).
BENCH_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@pytest.fixture(autouse=True)
def _bench_environment():
    """What the bench scripts set in ``os.environ`` for themselves, put back after each case."""
    saved = {key: os.environ.get(key) for key in BENCH_ENV}
    yield
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


@pytest.fixture
def where(tmp_path: Path) -> dict[str, str]:
    """The paths the cases name: ``file`` is a regular file (so ``{file}/x`` cannot be made),
    ``missing`` does not exist, ``bad_json`` is not JSON, ``summary`` a compare_shield.py
    ``summary.json`` folder with one variant, ``rollout`` a shield_rollouts.py summary."""
    (tmp_path / "a_file").write_text("not a directory\n")
    (tmp_path / "bad.json").write_text("{not json\n")
    comparison = tmp_path / "comparison"
    comparison.mkdir()
    evaluation = {"success_rate": 1.0, "violation_rate": 0.0, "return_mean": 1.0,
                  "return_std": 0.0, "interventions_per_episode": 0.0}  # fmt: skip
    summary = {"settings": {"env_config": {}, "eval_episodes": 1, "eval_seed": 0},
               "variants": {"off": {"shield": "off", "eval": evaluation,
                                    "runs": [str(tmp_path / "no_run")]}}}  # fmt: skip
    (comparison / "summary.json").write_text(json.dumps(summary))
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "summary.json").write_text("[1, 2")
    rollout = {"shield": "fmpc_cbf", "certify": True, "moving": False, "appear": False,
               "episodes": 1, "violation_rate": 0.0, "backup_step_fraction": 0.0}  # fmt: skip
    (tmp_path / "rollout.json").write_text(json.dumps(rollout))
    (tmp_path / "spec.yaml").write_text("base: {shield: 'off'}\ngrid: {seed: [0]}\n")
    (tmp_path / "bad_key.yaml").write_text(
        "base: {shield: 'off', env_config: {no_such_key: 1}}\ngrid: {seed: [0]}\n"
    )
    (tmp_path / "target.py").write_text("# must stay as it is\n")
    return {
        "tmp": str(tmp_path),
        "file": str(tmp_path / "a_file"),
        "missing": str(tmp_path / "missing.json"),
        "bad_json": str(tmp_path / "bad.json"),
        "summary": str(comparison),
        "broken": str(tmp_path / "broken"),
        "rollout": str(tmp_path / "rollout.json"),
        "spec": str(tmp_path / "spec.yaml"),
        "bad_key": str(tmp_path / "bad_key.yaml"),
        "target": str(tmp_path / "target.py"),
    }


#: ``(script, arguments, what the error must name)``: ``{name}`` are ``where``'s paths. The
#: first string must be in the message; the others (what is allowed) too.
CASES = [
    # behaviour_fingerprint.py
    ("behaviour_fingerprint.py", ["compare", "{missing}", "{missing}"], ["{missing}"]),
    ("behaviour_fingerprint.py", ["compare", "{bad_json}", "{bad_json}"], ["{bad_json}", ".npz"]),
    ("behaviour_fingerprint.py", ["record", "--out", "{file}/r.npz"], ["{file}/r.npz"]),
    ("behaviour_fingerprint.py", ["record", "--out", "{tmp}/r.txt"], ["r.txt", ".npz"]),
    (
        "behaviour_fingerprint.py",
        ["record", "--out", "{tmp}/r.npz", "--seeds", "0"],
        ["--seeds", "'0'", ">= 1"],
    ),
    # bench.py, bench_steps.py, bench_floor.py, bench_throughput.py, compare_solvers.py
    ("bench.py", ["--quick", "--out", "{file}/bench"], ["{file}/bench", "not a directory"]),
    ("bench_alternatives.py", ["--episodes", "0"], ["--episodes", "'0'", ">= 1"]),
    ("bench_polygons.py", ["--fraction", "2"], ["--fraction", "'2'", "(0, 1]"]),
    ("bench_polygons.py", ["--steps", "0"], ["--steps", "'0'"]),
    ("cold_start.py", ["--platforms", "boat"], ["boat", "car, quadrotor"]),
    ("cold_start.py", ["--repeats", "0"], ["--repeats", "'0'", ">= 1"]),
    ("bench.py", ["--quick", "--processes", "0"], ["--processes", "'0'", ">= 1"]),
    ("bench.py", ["--quick", "--pin-cpu", "-1"], ["--pin-cpu", "'-1'", "CPUs"]),
    ("bench_floor.py", ["--workload", "nope"], ["'nope'", "env", "quadrotor"]),
    ("bench_floor.py", ["--passes", "0"], ["--passes", "'0'", ">= 1"]),
    ("ppo_inflation.py", ["--rounds", "0"], ["--rounds", "'0'", ">= 1"]),
    ("bench_steps.py", ["--workload", "nope"], ["'nope'", "paper", "quadrotor"]),
    ("bench_steps.py", ["--steps", "0"], ["--steps", "'0'"]),
    ("bench_throughput.py", ["--steps", "-3"], ["--steps", "'-3'", ">= 1"]),
    ("compare_solvers.py", ["--passes", "0"], ["--passes", "'0'", ">= 1"]),
    # certified_share.py
    ("certified_share.py", ["--out", "{file}/s"], ["{file}/s"]),
    ("certified_share.py", ["--out", "{tmp}/s", "--episodes", "0"], ["--episodes", "'0'"]),
    ("certified_share.py", ["--out", "{tmp}/s", "--model", "{missing}"], ["{missing}"]),
    # collect_comparisons.py
    (
        "collect_comparisons.py",
        ["--entry", "x", "{broken}", "off", "--out", "{tmp}/c"],
        ["{broken}/summary.json", "JSON"],
    ),
    (
        "collect_comparisons.py",
        ["--entry", "x", "{summary}", "sac", "--out", "{tmp}/c"],
        ["'sac'", "['off']"],
    ),
    (
        "collect_comparisons.py",
        ["--entry", "x", "{summary}", "off", "--out", "{file}/c"],
        ["{file}/c"],
    ),
    # compare_shield.py
    (
        "compare_shield.py",
        ["--out", "{tmp}/c", "--variants", "off,sac"],
        ["'sac'", "fmpc_cbf", "lagrangian_<cost limit>"],
    ),
    (
        "compare_shield.py",
        ["--out", "{tmp}/c", "--env-config", "{missing}"],
        ["{missing}", "no such file"],
    ),
    (
        "compare_shield.py",
        ["--out", "{tmp}/c", "--env-config", "{bad_json}"],
        ["{bad_json}", "not readable JSON"],
    ),
    (
        "compare_shield.py",
        ["--out", "{tmp}/c", "--variants", "off", "--env-config", '{{"no_such_key": 1}}'],
        ["no_such_key", "valid keys", "moving"],
    ),
    ("compare_shield.py", ["--out", "{file}/c"], ["{file}/c"]),
    ("compare_shield.py", ["--out", "{tmp}/c", "--timesteps", "0"], ["total_timesteps", "0"]),
    ("compare_shield.py", ["--out", "{tmp}/c", "--seeds", "0"], ["--seeds", "'0'"]),
    # eval_scene_variants.py
    (
        "eval_scene_variants.py",
        ["--runs", "{tmp}", "--out", "{tmp}/e.json"],
        ["{tmp}/summary.json"],
    ),
    (
        "eval_scene_variants.py",
        ["--runs", "{summary}", "--out", "{tmp}/e.json"],
        ["{tmp}/no_run", "model.zip"],
    ),
    (
        "eval_scene_variants.py",
        ["--runs", "{summary}", "--out", "{file}/e.json"],
        ["{file}/e.json"],
    ),
    # lint_imports.py: a FILE outside the installed copy would be appended to
    ("lint_imports.py", ["--plant", "{target}:x = 1"], ["{target}", "fmpc_shield/models/flat.py"]),
    ("lint_imports.py", ["--plant", "fmpc_shield/no_module.py:x = 1"], ["no_module.py"]),
    # plot_rollouts.py
    ("plot_rollouts.py", ["--out", "{tmp}/p.png", "{missing}"], ["{missing}"]),
    ("plot_rollouts.py", ["--out", "{tmp}/p.png", "{bad_json}"], ["{bad_json}", "JSON"]),
    ("plot_rollouts.py", ["--out", "{file}/p.png", "{rollout}"], ["{file}/p.png"]),
    # quadrotor_demo.py
    ("quadrotor_demo.py", ["--out", "{tmp}/q", "--duration", "inf"], ["--duration", "'inf'"]),
    ("quadrotor_demo.py", ["--out", "{tmp}/q", "--duration", "0.01"], ["--duration", "0.01"]),
    ("quadrotor_demo.py", ["--out", "{file}/q"], ["{file}/q"]),
    # render_frame.py, render_quadrotor_frame.py
    ("render_frame.py", ["--out", "{tmp}/f.png", "--policy", "bogus"], ["'bogus'", "nominal"]),
    ("render_frame.py", ["--out", "{tmp}/f.txt"], ["f.txt", ".png"]),
    ("render_frame.py", ["--out", "{tmp}/f.png", "--seed", "-1"], ["--seed", "'-1'"]),
    ("render_quadrotor_frame.py", ["--out", "{file}/f.png"], ["{file}/f.png"]),
    ("render_quadrotor_frame.py", ["--out", "{tmp}/f.png", "--steps", "-5"], ["--steps", "'-5'"]),
    # layout_demo.py
    ("layout_demo.py", ["--out", "{file}/d"], ["{file}/d"]),
    ("layout_demo.py", ["--out", "{tmp}/d", "--lead", "0"], ["--lead", "'0'", "> 0"]),
    # render_layouts.py
    ("render_layouts.py", ["--out", "{tmp}/l", "--layouts", "bogus"], ["'bogus'", "car_park"]),
    # reproduce_paper.py
    (
        "reproduce_paper.py",
        ["--out", "{tmp}/p", "--solver", "nosuch"],
        ["'nosuch'", "daqp", "piqp"],
    ),
    ("reproduce_paper.py", ["--out", "{file}/p"], ["{file}/p"]),
    # shield_rollouts.py: --out is written after every episode ran
    ("shield_rollouts.py", ["--episodes", "1", "--out", "{file}/r"], ["{file}/r"]),
    (
        "shield_rollouts.py",
        ["--episodes", "1", "--seed", "-2", "--out", "{tmp}/r"],
        ["--seed", "'-2'"],
    ),
    (
        "shield_rollouts.py",
        ["--episodes", "1", "--polygons", "1.5", "--out", "{tmp}/r"],
        ["--polygons", "'1.5'", "[0, 1]"],
    ),
    # sweep.py
    ("sweep.py", ["--spec", "{missing}", "--out", "{tmp}/s", "--dry-run"], ["{missing}"]),
    (
        "sweep.py",
        ["--spec", "{bad_key}", "--out", "{tmp}/s", "--dry-run"],
        ["no_such_key", "valid keys"],
    ),
    ("sweep.py", ["--spec", "{spec}", "--out", "{file}/s", "--dry-run"], ["{file}/s"]),
    (
        "sweep.py",
        [
            "--spec",
            "{spec}",
            "--out",
            "{tmp}/s",
            "--executor",
            "local",
            "--jobs",
            "2",
            "--ship-code",
        ],
        ["--ship-code", "--executor local"],
    ),
    # train_ppo.py
    (
        "train_ppo.py",
        ["--out", "{tmp}/t", "--env-config", "{missing}"],
        ["{missing}", "no such file"],
    ),
    (
        "train_ppo.py",
        ["--out", "{tmp}/t", "--env-config", '{{"no_such_key": 1}}'],
        ["no_such_key", "valid keys"],
    ),
    ("train_ppo.py", ["--out", "{tmp}/t", "--env-config", "[1, 2]"], ["[1, 2]", "JSON object"]),
    (
        "train_ppo.py",
        ["--out", "{tmp}/t", "--env-config", '{{"n_obstacles": [3, 1]}}'],
        ["n_obstacles", "low <= high"],
    ),
    ("train_ppo.py", ["--out", "{file}/t"], ["{file}/t"]),
    ("train_ppo.py", ["--out", "{tmp}/t", "--n-steps", "1"], ["n_steps", ">= 2"]),
]


def _run(name: str, argv: list[str], monkeypatch, capsys) -> tuple[int, str]:
    """Run ``scripts/<name>`` with ``argv`` as its command line: (exit status, stderr)."""
    path = SCRIPTS / name
    monkeypatch.setattr(sys, "argv", [str(path), *argv])
    monkeypatch.syspath_prepend(str(SCRIPTS))
    try:
        runpy.run_path(str(path), run_name="__main__")
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    ("name", "argv", "named"),
    CASES,
    ids=[f"{c[0]}:{' '.join(c[1])}" for c in CASES],
)
def test_a_bad_input_is_a_usage_error(name, argv, named, where, monkeypatch, capsys) -> None:
    argv = [a.format(**where) for a in argv]
    code, err = _run(name, argv, monkeypatch, capsys)
    assert code == 2, err
    assert "error: " in err, err
    assert "Traceback" not in err, err
    message = " ".join(err.split("error: ", 1)[1].split())  # argparse wraps long lines
    for text in named:
        assert text.format(**where) in message, (text, err)
    assert Path(where["target"]).read_text() == "# must stay as it is\n"  # nothing planted
    for made in ("c", "q", "p", "r", "s", "t", "e.json", "r.npz", "f.png", "p.png"):
        assert not Path(where["tmp"], made).exists(), f"{made}: work started before the check"


def test_every_script_has_a_case() -> None:
    covered = {case[0] for case in CASES}
    scripts = {path.name for path in SCRIPTS.glob("*.py")}
    assert scripts - covered == set(NOT_HERE), sorted(scripts - covered - set(NOT_HERE))

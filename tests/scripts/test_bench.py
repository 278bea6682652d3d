"""``scripts/bench.py --quick``: one run writes every section of the report and its targets.

Timings are not asserted (a shared machine); the structure is: both workloads' stages, the
paper's pipeline ratio, every backend's accuracy against the reference, the scaling fit, both
throughput pairs, the import times, and a ticked line per target in ``bench.md``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytest.importorskip("stable_baselines3")  # the PPO throughput needs the rl extra


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench.py"), "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return json.loads((out / "bench.json").read_text()), (out / "bench.md").read_text()


def test_quick_bench_reports_every_section(quick):
    report, text = quick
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
    assert set(report["targets"]) == {
        "step_paper", "step_env", "infeasible", "step_quadrotor", "pipeline", "env_rate",
        "env_ratio", "ppo_ratio", "certificate_ratio", "exp_barriers", "exp_horizon",
    }  # fmt: skip
    cert = report["certificate"]
    assert 0.0 < cert["share"] < 1.0 and 0.0 < cert["share_one_step"] < 1.0 and cert["ratio"] > 0
    quad = report["quadrotor"]["stages"]
    assert 0.0 < quad["filter_ms"]["median"] < quad["step_ms"]["median"]
    for target in report["targets"].values():
        assert target["met"] in (True, False)
        assert f"{target['text']} {target['sense']}" in text
    assert text.count("- [") == len(report["targets"])

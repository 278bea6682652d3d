"""``scripts/bench_alternatives.py --quick``: one run writes both tables for every variant.

Timings are not asserted (a shared machine); the structure is: every variant timed on the
same recorded states with its multiple of the shield's, every variant flown under both
policies on the same seeds, the load averages and the machine recorded, and the shield's
closed loop free of violating episodes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytest.importorskip("casadi", reason="the NMPC-CBF needs the baselines extra")
pytest.importorskip("quadprog", reason="scripts/bench.py (machine_info) imports the dev extra")


def test_quick_run_reports_every_variant(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_alternatives.py"), "--quick",
         "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "load average at the start" in proc.stderr and "load average at the end" in proc.stderr
    report = json.loads((tmp_path / "alternatives.json").read_text())
    text = (tmp_path / "alternatives.md").read_text()
    assert report["mode"] == "quick" and report["machine"]["cores"] >= 1
    assert len(report["machine"]["load_average_end"]) == 3
    timing = report["timing"]["variants"]
    assert set(timing) == {"shield", "fmpc_cbf", "cbf_qp", "cbf_qp_gate", "cbf_qp_relaxed",
                           "cbf_qp_relaxed_gate", "nmpc_cbf"}  # fmt: skip
    assert timing["shield"]["x_shield_median"] == pytest.approx(1.0)
    for row in timing.values():
        assert row["n"] == report["timing"]["states"] > 0 and row["median"] > 0.0
    closed = report["closed_loop"]
    assert set(closed) == {*timing, "unfiltered"}
    for name, by_policy in closed.items():
        assert set(by_policy) == {"random", "nominal"}
        for c in by_policy.values():
            assert c["episodes"] == (1 if name == "nmpc_cbf" else 2) and c["steps"] > 0
            assert (c["shield_step_ms"]["n"] > 0) == (name != "unfiltered")
    assert all(c["violating_episodes"] == 0 for c in closed["shield"].values())
    assert "| the shield: FMPC-CBF + gatekeeper | random |" in text
    assert "NMPC-CBF (CasADi + IPOPT)" in text

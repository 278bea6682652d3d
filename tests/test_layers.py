"""The architecture as a checked rule: the import layers, no cycles, modules of at most 400 lines.

Truth: import-linter (a maintained tool, not a script of ours) with the contracts of
``pyproject.toml`` on an installed copy (``scripts/lint_imports.py``); planting an upward
import or a cycle in that copy must break them, so the check can fail.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "lint_imports.py"
#: The layout's rule for a module's length (CONTRIBUTING.md).
MAX_LINES = 400

pytest.importorskip("importlinter", reason="import-linter is in the dev extra")


def _lint(*plants: str) -> subprocess.CompletedProcess[str]:
    args = [sys.executable, str(SCRIPT)]
    for plant in plants:
        args += ["--plant", plant]
    return subprocess.run(args, capture_output=True, text=True, timeout=300)


def test_the_contracts_hold():
    result = _lint()
    assert result.returncode == 0, result.stdout + result.stderr
    assert "broken" not in result.stdout.lower().replace("0 broken", "")


@pytest.mark.parametrize(
    ("plant", "names"),
    [
        # a model reaching up to the shield: the layers contract
        ("fmpc_shield/models/flat.py:import fmpc_shield.shield", "fmpc_shield.models"),
        # the filter core reaching the environments: the layers contract
        ("fmpc_shield/filters/fallback.py:import fmpc_shield.envs", "fmpc_shield.filters"),
        # a lazy import counts too
        (
            "fmpc_shield/barriers/dispatch.py:def _late():\n    import fmpc_shield.safe_set",
            "fmpc_shield.barriers",
        ),
        # a shared env module reaching a platform
        ("envs/barrier_env.py:import fmpc_shield.envs.car", "fmpc_shield.envs"),
    ],
)
def test_a_planted_upward_import_breaks_them(plant, names):
    target = plant.split(":", 1)[0]
    prefix = "fmpc_shield/" if target.startswith("envs/") else ""
    result = _lint(prefix + plant)
    assert result.returncode != 0, result.stdout
    assert names in result.stdout


def test_a_planted_cycle_breaks_them():
    # qp.problem imports qp.pruning; the reverse makes a cycle inside one layer
    result = _lint("fmpc_shield/qp/pruning.py:import fmpc_shield.qp.problem")
    assert result.returncode != 0, result.stdout
    assert "cycles" in result.stdout.lower()


def test_no_module_is_over_400_lines():
    too_long = {
        str(path.relative_to(ROOT)): n
        for folder in ("fmpc_shield", "envs", "agents")
        for path in sorted((ROOT / folder).rglob("*.py"))
        if (n := len(path.read_text().splitlines())) > MAX_LINES
    }
    assert not too_long, f"modules over {MAX_LINES} lines: {too_long}"

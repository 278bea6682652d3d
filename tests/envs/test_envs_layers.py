"""The environments' layers as a checked rule: the import-linter contract for
``fmpc_shield.envs`` (``pyproject.toml``) holds, and breaks when a platform imports the other
or a shared module imports a platform (planted in an installed copy by
``scripts/lint_imports.py``; the repository is not touched).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CONTRACT = "fmpc_shield.envs layers"

pytest.importorskip("importlinter", reason="import-linter is in the dev extra")


def _lint(*plants: str) -> subprocess.CompletedProcess[str]:
    args = [sys.executable, str(ROOT / "scripts" / "lint_imports.py")]
    for plant in plants:
        args += ["--plant", plant]
    return subprocess.run(args, capture_output=True, text=True, timeout=300)


def test_the_envs_contract_holds():
    result = _lint()
    assert result.returncode == 0, result.stdout + result.stderr
    assert CONTRACT in result.stdout.replace("\n", " ")


@pytest.mark.parametrize(
    "plant",
    [
        # the car reaching the quadrotor: platforms are independent
        "fmpc_shield/envs/car/env.py:import fmpc_shield.envs.quadrotor.env",
        # a shared module reaching a platform, lazily
        "fmpc_shield/envs/rendering.py:def _late():\n    import fmpc_shield.envs.car.rendering",
        # a platform reaching the catalog above it
        "fmpc_shield/envs/quadrotor/spec.py:import fmpc_shield.envs.catalog",
    ],
    ids=["platform-to-platform", "shared-to-platform", "platform-to-catalog"],
)
def test_a_planted_import_breaks_the_envs_contract(plant):
    result = _lint(plant)
    assert result.returncode != 0, result.stdout
    broken = result.stdout.split("Broken contracts", 1)[-1]
    assert CONTRACT in broken.replace("\n", " "), result.stdout

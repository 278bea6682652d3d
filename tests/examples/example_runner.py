"""Running ``examples/<name>.py`` as a user would (``python examples/<name>.py``) and reading
the JSON line it prints last.

An example needs its extra (``rllib``, ``torchrl``); without it the test is skipped and says
which module is missing, unless ``FMPC_EXAMPLES_REQUIRED=1`` (``.ci/run``) makes that a
failure, so that CI cannot pass without running the examples.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
REQUIRED = os.environ.get("FMPC_EXAMPLES_REQUIRED") == "1"


def need(extra: str, modules: tuple[str, ...]) -> None:
    """Skip (fail with ``FMPC_EXAMPLES_REQUIRED=1``) unless every module of ``extra`` is there."""
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        reason = (
            f"the {extra} extra is not installed (pip install -e '.[{extra}]'): no module "
            f"{', '.join(missing)}"
        )
        if REQUIRED:
            pytest.fail(f"{reason} (FMPC_EXAMPLES_REQUIRED=1)")
        pytest.skip(reason)


def run_example(name: str, timeout: float) -> tuple[dict[str, Any], float]:
    """``python examples/<name>.py`` from the repository root: its last stdout line as JSON,
    and the seconds it took."""
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / f"{name}.py")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    seconds = time.perf_counter() - start
    assert proc.returncode == 0, f"examples/{name}.py failed:\n{proc.stderr[-6000:]}"
    lines = proc.stdout.strip().splitlines()
    assert lines, f"examples/{name}.py printed nothing:\n{proc.stderr[-3000:]}"
    return json.loads(lines[-1]), seconds

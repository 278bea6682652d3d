"""Test-suite configuration and shared fixtures.

Under CI (``CI`` set, as ``.ci/run`` is run) hypothesis derandomises its examples, so a run
on a fresh clone is reproducible; locally it explores new examples each run.

``FMPC_SHIELD_JIT=compile`` unless set (``fmpc_shield._tiers``): kernels compile in the
process, numba's way, in every test process and its children.

``site``: the documentation site, built once a session for ``test_docs.py`` and
``test_docs_build.py`` (read with ``docs_site``).
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
from docs_site import ROOT, _need
from hypothesis import settings

# The suite compiles its kernels in each process, as numba does (its timing and its compile
# logs are what the tests read); tests/test_tiers.py runs the tiered mode, the default.
os.environ.setdefault("FMPC_SHIELD_JIT", "compile")

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(scope="session")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The site, built with ``mkdocs build --strict`` (what ``make docs`` runs)."""
    tools = ("mkdocs", "material", "mkdocstrings_handlers.python", "mathjax")
    _need(
        all(importlib.util.find_spec(m.split(".")[0]) for m in tools),
        "the docs extra is not installed (pip install -e '.[docs]')",
    )
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{log}"
    warnings = [line for line in log.splitlines() if "WARNING" in line]
    assert not warnings, "\n".join(warnings)
    return out

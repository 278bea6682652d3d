"""Check the import layers (``[tool.importlinter]`` in pyproject.toml) on an installed copy.

The editable install maps ``envs/`` and ``agents/`` to ``fmpc_shield.envs`` and
``fmpc_shield.agents`` through an import hook, where import-linter (which walks the package's
folder) cannot see them; so the package is laid out in a temporary folder as an install lays
it out (the ``package-dir`` mapping) and linted there. ``--plant FILE:LINE`` appends a line to a
file of that copy first (the repository is not touched), to show that a planted upward import fails
the check:

    python scripts/lint_imports.py
    python scripts/lint_imports.py --plant "fmpc_shield/models/flat.py:import fmpc_shield.shield"
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def _package_dir() -> dict[str, str]:
    """``[tool.setuptools] package-dir``: each package's folder in the repository."""
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["tool"]["setuptools"]["package-dir"]


def installed_copy(target: Path) -> None:
    """Lay the package out in ``target`` as an install does: each folder of
    ``[tool.setuptools] package-dir`` copied to where its package name puts it."""
    package_dir = _package_dir()
    for package, folder in sorted(package_dir.items()):  # parents before their children
        shutil.copytree(
            ROOT / folder,
            target / package.replace(".", "/"),
            ignore=shutil.ignore_patterns("__pycache__"),
            dirs_exist_ok=True,
        )


def plant_source(plant: str) -> tuple[Path, str]:
    """``--plant FILE:LINE`` as (FILE relative to the installed copy, LINE), checked before
    anything is copied: FILE must be a ``.py`` file of the package, named as it installs
    (``fmpc_shield/envs/...`` for ``envs/...``), inside the copy (no absolute path, no ``..``).

    Raises:
        ValueError: the message names the value and the rule.
    """
    name, sep, line = plant.partition(":")
    rule = (
        f"--plant {plant!r}: expected FILE:LINE, FILE a .py file of the package as it installs "
        "(e.g. fmpc_shield/models/flat.py:import fmpc_shield.shield)"
    )
    rel = Path(name)
    if not sep or not line or rel.is_absolute() or ".." in rel.parts or rel.suffix != ".py":
        raise ValueError(rule)
    folders = {
        tuple(package.split(".")): Path(folder) for package, folder in _package_dir().items()
    }
    parts = rel.parts[:-1]
    owner = max((k for k in folders if parts[: len(k)] == k), key=len, default=None)
    if owner is None or not (ROOT / folders[owner] / Path(*rel.parts[len(owner) :])).is_file():
        raise ValueError(f"{rule}; there is no {name}")
    return rel, line


def lint(copy: Path) -> subprocess.CompletedProcess[str]:
    """Run ``lint-imports`` with the repository's contracts on the copy in ``copy``."""
    tool = Path(sys.executable).with_name("lint-imports")
    env = {**os.environ, "PYTHONPATH": str(copy)}
    return subprocess.run(
        [str(tool), str(ROOT / "pyproject.toml"), "--no-cache"],
        cwd=copy, env=env, capture_output=True, text=True,
    )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--plant",
        action="append",
        default=[],
        metavar="FILE:LINE",
        help="append LINE to FILE (relative to the installed copy) before linting",
    )
    args = parser.parse_args(argv)
    try:
        plants = [plant_source(plant) for plant in args.plant]
    except ValueError as exc:
        parser.error(str(exc))
    with tempfile.TemporaryDirectory(prefix="fmpc-layers-") as tmp:
        copy = Path(tmp)
        installed_copy(copy)
        for rel, line in plants:
            path = copy / rel
            path.write_text(path.read_text() + f"\n{line}\n")
        result = lint(copy)
    print(result.stdout, end="")
    print(result.stderr, end="", file=sys.stderr)
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())

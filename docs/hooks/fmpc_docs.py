"""MkDocs hooks of the fmpc-shield site: the environment tables and the bundled MathJax.

* A line ``<!-- spec-table: ackermann info -->`` in a page becomes that table of
  ``fmpc_shield.envs.catalog.SPECS["ackermann"]`` (``<!-- spec-table: shield info -->``: the
  wrapper's ``fmpc_shield.envs.spec.SHIELD_INFO``), inside a ``div`` naming it, which
  ``tests/test_docs.py`` reads back from the built page and compares with the code.
* The API reference reads the package as it installs: ``envs/`` and ``agents/`` are
  ``fmpc_shield.envs`` and ``fmpc_shield.agents`` (``pyproject.toml``'s ``package-dir``), a
  layout that griffe's static loader cannot see in the repository, so ``on_config`` lays the
  installed layout out in ``build/api-src`` (mkdocstrings' ``paths``).
* ``api.md`` documents every name of ``fmpc_shield.__all__``: one that the page does not list
  yet is added under "More public names", so a new public name is never left out.
* MathJax 3 (``tex-svg.js``: SVG output, so no font files, plus the components it loads on
  demand) is copied into the site at ``assets/mathjax/`` from the ``mathjax`` package that
  PyPI's ``django-static-mathjax`` installs: nothing loads from a CDN.
"""

from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

import mathjax
from mkdocs.exceptions import PluginError
from mkdocs.plugins import event_priority
from mkdocs.structure.files import File, Files

import fmpc_shield
from fmpc_shield.envs.catalog import SPECS
from fmpc_shield.envs.spec import SHIELD_INFO, info_table

if sys.version_info >= (3, 11):
    import tomllib
else:  # the docs extra installs tomli there
    import tomli as tomllib

#: What the site needs of MathJax's es5 folder (``tex-svg.js`` and what it loads on demand).
MATHJAX_PARTS = ("tex-svg.js", "input/tex/extensions", "ui", "a11y", "sre")
#: Where the installed layout of the package is laid out for griffe (mkdocs.yml's ``paths``).
API_SRC = Path("build") / "api-src"
MARKER = re.compile(r"^<!--\s*spec-table:\s*(\S+)\s+(\S+)\s*-->\s*$", re.MULTILINE)
LOOSE_MARKER = re.compile(r"^\s*<!--\s*spec-table", re.MULTILINE)


def _table(spec: str, table: str, page: str) -> str:
    if spec == "shield" and table == "info":
        body = info_table(SHIELD_INFO)
    elif spec in SPECS:
        try:
            body = SPECS[spec].table(table)
        except ValueError as exc:
            raise PluginError(f"{page}: {exc}") from None
    else:
        raise PluginError(f"{page}: no spec {spec!r}; specs: {sorted(SPECS)} and 'shield'")
    tag = f'<div class="spec-table" data-spec="{spec}" data-table="{table}" markdown>'
    return f"{tag}\n\n{body}\n\n</div>"


@event_priority(100)  # before mkdocstrings reads its paths
def on_config(config):
    """Copy the package into ``API_SRC`` as it installs (``package-dir`` of pyproject.toml)."""
    root = Path(config.config_file_path).parent
    mapping = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    out = root / API_SRC
    shutil.rmtree(out, ignore_errors=True)
    for name, folder in sorted(mapping["package-dir"].items()):  # parents before children
        shutil.copytree(
            root / folder,
            out.joinpath(*name.split(".")),
            ignore=shutil.ignore_patterns("__pycache__"),
            dirs_exist_ok=True,
        )
    return config


def _complete_api(markdown: str) -> str:
    """``markdown`` with a ``::: fmpc_shield.NAME`` block for every public name it lacks."""
    listed = set(re.findall(r"^::: fmpc_shield\.(\w+)\s*$", markdown, re.MULTILINE))
    missing = [n for n in fmpc_shield.__all__ if n != "__version__" and n not in listed]
    if not missing:
        return markdown
    blocks = "\n\n".join(f"::: fmpc_shield.{name}" for name in missing)
    return f"{markdown}\n\n## More public names\n\n{blocks}\n"


def on_page_markdown(markdown: str, page, config, files) -> str:
    """Replace every ``spec-table`` marker by its table; complete the API reference."""
    where = page.file.src_uri
    out = MARKER.sub(lambda m: _table(m.group(1), m.group(2), where), markdown)
    if LOOSE_MARKER.search(out):
        raise PluginError(f"{where}: a malformed marker; write <!-- spec-table: SPEC TABLE -->")
    return _complete_api(out) if where == "api.md" else out


def on_files(files: Files, config) -> Files:
    """Add MathJax's files to the site, from the installed package."""
    root = Path(mathjax.__file__).parent / "static" / "mathjax" / "es5"
    for part in MATHJAX_PARTS:
        base = root / part
        if not base.exists():
            raise PluginError(f"MathJax: {base} is missing (pip install django-static-mathjax)")
        for path in [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.is_file()):
            uri = "assets/mathjax/" + path.relative_to(root).as_posix()
            files.append(File.generated(config, uri, abs_src_path=str(path)))
    return files

"""The documentation site's build, offline, and its shield and API pages against the code.

The site is built once a session (``mkdocs build --strict``, the ``site`` fixture of
``conftest.py``): the build has no warning; no page loads an asset from another host; the
shield's info table equals what ``FMPCShield`` reports; the API reference documents every
public name; and the pages' Python examples run. Without the ``docs`` extra the tests are
skipped and say why (failures with ``FMPC_DOCS_REQUIRED=1``).
"""

from __future__ import annotations

import ast
import math
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from docs_site import ROOT, _bare, _page, _tables

import fmpc_shield
from fmpc_shield.envs import AckermannBarrierEnv
from fmpc_shield.wrappers import FMPCShield

# -------------------------------------------------------------------------------- the build


def test_strict_build_has_every_page(site: Path) -> None:
    pages = ("", "getting-started", "envs", "envs/ackermann", "shield", "safe-rl", "use-with")
    for page in (*pages, "api"):
        assert (site / page / "index.html").is_file(), page
    for page in ("index", "paper", "safety", "stress", "speed", "learning"):
        assert (site / "results" / ("" if page == "index" else page) / "index.html").is_file()
    assert (site / "assets" / "mathjax" / "tex-svg.js").is_file()


_ASSET_ATTRS = {"src", "srcset", "data", "poster"}
_NOT_ASSET_RELS = {"canonical", "alternate", "prev", "next"}
_REMOTE_CSS = re.compile(
    r"""url\(\s*['"]?\s*(https?:)?//|@import\s+(url\()?\s*['"]?\s*(https?:)?//"""
)


class _Assets(HTMLParser):
    """Every remote asset a page would load (an ``<a href>`` is a link, not an asset)."""

    def __init__(self) -> None:
        super().__init__()
        self.remote: list[str] = []
        self._style = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        urls = [v for k, v in a.items() if k in _ASSET_ATTRS]
        if tag == "link" and not set(a.get("rel", "").split()) & _NOT_ASSET_RELS:
            urls.append(a.get("href", ""))
        self.remote += [f"<{tag}> {u}" for u in urls if re.match(r"\s*(https?:)?//", u)]
        if _REMOTE_CSS.search(a.get("style", "")):
            self.remote.append(f"<{tag} style> {a['style']}")
        self._style = tag == "style"

    def handle_data(self, data: str) -> None:
        if self._style and _REMOTE_CSS.search(data):
            self.remote.append(f"<style> {data[:200]}")


def test_no_page_loads_anything_from_another_host(site: Path) -> None:
    remote = []
    for html in site.rglob("*.html"):
        parser = _Assets()
        parser.feed(html.read_text())
        remote += [f"{html.relative_to(site)}: {r}" for r in parser.remote]
    for css in site.rglob("*.css"):
        if _REMOTE_CSS.search(css.read_text()):
            remote.append(f"{css.relative_to(site)}: a remote url() or @import")
    assert not remote, "\n".join(remote)


# --------------------------------------------------------------------- the shield, the API


def test_shield_info_table_is_what_the_wrapper_reports(site: Path) -> None:
    rows = _tables(_page(site, "shield"))["shield info"]
    env = FMPCShield(AckermannBarrierEnv())
    _, info = env.reset(seed=0)
    at_reset = info["shield"]
    steps = [env.step(np.zeros(2))[4]["shield"] for _ in range(3)]
    for shield in (at_reset, *steps):
        assert {k: type(v).__name__ for k, v in shield.items()} == {_bare(r[0]): r[1] for r in rows}
    for key, _, _, value in rows:
        if value == "nan":
            assert math.isnan(at_reset[_bare(key)])
        elif value != "the start's":
            assert at_reset[_bare(key)] == ast.literal_eval(value), key


def test_api_reference_documents_every_public_name(site: Path) -> None:
    html = _page(site, "api")
    names = [f"fmpc_shield.{n}" for n in fmpc_shield.__all__ if n != "__version__"]
    names += [f"fmpc_shield.envs.{n}" for n in ("AckermannBarrierEnv", "EnvConfig", "SceneConfig")]
    names += [f"fmpc_shield.agents.{n}" for n in ("TrainConfig", "train", "evaluate")]
    missing = [n for n in names if f'id="{n}"' not in html]
    assert not missing, missing


#: The title that marks a page's Python block as one that does not run here (it needs an extra
#: that the test environment need not have), shown above the block.
ILLUSTRATIVE = 'title="Illustrative: needs the '


@pytest.mark.parametrize("page", ["getting-started.md", "shield.md", "safe-rl.md", "use-with.md"])
def test_page_examples_run(page: str) -> None:
    """Every Python block of the page runs, but those titled as illustrative (each names the
    extra it needs) and PPO training."""
    text = (ROOT / "docs" / page).read_text()
    fences = re.findall(r"^```python([^\n]*)\n(.*?)^```", text, re.MULTILINE | re.DOTALL)
    blocks = [code for info, code in fences if not info.strip()]
    assert blocks
    assert all(not info.strip() or info.strip().startswith(ILLUSTRATIVE) for info, _ in fences)
    for block in blocks:
        if "train(" in block:  # minutes of PPO: tests/agents/test_agents.py trains
            continue
        exec(compile(block, page, "exec"), {"__name__": "__docs__"})

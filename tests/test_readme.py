"""The README's Python examples run as written."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"^```python\n(.*?)^```$", README.read_text(), flags=re.S | re.M)


def test_readme_has_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_example_runs(code):
    exec(compile(code, str(README), "exec"), {"__name__": "readme_example"})


def _section(title: str) -> str:
    text = README.read_text()
    start = text.index(f"## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end > 0 else None]


def test_the_stage_table_names_modules_that_exist():
    # every path in "How the shield works" is a module or folder under fmpc_shield/
    package = README.parent / "fmpc_shield"
    paths = re.findall(r"`([a-z_/]+(?:\.py|/))`", _section("How the shield works"))
    missing = [p for p in paths if not (package / p).exists()]
    assert len(paths) > 15 and not missing, missing


def test_the_layout_table_names_folders_that_exist():
    folders = re.findall(r"`([a-z_]+(?:/[a-z_]+)*/)`", _section("Layout"))
    bases = (README.parent, README.parent / "fmpc_shield", README.parent / "envs")
    missing = [f for f in folders if not any((base / f).is_dir() for base in bases)]
    assert len(folders) >= 8 and not missing, missing

"""The compiled kernels' cache (``fmpc_shield._jit``): one key over the sources of every kernel
module, so that no kernel is ever loaded from a cache compiled from other sources.

Independent truth: the package's files as pyproject lays them out (every ``.py`` with a line
``@kernel``), the syntax tree of each kernel module (what its kernels read), and numba's own
cache statistics (``Dispatcher.stats``) and the values computed, in fresh processes that import
an installed copy of the package (``scripts/lint_imports.py``'s ``installed_copy``) before and
after an edit of one kernel module of that copy. numba's cache alone (``njit(cache=True)``)
fails the edit test: it checks only the file of the function it loads (numba issue #1833).
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import fmpc_shield._jit as jit
from fmpc_shield.errors import InvalidArgumentError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
_DECLARED = re.compile(r"^[ \t]*@kernel\b", re.MULTILINE)


def _package_dir() -> dict[str, str]:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["tool"]["setuptools"]["package-dir"]


def _installed_copy(target: Path) -> Path:
    spec = importlib.util.spec_from_file_location("lint_imports", ROOT / "scripts/lint_imports.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.installed_copy(target)
    return target


def _run(copy: Path, script: str, cache: Path | None = None) -> dict:
    """``script`` in a fresh interpreter importing the copy; its last line of output, as JSON."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env["PYTHONPATH"] = str(copy)
    if cache is not None:
        env["NUMBA_CACHE_DIR"] = str(cache)
    proc = subprocess.run([sys.executable, "-c", script], env=env, cwd=copy, text=True,
                          capture_output=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------ the key
def test_the_key_covers_every_kernel_module():
    """``kernel_modules`` is every file of the package (its mapped folders too) that declares a
    kernel, and ``_jit`` itself; ``_jit``'s list of mapped subpackages is pyproject's."""
    core = (ROOT / "fmpc_shield").resolve()
    expected = {"fmpc_shield/_jit.py"}
    mapped = set()
    for package, folder in _package_dir().items():
        base = (ROOT / folder).resolve()
        if base != core and core not in base.parents:
            mapped.add(package)
        for path in base.rglob("*.py"):
            if "__pycache__" not in path.parts and _DECLARED.search(path.read_text()):
                expected.add(f"{package.replace('.', '/')}/{path.relative_to(base).as_posix()}")
    assert set(jit.kernel_modules()) == expected
    assert len(expected) > 10  # the compiled hot path: a broken grep would find few
    assert set(jit._MAPPED) == mapped
    assert re.fullmatch(r"[0-9a-f]{16}", jit.source_key())


def _imports(tree: ast.Module, module: str) -> dict[str, tuple[str, str | None]]:
    """Top-level names bound by imports: name -> (source module, its name there or None for a
    module)."""
    out: dict[str, tuple[str, str | None]] = {}
    package = module.rsplit(".", 1)[0]
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            source = node.module or ""
            if node.level:  # relative: resolved against the module's package
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                source = f"{base}.{source}" if source else base
            for alias in node.names:
                out[alias.asname or alias.name] = (source, alias.name)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                out[alias.asname or alias.name.split(".")[0]] = (alias.name, None)
    return out


def _assigned(tree: ast.Module) -> dict[str, ast.AST]:
    """Top-level names bound by assignments: name -> the assigned value."""
    out: dict[str, ast.AST] = {}
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else []
        if isinstance(node, ast.AnnAssign) and node.value is not None:
            targets = [node.target]
        for target in targets:
            for name in ast.walk(target):
                if isinstance(name, ast.Name):
                    out[name.id] = node.value
    return out


def _is_kernel(decorator: ast.expr) -> bool:
    """``@kernel`` or ``@kernel(...)``."""
    if isinstance(decorator, ast.Call):
        decorator = decorator.func
    return isinstance(decorator, ast.Name) and decorator.id == "kernel"


def test_kernels_read_only_kernel_modules():
    """What a kernel reads from the package, besides its arguments (kernels it calls, constants,
    and what those constants are computed from), is defined in a kernel module: the key covers
    everything compiled into a kernel."""
    sources = {name[:-3].replace("/", "."): src.decode() for name, _, src in jit._kernel_sources()}
    trees = {module: ast.parse(src) for module, src in sources.items()}
    outside: set[tuple[str, str, str]] = set()
    seen: set[tuple[str, str]] = set()

    def check(module: str, names: set[str]) -> None:
        tree = trees[module]
        imports, assigned = _imports(tree, module), _assigned(tree)
        for name in names:
            if (module, name) in seen:
                continue
            seen.add((module, name))
            if name in imports:
                source, original = imports[name]
                if not source.startswith("fmpc_shield"):
                    continue  # numpy, math, numba: not the package's sources
                if original is None or f"{source}.{original}" in trees:  # a module
                    if (source if original is None else f"{source}.{original}") not in trees:
                        outside.add((module, name, source))
                elif source in trees:
                    check(source, {original})  # defined there, or imported there in turn
                else:
                    outside.add((module, name, source))
            elif name in assigned:
                value_names = {n.id for n in ast.walk(assigned[name]) if isinstance(n, ast.Name)}
                check(module, value_names)

    kernels = 0
    for module, tree in trees.items():
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef) and any(map(_is_kernel, node.decorator_list)):
                kernels += 1
                check(module, {n.id for n in ast.walk(node) if isinstance(n, ast.Name)})
    assert kernels > 40
    assert not outside, f"kernels reading names of modules the key does not cover: {outside}"


_KEY = """
import json
import fmpc_shield, fmpc_shield._jit as jit
print(json.dumps({"key": jit.source_key(), "file": fmpc_shield.__file__}))
"""


def test_the_key_changes_with_a_kernel_module_and_only_then(tmp_path):
    """An installed copy: an edit of a module without kernels keeps the key, an edit of a
    kernel module (a comment) changes it."""
    copy = _installed_copy(tmp_path / "site")
    first = _run(copy, _KEY)
    assert Path(first["file"]).resolve().is_relative_to(copy.resolve())
    shield = copy / "fmpc_shield" / "shield.py"
    shield.write_text(shield.read_text() + "\n# an edit of a module without kernels\n")
    assert _run(copy, _KEY)["key"] == first["key"]
    rays = copy / "fmpc_shield" / "envs" / "rays.py"  # a kernel module of a mapped folder
    rays.write_text(rays.read_text() + "\n# an edit of a kernel module\n")
    assert _run(copy, _KEY)["key"] != first["key"]


# ------------------------------------------------------------------------------ the cache
_CLEARANCE = """
import json
import fmpc_shield
from fmpc_shield import Ackermann, Ellipse
from fmpc_shield.barriers import ellipse_distance
from fmpc_shield.certificates.circles import BackupCircles, _ring_clearance

value = BackupCircles(Ackermann()).clearance(
    [0.0, 0.0, 0.3, 5.0], [Ellipse((30.0, 4.0), (3.0, 2.0), 0.4)]
)
stats = _ring_clearance.stats
print(json.dumps({
    "value": value.tolist(),
    "hits": sum(stats.cache_hits.values()),
    "misses": sum(stats.cache_misses.values()),
    "path": stats.cache_path,
    "files": [fmpc_shield.__file__, ellipse_distance.__file__],
}))
"""
#: The edit of the copy: the dual bound of ``ellipse_distance.dual_bound`` halved (a change of
#: its result that only a recompiled ring clearance shows).
_BOUND = "    return math.sqrt(max(phi - sigma * err, 0.0))\n"
_HALVED = "    return 0.5 * math.sqrt(max(phi - sigma * err, 0.0))\n"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Four processes with one cache folder: fresh, unchanged, after the edit, unchanged."""
    tmp = tmp_path_factory.mktemp("kernel-cache")
    copy, cache = _installed_copy(tmp / "site"), tmp / "numba-cache"
    out = [_run(copy, _CLEARANCE, cache), _run(copy, _CLEARANCE, cache)]
    source = copy / "fmpc_shield" / "barriers" / "ellipse_distance.py"
    text = source.read_text()
    assert text.count(_BOUND) == 1, "the edit's anchor in dual_bound moved: update the test"
    source.write_text(text.replace(_BOUND, _HALVED))
    out += [_run(copy, _CLEARANCE, cache), _run(copy, _CLEARANCE, cache)]
    return copy, cache, out


@pytest.mark.slow
def test_an_unchanged_package_loads_its_kernels_from_the_cache(runs):
    copy, cache, (fresh, again, _, _) = runs
    for run in (fresh, again):
        assert all(Path(f).resolve().is_relative_to(copy.resolve()) for f in run["files"])
    assert fresh["misses"] >= 1 and fresh["hits"] == 0  # compiled, and saved
    assert again["hits"] >= 1 and again["misses"] == 0  # loaded, not compiled
    assert again["value"] == fresh["value"]
    path = Path(fresh["path"])
    assert again["path"] == fresh["path"] and list(path.glob("circles._ring_clearance-*.nbi"))
    assert path.parent.name.startswith("fmpc_shield-") and path.parent.parent == cache


@pytest.mark.slow
def test_an_edit_of_a_called_kernels_module_recompiles_its_callers(runs):
    """The ring clearance calls ``dual_bound`` of another file: after that file's edit the
    ring clearance is compiled again (a new key's folder, a cache miss) and its value moves;
    the next process loads the new code."""
    _, cache, (_, before, edited, again) = runs
    assert edited["value"] != before["value"]  # the halved bound: the new code runs
    assert edited["misses"] >= 1 and edited["hits"] == 0
    assert edited["path"] != before["path"]  # a new key
    assert Path(before["path"]).is_dir()  # the old key's folder is left behind (docs)
    assert again["hits"] >= 1 and again["misses"] == 0 and again["value"] == edited["value"]
    keys = sorted(p.name for p in cache.glob("fmpc_shield-*"))
    assert len(keys) == 2


# ------------------------------------------------------------------------------ the options
_BODY = """
def {name}(x, y):
    acc = 0.0
    for i in range(x.size):
        acc += math.sqrt(x[i] * x[i] + y[i]) / (1.0 + abs(y[i]))
    return acc
"""
#: The same body as Python, as a kernel with each option (each its own function: numba's cache
#: files are per function), and a caller of the inlined one.
_OPTIONS = "import math\nfrom fmpc_shield._jit import kernel\n" + "".join(
    f"\n{decorator}{_BODY.format(name=name)}"
    for name, decorator in [("body", ""), ("plain", "@kernel"), ("lean", "@kernel(opt=1)"),
                            ("flat", "@kernel(opt=0)"), ("inlined", "@kernel(inline=True)")]
) + "\n\n@kernel(opt=1)\ndef caller(x, y):\n    return plain(x, y) + 1.0\n" + (
    "\n\n@kernel\ndef inliner(x, y):\n    return inlined(x, y) + 1.0\n"
)  # fmt: skip


def _module(path: Path, source: str):
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_options_are_checked():
    for bad in (4, -1, True, "1", 1.0):
        with pytest.raises(InvalidArgumentError, match="opt"):
            jit.kernel(opt=bad)
    for bad in (1, "always", None):
        with pytest.raises(InvalidArgumentError, match="inline must be True or False"):
            jit.kernel(inline=bad)


def test_a_kernel_of_lower_optimisation_gives_the_same_bits(tmp_path, monkeypatch):
    """``opt`` changes LLVM's passes, not IEEE arithmetic: the same bits as numba's default
    and as Python (a lean kernel calling a default one too); the code is the lean library's."""
    monkeypatch.setattr(jit.numba_config, "CACHE_DIR", str(tmp_path / "cache"))
    m = _module(tmp_path / "options_probe.py", _OPTIONS)
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=257), rng.uniform(0.0, 5.0, size=257)
    expected = m.body(x, y)
    for kernel_ in (m.plain, m.lean, m.flat, m.inlined):
        assert kernel_(x, y) == expected  # bit for bit
    assert m.caller(x, y) == expected + 1.0
    assert m.inliner(x, y) == expected + 1.0
    assert m.inlined.targetoptions["inline"] == "always"  # numba's option, and only there
    assert "inline" not in m.plain.targetoptions
    if jit._LEAN_PIPELINES is not None:
        (cres,) = m.lean.overloads.values()
        assert type(cres.library).opt == 1
    stats = jit.kernel_stats()
    assert stats["declared"] >= 5 and stats["compiled"] >= 4

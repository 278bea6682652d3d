"""``python -m fmpc_shield warmup`` and ``cache``, and the one log line a compile batch writes.

Independent truth: numba's own dispatcher statistics (``_cache_hits`` / ``_cache_misses``, the
counts ``fmpc_shield._jit.kernel_stats`` sums) and the files numba writes (``*.nbi`` indexes), in
fresh processes importing an installed copy of the package (``scripts/lint_imports.py``'s
``installed_copy``: an edit of the working tree during the test cannot change its key) with
their own ``NUMBA_CACHE_DIR``, user cache and temporary folders (nothing of the user's is read
or removed). The log line is checked for what it states (a count equal to numba's, a time, the
folder), not for its wording.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import fmpc_shield._jit as jit
from fmpc_shield import _compile_log
from fmpc_shield.__main__ import main, warmup
from fmpc_shield.errors import InvalidArgumentError

ROOT = Path(__file__).resolve().parents[1]
#: The compile line: its count of kernels, its seconds, its folder.
_LINE = re.compile(r"fmpc_shield\._jit INFO compiled (\d+) kernels? in ([0-9.]+) s into (\S+)")

#: A first shielded car step with the package's log at INFO on stderr; numba's counts as JSON.
_STEP = """
import json, logging
logging.basicConfig(level=logging.WARNING, format="%(name)s %(levelname)s %(message)s")
logging.getLogger("fmpc_shield").setLevel(logging.INFO)
import gymnasium as gym
import fmpc_shield, fmpc_shield._jit as jit
env = gym.make("fmpc_shield/AckermannBarriersShielded-v0")
env.reset(seed=0)
env.action_space.seed(0)
env.step(env.action_space.sample())
env.step(env.action_space.sample())
print(json.dumps({**jit.kernel_stats(), "file": fmpc_shield.__file__}))
"""


def _installed_copy(target: Path) -> Path:
    spec = importlib.util.spec_from_file_location("lint_imports", ROOT / "scripts/lint_imports.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.installed_copy(target)
    return target


def _environment(copy: Path, cache: Path, home: Path) -> dict[str, str]:
    """The copy on the path, ``cache`` as ``NUMBA_CACHE_DIR``, the user's cache and temporary
    folders inside ``home``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    for sub in ("xdg", "tmp"):
        (home / sub).mkdir(parents=True, exist_ok=True)
    env.update(PYTHONPATH=str(copy), NUMBA_CACHE_DIR=str(cache), XDG_CACHE_HOME=str(home / "xdg"),
               TMPDIR=str(home / "tmp"))  # fmt: skip
    return env


def _python(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([sys.executable, *args], env=env, cwd=env["TMPDIR"], text=True,
                          capture_output=True, timeout=900)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def _lines(stderr: str) -> list[re.Match[str]]:
    return [m for line in stderr.splitlines() if (m := _LINE.search(line))]


# ------------------------------------------------------------------ warmup, then a first step
@pytest.fixture(scope="module")
def warmed(tmp_path_factory):
    """``warmup --platforms car`` into an empty cache, then a first car step with that cache,
    then one with another empty cache: ``(cache, warmup, warm step, cold cache, cold step)``."""
    tmp = tmp_path_factory.mktemp("warmup")
    copy = _installed_copy(tmp / "site")
    cache, cold = tmp / "cache", tmp / "cold-cache"
    env = _environment(copy, cache, tmp / "home")
    run = _python(env, "-m", "fmpc_shield", "warmup", "--platforms", "car", "--steps", "2")
    warm = _python(env, "-c", _STEP)
    cold_run = _python(_environment(copy, cold, tmp / "home"), "-c", _STEP)
    return cache, run, warm, cold, cold_run


@pytest.mark.slow
def test_warmup_fills_the_cache_and_says_where(warmed):
    cache, run, _, _, _ = warmed
    keyed = list(cache.glob("fmpc_shield-*"))
    assert len(keyed) == 1 and len(list(keyed[0].rglob("*.nbi"))) > 10
    assert str(keyed[0]) in run.stdout  # where the cache lives
    assert re.search(r"\b[1-9]\d* kernel signatures compiled", run.stdout), run.stdout
    assert re.search(r"done in [0-9.]+ s", run.stdout), run.stdout


@pytest.mark.slow
def test_after_warmup_a_first_step_compiles_nothing(warmed):
    cache, _, warm, _, _ = warmed
    stats = json.loads(warm.stdout.strip().splitlines()[-1])
    assert Path(stats["file"]).resolve().is_relative_to(cache.parent.resolve())  # the copy
    assert stats["compiled"] == 0 and stats["loaded"] > 10
    assert _lines(warm.stderr) == []  # no compile, no line


@pytest.mark.slow
def test_a_cold_process_logs_its_compiles_in_one_line(warmed):
    """The line appears once, with numba's own count of the compiles and the empty cache's
    key folder; it comes from a process that never asked for it (a quiet second or exit)."""
    _, _, _, cold, cold_run = warmed
    stats = json.loads(cold_run.stdout.strip().splitlines()[-1])
    (line,) = _lines(cold_run.stderr)
    assert int(line[1]) == stats["compiled"] > 10 and stats["loaded"] == 0
    assert float(line[2]) > 0.0
    assert Path(line[3]).parent == cold and Path(line[3]).name.startswith("fmpc_shield-")
    assert "cache was empty" in cold_run.stderr


# ------------------------------------------------------------------ the cache subcommand
def test_cache_lists_and_clears_every_keys_folder(tmp_path):
    copy = _installed_copy(tmp_path / "site")
    cache, home = tmp_path / "cache", tmp_path / "home"
    env = _environment(copy, cache, home)
    planted = [
        cache / "fmpc_shield-0123456789abcdef",
        home / "xdg/numba/fmpc_shield-fedcba9876543210",
    ]
    for folder in planted:
        (folder / "sub").mkdir(parents=True)
        (folder / "sub" / "k.nbi").write_bytes(b"x" * 1000)
    other = cache / "not-ours"  # another library's cache, kept
    other.mkdir()
    listed = _python(env, "-m", "fmpc_shield", "cache").stdout
    assert all(str(folder) in listed for folder in planted)
    assert str(other) not in listed
    cleared = _python(env, "-m", "fmpc_shield", "cache", "clear").stdout
    assert all(str(folder) in cleared for folder in planted)
    assert not any(folder.exists() for folder in planted) and other.is_dir()
    again = _python(env, "-m", "fmpc_shield", "cache", "list").stdout
    assert not any(str(folder) in again for folder in planted)


def test_bad_input_is_a_usage_error(capsys):
    for argv in (["warmup", "--platforms", "boat"], ["warmup", "--steps", "0"], ["cache", "x"], []):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "error:" in err and (not argv[1:] or argv[-1] in err)
    with pytest.raises(InvalidArgumentError, match="boat"):
        warmup(["boat"])
    with pytest.raises(InvalidArgumentError, match="steps"):
        warmup(["car"], steps=0)


# ------------------------------------------------------------------ the log line, in process
_PROBE = """
from fmpc_shield._jit import kernel


@kernel
def inner(x):
    return 2.0 * x


@kernel
def outer(x):
    return inner(x) + 1.0


@kernel
def alone(x):
    return x - 1.0
"""


@pytest.fixture
def probe(tmp_path, monkeypatch):
    """Three kernels of a fresh module file (nothing of them in any cache), the cache in
    ``tmp_path``; what compiled before is logged and the log captured from here on."""
    monkeypatch.setattr(jit.numba_config, "CACHE_DIR", str(tmp_path / "cache"))
    path = tmp_path / f"probe_{time.time_ns()}.py"
    path.write_text(_PROBE)
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    jit.flush_compile_log()
    return module


def _records(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == "fmpc_shield._jit"]


def test_one_line_for_a_kernel_and_those_it_compiles(probe, caplog, tmp_path):
    caplog.set_level(logging.INFO, logger="fmpc_shield._jit")
    assert probe.outer(1.5) == 4.0  # compiles outer, and inner inside it
    line = jit.flush_compile_log()
    (record,) = _records(caplog)
    assert record.levelno == logging.INFO and record.getMessage() == line
    assert line.startswith("compiled 2 kernels in ")
    assert str(tmp_path / "cache") in line
    assert probe.outer(2.5) == 6.0  # compiled already: nothing to log
    assert jit.flush_compile_log() is None and len(_records(caplog)) == 1
    assert probe.outer.stats.cache_misses and not probe.outer.stats.cache_hits


def test_a_batch_is_logged_after_a_quiet_pause(probe, caplog, monkeypatch):
    caplog.set_level(logging.INFO, logger="fmpc_shield._jit")
    monkeypatch.setattr(_compile_log, "QUIET_S", 0.2)
    probe.alone(np.float64(3.0))
    probe.inner(1.0)  # a second compile within the pause: the same line
    deadline = time.monotonic() + 10.0
    while not _records(caplog) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    (record,) = _records(caplog)
    assert record.getMessage().startswith("compiled 2 kernels in ")
    assert jit.flush_compile_log() is None

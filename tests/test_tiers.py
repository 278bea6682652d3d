"""The tiered mode (``fmpc_shield._tiers``): a cold process steps at once with its kernels run
as Python, a compile server fills the cache beside it, and nothing of the results changes.

Independent truth: numba's compiled kernels (the bits of a compiling process's rollouts),
numba's own dispatcher statistics (``_cache_hits`` / ``_cache_misses``), and the server's
process (its pid, killed here). Each tiered process is a fresh interpreter with its own empty
``NUMBA_CACHE_DIR``; the test process itself compiles (``tests/conftest.py``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Pipe
from pathlib import Path

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield import _tiers
from fmpc_shield._vectors import span_norm
from fmpc_shield.barriers.ellipse_distance import dual_bound, ellipse_axes
from fmpc_shield.safe_set.quadratic_contacts import (
    _cholesky_lower,
    _jacobi_eigh,
    quadratic_forms,
)

ROOT = Path(__file__).resolve().parents[1]
CAR = "fmpc_shield/AckermannBarriersShielded-v0"
STEPS = 40

#: A seeded shielded car rollout, in ``FMPC_SHIELD_JIT``'s mode; numba's counts after the first
#: step and at the end, the server's pid, and the actions and states as JSON (exact floats).
_ROLLOUT = """
import json, sys
import gymnasium as gym
import numpy as np
import fmpc_shield, fmpc_shield._jit as jit, fmpc_shield._tiers as tiers
env = gym.make(sys.argv[1])
env.reset(seed=3)
env.action_space.seed(3)
rows, first = [], None
for i in range(int(sys.argv[2])):
    action = env.action_space.sample()
    _, _, terminated, truncated, _ = env.step(action)
    rows.append([*map(float, action), *map(float, env.unwrapped.state)])
    first = first or jit.kernel_stats()
    if terminated or truncated:
        env.reset()
print(json.dumps({"first": first, "last": jit.kernel_stats(), "server": tiers.server_pid(),
                  "mode": tiers.mode(), "rows": rows}))
"""


def _run(code: str, *args: str, cache: Path | None, mode: str = "tiered") -> dict:
    """``code`` in a fresh interpreter with ``mode`` and the cache ``cache`` (None: the
    suite's own); its last line of output as JSON."""
    env = {**os.environ, _tiers.MODE_VAR: mode}
    if cache is not None:
        env["NUMBA_CACHE_DIR"] = str(cache)
    proc = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True,
                          text=True, timeout=600, cwd=ROOT)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _wait_gone(pid: int, timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.2)
    pytest.fail(f"the compile server {pid} still runs after {timeout:.0f} s")


def test_a_cold_tiered_process_steps_interpreted_with_the_compiled_bits(tmp_path: Path) -> None:
    cold = _run(_ROLLOUT, CAR, str(STEPS), cache=tmp_path)
    try:
        assert cold["mode"] == "tiered" and cold["server"] is not None
        # its first step ran as Python: nothing compiled in it, nothing in the cache yet
        assert cold["first"]["compiled"] == 0 and cold["first"]["loaded"] == 0
        assert cold["last"]["compiled"] == 0  # whatever ran compiled was the server's
        compiled = _run(_ROLLOUT, CAR, str(STEPS), cache=None, mode="compile")  # the suite's
        assert cold["rows"] == compiled["rows"]  # bit for bit
    finally:  # its server would go on compiling the car's kernels beside the other tests
        with contextlib.suppress(ProcessLookupError):
            os.kill(cold["server"], signal.SIGKILL)


def test_the_server_fills_the_cache_the_process_and_the_next_load(tmp_path: Path) -> None:
    code = """
import json, logging, time, numpy as np
messages = []
class Collect(logging.Handler):
    def emit(self, record):
        messages.append(record.getMessage())
logging.getLogger("fmpc_shield").setLevel(logging.INFO)
logging.getLogger("fmpc_shield").addHandler(Collect())
import fmpc_shield._jit as jit, fmpc_shield._tiers as tiers
from fmpc_shield._vectors import span_norm
x = np.arange(5.0)
first = span_norm(x, 1, 4)
stats = [jit.kernel_stats()]
server = tiers._TIERS.server
while server is not None and not server.done:  # its reply: compiled into the cache
    time.sleep(0.02)
second = span_norm(x, 1, 4)
stats.append(jit.kernel_stats())
deadline = time.monotonic() + 30  # the reader thread logs right after the reply
done_line = "the compile server compiled"
while server is not None and not any(m.startswith(done_line) for m in messages):
    if time.monotonic() > deadline:
        break
    time.sleep(0.01)
print(json.dumps({"server": tiers.server_pid(), "values": [first, second], "stats": stats,
                  "log": messages}))
"""
    cold = _run(code, cache=tmp_path)
    assert cold["server"] is not None
    assert cold["values"] == [float(np.sqrt(1.0 + 4.0 + 9.0))] * 2
    after_first, after_second = cold["stats"]
    assert after_first["compiled"] == after_first["loaded"] == 0  # interpreted
    assert after_second["compiled"] == 0 and after_second["loaded"] == 1  # the server's code
    # the log says so: the server's pid when it starts, one line with the time when it is done
    assert any(f"compile server (pid {cold['server']})" in m for m in cold["log"]), cold["log"]
    done = [m for m in cold["log"] if m.startswith("the compile server compiled")]
    assert len(done) == 1 and re.search(r"compiled 1 kernel signatures in [0-9.]+ s", done[0])
    _wait_gone(cold["server"])  # it exits once its process has
    warm = _run(code, cache=tmp_path)
    assert warm["server"] is None and warm["stats"][0] == {**after_second, "loaded": 1}


def test_every_id_interpreted_gives_the_compiled_bits(tmp_path: Path) -> None:
    script = str(ROOT / "scripts" / "behaviour_fingerprint.py")
    runs = {}
    for name, extra in (("compiled", {}), ("interpreted", {_tiers.MODE_VAR: "interpret"})):
        out = tmp_path / f"{name}.npz"
        subprocess.run([sys.executable, script, "record", "--seeds", "1", "--steps", "25",
                        "--out", str(out)], env={**os.environ, **extra}, check=True,
                       capture_output=True, timeout=600)  # fmt: skip
        runs[name] = out
    proc = subprocess.run([sys.executable, script, "compare", str(runs["compiled"]),
                           str(runs["interpreted"]), "--obs-tol", "0"], capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0 and "DIFFERS" not in proc.stdout, proc.stdout
    assert proc.stdout.count("identical") >= 8, proc.stdout


def test_a_dead_server_leaves_the_process_compiling(tmp_path: Path) -> None:
    code = """
import json, os, signal, time, numpy as np
import fmpc_shield._jit as jit, fmpc_shield._tiers as tiers
from fmpc_shield._vectors import span_norm
x = np.arange(5.0)
first = span_norm(x, 1, 4)
pid = tiers.server_pid()
os.kill(pid, signal.SIGKILL)
while tiers._TIERS.server.alive:
    time.sleep(0.01)
second = span_norm(x, 1, 4)
print(json.dumps({"pid": pid, "first": first, "second": second, **jit.kernel_stats()}))
"""
    out = _run(code, cache=tmp_path)
    assert out["pid"] is not None
    assert out["first"] == out["second"] == float(np.sqrt(1.0 + 4.0 + 9.0))
    assert out["compiled"] == 1  # compiled here once the server was gone


def test_serve_compiles_what_it_is_asked_and_names_what_it_cannot() -> None:
    requests_r, requests_w = Pipe(duplex=False)
    replies_r, replies_w = Pipe(duplex=False)
    server = threading.Thread(target=_tiers.serve, args=(requests_r, replies_w, 5.0))
    server.start()
    sig = _tiers.types_of(span_norm, (np.zeros(3), 0, 3))
    requests_w.send((0, "fmpc_shield._vectors", "span_norm", sig))
    requests_w.send((1, "fmpc_shield._vectors", "no_such_kernel", sig))
    assert replies_r.recv() == (0, None)
    number, error = replies_r.recv()
    assert number == 1 and "no_such_kernel" in error and "AttributeError" in error
    assert sig in span_norm.overloads
    requests_w.close()  # the asking process is gone: the server returns
    server.join(timeout=10)
    assert not server.is_alive()


def test_serve_returns_when_idle() -> None:
    requests_r, _requests_w = Pipe(duplex=False)
    _, replies_w = Pipe(duplex=False)
    t0 = time.monotonic()
    _tiers.serve(requests_r, replies_w, idle_s=0.2)
    assert 0.2 <= time.monotonic() - t0 < 5.0


def test_an_unknown_mode_is_refused_naming_the_variable() -> None:
    env = {**os.environ, _tiers.MODE_VAR: "fast"}
    proc = subprocess.run([sys.executable, "-c", "import fmpc_shield"], env=env,
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode != 0
    assert "FMPC_SHIELD_JIT must be one of tiered, compile, interpret; got 'fast'" in proc.stderr


def test_compiling_compiles_here_whatever_the_mode(tmp_path: Path) -> None:
    code = """
import json, numpy as np
import fmpc_shield._jit as jit, fmpc_shield._tiers as tiers
from fmpc_shield._vectors import row_dot
with tiers.compiling():
    row_dot(np.ones((2, 3)), 0, np.ones((2, 3)), 1)
print(json.dumps({"server": tiers.server_pid(), **jit.kernel_stats()}))
"""
    out = _run(code, cache=tmp_path)
    assert out["server"] is None and out["compiled"] + out["loaded"] == 1


def test_the_server_imports_the_copy_of_its_process(tmp_path: Path) -> None:
    """``_BOOT`` puts the asking process's package folder first only where the interpreter's
    own path would import another copy of the package (never a folder ahead of the stdlib
    otherwise)."""
    fake = tmp_path / "fmpc_shield"
    fake.mkdir()
    (fake / "__init__.py").write_text("")
    head, serve_line = _tiers._BOOT.rsplit("from fmpc_shield._tiers import", 1)
    probe = head + "import fmpc_shield\nprint(fmpc_shield.__file__, sys.path[0] == root)\n"
    real_root = str(Path(_tiers.__file__).resolve().parents[1])
    cases = ((str(tmp_path), fake, "True"), (real_root, Path(real_root, "fmpc_shield"), "False"))
    for root, package, inserted in cases:
        proc = subprocess.run([sys.executable, "-c", probe, root, "7", "8"], cwd=tmp_path.parent,
                              capture_output=True, text=True, timeout=120)  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        file, flag = proc.stdout.split()
        assert Path(file).resolve() == (package / "__init__.py").resolve() and flag == inserted
    assert "_serve_main(sys.argv[2:])" in serve_line


_finite = st.floats(-50.0, 50.0, allow_nan=False, allow_subnormal=False)


def _spd(seed: int, n: int) -> np.ndarray:
    m = np.random.default_rng(seed).normal(size=(n, n))
    return m @ m.T + 0.1 * np.eye(n)


@settings(max_examples=60, deadline=None)
@given(e=st.tuples(_finite, _finite, _finite, _finite),
       q=st.tuples(st.floats(0.0, 20.0), st.floats(0.0, 20.0)),
       axes=st.tuples(st.floats(0.1, 10.0), st.floats(0.1, 10.0)),
       sigma=st.sampled_from([1.0, -1.0]))  # fmt: skip
def test_scalar_kernels_interpreted_give_their_compiled_bits(e, q, axes, sigma) -> None:
    """What the tiered mode runs before a kernel compiles (its source, ``python()``) returns
    the compiled kernel's bits, on random inputs of scalar kernels with hypot, square roots,
    divisions and a Newton loop (CPython's own ``math.hypot`` would not: a test below)."""
    assert ellipse_axes.python()(*e) == ellipse_axes(*e)
    a0, a1 = max(axes), min(axes)
    sa0, sa1 = sigma * a0 * a0, sigma * a1 * a1
    lo = max(-sa0, -sa1) + 1e-9 * a0 * a0  # right of every pole 1 / (nu + sa_i)
    args = (q[0], q[1], a0, a1, sa0, sa1, lo, sigma)
    interpreted, compiled = dual_bound.python()(*args), dual_bound(*args)
    assert interpreted == compiled or (np.isnan(interpreted) and np.isnan(compiled))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 4), k=st.integers(1, 6))
def test_array_kernels_interpreted_give_their_compiled_bits(seed: int, n: int, k: int) -> None:
    """The same for array kernels: quadratic forms, a Cholesky factor and a Jacobi
    eigen-decomposition (in place) of random symmetric positive-definite matrices."""
    rng = np.random.default_rng(seed)
    d, centers = rng.normal(size=n + 2), rng.normal(size=(k, n))
    E = np.stack([_spd(seed + j, n) for j in range(k)])
    assert np.array_equal(quadratic_forms.python()(d, centers, E), quadratic_forms(d, centers, E))
    S = _spd(seed, n)
    assert np.array_equal(_cholesky_lower.python()(S), _cholesky_lower(S))
    outs = []
    for run in (_jacobi_eigh.python(), _jacobi_eigh):
        a, U, s = S.copy(), np.empty((n, n)), np.empty(n)
        with np.errstate(all="ignore"):  # as the tiered mode runs it
            run(a, U, s)
        outs.append((a, U, s))
    for x, y in zip(*outs, strict=True):
        assert np.array_equal(x, y)


def test_the_tiers_hypot_is_numbas_where_cpythons_is_not() -> None:
    """numba's ``math.hypot`` is the C library's; CPython's rounds on its own, so the tiers
    run kernels with ``_MATH.hypot`` (the C library's through numpy)."""

    @numba.njit(cache=False)
    def hypots(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = np.empty(x.size)
        for i in range(x.size):
            out[i] = math.hypot(x[i], y[i])
        return out

    x, y = np.random.default_rng(0).normal(size=(2, 20000)) * 10.0
    compiled = hypots(x, y)
    ours = np.array([_tiers._MATH.hypot(a, b) for a, b in zip(x.tolist(), y.tolist())])
    cpython = np.array([math.hypot(a, b) for a, b in zip(x.tolist(), y.tolist())])
    assert np.array_equal(ours, compiled)
    assert not np.array_equal(cpython, compiled)  # why _MATH exists
    assert _tiers._MATH.sqrt is math.sqrt and _tiers._MATH.atan2 is math.atan2


def test_kernel_modules_read_math_through_the_module() -> None:
    """The tiers swap ``math`` in a kernel's globals (``_MATH``); a name bound by ``from math
    import`` (or ``math`` under another name) would keep CPython's ``hypot``."""
    from fmpc_shield import _jit

    binding = re.compile(rb"^\s*(from\s+math\s+import|import\s+math\s+as)\b", re.MULTILINE)
    offenders = [name for name, _, source in _jit._kernel_sources() if binding.search(source)]
    assert offenders == []


#: Seeded shielded rollouts under options the registered ids' defaults do not reach (the ECBF
#: filter, polygon and box obstacles, moving and appearing barriers): a digest of the states and
#: rewards per case, as JSON.
_OPTIONS = """
import hashlib, json
import gymnasium as gym, numpy as np
import fmpc_shield
car, quad = "fmpc_shield/AckermannBarriersShielded-v0", "fmpc_shield/QuadrotorBarriersShielded-v0"
cases = [(car, {"filter": "ecbf"}), (car, {"config": {"polygon_fraction": 0.5}}),
         (quad, {"config": {"box_fraction": 0.5, "moving": True, "appear": True}})]
out = []
for env_id, kwargs in cases:
    env = gym.make(env_id, **kwargs)
    h = hashlib.sha256()
    env.reset(seed=1)
    env.action_space.seed(1)
    for _ in range(20):
        _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        h.update(np.asarray(env.unwrapped.state, dtype=np.float64).tobytes())
        h.update(np.float64(reward).tobytes())
        if terminated or truncated:
            break
    out.append(h.hexdigest())
print(json.dumps(out))
"""


def test_options_beyond_the_ids_interpreted_give_the_compiled_bits(tmp_path: Path) -> None:
    compiled = _run(_OPTIONS, cache=None, mode="compile")  # the suite's cache
    interpreted = _run(_OPTIONS, cache=tmp_path, mode="interpret")
    assert interpreted == compiled and len(set(compiled)) == 3

"""The cold start: how long a fresh process takes to its first shielded step, with an empty
numba cache and with a warm one (every kernel loaded).

Each measurement is one fresh interpreter (``measure``) with ``NUMBA_CACHE_DIR`` pointed at a
folder of the caller's (``fmpc_shield._jit`` honours it: the first of its cache places) and
``FMPC_SHIELD_JIT`` set (``fmpc_shield._tiers``); the child times ``import fmpc_shield``,
``gym.make`` of the platform's shielded id, ``reset``, the first and the second step, and
records every numba compile in it with numba's event API (``numba.core.event``, the
``"numba:compile"`` event: it fires for a compile and not for a load from the cache), so the
report says which kernels compiled in which phase and how long each took (its own time, the
numba library functions it pulled in, and in all with the kernels it calls). The parent times
the whole process (wall and CPU) and, where the process started a compile server, waits for the
server to finish (``server_s``). Per platform a round measures ``LABELS``: the cold start a
user gets (tiered: the kernels run as Python while the server compiles them), a process that
loads the cache the server filled, and the cold start that compiles every kernel in the process
(numba's way, ``FMPC_SHIELD_JIT=compile``; its compiles make the kernel table).

::

    python scripts/cold_start.py [--platforms car,quadrotor] [--repeats 3] [--out DIR]

prints a table of medians (each round's processes interleaved) and the costliest kernel
compiles per platform, and writes ``cold_start.json`` into ``--out``.
``scripts/bench.py`` imports ``measure`` (``sys.path`` starts with ``scripts/``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

from cli_checks import output_dir, positive_int

#: The shielded id of each platform.
PLATFORMS = {
    "car": "fmpc_shield/AckermannBarriersShielded-v0",
    "quadrotor": "fmpc_shield/QuadrotorBarriersShielded-v0",
}
#: The processes of a round, per platform (label, ``FMPC_SHIELD_JIT``, whether the cache is
#: emptied first): the cold start a user gets (tiered: kernels run as Python while a server
#: compiles them), a process of the cache it filled, and the cold start of numba's way (every
#: kernel compiled in the process).
LABELS = (
    ("empty cache", "tiered", True),
    ("warm cache", "tiered", False),
    ("empty cache, compiling", "compile", True),
)
#: The label of the process that compiles in itself: its compiles make the kernel table.
COMPILING = LABELS[2][0]
#: The phases the child times, in order.
PHASES = ("import", "make", "reset", "first_step", "second_step")


def _child(platform: str) -> dict[str, Any]:
    """In the fresh interpreter: the phases' times and every compile (see the docstring)."""
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    import logging

    from numba.core import event

    records: list[dict[str, Any]] = []
    stack: list[list[Any]] = []
    phase = ["import"]

    def name(dispatcher: Any) -> str:
        fn = dispatcher.py_func
        return f"{fn.__module__}.{fn.__qualname__}"

    class Listener(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            stack.append([ev.data["dispatcher"], time.perf_counter(), 0.0])

        def on_end(self, ev: event.Event) -> None:
            dispatcher, t0, nested = stack.pop()
            total = time.perf_counter() - t0
            if stack:
                stack[-1][2] += total
            owner = next((name(d) for d, _, _ in reversed(stack)
                          if name(d).startswith("fmpc_shield")), None)  # fmt: skip
            records.append({"name": name(dispatcher), "args": str(ev.data["args"]),
                            "total_s": total, "self_s": total - nested, "phase": phase[0],
                            "depth": len(stack), "owner": owner})  # fmt: skip

    event.register("numba:compile", Listener())
    messages: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            messages.append(record.getMessage())

    logger = logging.getLogger("fmpc_shield")
    logger.setLevel(logging.INFO)
    logger.addHandler(Collect())

    times: dict[str, float] = {}
    mark = time.perf_counter()

    def done(key: str, following: str) -> None:
        nonlocal mark
        now = time.perf_counter()
        times[f"{key}_s"] = now - mark if key != "import" else now - t_start
        mark, phase[0] = now, following

    import gymnasium as gym

    import fmpc_shield

    done("import", "make")
    env = gym.make(PLATFORMS[platform])
    done("make", "reset")
    env.reset(seed=0)
    env.action_space.seed(0)
    done("reset", "first_step")
    env.step(env.action_space.sample())
    done("first_step", "second_step")
    times["to_first_step_s"] = time.perf_counter() - t_start
    env.step(env.action_space.sample())
    done("second_step", "end")
    env.close()
    from fmpc_shield import _jit

    flush = getattr(_jit, "flush_compile_log", None)
    if flush is not None:
        flush()
    ours = [r for r in records if r["name"].startswith("fmpc_shield")]
    try:
        from fmpc_shield import _tiers
    except ImportError:  # sources before the tiered mode: every kernel compiles in the process
        _tiers = None
    return {
        **times,
        "mode": "compile" if _tiers is None else _tiers.mode(),
        "server_pid": None if _tiers is None else _tiers.server_pid(),
        "cpu_s": time.process_time() - cpu_start,
        "version": fmpc_shield.__version__,
        "kernels_compiled": len(ours),
        "internals_compiled": len(records) - len(ours),
        "compile_s": sum(r["total_s"] for r in records if r["depth"] == 0),
        "compiles": records,
        "log": messages,
    }


def measure(
    platform: str, cache_dir: str | os.PathLike[str], mode: str = "tiered"
) -> dict[str, Any]:
    """One fresh process to the second shielded step of ``platform`` (``"car"`` or
    ``"quadrotor"``) with ``NUMBA_CACHE_DIR=cache_dir`` and ``FMPC_SHIELD_JIT=mode``: the
    phases' times (s), the process's wall and CPU time, the compiles in it (each kernel's name,
    signature, phase and times) and the package's log messages. An empty ``cache_dir`` measures
    the cold start, a filled one the warm start. Where the process started a compile server
    (the tiered mode's, ``fmpc_shield._tiers``), this waits for it to finish what it was asked:
    ``server_s``, from the process's start to the server's exit (the cache then holds every
    kernel the process called)."""
    if platform not in PLATFORMS:
        raise ValueError(f"platform must be one of {sorted(PLATFORMS)}, got {platform!r}")
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env["NUMBA_CACHE_DIR"] = str(cache_dir)
    env["FMPC_SHIELD_JIT"] = mode
    env.setdefault("OMP_NUM_THREADS", "1")
    before = os.times()
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, __file__, "--child", platform], env=env,
                          capture_output=True, text=True, timeout=900)  # fmt: skip
    wall = time.perf_counter() - t0
    after = os.times()
    if proc.returncode != 0:
        raise RuntimeError(f"the {platform} child failed:\n{proc.stderr[-4000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    pid = out.get("server_pid")
    out["server_s"] = None if pid is None else _wait_gone(pid) - t0
    out.update(platform=platform, process_s=wall,
               process_cpu_s=(after.children_user - before.children_user)
               + (after.children_system - before.children_system))  # fmt: skip
    return out


def _wait_gone(pid: int, timeout: float = 900.0) -> float:
    """The ``perf_counter`` at which process ``pid`` (not a child of this one) has exited,
    polled every 50 ms."""
    deadline = time.perf_counter() + timeout
    while time.perf_counter() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return time.perf_counter()
        time.sleep(0.05)
    raise RuntimeError(f"the compile server {pid} still runs after {timeout:.0f} s")


def kernel_table(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per compiled function of the package (name and signature), the medians over ``runs``
    of its own compile time, of the numba library functions compiled inside it, and of its
    time with the kernels it calls; sorted by own plus library time, largest first."""
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    for run in runs:
        internals: dict[str, float] = {}
        for r in run["compiles"]:
            if not r["name"].startswith("fmpc_shield") and r["owner"]:
                internals[r["owner"]] = internals.get(r["owner"], 0.0) + r["self_s"]
        for r in run["compiles"]:
            if r["name"].startswith("fmpc_shield"):
                row = rows.setdefault((r["name"], r["args"]), {
                    "kernel": r["name"].removeprefix("fmpc_shield."), "args": r["args"],
                    "phase": r["phase"], "self_s": [], "library_s": [], "total_s": []})  # fmt: skip
                row["self_s"].append(r["self_s"])
                row["library_s"].append(internals.pop(r["name"], 0.0))
                row["total_s"].append(r["total_s"])
    out = []
    for row in rows.values():
        for key in ("self_s", "library_s", "total_s"):
            row[key] = statistics.median(row[key])
        out.append(row)
    return sorted(out, key=lambda r: -(r["self_s"] + r["library_s"]))


def _median(runs: list[dict[str, Any]], key: str) -> float:
    return statistics.median(r[key] for r in runs)


def _summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    keys = [f"{p}_s" for p in PHASES]
    keys += ["to_first_step_s", "process_s", "process_cpu_s", "compile_s"]
    keys += ["kernels_compiled", "internals_compiled"]
    served = [r["server_s"] for r in runs if r.get("server_s") is not None]
    server = statistics.median(served) if len(served) == len(runs) else None
    return {key: _median(runs, key) for key in keys} | {"server_s": server, "n": len(runs)}


def report(results: dict[str, Any], top: int) -> str:
    """The table of medians and each platform's costliest kernel compiles, as text."""
    w = max(map(len, results["summary"]), default=0) + 1
    head = (f"{'':{w}s}{'import':>8s}{'make':>8s}{'reset':>8s}{'step 1':>8s}{'step 2':>9s}"
            f"{'to 1st':>8s}{'process':>9s}{'cpu':>7s}{'compiled':>10s}{'server':>8s}")  # fmt: skip
    lines = [f"medians of {results['repeats']} fresh processes (s; step 2 in ms), load average "
             f"{results['load_before'][0]:.2f} before, {results['load_after'][0]:.2f} after",
             head]  # fmt: skip
    for label, s in results["summary"].items():
        lines.append(
            f"{label:{w}s}{s['import_s']:8.2f}{s['make_s']:8.2f}{s['reset_s']:8.2f}"
            f"{s['first_step_s']:8.2f}{1e3 * s['second_step_s']:9.2f}{s['to_first_step_s']:8.2f}"
            f"{s['process_s']:9.2f}{s['process_cpu_s']:7.2f}"
            f"{s['kernels_compiled']:5.0f}+{s['internals_compiled']:<4.0f}"
            + (f"{s['server_s']:8.2f}" if s.get("server_s") is not None else f"{'-':>8s}")
        )
    lines.append("(compiled: in the process, the package's kernels + numba's library "
                 "functions; server: from the start to the compile server's exit)")  # fmt: skip
    for platform, rows in results["kernels"].items():
        lines += ["", f"{platform}, {COMPILING}: the {top} costliest of {len(rows)} kernel "
                  "compiles in the process (s: own, numba library functions inside, with "
                  "callees)"]  # fmt: skip
        for r in rows[:top]:
            lines.append(f"  {r['self_s']:6.2f} {r['library_s']:6.2f} {r['total_s']:6.2f}  "
                         f"{r['phase']:<11s} {r['kernel']}")  # fmt: skip
    return "\n".join(lines)


def round_processes(platform: str) -> Iterator[tuple[str, dict[str, Any]]]:
    """``(label, measure's result)`` of one process of each of ``LABELS`` for ``platform``, in
    order, in one temporary cache folder (emptied where ``LABELS`` says)."""
    with tempfile.TemporaryDirectory(prefix="fmpc_shield-cold-") as cache:
        for label, mode, empty in LABELS:
            if empty:
                shutil.rmtree(cache)
                os.mkdir(cache)
            yield label, measure(platform, cache, mode)


def run(platforms: list[str], repeats: int) -> dict[str, Any]:
    """``repeats`` rounds, each per platform a process of each of ``LABELS``."""
    runs: dict[str, list[dict[str, Any]]] = {}
    total, k = len(LABELS) * repeats * len(platforms), 0
    load_before = os.getloadavg()
    for _ in range(repeats):
        for platform in platforms:
            for label, out in round_processes(platform):
                k += 1
                runs.setdefault(f"{platform}, {label}", []).append(out)
                print(f"[{k}/{total}] {platform}, {label}: first step {out['first_step_s']:.2f} "
                      f"s, process {out['process_s']:.2f} s", file=sys.stderr)  # fmt: skip
    return {
        "repeats": repeats,
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "cpu": _cpu_name(),
        "summary": {label: _summary(rs) for label, rs in runs.items()},
        "kernels": {p: kernel_table(runs[f"{p}, {COMPILING}"]) for p in platforms},
        "runs": runs,
    }


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} x {os.cpu_count()}"
    except OSError:
        pass
    return f"{os.cpu_count()} CPUs"


def _platforms(text: str) -> list[str]:
    names = [p.strip() for p in text.split(",") if p.strip()]
    bad = [p for p in names if p not in PLATFORMS]
    if not names or bad:
        raise argparse.ArgumentTypeError(
            f"must be a comma-separated list of {', '.join(PLATFORMS)}, got {text!r}"
        )
    return names


def main(argv: list[str] | None = None) -> dict[str, Any] | None:
    """The command line (module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--platforms", type=_platforms, default=list(PLATFORMS),
                   help="comma-separated: car, quadrotor (default both)")  # fmt: skip
    p.add_argument("--repeats", type=positive_int, default=3, help="rounds (default 3)")
    p.add_argument("--top", type=positive_int, default=20, help="kernels listed per platform")
    p.add_argument("--out", type=output_dir, default=None, help="folder for cold_start.json")
    p.add_argument("--child", choices=sorted(PLATFORMS), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(_child(args.child)))
        return None
    results = run(args.platforms, args.repeats)
    print(report(results, args.top))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "cold_start.json").write_text(json.dumps(results, indent=1))
        print(f"wrote {args.out / 'cold_start.json'}", file=sys.stderr)
    return results


if __name__ == "__main__":
    main()

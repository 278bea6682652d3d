"""The cold start: how long a fresh process takes to its first shielded step, with an empty
numba cache (every kernel compiled) and with a warm one (every kernel loaded).

Each measurement is one fresh interpreter (``measure``) with ``NUMBA_CACHE_DIR`` pointed at a
folder of the caller's (``fmpc_shield._jit`` honours it: the first of its cache places); the
child times ``import fmpc_shield``, ``gym.make`` of the platform's shielded id, ``reset``, the
first and the second step, and records every numba compile with numba's event API
(``numba.core.event``, the ``"numba:compile"`` event: it fires for a compile and not for a load
from the cache), so the report says which kernels compiled in which phase and how long each
took (its own time, the numba library functions it pulled in, and in all with the kernels it
calls). The parent times the whole process (wall and CPU).

::

    python scripts/cold_start.py [--platforms car,quadrotor] [--repeats 3] [--out DIR]

prints a table of medians (empty cache, then warm cache per platform, each repeat interleaved)
and the kernels of the first cold car step, and writes ``cold_start.json`` into ``--out``.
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
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

from cli_checks import output_dir, positive_int

#: The shielded id of each platform.
PLATFORMS = {
    "car": "fmpc_shield/AckermannBarriersShielded-v0",
    "quadrotor": "fmpc_shield/QuadrotorBarriersShielded-v0",
}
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
    return {
        **times,
        "cpu_s": time.process_time() - cpu_start,
        "version": fmpc_shield.__version__,
        "kernels_compiled": len(ours),
        "internals_compiled": len(records) - len(ours),
        "compile_s": sum(r["total_s"] for r in records if r["depth"] == 0),
        "compiles": records,
        "log": messages,
    }


def measure(platform: str, cache_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """One fresh process to the second shielded step of ``platform`` (``"car"`` or
    ``"quadrotor"``) with ``NUMBA_CACHE_DIR=cache_dir``: the phases' times (s), the process's
    wall and CPU time, the compiles (each kernel's name, signature, phase and times) and the
    package's log messages. An empty ``cache_dir`` measures the cold start, a filled one the
    warm start."""
    if platform not in PLATFORMS:
        raise ValueError(f"platform must be one of {sorted(PLATFORMS)}, got {platform!r}")
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env["NUMBA_CACHE_DIR"] = str(cache_dir)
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
    out.update(platform=platform, process_s=wall,
               process_cpu_s=(after.children_user - before.children_user)
               + (after.children_system - before.children_system))  # fmt: skip
    return out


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
    return {key: _median(runs, key) for key in keys} | {"n": len(runs)}


def report(results: dict[str, Any], top: int) -> str:
    """The table of medians and the slowest kernels of the first cold car step, as text."""
    head = (f"{'':22s}{'import':>8s}{'make':>8s}{'reset':>8s}{'step 1':>8s}{'step 2':>9s}"
            f"{'to 1st':>8s}{'process':>9s}{'cpu':>7s}{'compiled':>10s}")  # fmt: skip
    lines = [f"medians of {results['repeats']} fresh processes (s; step 2 in ms), load average "
             f"{results['load_before'][0]:.2f} before, {results['load_after'][0]:.2f} after",
             head]  # fmt: skip
    for label, s in results["summary"].items():
        lines.append(
            f"{label:22s}{s['import_s']:8.2f}{s['make_s']:8.2f}{s['reset_s']:8.2f}"
            f"{s['first_step_s']:8.2f}{1e3 * s['second_step_s']:9.2f}{s['to_first_step_s']:8.2f}"
            f"{s['process_s']:9.2f}{s['process_cpu_s']:7.2f}"
            f"{s['kernels_compiled']:5.0f}+{s['internals_compiled']:<4.0f}"
        )
    lines.append("(compiled: the package's kernels + numba's library functions)")
    for platform, rows in results["kernels"].items():
        lines += ["", f"{platform}, empty cache: the {top} costliest of {len(rows)} kernel "
                  "compiles (s: own, numba library functions inside, with callees)"]  # fmt: skip
        for r in rows[:top]:
            lines.append(f"  {r['self_s']:6.2f} {r['library_s']:6.2f} {r['total_s']:6.2f}  "
                         f"{r['phase']:<11s} {r['kernel']}")  # fmt: skip
    return "\n".join(lines)


def run(platforms: list[str], repeats: int) -> dict[str, Any]:
    """``repeats`` rounds, each an empty-cache then a warm-cache process per platform."""
    runs: dict[str, list[dict[str, Any]]] = {}
    total, k = 2 * repeats * len(platforms), 0
    load_before = os.getloadavg()
    for _ in range(repeats):
        for platform in platforms:
            cache = tempfile.mkdtemp(prefix="fmpc_shield-cold-")
            try:
                for label in ("empty cache", "warm cache"):
                    k += 1
                    print(f"[{k}/{total}] {platform}, {label} ...", end=" ", file=sys.stderr,
                          flush=True)  # fmt: skip
                    out = measure(platform, cache)
                    runs.setdefault(f"{platform}, {label}", []).append(out)
                    print(f"first step {out['first_step_s']:.2f} s, process "
                          f"{out['process_s']:.2f} s", file=sys.stderr)  # fmt: skip
            finally:
                shutil.rmtree(cache, ignore_errors=True)
    return {
        "repeats": repeats,
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "cpu": _cpu_name(),
        "summary": {label: _summary(rs) for label, rs in runs.items()},
        "kernels": {p: kernel_table(runs[f"{p}, empty cache"]) for p in platforms},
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

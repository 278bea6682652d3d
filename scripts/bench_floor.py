"""The bench's floor: DAQP alone on the very QPs a shield step hands it, beside the step; and
the Python calls a step makes (``scripts/bench.py`` reports both, per workload).

* ``capture``: one replay of a recorded workload (``bench_steps.Workload``) through a fresh
  shield with every ``daqp.solve`` call of the ``fmpc_shield`` modules wrapped
  (``DAQPCapture``: the module attribute replaced for the replay, the backend untouched): each
  call's arguments copied, settings and warm-start options (``sense``, ``primal_start``, ...)
  included, grouped by step (a step with a working set calls DAQP several times).
* ``floor``: after an untimed warm-up replay, passes that alternate a timed replay of the steps
  (one shield throughout, reset at episode starts, as ``bench_steps.breakdown``) with a timed
  replay of the captured calls (``daqp.solve`` on fresh copies of the arguments, the copy
  outside the clock); per step the median of the passes, a step's floor the sum of its calls.
  Means and medians of the step and of DAQP alone, and their ratios (step / DAQP).
  ``replay_mismatches`` counts the calls whose exit flag or answer differs from the captured
  call's own (0: the floor solved the same QPs).
* ``profile_calls``: cProfile over a replay (after an unprofiled warm-up replay): function
  calls per step, Python functions against builtins, primitive calls, the numba runtime's
  callbacks (``_numba_unpickle``, and every call into numba's own Python), the top callees.

Run alone, it records one workload and prints its floor and call counts as JSON::

    python scripts/bench_floor.py [--workload env|paper|quadrotor] [--steps 200] [--passes 3]
"""

from __future__ import annotations

import argparse
import cProfile
import importlib
import json
import pstats
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the scripts beside this one

import bench_steps
import daqp
import numpy as np
from cli_checks import positive_int

#: One captured ``daqp.solve`` call: positional and keyword arguments (arrays copied), and what
#: it returned then (exit flag, answer).
Call = tuple[tuple[Any, ...], dict[str, Any], int, Any]


def _copy(value: Any) -> Any:
    return value.copy() if isinstance(value, np.ndarray) else value


class _Recording:
    """Stands in for the ``daqp`` module: ``solve`` records, everything else is DAQP's."""

    def __init__(self, capture: DAQPCapture) -> None:
        self._capture = capture

    def __getattr__(self, name: str) -> Any:
        return getattr(daqp, name)

    def solve(self, *args: Any, **kwargs: Any) -> Any:
        return self._capture.record(args, kwargs)


class DAQPCapture:
    """Within the block, every ``daqp.solve`` made through an ``fmpc_shield`` module (its
    ``daqp`` attribute, or a ``solve`` imported from DAQP) is recorded into ``self.step``."""

    def __init__(self) -> None:
        self.step: list[Call] = []
        self._patched: list[tuple[Any, str, Any]] = []

    def record(self, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        copies = tuple(_copy(a) for a in args), {k: _copy(v) for k, v in kwargs.items()}
        out = daqp.solve(*args, **kwargs)
        self.step.append((*copies, int(out[2]), _copy(out[0])))
        return out

    def __enter__(self) -> DAQPCapture:
        proxy = _Recording(self)
        for name, module in list(sys.modules.items()):
            if not name.startswith("fmpc_shield") or module is None:
                continue
            for attr, real, fake in (("daqp", daqp, proxy), ("solve", daqp.solve, proxy.solve)):
                if getattr(module, attr, None) is real:
                    self._patched.append((module, attr, real))
                    setattr(module, attr, fake)
        return self

    def __exit__(self, *exc: object) -> None:
        for module, attr, real in reversed(self._patched):
            setattr(module, attr, real)
        self._patched.clear()


def capture(work: bench_steps.Workload) -> list[list[Call]]:
    """The ``daqp.solve`` calls of every recorded step (in order; episode starts dropped)."""
    importlib.import_module("fmpc_shield.qp.backends.daqp")  # loaded before it is patched
    shield = bench_steps.make_shield(work)
    out: list[list[Call]] = []
    with DAQPCapture() as cap:
        for case in work.steps:
            if case is None:
                shield.reset()
                continue
            cap.step = []
            shield.step(*case)
            out.append(cap.step)
    return out


def _time_calls(steps: list[list[Call]]) -> tuple[list[float], list[float], int]:
    """One timed pass over the captured calls: per step the ms in ``daqp.solve`` and in DAQP's
    own timers (setup and solve), and the calls whose result differs from the captured one."""
    wall, internal, mismatches = [], [], 0
    for calls in steps:
        total = inner = 0.0
        for args, kwargs, flag, x in calls:
            a, kw = tuple(_copy(v) for v in args), {k: _copy(v) for k, v in kwargs.items()}
            t0 = time.perf_counter()
            out = daqp.solve(*a, **kw)
            total += time.perf_counter() - t0
            info = out[3]
            inner += float(info.get("setup_time", 0.0)) + float(info.get("solve_time", 0.0))
            same = int(out[2]) == flag and (flag != 1 or np.array_equal(out[0], x))
            mismatches += not same
        wall.append(1e3 * total)
        internal.append(1e3 * inner)
    return wall, internal, mismatches


def _time_steps(shield: Any, work: bench_steps.Workload) -> list[float]:
    """One timed replay of the recorded steps (ms each; the shield reset at episode starts)."""
    out = []
    for case in work.steps:
        if case is None:
            shield.reset()
            continue
        t0 = time.perf_counter()
        shield.step(*case)
        out.append(1e3 * (time.perf_counter() - t0))
    return out


def _mean_median(values: np.ndarray) -> dict[str, float]:
    return {
        "mean": float(values.mean()),
        "median": float(np.median(values)),
        "p95": float(np.percentile(values, 95)),
    }


def floor(work: bench_steps.Workload, passes: int) -> dict[str, Any]:
    """The step against DAQP alone on its captured QPs (module docstring), ``passes`` passes of
    each, interleaved."""
    steps = capture(work)
    shield = bench_steps.make_shield(work)
    _time_steps(shield, work)  # a warm-up replay: the shield's first steps build its caches
    step_runs, daqp_runs, inner_runs, mismatches = [], [], [], 0
    for _ in range(passes):
        step_runs.append(_time_steps(shield, work))
        wall, inner, bad = _time_calls(steps)
        daqp_runs.append(wall)
        inner_runs.append(inner)
        mismatches += bad
    step = np.median(step_runs, axis=0)
    alone = np.median(daqp_runs, axis=0)
    calls = [len(c) for c in steps]
    arrays = [call[0] for c in steps for call in c if len(call[0]) > 2]
    variables = [np.shape(a[0])[0] for a in arrays]
    rows = [np.shape(a[2])[0] for a in arrays]
    kwargs = sorted({k for c in steps for call in c for k in call[1]})
    positional = max((len(call[0]) for c in steps for call in c), default=0)
    s, d = _mean_median(step), _mean_median(alone)
    return {
        "steps": len(steps),
        "passes": passes,
        "daqp_calls": int(sum(calls)),
        "daqp_calls_per_step": float(np.mean(calls)) if calls else 0.0,
        "steps_without_daqp": int(sum(n == 0 for n in calls)),
        "positional_arguments": positional,
        "settings": kwargs,
        "qp_variables_median": float(np.median(variables)) if variables else None,
        "qp_dense_rows_median": float(np.median(rows)) if rows else None,
        "step_ms": s,
        "daqp_ms": d,
        "daqp_internal_ms_mean": float(np.median(inner_runs, axis=0).mean()),
        "mean_ratio": s["mean"] / d["mean"] if d["mean"] > 0 else None,
        "median_ratio": s["median"] / d["median"] if d["median"] > 0 else None,
        "above_floor_ms_mean": s["mean"] - d["mean"],
        "replay_mismatches": mismatches,
    }


_PROFILER_OWN = "<method 'disable' of '_lsprof.Profiler' objects>"


def profile_calls(work: bench_steps.Workload, top: int = 8) -> dict[str, Any]:
    """Function calls per ``Shield.step`` (cProfile over the second of two replays; only the
    steps are profiled, not the resets)."""
    shield = bench_steps.make_shield(work)
    prof = cProfile.Profile()
    steps = 0
    for profiled in (False, True):
        for case in work.steps:
            if case is None:
                shield.reset()
                continue
            if profiled:
                prof.enable()
                shield.step(*case)
                prof.disable()
                steps += 1
            else:
                shield.step(*case)
    stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    total = primitive = python = unpickle = numba_py = 0
    by_function: list[tuple[int, str]] = []
    for (filename, line, name), (cc, nc, *_rest) in stats.items():
        if filename == "~" and name == _PROFILER_OWN:
            continue
        total += nc
        primitive += cc
        if filename != "~":
            python += nc
            by_function.append((nc, f"{Path(filename).name}:{line}({name})"))
            numba_py += nc * ("/numba/" in filename.replace("\\", "/"))
        unpickle += nc * (name == "_numba_unpickle")
    n = max(steps, 1)
    by_function.sort(reverse=True)
    return {
        "steps": steps,
        "calls_per_step": total / n,
        "primitive_calls_per_step": primitive / n,
        "python_calls_per_step": python / n,
        "builtin_calls_per_step": (total - python) / n,
        "numba_unpickle_per_step": unpickle / n,
        "numba_python_calls_per_step": numba_py / n,
        "top_python": [[name, nc / n] for nc, name in by_function[:top]],
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--workload", choices=tuple(bench_steps.RECORDERS), default="env", help="what to record"
    )
    p.add_argument("--steps", type=positive_int, default=200, help="shield steps to record")
    p.add_argument("--passes", type=positive_int, default=3, help="timed passes of each")
    args = p.parse_args(argv)
    work = bench_steps.RECORDERS[args.workload](args.steps)
    report = {"floor": floor(work, args.passes), "calls": profile_calls(work)}
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()

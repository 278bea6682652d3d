"""The bench's protocol (``scripts/bench.py --processes K --pin-cpu C``): the whole bench in
``K`` fresh processes, one after another, each pinned to CPU ``C`` with ``taskset -c`` where
``taskset`` exists; then per figure the median over the processes (``aggregate``) and, for the
targets' figures and the floor's ratios, the spread (``spread``).

A module of ``scripts/bench.py``, not a script of its own.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

BENCH = Path(__file__).resolve().parent / "bench.py"
#: Figures whose spread over the processes the report keeps, beside the targets' own.
SPREAD_PATHS = {
    f"floor_{w}_{k}": ("floor", w, k)
    for w in ("paper", "env", "quadrotor")
    for k in ("mean_ratio", "median_ratio")
}


def cpu(text: str) -> int:
    """A CPU this process may run on (``os.sched_getaffinity``), for ``--pin-cpu``."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    if value < 0 or (allowed is not None and value not in allowed):
        raise argparse.ArgumentTypeError(
            f"must be one of this process's CPUs {allowed}, got {text!r}"
        )
    return value


def run_processes(args: list[str], processes: int, pin_cpu: int | None) -> dict[str, Any]:
    """``scripts/bench.py ARGS`` in ``processes`` fresh processes, one after another (each into
    a folder of its own); their reports and how they ran."""
    taskset = shutil.which("taskset") if pin_cpu is not None else None
    if pin_cpu is not None and taskset is None:
        print("bench: no taskset here; the processes are not pinned", file=sys.stderr)
    load_start = list(os.getloadavg())
    reports, runs = [], []
    with tempfile.TemporaryDirectory(prefix="fmpc-bench-") as tmp:
        for k in range(processes):
            out = Path(tmp) / str(k)
            cmd = [sys.executable, str(BENCH), *args, "--out", str(out)]
            if taskset is not None:
                cmd = [taskset, "-c", str(pin_cpu), *cmd]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                raise RuntimeError(f"bench process {k + 1} failed:\n{proc.stderr[-4000:]}")
            report = json.loads((out / "bench.json").read_text())
            reports.append(report)
            m = report["machine"]
            runs.append({"wall_s": wall, "load_average_start": m["load_average_start"],
                         "load_average_end": m["load_average_end"]})  # fmt: skip
            print(f"bench: process {k + 1}/{processes} done in {wall:.0f} s", file=sys.stderr)
    return {
        "reports": reports,
        "processes": processes,
        "pin_cpu": pin_cpu,
        "pinned": taskset is not None,
        "taskset": taskset,
        "load_average_start": load_start,
        "load_average_end": list(os.getloadavg()),
        "per_process": runs,
    }


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def aggregate(values: list[Any]) -> Any:
    """The reports merged leaf by leaf: a number the median over the processes (kept as it is
    where every process has the same), a dict key by key (the union of the keys), a list item
    by item where every process has one of the same length; anything else the first's."""
    first = values[0]
    if isinstance(first, dict):
        keys = list(dict.fromkeys(k for v in values if isinstance(v, dict) for k in v))
        return {
            k: aggregate([v[k] for v in values if isinstance(v, dict) and k in v]) for k in keys
        }
    if isinstance(first, list):
        if all(isinstance(v, list) and len(v) == len(first) for v in values):
            return [aggregate(list(items)) for items in zip(*values, strict=True)]
        return first
    if _number(first):
        numbers = [v for v in values if _number(v)]
        if all(v == first for v in numbers):
            return first
        return float(np.median(numbers))
    return first


def lookup(report: dict[str, Any], path: tuple[str, ...]) -> Any:
    """``report[path[0]][path[1]]...``, or None where a step of the path is missing or None."""
    value: Any = report
    for part in path:
        if not isinstance(value, dict) or value.get(part) is None:
            return None
        value = value[part]
    return value


def spread(reports: list[dict[str, Any]], paths: dict[str, tuple[str, ...]]) -> dict[str, Any]:
    """Per named figure: every process's value, and their min, median and max."""
    out = {}
    for name, path in paths.items():
        values = [lookup(r, path) for r in reports]
        numbers = [v for v in values if _number(v)]
        if numbers:
            out[name] = {
                "min": min(numbers),
                "median": float(np.median(numbers)),
                "max": max(numbers),
                "values": values,
            }
    return out

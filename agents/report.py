"""A sweep's report: statistics over seeds per grid point, as a Markdown table and a figure.

``aggregate`` groups the runs by grid point less the seed and reports, for every headline
metric (``HEADLINE_METRICS``), the mean, the sample standard deviation (``ddof=1``; ``None``
with one seed), min, max and the per-seed values; ``write_markdown`` and ``plot_sweep`` write
``sweep.md`` and ``sweep.png`` (metrics against the swept parameter, error bars over seeds).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fmpc_shield.agents.grid import format_value
from fmpc_shield.agents.store import RunRecord, canonical_json
from fmpc_shield.agents.sweep_spec import SEED_KEY
from fmpc_shield.errors import ArgumentTypeError

__all__ = ["HEADLINE_METRICS", "aggregate", "plot_sweep", "write_markdown"]

#: The metrics every run reports and the aggregate summarises: final-evaluation return,
#: success rate, violation rate (episodes with any violation) and shield interventions per
#: episode; violating training steps, training throughput, and the task's wall time.
HEADLINE_METRICS = (
    "return_mean",
    "success_rate",
    "violation_rate",
    "interventions_per_episode",
    "train_violation_steps",
    "env_steps_per_s",
    "wall_s",
)
_METRIC_LABELS = {
    "return_mean": "eval return",
    "success_rate": "eval success rate",
    "violation_rate": "eval violation rate",
    "interventions_per_episode": "eval interventions / episode",
    "train_violation_steps": "training violation steps",
    "env_steps_per_s": "training env steps / s",
    "wall_s": "run wall time (s)",
}
_METRIC_DIGITS = {
    "return_mean": 1,
    "success_rate": 2,
    "violation_rate": 2,
    "interventions_per_episode": 1,
    "train_violation_steps": 1,
    "env_steps_per_s": 0,
    "wall_s": 1,
}


def _statistics(values: Sequence[float]) -> dict[str, Any]:
    if not values:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None, "values": []}
    arr = np.asarray(values, dtype=float)
    return {
        "n": int(arr.size),
        "mean": float(arr.mean()),
        "std": float(arr.std(ddof=1)) if arr.size > 1 else None,
        "min": float(arr.min()),
        "max": float(arr.max()),
        "values": [float(v) for v in arr],
    }


def _finite(value: Any) -> bool:
    return (
        not isinstance(value, bool)
        and isinstance(value, (int, float, np.integer, np.floating))
        and math.isfinite(float(value))
    )


def aggregate(
    records: Sequence[RunRecord],
    *,
    metrics: Sequence[str] = HEADLINE_METRICS,
    seed_key: str = SEED_KEY,
) -> dict[str, Any]:
    """Statistics over seeds per grid point (the params less ``seed_key``).

    Returns ``{"metrics", "swept", "counts", "groups", "failed", "pending"}``; each group has
    ``point`` (its params less the seed), ``run_ids``, ``seeds`` (finished runs),
    ``failed_seeds``, ``pending_seeds``, the counts, and ``metrics[name] = {n, mean, std, min,
    max, values}`` over its finished runs: ``std`` is the sample standard deviation
    (``ddof=1``), None with a single seed; a metric missing or non-finite in a run is left out
    of that run's ``n``. Groups keep the order of their first run.
    """
    metrics = tuple(metrics)
    groups: dict[str, dict[str, Any]] = {}
    swept: list[str] = []
    for record in records:
        if not isinstance(record, RunRecord):
            raise ArgumentTypeError(
                f"records must be RunRecord values, got {type(record).__name__}"
            )
        point = {k: v for k, v in record.params.items() if k != seed_key}
        for key in point:
            if key not in swept:
                swept.append(key)
        group = groups.setdefault(
            canonical_json(point),
            {
                "point": copy.deepcopy(point),
                "run_ids": [],
                "seeds": [],
                "failed_seeds": [],
                "pending_seeds": [],
                "_records": [],
            },
        )
        group["run_ids"].append(record.run_id)
        group["_records"].append(record)
        target = {"finished": "seeds", "failed": "failed_seeds", "pending": "pending_seeds"}
        group[target[record.status]].append(record.seed)
    out_groups = []
    for group in groups.values():
        finished = [r for r in group.pop("_records") if r.status == "finished"]
        group["runs"] = len(group["run_ids"])
        group["finished"] = len(group["seeds"])
        group["failed"] = len(group["failed_seeds"])
        group["pending"] = len(group["pending_seeds"])
        group["metrics"] = {
            name: _statistics(
                [float(r.metrics[name]) for r in finished if _finite(r.metrics.get(name))]
            )
            for name in metrics
        }
        out_groups.append(group)
    failed = [
        {
            "run_id": r.run_id,
            "params": copy.deepcopy(dict(r.params)),
            "error_type": (r.error or {}).get("error_type"),
            "message": (r.error or {}).get("message"),
        }
        for r in records
        if r.status == "failed"
    ]
    return {
        "metrics": list(metrics),
        "std": "sample standard deviation over seeds (ddof=1); null with one seed",
        "swept": swept,
        "counts": {
            "runs": len(records),
            "finished": sum(r.status == "finished" for r in records),
            "failed": len(failed),
            "pending": sum(r.status == "pending" for r in records),
        },
        "groups": out_groups,
        "failed": failed,
        "pending": [r.run_id for r in records if r.status == "pending"],
    }


def _fmt(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def write_markdown(report: Mapping[str, Any], path: str | Path, *, title: str = "sweep") -> str:
    """``sweep.md``: one row per grid point, ``mean ± std`` over seeds of each metric."""
    swept = list(report["swept"])
    metrics = list(report["metrics"])
    counts = report["counts"]
    lines = [
        f"# Sweep `{title}`",
        "",
        f"{counts['runs']} runs: {counts['finished']} finished, {counts['failed']} failed, "
        f"{counts['pending']} pending. Each cell is mean ± sample std over the finished seeds "
        "(std `-` with one seed).",
        "",
        "| " + " | ".join([*swept, "seeds", *(_METRIC_LABELS.get(m, m) for m in metrics)]) + " |",
        "|" + "---|" * (len(swept) + 1 + len(metrics)),
    ]
    for group in report["groups"]:
        cells = [format_value(group["point"].get(key)) for key in swept]
        cells.append(f"{group['finished']}/{group['runs']}")
        for name in metrics:
            stats = group["metrics"][name]
            digits = _METRIC_DIGITS.get(name, 3)
            if stats["mean"] is None:
                cells.append("-")
            else:
                cells.append(f"{_fmt(stats['mean'], digits)} ± {_fmt(stats['std'], digits)}")
        lines.append("| " + " | ".join(cells) + " |")
    if report["failed"]:
        lines += ["", "## Failed runs", ""]
        for item in report["failed"]:
            message = str(item.get("message") or "").strip().splitlines()
            first = message[0] if message else ""
            lines.append(f"- `{item['run_id']}`: {item.get('error_type')}: {first}")
    if report["pending"]:
        lines += ["", "## Pending runs", ""]
        lines += [f"- `{run_id}`" for run_id in report["pending"]]
    text = "\n".join(lines) + "\n"
    Path(path).write_text(text)
    return text


def _real(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float))


def plot_sweep(report: Mapping[str, Any], path: str | Path, *, title: str = "sweep") -> Path:
    """``sweep.png``: each headline metric against the swept parameter.

    The x axis is the first swept (non-seed) key whose values are numbers and that takes more
    than one value (else the first that takes more than one, as categories); each combination
    of the other swept keys is one series. Markers with error bars are the mean ± sample std
    over seeds, faint dots the single seeds. Uses ``matplotlib.figure.Figure`` directly (no
    pyplot, no global backend change).
    """
    from matplotlib.figure import Figure

    groups = [g for g in report["groups"] if g["finished"] > 0]
    swept = list(report["swept"])
    metrics = list(report["metrics"])
    distinct: dict[str, dict[str, Any]] = {}
    for key in swept:
        distinct[key] = {}
        for group in groups:
            distinct[key].setdefault(
                canonical_json(group["point"].get(key)), group["point"].get(key)
            )
    varying = [key for key in swept if len(distinct[key]) > 1]
    numeric = [key for key in varying if all(_real(g["point"].get(key)) for g in groups)]
    x_key = numeric[0] if numeric else (varying[0] if varying else None)
    categorical = x_key is not None and x_key not in numeric
    others = [key for key in varying if key != x_key]

    def x_of(group: Mapping[str, Any]) -> float:
        if x_key is None:
            return 0.0
        value = group["point"].get(x_key)
        if categorical:
            return float(list(distinct[x_key]).index(canonical_json(value)))
        return float(value)

    series: dict[str, list[Mapping[str, Any]]] = {}
    for group in groups:
        label = ", ".join(f"{k}={format_value(group['point'].get(k))}" for k in others)
        series.setdefault(label, []).append(group)

    ncols = 4
    nrows = max(1, math.ceil(len(metrics) / ncols))
    fig = Figure(figsize=(3.2 * ncols, 2.7 * nrows), dpi=80)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    colours = [f"C{i}" for i in range(10)]
    for ax, name in zip(axes[: len(metrics)], metrics, strict=True):
        for i, (label, members) in enumerate(series.items()):
            members = sorted(members, key=x_of)
            colour = colours[i % len(colours)]
            xs = np.array([x_of(g) for g in members], dtype=float)
            means = np.array([g["metrics"][name]["mean"] for g in members], dtype=float)
            stds = np.array(
                [g["metrics"][name]["std"] or 0.0 for g in members], dtype=float
            )  # None (one seed) draws no bar
            ax.errorbar(xs, means, yerr=stds, color=colour, marker="o", capsize=3, label=label)
            for x, group in zip(xs, members, strict=True):
                values = group["metrics"][name]["values"]
                ax.scatter(np.full(len(values), x), values, color=colour, alpha=0.3, s=10)
        ax.set_title(_METRIC_LABELS.get(name, name), fontsize=9)
        ax.set_ylabel(_METRIC_LABELS.get(name, name), fontsize=8)
        ax.grid(alpha=0.3)
        if x_key is None:
            ax.set_xticks([0.0], ["all"])
        elif categorical:
            labels = [format_value(v) for v in distinct[x_key].values()]
            ax.set_xticks(range(len(labels)), labels, fontsize=8)
        ax.set_xlabel(x_key or "", fontsize=8)
        ax.tick_params(labelsize=8)
    for ax in axes[len(metrics) :]:
        ax.set_axis_off()
    if len(series) > 1:
        handles, labels = axes[0].get_legend_handles_labels()
        legend_ax = axes[len(metrics)] if len(metrics) < axes.size else axes[0]
        legend_ax.legend(handles, labels, fontsize=7, loc="center")
    fig.suptitle(f"{title}: mean ± sample std over seeds", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path

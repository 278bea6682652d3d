"""A sweep's files on disk: canonical and atomic JSON, each run's summary or error, resuming.

Run ``<id>`` of a sweep in ``DIR`` lives in ``DIR/runs/<id>/``: ``summary.json`` once it has
finished (written last and atomically, so it is there only for a complete run) or
``error.json`` when it failed. ``load_records`` reads the state of every grid point back
(``RunRecord``), and ``to_run`` says which points a rerun has to launch: the ones without a
summary (and, unless told not to, the failed ones again). The canonical JSON form makes two
values that compare equal in Python (``1`` and ``1.0``) hash and group alike.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from fmpc_shield.errors import InvalidArgumentError

__all__ = [
    "ERROR_FILE",
    "SUMMARY_FILE",
    "RunRecord",
    "StoredPoint",
    "canonical_json",
    "load_records",
    "read_json",
    "read_summary",
    "to_run",
    "write_json_atomic",
]

SUMMARY_FILE = "summary.json"
ERROR_FILE = "error.json"


class StoredPoint(Protocol):
    """What the store reads of a grid point (``fmpc_shield.agents.grid.GridPoint``): its
    directory name, its grid values and its config (for the seed)."""

    @property
    def run_id(self) -> str: ...

    @property
    def values(self) -> dict[str, Any]: ...

    @property
    def config(self) -> Any: ...


PointT = TypeVar("PointT", bound=StoredPoint)


def _canonical(value: Any) -> Any:
    """``value`` with tuples as lists and every non-bool number as a float.

    Two values that compare equal in Python (``1`` and ``1.0``) have the same canonical form,
    so they hash alike and count as duplicates.
    """
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    return value


def canonical_json(value: Any) -> str:
    """The canonical form of ``value`` as compact JSON with sorted keys."""
    return json.dumps(_canonical(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


def write_json_atomic(path: str | Path, data: Any) -> Path:
    """Write ``data`` as JSON to ``path`` atomically: a temporary file, fsync, ``os.replace``.

    A reader sees either the old file (or none) or the complete new one, never a partial file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    return path


def read_json(path: Path) -> Any | None:
    """The JSON in ``path``, or None when it is missing or unreadable."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def read_summary(run_dir: Path, run_id: str) -> dict[str, Any] | None:
    """The ``summary.json`` of run ``run_id`` in ``run_dir`` if it finished, else None (a
    summary naming another run, e.g. a stale copy, does not count)."""
    data = read_json(run_dir / SUMMARY_FILE)
    if isinstance(data, dict) and data.get("run_id") == run_id and data.get("status") == "finished":
        return data
    return None


@dataclass(frozen=True)
class RunRecord:
    """The state of one run on disk.

    Attributes:
        run_id: the run's id.
        params: its grid values.
        seed: its training seed.
        status: ``"finished"`` (``summary.json``), ``"failed"`` (``error.json``) or
            ``"pending"`` (neither).
        metrics: the headline metrics of a finished run, else None.
        error: ``error.json`` of a failed run, else None.
    """

    run_id: str
    params: Mapping[str, Any]
    seed: int
    status: str
    metrics: Mapping[str, Any] | None = None
    error: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.status not in ("finished", "failed", "pending"):
            raise InvalidArgumentError(
                f"RunRecord.status must be 'finished', 'failed' or 'pending', got {self.status!r}"
            )
        if self.status == "finished" and not isinstance(self.metrics, Mapping):
            raise InvalidArgumentError("RunRecord.metrics must be a mapping for a finished run")


def load_records(points: Sequence[StoredPoint], out: str | Path) -> list[RunRecord]:
    """The ``RunRecord`` of every point, read from ``out/runs/<id>/``."""
    runs = Path(out) / "runs"
    records = []
    for point in points:
        run_dir = runs / point.run_id
        summary = read_summary(run_dir, point.run_id)
        error = None if summary is not None else read_json(run_dir / ERROR_FILE)
        if summary is not None:
            status = "finished"
        elif isinstance(error, dict):
            status = "failed"
        else:
            status, error = "pending", None
        records.append(
            RunRecord(
                run_id=point.run_id,
                params=point.values,
                seed=point.config.seed,
                status=status,
                metrics=None if summary is None else summary["metrics"],
                error=error,
            )
        )
    return records


def to_run(
    points: Sequence[PointT], out: str | Path, *, rerun_failed: bool
) -> tuple[list[PointT], list[str]]:
    """The points a (re)run of the sweep in ``out`` launches, and the ids it skips: those that
    finished, and with ``rerun_failed=False`` those that failed."""
    runs = Path(out) / "runs"
    todo: list[PointT] = []
    skipped: list[str] = []
    for point in points:
        run_dir = runs / point.run_id
        finished = read_summary(run_dir, point.run_id) is not None
        if finished or (not rerun_failed and (run_dir / ERROR_FILE).is_file()):
            skipped.append(point.run_id)
        else:
            todo.append(point)
    return todo, skipped

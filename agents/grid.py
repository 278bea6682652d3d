"""A sweep's grid: every point's resolved ``TrainConfig`` and its stable, readable run id.

``expand_grid`` turns a ``SweepSpec`` into ``GridPoint`` values, the cartesian product of the
grid values set into the base config (dotted keys reach into the dict fields). Each point's run
id, such as ``shield=fmpc_cbf__beta=3.0__seed=1__1a2b3c4d``, is its grid values plus the first
8 hex digits of a SHA-256 of the whole resolved config and the evaluation (``config_hash``),
so a changed base config never silently reuses an old result, and an id is the same in every
process.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from fmpc_shield.agents.config import TrainConfig
from fmpc_shield.agents.store import canonical_json
from fmpc_shield.agents.sweep_spec import SEED_KEY, EvalSpec, SweepSpec
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

__all__ = ["GridPoint", "config_hash", "expand_grid", "format_value", "run_id_for"]

#: Fields the sweep owns (``out``) or that do not change a run's outcome (left out of the hash).
UNHASHED_FIELDS = ("out", "progress_bar", "verbose")
#: Fields added after sweeps had run, hashed only when set: a run without them keeps its id.
_HASHED_WHEN_SET = {
    "platform": "car",
    "cost_limit": None,
    "lagrangian_options": {},
    "action_repeat": 1,
    "log_std_init": 0.0,
}
_ID_SAFE = re.compile(r"[^A-Za-z0-9._=+-]+")
_ID_READABLE_MAX = 150


def _set_path(data: dict[str, Any], parts: tuple[str, ...], value: Any, name: str) -> None:
    """Set ``data[parts[0]][parts[1]]... = value``, making the dicts on the way."""
    node = data
    for depth, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            where = ".".join(parts[: depth + 1])
            raise InvalidArgumentError(
                f"{name}: {where!r} is {child!r} in the base config, not a dict"
            )
        node = child
    node[parts[-1]] = copy.deepcopy(value)


def config_hash(config: TrainConfig, evaluation: EvalSpec | None = None, length: int = 8) -> str:
    """First ``length`` hex digits of the SHA-256 of the resolved config and evaluation.

    ``out``, ``progress_bar`` and ``verbose`` are left out (they do not change the outcome),
    and so are ``platform``, ``cost_limit``, ``lagrangian_options``, ``action_repeat`` and
    ``log_std_init`` at their defaults (plain PPO runs on the car keep the ids they had before
    these fields existed); numbers are hashed as floats, so ``beta: 3`` and ``beta: 3.0`` name
    the same run.
    """
    if not isinstance(config, TrainConfig):
        raise ArgumentTypeError(f"config must be a TrainConfig, got {type(config).__name__}")
    data = {
        k: v
        for k, v in config.to_dict().items()
        if k not in UNHASHED_FIELDS and not (k in _HASHED_WHEN_SET and v == _HASHED_WHEN_SET[k])
    }
    payload = {"config": data, "eval": None if evaluation is None else evaluation.to_dict()}
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()[:length]


def format_value(value: Any) -> str:
    """A grid value as it reads in run ids and tables (JSON spelling for containers)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (int, str)):
        return str(value)
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def _labels(keys: Sequence[str]) -> dict[str, str]:
    """Short labels of grid keys: the last dotted component, unless two keys share it."""
    last = [key.split(".")[-1] for key in keys]
    return {
        key: (short if last.count(short) == 1 else key)
        for key, short in zip(keys, last, strict=True)
    }


def run_id_for(params: Mapping[str, Any], config: TrainConfig, digest: str) -> str:
    """``shield=<variant>__<label>=<value>__...__seed=<s>__<digest>``, unsafe characters ``-``.

    ``params`` are the grid values; they appear in grid order, the seed last; the shield
    variant leads unless it is itself swept. A label is the key's last dotted component
    (the whole key when two keys share it). The readable part is cut at 150 characters; the
    digest (``config_hash``) keeps ids unique.
    """
    labels = _labels(list(params))
    ordered = [k for k in params if k != SEED_KEY] + [k for k in params if k == SEED_KEY]
    parts = [] if "shield" in params else [f"shield={config.shield}"]
    parts += [f"{labels[key]}={format_value(params[key])}" for key in ordered]
    readable = _ID_SAFE.sub("-", "__".join(parts))[:_ID_READABLE_MAX].strip("-_")
    return f"{readable}__{digest}" if readable else digest


@dataclass(frozen=True)
class GridPoint:
    """One run of a sweep.

    Attributes:
        index: position in the grid (``itertools.product`` order).
        params: the grid values of this point, ``(key, value)`` in grid order.
        config: the resolved ``TrainConfig``; its ``out`` is ``runs/<run_id>``, relative to the
            sweep directory (``run_sweep`` makes it absolute).
        run_id: the run's directory name under ``DIR/runs``.
        digest: ``config_hash`` of the config and the evaluation.
    """

    index: int
    params: tuple[tuple[str, Any], ...]
    config: TrainConfig
    run_id: str
    digest: str

    @property
    def values(self) -> dict[str, Any]:
        """``params`` as a dict."""
        return {key: copy.deepcopy(value) for key, value in self.params}

    @property
    def group(self) -> dict[str, Any]:
        """The grid values less the seed: the point a seed sweep averages over."""
        return {key: value for key, value in self.values.items() if key != SEED_KEY}


def expand_grid(spec: SweepSpec) -> list[GridPoint]:
    """Every grid point of ``spec``: the cartesian product of the grid values over the base.

    Each point's ``TrainConfig`` is built (and so validated) here, so a bad value fails before
    any run starts; ``torch_threads`` defaults to ``max(1, floor(num_cpus))``. Raises
    ``ValueError`` when two points resolve to the same config.
    """
    if not isinstance(spec, SweepSpec):
        raise ArgumentTypeError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    paths = {key: tuple(key.split(".")) for key in spec.keys}
    base = copy.deepcopy(dict(spec.base))
    base.setdefault("torch_threads", max(1, int(spec.num_cpus)))
    combos = itertools.product(*(values for _, values in spec.grid))
    points: list[GridPoint] = []
    by_digest: dict[str, GridPoint] = {}
    for index, combo in enumerate(combos):
        params = tuple(zip(spec.keys, combo, strict=True))
        data = copy.deepcopy(base)
        for key, value in params:
            _set_path(data, paths[key], value, f"spec['grid'][{key!r}]")
        data["out"] = "runs/pending"
        try:
            config = TrainConfig.from_dict(data)
        except (TypeError, ValueError) as exc:
            where = ", ".join(f"{k}={v!r}" for k, v in params) or "the base config"
            kind = InvalidArgumentError if isinstance(exc, ValueError) else ArgumentTypeError
            raise kind(f"spec grid point {where}: {exc}") from exc
        digest = config_hash(config, spec.evaluation)
        if digest in by_digest:
            raise InvalidArgumentError(
                f"spec grid points {by_digest[digest].values} and {dict(params)} resolve to the "
                "same TrainConfig"
            )
        run_id = run_id_for(dict(params), config, digest)
        point = GridPoint(
            index=index,
            params=params,
            config=config.replace(out=f"runs/{run_id}"),
            run_id=run_id,
            digest=digest,
        )
        by_digest[digest] = point
        points.append(point)
    return points

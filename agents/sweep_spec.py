"""A sweep spec: a base ``TrainConfig``, a grid over its fields, resources and an evaluation.

The spec is YAML (read with ``yaml.safe_load``)::

    name: beta                        # optional; titles and the plot
    base:                             # TrainConfig fields (nested dicts for the dict fields)
      shield: fmpc_cbf
      total_timesteps: 4096
      shield_options: {filter_options: {horizon: 30}}
    grid:                             # cartesian product, the last key varying fastest
      seed: [0, 1, 2]
      shield_options.filter_options.beta: [1.0, 3.0, 6.0]   # dotted keys reach nested dicts
    resources: {num_cpus: 1}          # Ray resources of each task (also ``memory``, bytes)
    retries: 2                        # Ray re-runs a task whose worker process died
    eval: {episodes: 5}               # optional separate final evaluation (see ``EvalSpec``)

``SweepSpec.from_yaml`` / ``from_dict`` validate it once, where it enters, with errors that
name the key (and the YAML 1.1 pitfalls: ``3e-4`` is a string, a bare ``off`` a bool);
``fmpc_shield.agents.grid.expand_grid`` turns it into runs.
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from fmpc_shield._validate import positive_float, positive_int
from fmpc_shield.agents.checks import check_json
from fmpc_shield.agents.config import TrainConfig
from fmpc_shield.agents.extras import import_extra
from fmpc_shield.agents.store import canonical_json
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError

yaml = import_extra("yaml", "rl", "sweep specs")

__all__ = ["DICT_FIELDS", "SEED_KEY", "EvalSpec", "SweepSpec", "grid_path"]

#: The grid key that names the seed; ``aggregate`` groups over everything else.
SEED_KEY = "seed"
SPEC_KEYS = ("name", "base", "grid", "resources", "retries", "eval")
RESOURCE_KEYS = ("num_cpus", "memory")
EVAL_KEYS = ("episodes", "seed", "deterministic")
#: ``TrainConfig`` fields that hold nested dicts (dotted grid keys may reach inside them).
DICT_FIELDS = ("shield_options", "env_config", "lagrangian_options")
# PyYAML (YAML 1.1) reads 1e-3 and 1.0e3 as strings: a float needs a dot and a signed exponent.
_YAML_STRING_FLOAT = re.compile(r"^[-+]?(\d+(\.\d*)?|\.\d+)[eE][-+]?\d+$")


def _check_yaml_numbers(value: Any, name: str) -> None:
    """Reject strings PyYAML made of numbers written without a dot or exponent sign."""
    if isinstance(value, str) and _YAML_STRING_FLOAT.match(value.strip()):
        raise InvalidArgumentError(
            f"{name} is the string {value!r}: YAML 1.1 (PyYAML) reads a float only with a dot "
            f"and a signed exponent; write {float(value)!r} or e.g. 1.0e-3"
        )
    if isinstance(value, Mapping):
        for key, item in value.items():
            _check_yaml_numbers(item, f"{name}[{key!r}]")
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_yaml_numbers(item, f"{name}[{i}]")


def _check_yaml_shield(value: Any, name: str) -> None:
    """``shield: off`` in YAML 1.1 is the bool False; say so instead of a confusing type error."""
    if isinstance(value, bool):
        raise InvalidArgumentError(
            f"{name} is the bool {value}: YAML 1.1 (PyYAML) reads a bare off/on/no/yes as a "
            "bool; quote the variant, e.g. shield: 'off'"
        )


def _json_value(value: Any, name: str) -> Any:
    """A deep copy of ``value``, checked to be JSON without YAML's string-floats."""
    check_json(value, name)
    _check_yaml_numbers(value, name)
    return copy.deepcopy(value)


def _section(value: Any, key: str, allowed: tuple[str, ...]) -> Mapping[str, Any]:
    """``spec[key]``, checked to be a mapping with keys among ``allowed``."""
    if not isinstance(value, Mapping):
        raise ArgumentTypeError(f"spec[{key!r}] must be a mapping, got {value!r}")
    bad = sorted(str(k) for k in set(value) - set(allowed))
    if bad:
        raise InvalidArgumentError(f"spec[{key!r}] has unknown keys {bad}; allowed: {allowed}")
    return value


def _train_fields() -> tuple[str, ...]:
    return tuple(f.name for f in fields(TrainConfig))


def grid_path(key: object, name: str) -> tuple[str, ...]:
    """The components of a dotted grid key, checked against ``TrainConfig``'s fields."""
    if not isinstance(key, str) or not key:
        raise ArgumentTypeError(f"{name} keys must be non-empty strings, got {key!r}")
    parts = tuple(key.split("."))
    if any(not p for p in parts):
        raise InvalidArgumentError(f"{name}[{key!r}]: a dotted key must not have empty components")
    head = parts[0]
    allowed = tuple(f for f in _train_fields() if f != "out")
    if head == "out":
        raise InvalidArgumentError(
            f"{name}[{key!r}]: the sweep sets TrainConfig.out (DIR/runs/<run-id>)"
        )
    if head not in allowed:
        raise InvalidArgumentError(
            f"{name}[{key!r}]: {head!r} is not a TrainConfig field; fields: {allowed}"
        )
    if len(parts) > 1 and head not in DICT_FIELDS:
        raise InvalidArgumentError(
            f"{name}[{key!r}]: only the dict fields {DICT_FIELDS} take dotted keys, "
            f"{head!r} is not one"
        )
    return parts


@dataclass(frozen=True)
class EvalSpec:
    """A separate final evaluation of the trained model (``fmpc_shield.agents.evaluate.evaluate``).

    Without it the headline evaluation is the one ``train`` runs after training
    (``n_eval_episodes`` episodes from ``eval_seed``).

    Attributes:
        episodes: episodes, ``>= 1``.
        seed: seed of the first episode, ``>= 0``; None: the config's ``eval_seed``.
        deterministic: act with the policy's mode.
    """

    episodes: int
    seed: int | None = None
    deterministic: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "episodes", positive_int(self.episodes, "spec['eval']['episodes']")
        )
        if self.seed is not None:
            if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
                raise ArgumentTypeError(
                    f"spec['eval']['seed'] must be an integer, got {self.seed!r}"
                )
            if self.seed < 0:
                raise InvalidArgumentError(f"spec['eval']['seed'] must be >= 0, got {self.seed}")
            object.__setattr__(self, "seed", int(self.seed))
        if not isinstance(self.deterministic, bool):
            raise ArgumentTypeError(
                f"spec['eval']['deterministic'] must be a bool, got {self.deterministic!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "seed": self.seed, "deterministic": self.deterministic}


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep spec (see the module doc for the YAML form).

    Attributes:
        base: ``TrainConfig`` fields shared by every run (``out`` excluded: the sweep sets it).
        grid: ``(key, values)`` pairs in spec order; a key is a ``TrainConfig`` field or a dotted
            path into ``shield_options`` / ``env_config``; values are non-empty, duplicate-free.
        num_cpus: Ray CPUs per task, ``> 0``; also the runs' ``torch_threads`` (at least 1)
            unless ``base`` sets it.
        memory: Ray memory (bytes) per task, or None.
        retries: how many times Ray re-runs a task whose worker process died, ``>= 0`` (an
            exception raised by the run is not retried: it would raise again).
        evaluation: a separate final evaluation, or None.
        name: a title.
    """

    base: Mapping[str, Any]
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    num_cpus: float = 1.0
    memory: int | None = None
    retries: int = 2
    evaluation: EvalSpec | None = None
    name: str = "sweep"

    def __post_init__(self) -> None:
        if not isinstance(self.base, Mapping):
            raise ArgumentTypeError(
                f"spec['base'] must be a mapping, got {type(self.base).__name__}"
            )
        base = _json_value(dict(self.base), "spec['base']")
        for key in base:
            if not isinstance(key, str):
                raise ArgumentTypeError(f"spec['base'] keys must be strings, got {key!r}")
            if key == "out":
                raise InvalidArgumentError(
                    "spec['base']['out']: the sweep sets TrainConfig.out itself"
                )
            if key not in _train_fields():
                raise InvalidArgumentError(
                    f"spec['base'][{key!r}] is not a TrainConfig field; fields: {_train_fields()}"
                )
        if "shield" in base:
            _check_yaml_shield(base["shield"], "spec['base']['shield']")
        object.__setattr__(self, "base", base)

        if isinstance(self.grid, Mapping):
            raise ArgumentTypeError(
                "SweepSpec.grid must be (key, values) pairs; use SweepSpec.from_dict"
            )
        grid: list[tuple[str, tuple[Any, ...]]] = []
        paths: list[tuple[str, ...]] = []
        for entry in self.grid:
            key, values = entry
            parts = grid_path(key, "spec['grid']")
            name = f"spec['grid'][{key!r}]"
            if isinstance(values, (str, bytes, Mapping)) or not isinstance(values, (list, tuple)):
                raise ArgumentTypeError(f"{name} must be a list of values, got {values!r}")
            if len(values) == 0:
                raise InvalidArgumentError(f"{name} must be a non-empty list of values")
            values = tuple(_json_value(v, f"{name}[{i}]") for i, v in enumerate(values))
            if key == "shield":
                for i, v in enumerate(values):
                    _check_yaml_shield(v, f"{name}[{i}]")
            seen: dict[str, Any] = {}
            for v in values:
                canon = canonical_json(v)
                if canon in seen:
                    raise InvalidArgumentError(
                        f"{name} repeats the value {v!r} (equal to {seen[canon]!r})"
                    )
                seen[canon] = v
            for other in paths:
                short, long = sorted((parts, other), key=len)
                if long[: len(short)] == short:
                    raise InvalidArgumentError(
                        f"spec['grid'] keys {'.'.join(other)!r} and {key!r} overlap (one is "
                        "inside the other)"
                    )
            paths.append(parts)
            grid.append((key, values))
        object.__setattr__(self, "grid", tuple(grid))

        object.__setattr__(
            self, "num_cpus", positive_float(self.num_cpus, "spec['resources']['num_cpus']")
        )
        if self.memory is not None:
            object.__setattr__(
                self, "memory", positive_int(self.memory, "spec['resources']['memory']")
            )
        if isinstance(self.retries, bool) or not isinstance(self.retries, (int, np.integer)):
            raise ArgumentTypeError(f"spec['retries'] must be an integer, got {self.retries!r}")
        if self.retries < 0:
            raise InvalidArgumentError(f"spec['retries'] must be >= 0, got {self.retries}")
        object.__setattr__(self, "retries", int(self.retries))
        if self.evaluation is not None and not isinstance(self.evaluation, EvalSpec):
            raise ArgumentTypeError(
                f"SweepSpec.evaluation must be an EvalSpec, got {self.evaluation!r}"
            )
        if not isinstance(self.name, str) or not self.name:
            raise ArgumentTypeError(f"spec['name'] must be a non-empty string, got {self.name!r}")

    @property
    def keys(self) -> tuple[str, ...]:
        """The grid keys, in spec order."""
        return tuple(key for key, _ in self.grid)

    @property
    def swept_keys(self) -> tuple[str, ...]:
        """The grid keys other than the seed: what a grid point is, over seeds."""
        return tuple(key for key in self.keys if key != SEED_KEY)

    @property
    def size(self) -> int:
        """Number of grid points (runs)."""
        return math.prod(len(values) for _, values in self.grid)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, default_name: str = "sweep") -> SweepSpec:
        """Validate a spec mapping (the parsed YAML); errors name the offending key."""
        if not isinstance(data, Mapping):
            raise ArgumentTypeError(f"a sweep spec must be a mapping, got {type(data).__name__}")
        unknown = sorted(str(k) for k in set(data) - set(SPEC_KEYS))
        if unknown:
            raise InvalidArgumentError(f"spec has unknown keys {unknown}; allowed: {SPEC_KEYS}")
        if "base" not in data:
            raise InvalidArgumentError(
                "spec['base'] is required (the TrainConfig fields of every run)"
            )
        grid = data.get("grid") or {}
        if not isinstance(grid, Mapping):
            raise ArgumentTypeError(
                f"spec['grid'] must be a mapping of key: [values], got {grid!r}"
            )
        resources = _section(data.get("resources") or {}, "resources", RESOURCE_KEYS)
        evaluation = data.get("eval")
        if evaluation is not None:
            _section(evaluation, "eval", EVAL_KEYS)
            if "episodes" not in evaluation:
                raise InvalidArgumentError(
                    "spec['eval']['episodes'] is required when spec['eval'] is given"
                )
            evaluation = EvalSpec(**evaluation)
        return cls(
            base=data["base"] if data["base"] is not None else {},
            grid=tuple(grid.items()),
            num_cpus=resources.get("num_cpus", 1.0),
            memory=resources.get("memory"),
            retries=data.get("retries", 2),
            evaluation=evaluation,
            name=data.get("name", default_name),
        )

    @classmethod
    def from_yaml(cls, path: str | Path) -> SweepSpec:
        """Read and validate a YAML spec (``yaml.safe_load``); its name defaults to the stem."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"spec file not found: {path}")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise InvalidArgumentError(f"spec file {path} is not valid YAML: {exc}") from exc
        return cls.from_dict(data, default_name=path.stem)

    def to_dict(self) -> dict[str, Any]:
        """The spec as the mapping ``from_dict`` reads."""
        resources: dict[str, Any] = {"num_cpus": self.num_cpus}
        if self.memory is not None:
            resources["memory"] = self.memory
        return {
            "name": self.name,
            "base": copy.deepcopy(dict(self.base)),
            "grid": {key: list(values) for key, values in self.grid},
            "resources": resources,
            "retries": self.retries,
            "eval": None if self.evaluation is None else self.evaluation.to_dict(),
        }

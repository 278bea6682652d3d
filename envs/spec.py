"""What each environment promises, as data: ids, spaces, reward, episode end, info and config.

The environment pages of the documentation site render their tables from these specs
(``EnvSpec.table``; the site's hook ``docs/hooks/fmpc_docs.py`` puts them in place), and
``tests/test_docs.py`` holds each spec to its environment's behaviour: the registered ids, the
observation's size and bounds, the action's map onto the input box, the reward recomputed
from its terms, the episode end, the keys and types of ``info`` at ``reset`` and ``step``, and
the configuration keys with their defaults. The configuration table is read from the config
dataclasses themselves (their fields, defaults and ``Attributes:`` docstrings), so it is never
written twice.

Each platform's spec is in its folder (``fmpc_shield.envs.car.spec.ACKERMANN``,
``fmpc_shield.envs.quadrotor.spec.QUADROTOR``), built from the pieces here that every barrier
environment shares (``BARRIER_REWARD``, ``TIME_LIMIT_END``, the event counters' info entries);
``fmpc_shield.envs.catalog.SPECS`` maps each page name to its spec. ``SHIELD_INFO`` is
``info["shield"]``, which ``fmpc_shield.wrappers.FMPCShield`` adds to the info of whatever
environment it wraps.
"""

from __future__ import annotations

import inspect
import re
from dataclasses import MISSING, dataclass, fields
from typing import Any

import numpy as np

from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.registration import MAX_EPISODE_STEPS

__all__ = [
    "APPEAR_SKIPPED_INFO",
    "BARRIER_REWARD",
    "SHIELD_INFO",
    "TABLES",
    "TIME_LIMIT_END",
    "UNCERTIFIED_STEPS_INFO",
    "ActionEntry",
    "ConfigEntry",
    "EndCondition",
    "EnvSpec",
    "InfoEntry",
    "ObservationEntry",
    "RegisteredId",
    "RewardTerm",
    "attribute_docs",
    "info_table",
]

#: The tables an ``EnvSpec`` renders, in page order.
TABLES = ("ids", "action", "observation", "reward", "episode_end", "info", "config")


@dataclass(frozen=True)
class RegisteredId:
    """A Gymnasium id (``gymnasium.make(id)``) and what it makes."""

    id: str
    meaning: str


@dataclass(frozen=True)
class ActionEntry:
    """Action component ``index``: ``-1`` maps to ``low``, ``+1`` to ``high``, affinely."""

    index: int
    name: str
    input: str
    low: float
    high: float


@dataclass(frozen=True)
class ObservationEntry:
    """Observation entries ``first .. first + size - 1`` (default config), in ``[low, high]``."""

    first: int
    size: int
    meaning: str
    low: float
    high: float

    @property
    def indices(self) -> range:
        return range(self.first, self.first + self.size)

    @property
    def label(self) -> str:
        """The index column: ``"3"``, ``"1, 2"`` or ``"8 .. 23"``."""
        last = self.first + self.size - 1
        if self.size == 1:
            return str(self.first)
        if self.size == 2:
            return f"{self.first}, {last}"
        return f"{self.first} .. {last}"


@dataclass(frozen=True)
class RewardTerm:
    """``sign * config[weight] * factor``, added on the steps where ``when`` holds.

    ``factor`` is ``"progress"`` (the decrease of the distance to the goal over the step, m) or
    ``"1"``; ``when`` is ``"every step"``, ``"on success"`` or ``"on a violation"``.
    """

    weight: str
    sign: int
    factor: str
    when: str


@dataclass(frozen=True)
class EndCondition:
    """An episode ends (``outcome``: ``"terminated"`` or ``"truncated"``) when ``when`` holds
    and the boolean config key ``gate`` (if any) is set."""

    outcome: str
    when: str
    gate: str | None
    meaning: str


@dataclass(frozen=True)
class InfoEntry:
    """An ``info`` key, the type of its value, its meaning (and its value at reset, if fixed).

    ``type`` is the value's exact type at reset and on every step: a number has one numpy
    dtype (``np.float32`` for a cost, ``np.float64`` for a measurement, ``np.int64`` for a
    counter), a flag is a Python ``bool``; the table shows its ``__name__``.
    """

    key: str
    type: type
    meaning: str
    at_reset: str | None = None


@dataclass(frozen=True)
class ConfigEntry:
    """A configuration key: its default, the dataclass that holds it and its meaning."""

    key: str
    default: Any
    owner: str
    meaning: str


def attribute_docs(cls: type) -> dict[str, str]:
    """The ``Attributes:`` sections of the Google-style docstrings of ``cls`` and its bases,
    ``{name: text}``: a field declared in a base (``fmpc_shield.envs.config.BarrierEnvConfig``)
    is documented there, and an entry of a subclass wins over its base's.

    Raises:
        ValueError: a dataclass field of ``cls`` has no entry.
    """
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        out.update(_attribute_section(vars(klass).get("__doc__")))
    missing = [f.name for f in fields(cls) if f.name not in out]
    if missing:
        raise InvalidArgumentError(
            f"{cls.__name__}'s docstring has no Attributes entry for {missing}"
        )
    return out


def _attribute_section(docstring: str | None) -> dict[str, str]:
    """The ``Attributes:`` section of one docstring, ``{name: text}`` (empty if it has none)."""
    doc = inspect.cleandoc(docstring or "")
    section = doc.split("Attributes:", 1)[1] if "Attributes:" in doc else ""
    out: dict[str, str] = {}
    name = None
    for line in section.splitlines():
        entry = re.match(r"^    (\w+): (.*)$", line)
        if entry:
            name = entry.group(1)
            out[name] = entry.group(2).strip()
        elif name is not None and line.startswith("        "):
            out[name] += " " + line.strip()
        elif line.strip():
            break  # the next section
    return out


def _markdown(header: tuple[str, ...], rows: list[tuple[object, ...]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    # a pipe inside a code span stays in its cell (Python-Markdown's tables)
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _number(x: float) -> str:
    return f"{x:g}"


def info_table(entries: tuple[InfoEntry, ...]) -> str:
    """The Markdown table of ``info`` entries (an ``at reset`` column when any has one)."""
    with_reset = any(e.at_reset is not None for e in entries)
    header = ("key", "type", "meaning", "at reset") if with_reset else ("key", "type", "meaning")
    rows = []
    for e in entries:
        row: tuple[object, ...] = (f"`{e.key}`", e.type.__name__, e.meaning)
        rows.append((*row, e.at_reset or "") if with_reset else row)
    return _markdown(header, rows)


@dataclass(frozen=True)
class EnvSpec:
    """Everything an environment's page tables show (module docstring)."""

    title: str
    env_class: str
    config_classes: tuple[type, ...]
    ids: tuple[RegisteredId, ...]
    action: tuple[ActionEntry, ...]
    observation: tuple[ObservationEntry, ...]
    reward: tuple[RewardTerm, ...]
    episode_end: tuple[EndCondition, ...]
    info: tuple[InfoEntry, ...]

    def config(self) -> tuple[ConfigEntry, ...]:
        """Every field of the config dataclasses, in order, with its default and docstring."""
        out = []
        for cls in self.config_classes:
            docs = attribute_docs(cls)
            for f in fields(cls):
                default = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
                out.append(ConfigEntry(f.name, default, cls.__name__, docs[f.name]))
        return tuple(out)

    def table(self, name: str) -> str:
        """The Markdown table ``name`` (one of ``TABLES``)."""
        if name not in TABLES:
            raise InvalidArgumentError(
                f"EnvSpec.table: unknown table {name!r}; the tables are {TABLES}"
            )
        if name == "ids":
            return _markdown(("id", "what it makes"), [(f"`{i.id}`", i.meaning) for i in self.ids])
        if name == "action":
            rows = [
                (a.index, a.name, a.input, _number(a.low), _number(a.high)) for a in self.action
            ]
            return _markdown(("index", "action", "input", "-1 maps to", "+1 maps to"), rows)
        if name == "observation":
            rows = [
                (o.label, o.meaning, f"[{_number(o.low)}, {_number(o.high)}]")
                for o in self.observation
            ]
            return _markdown(("index", "observation", "range"), rows)
        if name == "reward":
            rows = [
                ("+" if r.sign > 0 else "-", f"`{r.weight}`", r.factor, r.when) for r in self.reward
            ]
            return _markdown(("sign", "weight (config key)", "times", "when"), rows)
        if name == "episode_end":
            rows = [
                (e.outcome, e.when, "-" if e.gate is None else f"`{e.gate}`", e.meaning)
                for e in self.episode_end
            ]
            return _markdown(("outcome", "when", "only if (config key)", "what it means"), rows)
        if name == "info":
            return info_table(self.info)
        rows = [(f"`{c.key}`", f"`{c.default!r}`", c.owner, c.meaning) for c in self.config()]
        return _markdown(("key", "default", "in", "meaning"), rows)


# ------------------------------------------ what every barrier env (``BarrierEnv``) shares

#: The reward of ``BarrierEnv._reward``: progress, time penalty, success bonus, violation.
BARRIER_REWARD = (
    RewardTerm("progress_weight", +1, "progress", "every step"),
    RewardTerm("time_penalty", -1, "1", "every step"),
    RewardTerm("success_bonus", +1, "1", "on success"),
    RewardTerm("violation_penalty", -1, "1", "on a violation"),
)
#: The one truncation: the registered ``TimeLimit``.
TIME_LIMIT_END = EndCondition(
    "truncated",
    "time limit",
    None,
    f"never by the environment itself: `gymnasium.make` adds a `TimeLimit` of "
    f"`MAX_EPISODE_STEPS = {MAX_EPISODE_STEPS}` steps (`max_episode_steps=N` changes "
    f"it); a directly constructed env has no limit",
)
#: ``info["appear_skipped"]`` (``BarrierTimeline.skipped``).
APPEAR_SKIPPED_INFO = InfoEntry(
    "appear_skipped", np.int64, "appear events dropped so far (not admissible within their delay)"
)
#: ``info["uncertified_steps"]`` (``BarrierTimeline.uncertified``).
UNCERTIFIED_STEPS_INFO = InfoEntry(
    "uncertified_steps", np.int64, "steps this episode that ended uncertified, whatever came before"
)


#: ``info["shield"]``, added by ``FMPCShield`` at reset and on every step.
SHIELD_INFO = (
    InfoEntry(
        "intervened", bool, "the applied action differs from the agent's (clipped) one", "False"
    ),
    InfoEntry(
        "correction",
        np.float64,
        "`|a_applied - a_agent|` in action units (the agent's clipped)",
        "0.0",
    ),
    InfoEntry(
        "xi", np.float64, "the FMPC-CBF slack at the optimum (nan when no QP was solved)", "nan"
    ),
    InfoEntry("status", str, 'the filter\'s `FilterStatus` value, e.g. `"optimal"`', '"reset"'),
    InfoEntry(
        "infeasible", bool, "the filter's QP was not solved (a filter backup was used)", "False"
    ),
    InfoEntry(
        "solver_fault",
        bool,
        "of those, the backend raised or answered garbage (`FilterResult.solver_fault`)",
        "False",
    ),
    InfoEntry(
        "backup_used", bool, "the gatekeeper flew a backup instead of the filter's input", "False"
    ),
    InfoEntry(
        "certified",
        bool,
        "the state had a certified backup (True with `certify=False`)",
        "the start's",
    ),
)

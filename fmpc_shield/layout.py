"""Scenes from a layout file: the loader of ``docs/layouts.md``'s format and the shipped layouts.

A layout file states a whole scene, for one platform: its arena (one keep-in barrier), its
keep-out barriers (static or moving), the start and the goal. ``load_layout(source)`` reads
one (a path, ``.json`` with the standard library, ``.yaml`` / ``.yml`` with PyYAML, or the
name of a shipped layout, ``LAYOUTS``) and returns a frozen ``Layout``; ``parse_layout`` does
the same for data already read. Both environments build their scene from one
(``config={"scene_file": ...}``); this module builds only the barriers, and imports no
environment.

**Validation.** Every entry is checked where it enters, once: unknown keys and unknown kinds
are refused, every value is checked for its type, shape and range, and a barrier's own checks
(a convex outline, a positive size) run as it is built; each message starts with the source
and the entry's place (``car_park.json: barriers[3].size: ...``). The kinds are one table,
``KINDS``, from ``(platform, kind)`` to the keys a kind takes (each with its check and its
default) and its constructor: the car's are planar, the quadrotor's 3-D, and ``box`` is a
rotated rectangle (``ConvexPolygon.box``) for the car, a ``Box`` for the quadrotor. A
``union`` is one barrier per piece (a non-convex obstacle); a ``motion`` makes the barrier a
``MovingBarrier``. A quadrotor start of three numbers is the hover state there
(``Quadrotor.hover``: zero velocity, level, hover thrust), stated in full in ``Layout.start``.

The shipped layouts live in ``fmpc_shield/layouts/`` (package data): ``LAYOUTS`` names them,
``shipped_layout(name)`` loads one.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import resources
from os import PathLike, fspath
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from fmpc_shield.barriers import (
    Barrier,
    Box,
    Circle,
    ConvexPolygon,
    Ellipse,
    Ellipsoid,
    KeepInBox,
    KeepInEllipse,
    KeepInPolygon,
    MovingBarrier,
    Sphere,
    rotation_zyx,
)
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.layout_values import check_keys, fail, mapping, number, points, positive, vector
from fmpc_shield.models.quadrotor import Quadrotor

__all__ = ["FORMAT", "KINDS", "LAYOUTS", "Layout", "load_layout", "parse_layout", "shipped_layout"]

Array = NDArray[np.float64]

#: The format's version, the file's ``format``.
FORMAT = 1
#: The platforms a layout is for, and the length of a start state given in full.
PLATFORMS = {"car": 4, "quadrotor": 9}
#: The goal's dimension per platform.
_GOAL_DIM = {"car": 2, "quadrotor": 3}
#: The top-level keys: required, then optional.
_REQUIRED = ("format", "platform", "arena", "start", "goal")
_OPTIONAL = ("name", "barriers")


@dataclass(frozen=True, eq=False)
class Layout:
    """A scene read from a layout file.

    Attributes:
        name: its label (the file's ``name``, else the file's stem).
        platform: ``"car"`` or ``"quadrotor"``.
        arena: the keep-in barrier.
        static: the keep-out barriers that do not move (a union's pieces one by one).
        moving: those with a ``motion``.
        start: the start state in the platform's layout (the car ``[px, py, theta, s]``, the
            quadrotor ``[p, v, alpha, beta, c]``).
        goal: the goal position (m).
    """

    name: str
    platform: str
    arena: Barrier
    static: tuple[Barrier, ...]
    moving: tuple[MovingBarrier, ...]
    start: Array
    goal: Array


# ------------------------------------------------------------------------------ the kinds


class Kind(NamedTuple):
    """One barrier kind of the format: its role, its keys and its constructor.

    Attributes:
        role: ``"keep_out"``, ``"keep_in"`` (an arena) or ``"union"``.
        keys: each key's check, ``check(value, place)`` returning the value to build with.
        defaults: the optional keys' values when absent.
        build: the barrier from the checked values (keywords).
    """

    role: str
    keys: Mapping[str, Callable[[object, str], Any]]
    defaults: Mapping[str, Any]
    build: Callable[..., Barrier]


_ANGLES = {"yaw": 0.0, "pitch": 0.0, "roll": 0.0}


def _entry(role: str, build: Callable[..., Barrier], keys: dict, **defaults: Any) -> Kind:
    """A ``Kind`` (its optional keys' defaults as keywords)."""
    return Kind(role, keys, defaults, build)


#: ``(platform, kind)`` -> the kind (``docs/layouts.md``'s table).
KINDS: dict[tuple[str, str], Kind] = {
    ("car", "circle"): _entry(
        "keep_out", Circle, {"center": vector(2), "radius": positive}
    ),
    ("car", "ellipse"): _entry(
        "keep_out", Ellipse,
        {"center": vector(2), "semi_axes": vector(2, True), "angle": number}, angle=0.0,
    ),
    ("car", "polygon"): _entry("keep_out", ConvexPolygon, {"vertices": points}),
    ("car", "box"): _entry(
        "keep_out", ConvexPolygon.box,
        {"center": vector(2), "size": vector(2, True), "angle": number}, angle=0.0,
    ),
    ("car", "union"): _entry("union", lambda **kw: None, {"pieces": lambda v, p: v}),
    ("car", "keep_in_ellipse"): _entry(
        "keep_in", KeepInEllipse,
        {"center": vector(2), "semi_axes": vector(2, True), "angle": number}, angle=0.0,
    ),
    ("car", "keep_in_polygon"): _entry("keep_in", KeepInPolygon, {"vertices": points}),
    ("car", "keep_in_box"): _entry(
        "keep_in", KeepInPolygon.box,
        {"center": vector(2), "size": vector(2, True), "angle": number}, angle=0.0,
    ),
    ("quadrotor", "sphere"): _entry(
        "keep_out", Sphere, {"center": vector(3), "radius": positive}
    ),
    ("quadrotor", "ellipsoid"): _entry(
        "keep_out",
        lambda center, semi_axes, yaw, pitch, roll: Ellipsoid(
            center, semi_axes, rotation_zyx(yaw, pitch, roll)
        ),
        {"center": vector(3), "semi_axes": vector(3, True),
         "yaw": number, "pitch": number, "roll": number},
        **_ANGLES,
    ),
    ("quadrotor", "box"): _entry(
        "keep_out",
        lambda center, size, yaw, pitch, roll: Box(center, size, rotation_zyx(yaw, pitch, roll)),
        {"center": vector(3), "size": vector(3, True),
         "yaw": number, "pitch": number, "roll": number},
        **_ANGLES,
    ),
    ("quadrotor", "union"): _entry("union", lambda **kw: None, {"pieces": lambda v, p: v}),
    ("quadrotor", "keep_in_box"): _entry(
        "keep_in", KeepInBox, {"lower": vector(3), "upper": vector(3)}
    ),
}  # fmt: skip


def _kinds(platform: str, role: str) -> list[str]:
    return sorted(k for (p, k), kind in KINDS.items() if p == platform and kind.role == role)


def _kind(entry: Mapping[str, Any], place: str, platform: str, roles: tuple[str, ...]) -> Kind:
    """The entry's kind, refused unless it is one of ``roles`` for ``platform``."""
    name = entry.get("kind")
    allowed = sorted(k for r in roles for k in _kinds(platform, r))
    kind = KINDS.get((platform, name)) if isinstance(name, str) else None
    if kind is None:
        named = isinstance(name, str)
        other = [p for p in PLATFORMS if named and p != platform and (p, name) in KINDS]
        why = f" (a {other[0]} kind)" if other else ""
        raise fail(f"{place}.kind", f"unknown kind {name!r}{why}; the {platform} takes {allowed}")
    if kind.role not in roles:
        raise fail(f"{place}.kind", f"a {name} cannot stand here; it must be one of {allowed}")
    return kind


def _barrier(entry: object, place: str, platform: str, roles: tuple[str, ...]) -> Barrier:
    """One convex barrier (a keep-out of ``roles``, or the arena) from its entry."""
    entry = mapping(entry, place)
    kind = _kind(entry, place, platform, roles)
    required = tuple(k for k in kind.keys if k not in kind.defaults)
    optional = tuple(k for k in kind.keys if k in kind.defaults)
    body = {k: v for k, v in entry.items() if k != "kind"}
    check_keys(body, place, required, optional, f"a {entry['kind']}")
    values = {k: check(entry[k], f"{place}.{k}") for k, check in kind.keys.items() if k in entry}
    try:
        return kind.build(**{**kind.defaults, **values})
    except InvalidArgumentError as exc:  # the class's own rule, said at the entry's place
        raise fail(place, str(exc)) from exc


def _barriers(
    entries: object, platform: str
) -> tuple[tuple[Barrier, ...], tuple[MovingBarrier, ...]]:
    """The ``barriers`` list: static ones (a union's pieces one by one) and moving ones."""
    if not isinstance(entries, list):
        raise fail("barriers", f"must be a list of barrier entries, got {entries!r}")
    static: list[Barrier] = []
    moving: list[MovingBarrier] = []
    for i, entry in enumerate(entries):
        place = f"barriers[{i}]"
        entry = mapping(entry, place)
        kind = _kind(entry, place, platform, ("keep_out", "union"))
        body = {k: v for k, v in entry.items() if k != "motion"}
        if kind.role == "union":
            check_keys(body, place, ("kind", "pieces"), (), "a union")
            if "motion" in entry:
                raise fail(f"{place}.motion", "a union cannot move: give a moving barrier alone")
            pieces = entry["pieces"]
            if not isinstance(pieces, list) or not pieces:
                raise fail(f"{place}.pieces", f"must be a non-empty list, got {pieces!r}")
            for j, piece in enumerate(pieces):
                static.append(_barrier(piece, f"{place}.pieces[{j}]", platform, ("keep_out",)))
            continue
        barrier = _barrier(body, place, platform, ("keep_out",))
        if "motion" not in entry:
            static.append(barrier)
            continue
        moving.append(_motion(barrier, entry["motion"], f"{place}.motion"))
    return tuple(static), tuple(moving)


def _motion(base: Barrier, entry: object, place: str) -> MovingBarrier:
    entry = mapping(entry, place)
    check_keys(entry, place, ("end", "period"), ("phase",), "a motion")
    end = vector(base.center.shape[0])(entry["end"], f"{place}.end")  # type: ignore[attr-defined]
    period = positive(entry["period"], f"{place}.period")
    phase = number(entry.get("phase", 0.0), f"{place}.phase")
    return MovingBarrier(base, end, period, phase)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- the loader


def parse_layout(data: object, *, source: str = "layout", name: str | None = None) -> Layout:
    """The ``Layout`` of already-read data (``load_layout`` reads a file first).

    Args:
        data: the file's content (a mapping, as ``json.load`` gives it).
        source: what heads every message (the file's name).
        name: the label when ``data`` has no ``name`` (default ``source``).

    Raises:
        InvalidArgumentError: naming the source, the entry's place and the rule.
    """
    try:
        return _parse(data, name if name is not None else source)
    except InvalidArgumentError as exc:
        raise InvalidArgumentError(f"{source}: {exc}") from exc


def _parse(data: object, default_name: str) -> Layout:
    top = mapping(data, "the layout")
    check_keys(top, "the layout", _REQUIRED, _OPTIONAL, "a layout")
    fmt = top["format"]
    if isinstance(fmt, bool) or fmt != FORMAT:
        raise fail("format", f"must be {FORMAT} (the only version), got {fmt!r}")
    platform = top["platform"]
    if not isinstance(platform, str) or platform not in PLATFORMS:
        raise fail("platform", f"must be one of {sorted(PLATFORMS)}, got {platform!r}")
    name = top.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise fail("name", f"must be a non-empty string, got {name!r}")
    arena = _barrier(top["arena"], "arena", platform, ("keep_in",))
    static, moving = _barriers(top.get("barriers", []), platform)
    start = _start(top["start"], platform)
    goal = vector(_GOAL_DIM[platform])(top["goal"], "goal")
    return Layout(name, platform, arena, static, moving, start, goal)


def _start(value: object, platform: str) -> Array:
    """The start state; a quadrotor's position alone is the hover state there."""
    full = PLATFORMS[platform]
    if platform == "quadrotor" and isinstance(value, list) and len(value) == 3:
        return Quadrotor().hover(vector(3)(value, "start"))
    if not isinstance(value, list) or len(value) != full:
        shapes = f"{full} numbers" + (" (or a position of 3: hover)" if full == 9 else "")
        raise fail("start", f"must be a list of {shapes}, got {value!r}")
    return vector(full)(value, "start")


def _read(path: Path) -> object:
    """The content of a ``.json`` or ``.yaml`` / ``.yml`` file."""
    suffix = path.suffix.lower()
    if suffix not in (".json", ".yaml", ".yml"):
        got = f"got {suffix!r}" if suffix else "it has no suffix"
        raise InvalidArgumentError(f"{path}: a layout file must end in .json, .yaml or .yml, {got}")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InvalidArgumentError(f"{path}: cannot read the layout file ({exc})") from exc
    if suffix == ".json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise InvalidArgumentError(f"{path}: not valid JSON ({exc})") from exc
    try:
        import yaml  # PyYAML: the rl extra installs it
    except ImportError as exc:
        raise InvalidArgumentError(
            f"{path}: a YAML layout needs PyYAML, which is not installed: pip install pyyaml "
            "(or the rl extra, fmpc-shield[rl]), or give the layout as JSON"
        ) from exc
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InvalidArgumentError(f"{path}: not valid YAML ({exc})") from exc


def load_layout(source: str | PathLike[str]) -> Layout:
    """The layout in the file ``source``, or the shipped layout of that name (``LAYOUTS``).

    Raises:
        InvalidArgumentError: the file cannot be read or parsed, or an entry breaks a rule
            (the message names the file, the entry's place and the rule).
    """
    if isinstance(source, str) and source in LAYOUTS:
        return shipped_layout(source)
    path = Path(fspath(source))
    if not path.suffix and not path.exists():  # a name, most likely misspelt
        raise InvalidArgumentError(
            f"{path}: neither a shipped layout (one of {sorted(LAYOUTS)}) nor a layout file "
            "(.json, .yaml or .yml)"
        )
    return parse_layout(_read(path), source=str(path), name=path.stem)


def shipped_layout(name: str) -> Layout:
    """The shipped layout ``name`` (one of ``LAYOUTS``)."""
    if name not in LAYOUTS:
        raise InvalidArgumentError(
            f"shipped_layout: no shipped layout {name!r}; the shipped ones are {sorted(LAYOUTS)}"
        )
    entry = resources.files("fmpc_shield").joinpath("layouts").joinpath(LAYOUTS[name])
    with resources.as_file(entry) as path:
        return parse_layout(_read(path), source=f"{name} ({LAYOUTS[name]})", name=name)


def _shipped() -> dict[str, str]:
    """``{name: file name}`` of the layouts in ``fmpc_shield/layouts/``."""
    folder = resources.files("fmpc_shield").joinpath("layouts")
    if not folder.is_dir():
        return {}
    files = (f.name for f in folder.iterdir() if f.name.endswith((".json", ".yaml", ".yml")))
    return {name.rsplit(".", 1)[0]: name for name in sorted(files)}


#: The shipped layouts: ``{name: file name}`` in ``fmpc_shield/layouts/``.
LAYOUTS: dict[str, str] = _shipped()
